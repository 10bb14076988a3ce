//! Pairing and buffering of bus frames for the learner, independent of the transport so that
//! it can be tested without shared memory.
//!
//! Scenes wait (bounded) for the plan that answers them; a pair becomes a validated
//! [`Experience`] in a bounded FIFO. When the learner falls behind the FIFO drops its oldest
//! rollouts and counts them as skipped: the receive side never waits for training, so the
//! lossless topics never push back on perception or the planner.
//!
//! Perception re-sends a scene whose plan is late (the same frame: same sequence and wall
//! time), and the planner answers every copy, so scenes and plans can arrive twice. A scene is
//! identified by (world, sequence, wall time) — the wall time tells a restarted perception's
//! sequence 0 from the old one's — and the pairs already made are remembered (bounded), so a
//! copy is counted as a duplicate and never trained on twice.

use std::collections::HashSet;
use std::collections::{BTreeMap, VecDeque};

use diver_bus::OwnedFrame;
use serde::Serialize;

use crate::experience::Experience;
use crate::outcome::{EpisodeOutcome, OutcomeConfig, OutcomeCredit, OutcomeError, OutcomeStats};
use crate::rollout::{Rollout, RolloutError};

/// Counters of the ingest side.
#[derive(Debug, Clone, Copy, Default, Serialize, PartialEq, Eq)]
pub struct IngestStats {
    pub scenes: u64,
    pub plans: u64,
    /// Frames refused (bad table, NaN/inf, wrong shapes, unpaired data).
    pub rejected: u64,
    /// Plans whose scene was never seen (or already evicted).
    pub unpaired: u64,
    /// Rollouts dropped because the learner was behind.
    pub skipped: u64,
    /// Rollouts handed to the learner.
    pub accepted: u64,
    /// Re-sent copies of a scene already waiting or already paired (ignored).
    pub duplicate_scenes: u64,
    /// Further plans for a scene already paired (ignored: no rollout is trained on twice).
    pub duplicate_plans: u64,
    /// The episode-outcome credit (all zero when it is off).
    pub outcome: OutcomeStats,
}

/// Appends to the FIFO; when it is full the oldest uncredited rollout goes (an episode's credited
/// rollouts arrive together and are the scarce ones), else the oldest, counted as skipped.
fn push_fifo(
    buffer: &mut VecDeque<Experience>,
    capacity: usize,
    stats: &mut IngestStats,
    exp: Experience,
) {
    if buffer.len() >= capacity {
        let drop = buffer
            .iter()
            .position(|e| e.outcome_credit.is_none())
            .unwrap_or(0);
        buffer.remove(drop);
        stats.skipped += 1;
    }
    buffer.push_back(exp);
}

/// How many paired scenes are remembered to recognise their copies.
const REMEMBERED_PAIRS: usize = 1024;

/// A scene's identity: (world, sequence, wall time).
type SceneKey = (u64, u64, i64);

fn scene_key(f: &OwnedFrame) -> SceneKey {
    let h = f.header();
    (h.frame_id, h.sequence, h.wall_time_ns)
}

/// Scene cache + rollout FIFO.
#[derive(Debug)]
pub struct Ingest {
    /// Waiting scenes by (frame id, sequence).
    pending: BTreeMap<(u64, u64), OwnedFrame>,
    max_pending: usize,
    buffer: VecDeque<Experience>,
    capacity: usize,
    dt: f32,
    /// Scenes already paired, oldest first, and the same as sets (by full key, and by the
    /// (world, sequence) a plan names).
    paired: VecDeque<SceneKey>,
    paired_keys: HashSet<SceneKey>,
    paired_replies: HashSet<(u64, u64)>,
    /// Rollouts waiting for their episode's outcome (r_CL on), outside the FIFO.
    credit: Option<OutcomeCredit>,
    pub stats: IngestStats,
}

impl Ingest {
    /// `capacity` rollouts are kept for training; `max_pending` scenes wait for their plan.
    pub fn new(capacity: usize, max_pending: usize, dt: f32) -> Self {
        Self {
            pending: BTreeMap::new(),
            max_pending: max_pending.max(1),
            buffer: VecDeque::with_capacity(capacity),
            capacity: capacity.max(1),
            dt,
            paired: VecDeque::new(),
            paired_keys: HashSet::new(),
            paired_replies: HashSet::new(),
            credit: None,
            stats: IngestStats::default(),
        }
    }

    /// Holds every rollout until its episode's outcome credits it (or it leaves the credit
    /// window): see [`crate::outcome`]. The FIFO then only holds rollouts ready to train on.
    pub fn with_outcome_credit(mut self, cfg: OutcomeConfig) -> Self {
        self.credit = Some(OutcomeCredit::new(cfg));
        self
    }

    /// An `episode` frame's JSON from `world`: the rollouts waiting for that episode go to the
    /// FIFO, credited. Returns how many; without the credit on, the frame is ignored.
    pub fn push_outcome(&mut self, world: u64, json: &[u8]) -> Result<usize, OutcomeError> {
        let Some(credit) = self.credit.as_mut() else {
            return Ok(0);
        };
        let outcome = EpisodeOutcome::parse(json)?;
        let mut released = Vec::new();
        credit.outcome(world, &outcome, &mut released);
        self.stats.outcome = credit.stats;
        let n = released.len();
        for r in released {
            push_fifo(&mut self.buffer, self.capacity, &mut self.stats, r);
        }
        Ok(n)
    }

    /// Rollouts waiting for their episode's outcome (not yet in the FIFO).
    pub fn awaiting_outcome(&self) -> usize {
        self.credit.as_ref().map_or(0, OutcomeCredit::waiting)
    }

    /// A scene frame arrived (already copied out of shared memory).
    pub fn push_scene(&mut self, frame: OwnedFrame) {
        self.stats.scenes += 1;
        if let Err(e) = frame.view(true) {
            self.stats.rejected += 1;
            tracing::warn!(error = %e, "rejected scene frame");
            return;
        }
        let full = scene_key(&frame);
        let key = (full.0, full.1);
        let waiting_copy = self
            .pending
            .get(&key)
            .is_some_and(|f| f.header().wall_time_ns == full.2);
        if waiting_copy || self.paired_keys.contains(&full) {
            self.stats.duplicate_scenes += 1;
            return;
        }
        self.pending.insert(key, frame);
        while self.pending.len() > self.max_pending {
            // Evict the oldest scene (smallest sequence).
            let oldest = self
                .pending
                .iter()
                .min_by_key(|((_, seq), _)| *seq)
                .map(|(k, _)| *k);
            if let Some(k) = oldest {
                self.pending.remove(&k);
            }
        }
    }

    /// A plan frame arrived: pair it with its scene, validate, buffer. Returns the accepted
    /// rollout's index in the buffer's newest position, or why it was refused.
    pub fn push_plan(&mut self, plan: OwnedFrame) -> Result<&mut Experience, RolloutError> {
        self.stats.plans += 1;
        let key = (plan.header().frame_id, plan.header().reply_to);
        let Some(scene) = self.pending.remove(&key) else {
            if self.paired_replies.contains(&key) {
                self.stats.duplicate_plans += 1;
                return Err(RolloutError::Duplicate {
                    reply_to: key.1,
                    frame: key.0,
                });
            }
            self.stats.unpaired += 1;
            return Err(RolloutError::Unpaired {
                reply_to: key.1,
                plan_frame: key.0,
                scene_seq: u64::MAX,
                scene_frame: key.0,
            });
        };
        self.remember_pair(scene_key(&scene));
        let exp = Rollout::new(scene, plan).and_then(|r| Experience::from_rollout(&r, self.dt));
        let exp = match exp {
            Ok(e) => e,
            Err(e) => {
                self.stats.rejected += 1;
                return Err(e);
            }
        };
        self.stats.accepted += 1;
        if let Some(credit) = self.credit.as_mut() {
            let mut released = Vec::new();
            let held = credit.hold(exp, &mut released);
            self.stats.outcome = credit.stats;
            for r in released {
                push_fifo(&mut self.buffer, self.capacity, &mut self.stats, r);
            }
            if held && let Some(exp) = credit.last_held() {
                return Ok(exp);
            }
        } else {
            push_fifo(&mut self.buffer, self.capacity, &mut self.stats, exp);
        }
        self.buffer
            .back_mut()
            .ok_or_else(|| RolloutError::Inconsistent("empty buffer".into()))
    }

    /// Remembers a paired scene (the oldest memory goes when full).
    fn remember_pair(&mut self, key: SceneKey) {
        self.paired.push_back(key);
        self.paired_keys.insert(key);
        self.paired_replies.insert((key.0, key.1));
        while self.paired.len() > REMEMBERED_PAIRS {
            if let Some(old) = self.paired.pop_front() {
                self.paired_keys.remove(&old);
                // A newer scene may share (world, sequence) (a restarted perception).
                if !self.paired.iter().any(|k| (k.0, k.1) == (old.0, old.1)) {
                    self.paired_replies.remove(&(old.0, old.1));
                }
            }
        }
    }

    /// Counts a frame the transport refused before it reached us.
    pub fn count_rejected(&mut self) {
        self.stats.rejected += 1;
    }

    /// Rollouts waiting for the learner.
    pub fn len(&self) -> usize {
        self.buffer.len()
    }

    pub fn is_empty(&self) -> bool {
        self.buffer.is_empty()
    }

    /// Takes up to `n` rollouts, oldest first.
    pub fn take(&mut self, n: usize) -> Vec<Experience> {
        let n = n.min(self.buffer.len());
        self.buffer.drain(..n).collect()
    }
}
