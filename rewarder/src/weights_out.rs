//! The `weights` topic's publisher, in a thread of its own.
//!
//! A planner that (re)starts takes the learner's newest weights from the topic's history before
//! its first scene (it waits 1 s for them), and iceoryx2 hands a new subscriber that history
//! only when the publisher updates its connections, at a send or an explicit call. The update
//! loop made that call once per GRPO update, and one update can outlast the planner's wait:
//! 1.9 s measured (test build, 2 loaded cores; `tests/restart.rs` then saw the restarted
//! planner answer with its start checkpoint). This thread updates the connections every
//! [`CONNECT_EVERY`] whatever the learner is doing, and sends each version it is handed.
//! History fires no event of its own; the update wakes subscribers that joined since the last
//! one ([`Publisher::update_connections`]), so a restarted planner starts with the newest
//! weights about [`CONNECT_EVERY`] after it subscribes instead of at the end of its 1 s wait.

use std::sync::mpsc::{self, RecvTimeoutError};
use std::thread::JoinHandle;
use std::time::Duration;

use anyhow::{Context, anyhow};
use diver_bus::{Bus, BusOptions, Publisher, TensorSpec, TensorsMut, schema, topics};

/// How often the thread hands history to subscribers that connected since: well inside a
/// starting planner's 1 s wait; a sleeping thread's 10 wake-ups a second cost nothing.
pub const CONNECT_EVERY: Duration = Duration::from_millis(100);

/// One version to send, and where to say whether it went out.
struct Request {
    version: u64,
    safetensors: Vec<u8>,
    done: mpsc::Sender<anyhow::Result<()>>,
}

/// The handle the update loop publishes through; dropping it ends and joins the thread.
pub struct WeightsPublisher {
    requests: Option<mpsc::Sender<Request>>,
    thread: Option<JoinHandle<()>>,
}

impl WeightsPublisher {
    /// Starts the thread and returns once its publisher is on the bus (`opts` as for
    /// [`Bus::with_options`]; the process passes the defaults).
    pub fn start(opts: BusOptions) -> anyhow::Result<Self> {
        let (requests, incoming) = mpsc::channel();
        let (ready_tx, ready_rx) = mpsc::channel();
        let thread = std::thread::Builder::new()
            .name("rewarder-weights".into())
            .spawn(move || serve(opts, incoming, ready_tx))
            .context("spawning the weights thread")?;
        match ready_rx.recv() {
            Ok(Ok(())) => Ok(WeightsPublisher {
                requests: Some(requests),
                thread: Some(thread),
            }),
            Ok(Err(e)) => Err(e.context("the weights publisher")),
            Err(_) => Err(anyhow!(
                "the weights thread ended before its publisher was up"
            )),
        }
    }

    /// Sends one version (safetensors bytes) on the topic; returns when it is out.
    pub fn publish(&self, version: u64, safetensors: Vec<u8>) -> anyhow::Result<()> {
        let (done, outcome) = mpsc::channel();
        self.requests
            .as_ref()
            .ok_or_else(|| anyhow!("the weights publisher is closed"))?
            .send(Request {
                version,
                safetensors,
                done,
            })
            .map_err(|_| anyhow!("the weights thread has ended"))?;
        outcome
            .recv()
            .map_err(|_| anyhow!("the weights thread ended while sending v{version}"))?
    }
}

impl Drop for WeightsPublisher {
    fn drop(&mut self) {
        // Closing the channel ends the thread's loop.
        self.requests = None;
        if let Some(t) = self.thread.take()
            && t.join().is_err()
        {
            tracing::warn!("the weights thread panicked");
        }
    }
}

fn serve(
    opts: BusOptions,
    incoming: mpsc::Receiver<Request>,
    ready: mpsc::Sender<anyhow::Result<()>>,
) {
    let up = Bus::with_options("rewarder-weights", opts).and_then(|bus| {
        let publisher = bus.publisher(&topics::WEIGHTS)?;
        Ok((bus, publisher))
    });
    // The bus node lives as long as its publisher.
    let (_bus, mut publisher) = match up {
        Ok(up) => {
            let _ = ready.send(Ok(()));
            up
        }
        Err(e) => {
            let _ = ready.send(Err(e.into()));
            return;
        }
    };
    loop {
        match incoming.recv_timeout(CONNECT_EVERY) {
            Ok(r) => {
                let sent = send(&mut publisher, r.version, &r.safetensors);
                let _ = r.done.send(sent);
            }
            Err(RecvTimeoutError::Timeout) => {}
            Err(RecvTimeoutError::Disconnected) => break,
        }
        match publisher.update_connections() {
            Ok(0) => {}
            Ok(joined) => tracing::debug!(joined, "weights: history handed to new subscribers"),
            Err(e) => tracing::debug!(error = %e, "weights: updating connections failed"),
        }
    }
}

fn send(publisher: &mut Publisher, version: u64, bytes: &[u8]) -> anyhow::Result<()> {
    let name = schema::weights::SAFETENSORS.name;
    let mut loan = publisher.loan(&[TensorSpec::u8(name, &[bytes.len()])])?;
    loan.header_mut().weights_version = version;
    loan.u8_mut(name)?.copy_from_slice(bytes);
    loan.send()?;
    Ok(())
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used, clippy::expect_used)]

    use super::*;

    fn opts() -> BusOptions {
        BusOptions {
            prefix: Some(format!("diver_wout_{}_", std::process::id())),
            ..BusOptions::default()
        }
    }

    /// A subscriber that connects after the last send (a restarted planner) gets that version
    /// from the history within the planner's 1 s wait while the publishing thread's owner is
    /// busy and sends nothing (an update in progress): the thread, not the next publish,
    /// hands it over, and wakes the waiting subscriber: it has the version a few
    /// [`CONNECT_EVERY`] after subscribing, not at the end of its wait (without the wake,
    /// `recv_timeout` found the history only when its 1 s ran out).
    #[test]
    fn a_late_subscriber_gets_the_newest_version_while_the_owner_is_busy() {
        let weights = WeightsPublisher::start(opts()).unwrap();
        weights.publish(6, vec![1, 2, 3]).unwrap();
        weights.publish(7, vec![4, 5, 6, 7]).unwrap();
        let bus = Bus::with_options("planner-test", opts()).unwrap();
        let mut sub = bus.subscriber(&topics::WEIGHTS).unwrap();
        assert_eq!(sub.publishers(), 1);
        let t0 = std::time::Instant::now();
        let frame = sub
            .recv_timeout(Duration::from_secs(1))
            .unwrap()
            .expect("no history within the planner's 1 s wait");
        let waited = t0.elapsed();
        // Two ticks is the expectation; five leaves room for a loaded CI machine and stays
        // half the wait it replaces.
        assert!(
            waited < 5 * CONNECT_EVERY,
            "history after {waited:?}: the new subscriber was not woken"
        );
        assert_eq!(frame.header().weights_version, 7);
        let bytes = frame.u8(schema::weights::SAFETENSORS.name).unwrap();
        assert_eq!(bytes.data, &[4, 5, 6, 7]);
        drop(weights);
    }
}
