//! diver-recorder: the session file of a diver pipeline.
//!
//! - [`writer`]: one MCAP file per session: an exact channel per bus topic (frame header +
//!   payload as received, layout in [`layout`] and the README), Foxglove channels derived from
//!   the frames ([`viz`]), metadata, and every weights version as an attachment.
//! - [`record`]: the recorder process (`diver recorder` / `diver record`).
//! - [`files`]: a session is a folder of numbered files (`session.mcap`, `session-001.mcap`,
//!   …); a restarted or splitting recorder writes the next one, never over an old one.
//! - [`reader`], [`damage`], [`session`]: a tolerant streaming reader (an unfinished file ends
//!   with a warning; a damaged chunk or record is skipped and reported) and the session's
//!   files read in order as one.
//! - [`info`], [`recover`], [`replay`], [`verify`]: the `diver info`, `diver recover`,
//!   `diver replay` and `diver replay --verify planner` commands.

pub mod damage;
pub mod derive;
pub mod error;
pub mod files;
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

pub use damage::Damage;
pub use error::{RecorderError, Result};
pub use info::{Info, SessionInfo, info, info_session};
pub use record::{RecordReport, RecorderArgs, record, run};
pub use recover::{RecoverReport, recover, recover_in_place};
pub use replay::{ReplayArgs, ReplayReport, replay};
pub use session::{FileRead, Frames, Recorded, RecordedFrame, SessionItems};
pub use verify::{PlanOracle, RecordedScene, VerifyReport, verify};
pub use writer::{SessionWriter, WriteStats, WriterOptions, weights_attachment_name};

/// `diver info FILE|SESSION_DIR`.
#[derive(Debug, Clone, clap::Args)]
pub struct InfoArgs {
    /// A session file, or a session folder (each of its files, then the totals).
    pub file: std::path::PathBuf,
    /// Print JSON instead of text.
    #[arg(long)]
    pub json: bool,
}

/// Prints what a session file (or each file of a session folder) holds.
pub fn run_info(args: InfoArgs) -> anyhow::Result<()> {
    if args.file.is_dir() {
        let i = info_session(&args.file)?;
        if args.json {
            println!("{}", serde_json::to_string_pretty(&i)?);
        } else {
            print!("{}", info::render_session(&i));
        }
        return Ok(());
    }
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
    if !r.damage.is_empty() || r.orphaned > 0 {
        println!(
            "skipped {} damaged stretches: {} messages known lost ({} whose channel record was lost)",
            r.damage.len(),
            r.lost_messages(),
            r.orphaned
        );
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
