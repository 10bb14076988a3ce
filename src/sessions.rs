//! The recorder's session reader handed to the rewarder's offline training (`diver train`):
//! one reader of the session format for replay, `--verify` and training. The process crates do
//! not depend on each other, so the binary wires them, as it does for `--verify`.

use std::path::Path;

use diver_bus::OwnedFrame;
use diver_recorder::{Frames, Recorded, RecorderError};

/// [`diver_rewarder::session::SessionReader`] over [`diver_recorder::Frames`].
pub struct RecordedSessions;

impl diver_rewarder::session::SessionReader for RecordedSessions {
    fn frames(&self, path: &Path, topics: &[&str]) -> anyhow::Result<Vec<(String, OwnedFrame)>> {
        let mut frames = Frames::open(path)?;
        let mut out = Vec::new();
        for item in &mut frames {
            match item {
                Ok(Recorded::Frame(f)) if topics.contains(&f.spec.name) => {
                    out.push((f.spec.name.to_string(), f.frame));
                }
                Ok(_) => {}
                // One unreadable message is skipped; the rest of the session still trains.
                Err(e @ RecorderError::BadFrame { .. }) => {
                    tracing::warn!(error = %e, "unreadable recorded frame skipped")
                }
                Err(e) => return Err(e.into()),
            }
        }
        for file in frames.read() {
            for w in file.warnings() {
                tracing::warn!("{w}");
            }
        }
        Ok(out)
    }
}
