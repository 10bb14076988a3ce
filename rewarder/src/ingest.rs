//! Pairing and buffering of bus frames for the learner, independent of the transport so that
//! it can be tested without shared memory.
//!
//! Scenes wait (bounded) for the plan that answers them; a pair becomes a validated
//! [`Experience`] in a bounded FIFO. When the learner falls behind the FIFO drops its oldest
//! rollouts and counts them as skipped: the receive side never waits for training, so the
//! lossless topics never push back on perception or the planner.

use std::collections::{BTreeMap, VecDeque};

use diver_bus::OwnedFrame;
use serde::Serialize;

use crate::experience::Experience;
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
            stats: IngestStats::default(),
        }
    }

    /// A scene frame arrived (already copied out of shared memory).
    pub fn push_scene(&mut self, frame: OwnedFrame) {
        self.stats.scenes += 1;
        if let Err(e) = frame.view(true) {
            self.stats.rejected += 1;
            tracing::warn!(error = %e, "rejected scene frame");
            return;
        }
        let key = (frame.header().frame_id, frame.header().sequence);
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
            self.stats.unpaired += 1;
            return Err(RolloutError::Unpaired {
                reply_to: key.1,
                plan_frame: key.0,
                scene_seq: u64::MAX,
                scene_frame: key.0,
            });
        };
        let exp = Rollout::new(scene, plan).and_then(|r| Experience::from_rollout(&r, self.dt));
        let exp = match exp {
            Ok(e) => e,
            Err(e) => {
                self.stats.rejected += 1;
                return Err(e);
            }
        };
        if self.buffer.len() >= self.capacity {
            self.buffer.pop_front();
            self.stats.skipped += 1;
        }
        self.buffer.push_back(exp);
        self.stats.accepted += 1;
        self.buffer
            .back_mut()
            .ok_or_else(|| RolloutError::Inconsistent("empty buffer".into()))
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
