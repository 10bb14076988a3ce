//! `cargo run --release -p diver-planner --example bench [-- --json]`

#![allow(clippy::unwrap_used, clippy::expect_used)] // a short example: a failure panics with its cause
use clap::Parser;

#[derive(Parser)]
struct Cli {
    #[command(flatten)]
    bench: diver_planner::BenchArgs,
}

fn main() -> anyhow::Result<()> {
    // candle 0.11 re-derives its thread count from /proc/cpuinfo on every op unless
    // RAYON_NUM_THREADS is set: that alone doubles the plan latency here (24 → 10.5 ms).
    if std::env::var_os("RAYON_NUM_THREADS").is_none() {
        let n = std::thread::available_parallelism().map_or(1, |n| n.get());
        // SAFETY: first statement of main, before any other thread exists to read the env.
        unsafe { std::env::set_var("RAYON_NUM_THREADS", n.to_string()) };
    }
    diver_planner::bench(Cli::parse().bench)?;
    Ok(())
}
