//! Recorded sessions as training data. Sessions are read by the recorder's reader (the one
//! `replay` and `--verify` use: a folder's files in the recorder's order, files cut off by a
//! crash read up to their last complete chunk); process crates do not depend on each other, so
//! the `diver` binary hands it in as a [`SessionReader`]. This module turns the frames into
//! imitation scenes and rollouts.

use std::path::Path;

use diver_bus::{OwnedFrame, topics};

use crate::experience::Experience;
use crate::learner::ImitationScene;
use crate::rollout::Rollout;
use crate::scene;

/// Reads the exact-channel frames of a recorded session (an MCAP file or a session folder).
pub trait SessionReader {
    /// The frames of `topics` (bus topic names), in log order, each with its topic name.
    fn frames(&self, path: &Path, topics: &[&str]) -> anyhow::Result<Vec<(String, OwnedFrame)>>;
}

/// Valid scene frames as imitation data (invalid ones are skipped and counted).
pub fn imitation_scenes(frames: &[(String, OwnedFrame)]) -> (Vec<ImitationScene>, usize) {
    let mut out = Vec::new();
    let mut rejected = 0;
    for (topic, f) in frames {
        if topic != topics::SCENE.name {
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
            t if t == topics::SCENE.name => {
                scenes.insert((f.header().frame_id, f.header().sequence), f);
            }
            t if t == topics::PLAN.name => {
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
