//! Recorded sessions as training data: the recorder's exact MCAP channels hold every frame as
//! received (`FrameHeader` bytes, then payload), so scenes and plans are read back bit-exact.
//! Files cut off by a crash are read up to their last complete chunk. A session is a folder
//! whose files (`session.mcap`, `session-001.mcap`, … as the recorder numbers them: a restart
//! or a split starts the next one) are read in order as one session.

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

/// Frames of the given topics from a session MCAP file or a session folder.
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

/// The recording files of a session folder in the recorder's order (`session.mcap` = 0, then
/// `session-NNN.mcap` = NNN), or the file itself. The recorder crate names them
/// (`diver_recorder::files`); process crates do not depend on each other, so the rule is
/// repeated here.
pub fn session_files(path: &Path) -> Result<Vec<std::path::PathBuf>> {
    if !path.is_dir() {
        return Ok(vec![path.to_path_buf()]);
    }
    let entries = std::fs::read_dir(path).map_err(|e| Error::Io {
        path: path.to_path_buf(),
        source: e,
    })?;
    let mut files = Vec::new();
    for entry in entries {
        let entry = entry.map_err(|e| Error::Io {
            path: path.to_path_buf(),
            source: e,
        })?;
        let name = entry.file_name();
        let Some(rest) = name
            .to_str()
            .and_then(|n| n.strip_prefix("session"))
            .and_then(|n| n.strip_suffix(".mcap"))
        else {
            continue;
        };
        let index = match rest.strip_prefix('-') {
            None if rest.is_empty() => 0,
            Some(n) if n.len() >= 3 && n.bytes().all(|b| b.is_ascii_digit()) => {
                match n.parse::<u32>() {
                    Ok(i) if i > 0 => i,
                    _ => continue,
                }
            }
            _ => continue,
        };
        files.push((index, entry.path()));
    }
    files.sort();
    if files.is_empty() {
        return Err(Error::Session(format!(
            "session folder {} holds no session.mcap / session-NNN.mcap",
            path.display()
        )));
    }
    Ok(files.into_iter().map(|(_, p)| p).collect())
}

/// Reads the exact-channel frames of `topics` from a session MCAP file, or from every file of
/// a session folder in order.
pub fn read_frames(path: &Path, topics: &[String]) -> Result<Vec<(String, OwnedFrame)>> {
    if !path.is_dir() {
        return read_file_frames(path, topics);
    }
    let mut out = Vec::new();
    for file in session_files(path)? {
        match read_file_frames(&file, topics) {
            Ok(frames) => out.extend(frames),
            // An empty or never-started file of a folder holds nothing to train on.
            Err(Error::Session(why)) => {
                tracing::warn!(file = %file.display(), "session file skipped: {why}")
            }
            Err(e) => return Err(e),
        }
    }
    Ok(out)
}

/// Reads the exact-channel frames of `topics` from one MCAP file.
fn read_file_frames(path: &Path, topics: &[String]) -> Result<Vec<(String, OwnedFrame)>> {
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

#[cfg(test)]
mod tests {
    use std::collections::BTreeMap;
    use std::io::BufWriter;

    use diver_bus::{FrameLayout, TensorSpec};
    use mcap::records::MessageHeader;

    use super::*;

    /// A recorder-like file: an exact `scene` channel with frames of these sequences.
    fn write(path: &Path, seqs: std::ops::Range<u64>) {
        let file = std::fs::File::create(path).unwrap();
        let mut w = mcap::WriteOptions::new()
            .create(BufWriter::new(file))
            .unwrap();
        let ch = w
            .add_channel(0, "scene", FRAME_ENCODING, &BTreeMap::new())
            .unwrap();
        let layout = FrameLayout::new(&[TensorSpec::f32("x", &[1])]).unwrap();
        for s in seqs {
            let mut f = OwnedFrame::with_layout(&layout);
            f.header_mut().sequence = s;
            let mut data = f.header().as_bytes().to_vec();
            data.extend_from_slice(f.payload());
            let header = MessageHeader {
                channel_id: ch,
                sequence: s as u32,
                log_time: s,
                publish_time: s,
            };
            w.write_to_known_channel(&header, &data).unwrap();
        }
        w.finish().unwrap();
    }

    #[test]
    fn a_session_folder_is_read_in_the_recorders_file_order() {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path();
        // Written out of order; read by number, not by name or creation time.
        write(&d.join("session-010.mcap"), 5..6);
        write(&d.join("session.mcap"), 0..3);
        write(&d.join("session-001.mcap"), 3..5);
        write(&d.join("other.mcap"), 100..101);
        std::fs::write(d.join("session-002.mcap"), b"").unwrap();
        let files = session_files(d).unwrap();
        let names: Vec<_> = files
            .iter()
            .filter_map(|p| p.file_name()?.to_str().map(str::to_string))
            .collect();
        assert_eq!(
            names,
            [
                "session.mcap",
                "session-001.mcap",
                "session-002.mcap",
                "session-010.mcap"
            ]
        );
        let frames = read_frames(d, &["scene".to_string()]).unwrap();
        let seqs: Vec<u64> = frames.iter().map(|(_, f)| f.header().sequence).collect();
        assert_eq!(seqs, [0, 1, 2, 3, 4, 5], "the empty file is skipped");
        let one = read_frames(&d.join("session-001.mcap"), &["scene".to_string()]).unwrap();
        assert_eq!(one.len(), 2, "a single file still reads");
        let empty = tempfile::tempdir().unwrap();
        assert!(read_frames(empty.path(), &["scene".to_string()]).is_err());
    }
}
