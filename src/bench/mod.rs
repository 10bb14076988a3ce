//! `diver bench ...`: benchmarks that print human tables or one JSON object.

pub mod faults;
pub mod ipc;
mod ipc_floor;
pub mod nodes;
pub mod pipeline;
pub mod scale_out;

#[derive(clap::Args)]
pub struct BenchArgs {
    #[command(subcommand)]
    what: Bench,
}

#[derive(clap::Subcommand)]
enum Bench {
    /// One-way latency of iceoryx2 (WaitSet wake-up) vs zenoh (loopback TCP) between two
    /// processes, plus the CPU use of an idle subscriber.
    Ipc(ipc::IpcArgs),
    /// Planner latency (M = 20, 2 steps, batch 1), batch-8 throughput and GFLOP/s.
    Planner(diver_planner::BenchArgs),
    /// GRPO learner updates/s and scenes/s at the default sizes.
    Learner(diver_rewarder::BenchArgs),
    /// Publish synthetic frames at a fixed rate (a stand-in node for launch files).
    Source(nodes::SourceArgs),
    /// Subscribe to a topic and log its rate.
    Sink(nodes::SinkArgs),
    /// A real pipeline under fault injection (kill -9 of each node, SIGSTOP/SIGCONT): what the
    /// session kept, whether the learner resumed, how soon plans flowed again, RSS per node.
    Faults(faults::FaultsArgs),
    /// Rollouts/s a learner ingests over zenoh vs iceoryx2, wire bytes, ingress CPU, weights
    /// fan-out latency to N actors, and how many actors one learner keeps up with.
    ScaleOut(scale_out::ScaleOutArgs),
    /// The default launch unpaced (perception without `--rate`) for 60 s: scenes produced,
    /// rollouts the learner trained on vs skipped, GRPO updates/s, CPU share of each node.
    Pipeline(pipeline::PipelineArgs),
}

pub fn run(args: BenchArgs) -> anyhow::Result<()> {
    match args.what {
        Bench::Ipc(a) => ipc::run(a),
        Bench::Planner(a) => diver_planner::bench(a).map(|_| ()),
        Bench::Learner(a) => {
            let r = diver_rewarder::bench(&a)?;
            diver_rewarder::bench::print_report(&r, a.json)
        }
        Bench::Source(a) => nodes::source(a),
        Bench::Sink(a) => nodes::sink(a),
        Bench::Faults(a) => faults::run(a),
        Bench::ScaleOut(a) => scale_out::run(a),
        Bench::Pipeline(a) => pipeline::run(a),
    }
}

/// p50 / p99 of a sample of durations in µs.
pub fn percentiles(v: &mut [f64]) -> (f64, f64) {
    if v.is_empty() {
        return (f64::NAN, f64::NAN);
    }
    v.sort_by(|a, b| a.total_cmp(b));
    let at = |q: f64| v[((v.len() as f64 - 1.0) * q).round() as usize];
    (at(0.5), at(0.99))
}
