//! `cargo run --release -p diver-planner --example bench [-- --json]`
use clap::Parser;

#[derive(Parser)]
struct Cli {
    #[command(flatten)]
    bench: diver_planner::BenchArgs,
}

fn main() -> anyhow::Result<()> {
    diver_planner::bench(Cli::parse().bench)?;
    Ok(())
}
