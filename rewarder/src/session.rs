//! Recorded sessions as training data: the recorder's exact MCAP channels hold every frame as
//! received (`FrameHeader` bytes, then payload), so scenes and plans are read back bit-exact.
//! Files cut off by a crash are read up to their last complete chunk.

use std::path::Path;

use diver_bus::{HEADER_BYTES, OwnedFrame};

use crate::experience::Experience;
use crate::learner::ImitationScene;
use crate::rollout::Rollout;
use crate::scene;
use crate::{Error, Result};

/// Message encoding of the recorder's exact channels.
pub const FRAME_ENCODING: &str = "diver.frame";

/// A source of bus frames (topic name + frame) in log order: a recorded session, or frames
/// produced in-process (e.g. expert-driven perception worlds wired by the `diver` binary).
pub trait FrameSource {
    fn frames(&mut self) -> Result<Vec<(String, OwnedFrame)>>;
}

/// Frames of the given topics from a session MCAP.
pub struct McapSession {
    pub path: std::path::PathBuf,
    pub topics: Vec<String>,
}

impl FrameSource for McapSession {
    fn frames(&mut self) -> Result<Vec<(String, OwnedFrame)>> {
        read_frames(&self.path, &self.topics)
    }
}

/// Frames already in memory.
impl FrameSource for Vec<(String, OwnedFrame)> {
    fn frames(&mut self) -> Result<Vec<(String, OwnedFrame)>> {
        Ok(std::mem::take(self))
    }
}

/// Reads the exact-channel frames of `topics` from a session MCAP.
pub fn read_frames(path: &Path, topics: &[String]) -> Result<Vec<(String, OwnedFrame)>> {
    let bytes = std::fs::read(path).map_err(|e| Error::Io {
        path: path.to_path_buf(),
        source: e,
    })?;
    let stream =
        mcap::MessageStream::new_with_options(&bytes, mcap::read::Options::IgnoreEndMagic.into())
            .map_err(|e| Error::Session(format!("{}: {e}", path.display())))?;
    let mut out = Vec::new();
    for msg in stream {
        let msg = match msg {
            Ok(m) => m,
            Err(e) => {
                tracing::warn!(path = %path.display(), error = %e, "session ends early");
                break;
            }
        };
        if msg.channel.message_encoding != FRAME_ENCODING
            || !topics.iter().any(|t| *t == msg.channel.topic)
        {
            continue;
        }
        if msg.data.len() < HEADER_BYTES {
            continue;
        }
        let (h, p) = msg.data.split_at(HEADER_BYTES);
        match OwnedFrame::from_bytes(h, p) {
            Ok(f) => out.push((msg.channel.topic.clone(), f)),
            Err(e) => tracing::warn!(error = %e, "unreadable recorded frame"),
        }
    }
    Ok(out)
}

/// Valid scene frames as imitation data (invalid ones are skipped and counted).
pub fn imitation_scenes(frames: &[(String, OwnedFrame)]) -> (Vec<ImitationScene>, usize) {
    let mut out = Vec::new();
    let mut rejected = 0;
    for (topic, f) in frames {
        if topic != "scene" {
            continue;
        }
        let parsed = f
            .view(true)
            .and_then(|v| Ok((scene::scene_inputs(&v)?, scene::n_ref_valid(&v)?)));
        match parsed {
            Ok(s) => out.push(s),
            Err(_) => rejected += 1,
        }
    }
    (out, rejected)
}

/// Scene + plan pairs as rollouts (unpaired or invalid frames skipped and counted).
pub fn rollouts(frames: Vec<(String, OwnedFrame)>, dt: f32) -> (Vec<Experience>, usize) {
    let mut scenes = std::collections::HashMap::new();
    let mut out = Vec::new();
    let mut rejected = 0;
    for (topic, f) in frames {
        match topic.as_str() {
            "scene" => {
                scenes.insert((f.header().frame_id, f.header().sequence), f);
            }
            "plan" => {
                let key = (f.header().frame_id, f.header().reply_to);
                let Some(s) = scenes.remove(&key) else {
                    rejected += 1;
                    continue;
                };
                match Rollout::new(s, f).and_then(|r| Experience::from_rollout(&r, dt)) {
                    Ok(e) => out.push(e),
                    Err(_) => rejected += 1,
                }
            }
            _ => {}
        }
    }
    (out, rejected)
}
