//! `--learner-paced`: perception steps its worlds as fast as the online learner trains, not
//! at a fixed `--rate`.
//!
//! A fixed rate is a machine constant: 10 steps/s kept the learner fed on one 2-core VM and
//! starved or flooded it on another. The learner says after every update how many rollouts wait
//! in its FIFO (`backlog` in its `metrics` frame); perception holds its worlds — asleep on the
//! metrics topic, never polling — while that backlog plus the scenes it sent since would exceed
//! two batches. This is the rate limiter of Reverb-style replay (inserts wait for the sampler):
//! the learner then trains on (nearly) every rollout instead of dropping the oldest.
//!
//! Until the learner's first metrics frame the gate assumes the learner's defaults (an empty
//! FIFO of 16, batches of 4), so the first steps do not flood a learner still loading its model.
//! The gate fails open: when no metrics frame has come for `stale_after` (the learner died, is
//! restarting or is not part of this pipeline), perception steps freely and says so once, so a
//! dead learner never stops the worlds.

use std::time::{Duration, Instant};

use diver_bus::{Bus, BusError, Frame, Subscriber, schema, topics};

/// What a `metrics` frame says about the learner's FIFO (the rest of the frame is ignored).
#[derive(Debug, Clone, Copy, serde::Deserialize)]
struct Backlog {
    waiting: u64,
    capacity: u64,
    batch: u64,
}

#[derive(Debug, serde::Deserialize)]
struct MetricsBacklog {
    backlog: Backlog,
}

/// The newest backlog heard, when, and how many scenes perception had sent by then.
#[derive(Debug, Clone, Copy)]
struct Heard {
    backlog: Backlog,
    at: Instant,
    sent_at: u64,
}

/// Counters of the gate (logged when perception stops).
#[derive(Debug, Default, Clone, Copy)]
pub struct PaceStats {
    /// Steps that waited for the learner.
    pub holds: u64,
    /// Time spent waiting.
    pub held: Duration,
    /// Times the gate opened because the learner went quiet.
    pub stale_opens: u64,
}

/// The gate: a subscription to the learner's metrics and the newest backlog it carried.
pub struct LearnerPace {
    sub: Subscriber,
    heard: Option<Heard>,
    stale_after: Duration,
    quiet_said: bool,
    pub stats: PaceStats,
}

impl LearnerPace {
    pub fn new(bus: &Bus, stale_after: Duration) -> Result<Self, BusError> {
        Ok(Self {
            sub: bus.subscriber(&topics::METRICS)?,
            heard: Some(Heard {
                backlog: Backlog {
                    waiting: 0,
                    capacity: 16,
                    batch: 4,
                },
                at: Instant::now(),
                sent_at: 0,
            }),
            stale_after,
            quiet_said: false,
            stats: PaceStats::default(),
        })
    }

    /// Rollouts the learner can still queue without dropping any: at most two batches wait
    /// (one being trained on, one ready), never more than the FIFO minus one step of worlds.
    fn room(b: &Backlog, worlds: u64) -> u64 {
        let cap = b.capacity.saturating_sub(worlds).max(worlds);
        (2 * b.batch).clamp(worlds, cap)
    }

    /// Holds until the learner's backlog leaves room for `worlds` more rollouts, `sent` being
    /// the scenes perception has published so far. Returns `false` on a stop request.
    pub fn wait_for_room(&mut self, bus: &Bus, sent: u64, worlds: u64) -> anyhow::Result<bool> {
        let started = Instant::now();
        let mut held = false;
        loop {
            while let Some(f) = self.recv(Duration::ZERO)? {
                self.hear(&f, sent);
            }
            let Some(h) = self.heard else {
                break;
            };
            let age = h.at.elapsed();
            if age >= self.stale_after {
                if !self.quiet_said {
                    tracing::warn!(
                        quiet_s = age.as_secs_f64(),
                        "learner-paced: no learner metrics lately; stepping freely until it is back"
                    );
                    self.quiet_said = true;
                    self.stats.stale_opens += 1;
                }
                break;
            }
            let backlog = h.backlog.waiting + sent.saturating_sub(h.sent_at);
            if backlog + worlds <= Self::room(&h.backlog, worlds) {
                break;
            }
            if bus.should_stop() {
                return Ok(false);
            }
            held = true;
            // Asleep until the next metrics frame, or until the newest one is stale.
            let nap = (self.stale_after - age).min(Duration::from_millis(200));
            match self.recv(nap) {
                Ok(Some(f)) => self.hear(&f, sent),
                Ok(None) => {}
                Err(e) => return Err(e),
            }
        }
        if held {
            self.stats.holds += 1;
            self.stats.held += started.elapsed();
        }
        Ok(!bus.should_stop())
    }

    fn recv(&mut self, timeout: Duration) -> anyhow::Result<Option<Frame>> {
        let got = if timeout.is_zero() {
            self.sub.try_recv()
        } else {
            self.sub.recv_timeout(timeout)
        };
        match got {
            Ok(f) => Ok(f),
            // Latched by the bus: the loop's next `bus.should_stop()` sees it.
            Err(BusError::TerminationRequested) => Ok(None),
            Err(e) if e.is_frame_error() => {
                tracing::warn!("learner-paced: rejected a metrics frame: {e}");
                Ok(None)
            }
            Err(e) => Err(e.into()),
        }
    }

    fn hear(&mut self, f: &Frame, sent: u64) {
        let parsed = f
            .u8(schema::json::JSON.name)
            .map_err(anyhow::Error::from)
            .and_then(|t| Ok(serde_json::from_slice::<MetricsBacklog>(t.data)?));
        match parsed {
            Ok(m) => {
                if self.quiet_said {
                    tracing::info!("learner-paced: the learner is back; pacing again");
                    self.quiet_said = false;
                }
                self.heard = Some(Heard {
                    backlog: m.backlog,
                    at: Instant::now(),
                    sent_at: sent,
                });
            }
            // An older learner without `backlog`: not a reason to stop the worlds.
            Err(e) => tracing::debug!(error = %e, "learner-paced: metrics without a backlog"),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn room_is_two_batches_within_the_fifo() {
        let b = |capacity, batch| Backlog {
            waiting: 0,
            capacity,
            batch,
        };
        assert_eq!(LearnerPace::room(&b(16, 4), 2), 8);
        // A FIFO smaller than two batches: what fits beside one step of worlds.
        assert_eq!(LearnerPace::room(&b(6, 4), 2), 4);
        // Never less than one step of worlds, or perception could never step.
        assert_eq!(LearnerPace::room(&b(1, 1), 4), 4);
    }
}
