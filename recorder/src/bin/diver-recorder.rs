//! Standalone recorder tools (the `diver` binary offers the same as subcommands):
//! `diver-recorder record|replay|info|recover`.

use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(about = "diver session recorder: record, replay, info, recover")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Record bus topics into the next file of <session dir> until SIGINT/SIGTERM.
    Record(diver_recorder::RecorderArgs),
    /// Republish a session (file or folder) onto the bus.
    Replay(diver_recorder::ReplayArgs),
    /// Describe a session file or folder.
    Info(diver_recorder::InfoArgs),
    /// Rebuild an indexed file from an unfinished or damaged one.
    Recover(diver_recorder::RecoverArgs),
}

fn main() -> anyhow::Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info")),
        )
        .with_writer(std::io::stderr)
        .init();
    match Cli::parse().command {
        Command::Record(a) => diver_recorder::run(a),
        Command::Replay(a) => diver_recorder::run_replay(a),
        Command::Info(a) => diver_recorder::run_info(a),
        Command::Recover(a) => diver_recorder::run_recover(a),
    }
}
