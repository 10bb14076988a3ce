//! `diver`: one binary for every diver process and tool (launch, perception, planner, rewarder,
//! recorder, replay, bridge, monitor, bench, train, ...). Each subcommand is a thin wrapper
//! over the crate that owns the work.

use clap::{Parser, Subcommand};

mod bench;
mod bridge;
mod launch;
mod monitor;
mod topics_cmd;
mod wire;

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

/// DIVER: reinforced diffusion planning as a pipeline of cooperating processes.
#[derive(Parser)]
#[command(name = "diver", version, about, long_about = None)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Start the pipeline of a launch file and supervise it.
    Launch(launch::LaunchArgs),
    /// Benchmarks (IPC, planner, learner) and synthetic bus sources/sinks.
    Bench(bench::BenchArgs),
    /// List the bus topic table (names, schema ids, QoS, sizes).
    Topics(topics_cmd::TopicsArgs),
    /// Mirror bus topics to zenoh (read-only) with liveliness per live node.
    Bridge(bridge::BridgeArgs),
    /// Watch a running pipeline over zenoh.
    Monitor(monitor::MonitorArgs),
    /// (internal) the subscriber side of `diver bench ipc`.
    #[command(hide = true)]
    BenchIpcPeer(bench::ipc::PeerArgs),
}

fn init_tracing() {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| {
        tracing_subscriber::EnvFilter::new("info,zenoh=warn,zenoh_transport=warn")
    });
    tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .init();
}

fn main() -> std::process::ExitCode {
    init_tracing();
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Launch(a) => match launch::run(a) {
            Ok(code) => return code,
            Err(e) => Err(e),
        },
        Command::Bench(a) => bench::run(a),
        Command::Topics(a) => topics_cmd::run(a),
        Command::Bridge(a) => bridge::run(a),
        Command::Monitor(a) => monitor::run(a),
        Command::BenchIpcPeer(a) => bench::ipc::run_peer(a),
    };
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
