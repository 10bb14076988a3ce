//! diver-recorder: the session file of a diver pipeline.
//!
//! - [`writer`]: one MCAP file per session: an exact channel per bus topic (frame header +
//!   payload as received, layout in [`layout`] and the README), Foxglove channels derived from
//!   the frames ([`viz`]), metadata, and every weights version as an attachment.
//! - [`record`]: the recorder process (`diver recorder` / `diver record`).
//! - [`reader`], [`session`]: a tolerant streaming reader (an unfinished file ends with a
//!   warning; a corrupt one is an error naming the byte offset).
//! - [`info`], [`recover`], [`replay`], [`verify`]: the `diver info`, `diver recover`,
//!   `diver replay` and `diver replay --verify planner` commands.

pub mod error;
pub mod filter;
pub mod info;
pub mod layout;
pub mod reader;
pub mod record;
pub mod recover;
pub mod replay;
pub mod session;
pub mod verify;
pub mod viz;
pub mod writer;

pub use error::{RecorderError, Result};
pub use info::{Info, info};
pub use record::{RecordReport, RecorderArgs, record, run};
pub use recover::{RecoverReport, recover};
pub use replay::{ReplayArgs, ReplayReport, replay};
pub use session::{Frames, Recorded, RecordedFrame};
pub use verify::{PlanOracle, RecordedScene, VerifyReport, verify};
pub use writer::{SessionWriter, WriteStats, WriterOptions, weights_attachment_name};

/// `diver info FILE`.
#[derive(Debug, Clone, clap::Args)]
pub struct InfoArgs {
    pub file: std::path::PathBuf,
    /// Print JSON instead of text.
    #[arg(long)]
    pub json: bool,
}

/// Prints what a session file holds.
pub fn run_info(args: InfoArgs) -> anyhow::Result<()> {
    let i = info(&args.file)?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&i)?);
    } else {
        print!("{}", info::render(&i));
    }
    Ok(())
}

/// `diver recover IN OUT`.
#[derive(Debug, Clone, clap::Args)]
pub struct RecoverArgs {
    pub input: std::path::PathBuf,
    pub output: std::path::PathBuf,
}

/// Rebuilds a finished, indexed file from an unfinished one.
pub fn run_recover(args: RecoverArgs) -> anyhow::Result<()> {
    let r = recover(&args.input, &args.output)?;
    if let Some(w) = &r.input_warning {
        tracing::warn!("{w}");
    }
    println!(
        "recovered {} messages on {} channels, {} attachments, {} metadata records into {} ({} bytes)",
        r.messages,
        r.channels,
        r.attachments,
        r.metadata,
        args.output.display(),
        r.output_bytes
    );
    Ok(())
}

/// `diver replay` entry point (without `--verify`, which needs the planner).
pub fn run_replay(args: ReplayArgs) -> anyhow::Result<()> {
    replay::run(args)
}
