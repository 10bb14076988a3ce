//! Synthetic bus nodes for exercising launch files, the bridge and monitors without the model:
//! `diver bench source` publishes frames at a fixed rate, `diver bench sink` counts them.

use std::time::{Duration, Instant};

use anyhow::Result;
use diver_bus::schema::bench::{DATA, X};
use diver_bus::{Bus, BusError, TensorSpec, TensorsMut, topics};

#[derive(clap::Args)]
pub struct SourceArgs {
    /// Topic to publish.
    #[arg(long, default_value = "scene")]
    topic: String,
    /// Frames per second.
    #[arg(long, default_value_t = 10.0)]
    hz: f64,
    /// Bytes of the `data` tensor.
    #[arg(long, default_value_t = 4096)]
    size: usize,
}

#[derive(clap::Args)]
pub struct SinkArgs {
    #[arg(long, default_value = "scene")]
    topic: String,
}

pub fn source(args: SourceArgs) -> Result<()> {
    let spec = topics::by_name(&args.topic)?;
    let bus = Bus::new("bench_source")?;
    let mut publisher = bus.publisher(spec)?;
    bus.ready()?;
    let period = Duration::from_secs_f64(1.0 / args.hz.max(0.001));
    let start = Instant::now();
    let mut n = 0u64;
    while !bus.should_stop() {
        let mut loan = publisher.loan(&[
            TensorSpec::u8(DATA.name, &[args.size]),
            TensorSpec::f32(X.name, &[6, 2]),
        ])?;
        loan.header_mut().sim_time_ns = (n as f64 * period.as_secs_f64() * 1e9) as i64;
        loan.f32_mut(X.name)?.fill(n as f32);
        loan.u8_mut(DATA.name)?.fill((n % 251) as u8);
        loan.send()?;
        n += 1;
        let next = start + period.mul_f64(n as f64);
        std::thread::sleep(next.saturating_duration_since(Instant::now()));
    }
    tracing::info!(sent = n, "source stopped");
    Ok(())
}

pub fn sink(args: SinkArgs) -> Result<()> {
    let spec = topics::by_name(&args.topic)?;
    let bus = Bus::new("bench_sink")?;
    let mut sub = bus.subscriber(spec)?;
    bus.ready()?;
    let mut last_report = Instant::now();
    let mut since = 0u64;
    loop {
        match sub.recv_timeout(Duration::from_secs(1)) {
            Ok(Some(_)) => since += 1,
            Ok(None) => {}
            Err(BusError::TerminationRequested) => break,
            Err(e) if e.is_frame_error() => tracing::warn!("bad frame: {e}"),
            Err(e) => return Err(e.into()),
        }
        if last_report.elapsed() >= Duration::from_secs(5) {
            let s = sub.stats();
            tracing::info!(
                hz = since as f64 / last_report.elapsed().as_secs_f64(),
                received = s.received,
                gaps = s.gaps,
                rejected = s.rejected,
                "sink"
            );
            since = 0;
            last_report = Instant::now();
        }
    }
    Ok(())
}
