//! The floor of `diver bench ipc`: the same ping between two processes over bare iceoryx2
//! (a `[u8]` publish-subscribe service plus an event service, the subscriber asleep in a WaitSet
//! it attached once), with none of diver's contract: no frame header, no tensor table, no
//! validation, no backpressure handler. What diver's bus adds on top is its figure minus this.

use std::time::Duration;

use anyhow::{Result, anyhow};
use iceoryx2::prelude::*;

use super::ipc::{
    END_MARK, Latencies, PeerProc, SIZES, ack, count_for, mono_ns, print_result, record,
};

type Ipc = ipc::Service;

/// Largest payload of the run (the publisher's segment is sized once, as the bus's is).
const MAX_LEN: usize = 16 << 20;

fn service_name(base: &str, what: &str) -> Result<ServiceName> {
    ServiceName::new(&format!("{base}/{what}")).map_err(|e| anyhow!("service name: {e:?}"))
}

/// Publisher side: spawns the floor subscriber and measures every size of [`SIZES`].
pub fn bench(samples: usize, prefix: &str) -> Result<Latencies> {
    let base = format!("{prefix}floor_{}", std::process::id());
    let node = NodeBuilder::new()
        .create::<Ipc>()
        .map_err(|e| anyhow!("iceoryx2 node: {e:?}"))?;
    let data = node
        .service_builder(&service_name(&base, "data")?)
        .publish_subscribe::<[u8]>()
        .subscriber_max_buffer_size(4)
        .open_or_create()
        .map_err(|e| anyhow!("floor service: {e:?}"))?;
    let publisher = data
        .publisher_builder()
        .initial_max_slice_len(MAX_LEN)
        .allocation_strategy(AllocationStrategy::Static)
        .create()
        .map_err(|e| anyhow!("floor publisher: {e:?}"))?;
    let notifier = node
        .service_builder(&service_name(&base, "wake")?)
        .event()
        .open_or_create()
        .map_err(|e| anyhow!("floor event: {e:?}"))?
        .notifier_builder()
        .create()
        .map_err(|e| anyhow!("floor notifier: {e:?}"))?;
    let peer = PeerProc::spawn(
        &["--transport", "iceoryx2-floor", "--service", &base],
        prefix,
    )?;
    peer.expect("ready", Duration::from_secs(20))?;
    let send = |size: usize, mark: u64| -> Result<()> {
        let sample = publisher
            .loan_slice_uninit(size.max(16))
            .map_err(|e| anyhow!("floor loan: {e:?}"))?;
        // The writer fills every byte, so the loan is never zeroed first.
        let mut sample = sample.write_from_fn(|_| 0xA5);
        let p = sample.payload_mut();
        p[..8].copy_from_slice(&mark.to_le_bytes());
        p[8..16].copy_from_slice(&mono_ns().to_le_bytes());
        sample.send().map_err(|e| anyhow!("floor send: {e:?}"))?;
        notifier
            .notify()
            .map_err(|e| anyhow!("floor notify: {e:?}"))?;
        Ok(())
    };
    // The subscriber connects on its first receive: warm up until it has acked.
    let deadline = std::time::Instant::now() + Duration::from_secs(20);
    loop {
        send(1024, 0)?;
        if peer.expect("a", Duration::from_millis(100)).is_ok() {
            break;
        }
        anyhow::ensure!(
            std::time::Instant::now() < deadline,
            "the floor subscriber never received a warm-up sample"
        );
    }
    for _ in 0..20 {
        send(1024, 0)?;
        peer.expect("a", Duration::from_secs(5))?;
    }
    for &size in &SIZES {
        for _ in 0..count_for(size, samples) {
            send(size, size as u64)?;
            peer.expect("a", Duration::from_secs(5))?;
            // Same pause as the bus run: the subscriber is asleep again when the next one comes.
            std::thread::sleep(Duration::from_micros(300));
        }
    }
    send(1024, END_MARK)?;
    let line = peer.expect("{", Duration::from_secs(20))?;
    Ok(super::ipc::parse_result(&line)?.0)
}

/// Subscriber side (`diver bench-ipc-peer --transport iceoryx2-floor --service BASE`).
pub fn peer(base: &str) -> Result<()> {
    let node = NodeBuilder::new()
        .create::<Ipc>()
        .map_err(|e| anyhow!("iceoryx2 node: {e:?}"))?;
    let data = node
        .service_builder(&service_name(base, "data")?)
        .publish_subscribe::<[u8]>()
        .subscriber_max_buffer_size(4)
        .open_or_create()
        .map_err(|e| anyhow!("floor service: {e:?}"))?;
    let subscriber = data
        .subscriber_builder()
        .buffer_size(4)
        .create()
        .map_err(|e| anyhow!("floor subscriber: {e:?}"))?;
    let listener = node
        .service_builder(&service_name(base, "wake")?)
        .event()
        .open_or_create()
        .map_err(|e| anyhow!("floor event: {e:?}"))?
        .listener_builder()
        .create()
        .map_err(|e| anyhow!("floor listener: {e:?}"))?;
    let waitset = WaitSetBuilder::new()
        .create::<Ipc>()
        .map_err(|e| anyhow!("waitset: {e:?}"))?;
    let _guard = waitset
        .attach_notification(&listener)
        .map_err(|e| anyhow!("attach: {e:?}"))?;
    println!("ready");
    std::io::Write::flush(&mut std::io::stdout())?;
    let mut lat = Latencies::new();
    let mut done = false;
    let mut failure: Option<anyhow::Error> = None;
    while !done {
        waitset
            .wait_and_process_once_with_timeout(
                |_| {
                    let _ = listener.try_wait(|_| {});
                    loop {
                        let sample = match subscriber.receive() {
                            Ok(Some(s)) => s,
                            Ok(None) => break,
                            Err(e) => {
                                failure = Some(anyhow!("floor receive: {e:?}"));
                                return CallbackProgression::Stop;
                            }
                        };
                        let now = mono_ns();
                        let p = sample.payload();
                        let (Some(mark), Some(sent)) = (word(p, 0), word(p, 8)) else {
                            continue;
                        };
                        if mark == END_MARK {
                            done = true;
                            break;
                        }
                        record(&mut lat, mark, sent, now);
                        drop(sample);
                        ack();
                    }
                    CallbackProgression::Stop
                },
                Duration::from_secs(60),
            )
            .map_err(|e| anyhow!("wait: {e:?}"))?;
        if let Some(e) = failure.take() {
            return Err(e);
        }
    }
    print_result(&lat, f64::NAN);
    Ok(())
}

/// The little-endian u64 at `at`, if the payload is long enough.
fn word(p: &[u8], at: usize) -> Option<u64> {
    let bytes: [u8; 8] = p.get(at..at + 8)?.try_into().ok()?;
    Some(u64::from_le_bytes(bytes))
}
