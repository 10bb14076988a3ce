//! `cargo run -p diver-rewarder --example bench_learner -- [--json]`: the learner benchmark
//! without the `diver` binary.

#![allow(clippy::unwrap_used, clippy::expect_used)] // a short example: a failure panics with its cause

use clap::Parser;
use diver_rewarder::bench::{BenchArgs, bench, print_report};

#[derive(Parser)]
struct Cli {
    #[command(flatten)]
    bench: BenchArgs,
}

fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    let report = bench(&cli.bench)?;
    print_report(&report, cli.bench.json)
}
