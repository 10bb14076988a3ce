//! r_CL: the closed loop's own outcome, credited to the plans that led to it (issue #12).
//!
//! Every other reward term scores a planned mode against the scene it was planned in: how close
//! it passes the forecast agents, how well it keeps its lane, how far it goes. None of them sees
//! what executing the plan did. GRPO on those terms spread the modes and moved their proxies in
//! eight runs from the round-8 IL without the executed plan driving better (README, "Where the
//! learning stands"). The episode's end is the one signal that is the closed-loop objective
//! itself, and the world already says it (the `episode` topic: driving score, how it ended).
//!
//! Only the executed mode (`chosen` of the plan frame) was tried, so only it is credited: the
//! other modes of the group get no r_CL. Its credit is the episode's driving score minus a
//! baseline, the running mean of its scenario family's driving scores (REINFORCE with a
//! baseline: without it every executed mode of an easy family would be pushed up and every one
//! of a hard family down, whatever it did). GRPO's group normalisation then moves the executed
//! mode against its siblings by that advantage: away from what it did in an episode that went
//! worse than the family usually goes, toward it in one that went better.
//!
//! Which plans led to the outcome: the ones of the last `horizon_s` seconds of the episode (sim
//! time). A rollout waits here until its episode ends or it falls out of that window; a rollout
//! older than the window goes to the learner uncredited at once, so the learner's data lags by
//! at most the window. An episode whose outcome never comes (a perception that died, an
//! `episode` frame lost) is released uncredited when its world has moved two episodes on.
//! Episodes no driver could have finished (`impossible` set) credit nothing.
//!
//! Measured (README, "The episode's outcome as a reward"): on `val` with the deterministic
//! planner, four 600 s runs from the round-8 IL do not drive better than the same run without it
//! (snapshot means 0.753 / 0.743 over whole episodes, 0.721 over the last 3 s, 0.705 at λ_CL 0.3,
//! against 0.742). It does raise the training worlds' own episode scores, which the stochastic
//! planner drives, 0.24 below the deterministic one.

use std::collections::{BTreeMap, HashMap, VecDeque};

use serde::{Deserialize, Serialize};

use crate::experience::Experience;

/// Episodes of one world waiting for their outcome at most; older ones are released uncredited.
const OPEN_EPISODES: usize = 2;

/// How r_CL is credited.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq)]
#[serde(default)]
pub struct OutcomeConfig {
    /// The plans of this many seconds before an episode's end are credited with its outcome.
    pub horizon_s: f32,
    /// Rate of the per-family running mean the outcome is measured against (an exponential
    /// moving average: after n episodes of a family the first weighs (1 − rate)ⁿ).
    pub baseline_rate: f32,
}

impl Default for OutcomeConfig {
    fn default() -> Self {
        Self {
            horizon_s: 3.0,
            baseline_rate: 0.05,
        }
    }
}

impl OutcomeConfig {
    /// A window of finite, non-negative seconds and a baseline rate in (0, 1].
    pub fn check(&self) -> Result<(), String> {
        if !(self.horizon_s.is_finite() && self.horizon_s >= 0.0) {
            return Err(format!("horizon_s must be ≥ 0 s, got {}", self.horizon_s));
        }
        if !(self.baseline_rate > 0.0 && self.baseline_rate <= 1.0) {
            return Err(format!(
                "baseline_rate must be in (0, 1], got {}",
                self.baseline_rate
            ));
        }
        Ok(())
    }
}

/// The part of an `episode` frame's JSON (perception's `EpisodeSummary`) the credit needs.
#[derive(Debug, Clone, Deserialize)]
pub struct EpisodeOutcome {
    pub episode_id: u64,
    pub family: String,
    pub driving_score: f64,
    /// Set when no driver could have succeeded.
    #[serde(default)]
    pub impossible: Option<serde_json::Value>,
}

/// Why an `episode` frame was not used.
#[derive(Debug, thiserror::Error)]
pub enum OutcomeError {
    #[error("episode frame is not an episode summary: {0}")]
    Json(#[from] serde_json::Error),
    #[error("episode {episode} has a non-finite driving score {score}")]
    NotFinite { episode: u64, score: f64 },
}

impl EpisodeOutcome {
    pub fn parse(json: &[u8]) -> Result<Self, OutcomeError> {
        let o: Self = serde_json::from_slice(json)?;
        if !o.driving_score.is_finite() {
            return Err(OutcomeError::NotFinite {
                episode: o.episode_id,
                score: o.driving_score,
            });
        }
        Ok(o)
    }
}

/// Counters of the credit (part of the ingest counters).
#[derive(Debug, Clone, Copy, Default, Serialize, PartialEq, Eq)]
pub struct OutcomeStats {
    /// Episode outcomes heard.
    pub outcomes: u64,
    /// Rollouts released with an outcome credit.
    pub credited: u64,
    /// Rollouts released without one (older than the window, no outcome, impossible episode,
    /// no executed mode named).
    pub uncredited: u64,
    /// Outcomes that named no waiting episode (its rollouts were already released, or none came).
    pub unmatched: u64,
}

/// One episode's rollouts waiting for its end, oldest first.
#[derive(Debug)]
struct OpenEpisode {
    episode: i64,
    rollouts: VecDeque<Experience>,
}

/// The rollouts waiting for their episode's outcome, per world, and the family baselines.
#[derive(Debug)]
pub struct OutcomeCredit {
    cfg: OutcomeConfig,
    worlds: BTreeMap<u64, VecDeque<OpenEpisode>>,
    baselines: HashMap<String, f64>,
    /// World of the rollout held last.
    last_world: Option<u64>,
    pub stats: OutcomeStats,
}

impl OutcomeCredit {
    pub fn new(cfg: OutcomeConfig) -> Self {
        Self {
            cfg,
            worlds: BTreeMap::new(),
            baselines: HashMap::new(),
            last_world: None,
            stats: OutcomeStats::default(),
        }
    }

    /// Rollouts waiting.
    pub fn waiting(&self) -> usize {
        self.worlds
            .values()
            .flatten()
            .map(|e| e.rollouts.len())
            .sum()
    }

    /// Holds `exp` until its episode ends. Rollouts it makes leave the window (or whole
    /// episodes of its world that will not hear their outcome) go to `released`, uncredited.
    /// Returns whether it was held ([`Self::last_held`] then finds it, for scoring); a rollout
    /// that does not say where it came from goes straight back through `released`.
    pub fn hold(&mut self, exp: Experience, released: &mut Vec<Experience>) -> bool {
        let Some(origin) = exp.origin else {
            self.stats.uncredited += 1;
            released.push(exp);
            return false;
        };
        self.last_world = Some(origin.world);
        let open = self.worlds.entry(origin.world).or_default();
        if open.back().is_none_or(|e| e.episode != origin.episode) {
            open.push_back(OpenEpisode {
                episode: origin.episode,
                rollouts: VecDeque::new(),
            });
        }
        while open.len() > OPEN_EPISODES {
            if let Some(old) = open.pop_front() {
                self.stats.uncredited += old.rollouts.len() as u64;
                released.extend(old.rollouts);
            }
        }
        let Some(current) = open.back_mut() else {
            released.push(exp);
            return false;
        };
        let window_ns = (f64::from(self.cfg.horizon_s.max(0.0)) * 1e9) as i64;
        while current.rollouts.front().is_some_and(|r| {
            r.origin
                .is_some_and(|o| o.sim_time_ns < origin.sim_time_ns - window_ns)
        }) {
            if let Some(r) = current.rollouts.pop_front() {
                self.stats.uncredited += 1;
                released.push(r);
            }
        }
        current.rollouts.push_back(exp);
        true
    }

    /// The rollout [`Self::hold`] held last, while it still waits.
    pub fn last_held(&mut self) -> Option<&mut Experience> {
        let world = self.last_world?;
        self.worlds.get_mut(&world)?.back_mut()?.rollouts.back_mut()
    }

    /// The outcome of `world`'s episode: its waiting rollouts go to `released`, each with
    /// `outcome_credit` = driving score − the family's baseline (before this episode joins it).
    pub fn outcome(&mut self, world: u64, o: &EpisodeOutcome, released: &mut Vec<Experience>) {
        self.stats.outcomes += 1;
        let episode = o.episode_id as i64;
        let found = self.worlds.get_mut(&world).and_then(|open| {
            let i = open.iter().position(|e| e.episode == episode)?;
            open.remove(i)
        });
        let score = o.driving_score;
        let baseline = self.baselines.entry(o.family.clone()).or_insert(score);
        let advantage = (score - *baseline) as f32;
        *baseline += f64::from(self.cfg.baseline_rate) * (score - *baseline);
        let Some(ended) = found else {
            self.stats.unmatched += 1;
            return;
        };
        for mut r in ended.rollouts {
            if o.impossible.is_none() && r.origin.is_some_and(|x| x.chosen.is_some()) {
                r.outcome_credit = Some(advantage);
                self.stats.credited += 1;
            } else {
                self.stats.uncredited += 1;
            }
            released.push(r);
        }
    }

    /// The running baseline of a family (None before its first outcome).
    pub fn baseline(&self, family: &str) -> Option<f64> {
        self.baselines.get(family).copied()
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]

    use super::*;
    use crate::experience::Origin;

    fn rollout(world: u64, episode: i64, t_s: f64, chosen: Option<usize>) -> Experience {
        let mut e = Experience::empty_for_tests();
        e.origin = Some(Origin {
            world,
            episode,
            sim_time_ns: (t_s * 1e9) as i64,
            chosen,
        });
        e
    }

    fn outcome(episode: u64, family: &str, score: f64) -> EpisodeOutcome {
        EpisodeOutcome {
            episode_id: episode,
            family: family.into(),
            driving_score: score,
            impossible: None,
        }
    }

    fn times(rs: &[Experience]) -> Vec<f64> {
        rs.iter()
            .map(|r| r.origin.unwrap().sim_time_ns as f64 / 1e9)
            .collect()
    }

    #[test]
    fn only_the_window_before_the_end_is_credited_against_the_family_baseline() {
        let mut c = OutcomeCredit::new(OutcomeConfig {
            horizon_s: 1.0,
            baseline_rate: 0.5,
        });
        let mut out = Vec::new();
        // World 0, episode 0: plans every 0.5 s from 0 to 3 s.
        for k in 0..=6 {
            c.hold(rollout(0, 0, 0.5 * f64::from(k), Some(1)), &mut out);
        }
        // Older than 1 s before the newest (3.0 s) left uncredited: 0, 0.5, 1.0, 1.5.
        assert_eq!(times(&out), [0.0, 0.5, 1.0, 1.5]);
        assert!(out.iter().all(|r| r.outcome_credit.is_none()));
        assert_eq!(c.waiting(), 3);
        out.clear();
        // The family's first outcome is its baseline: advantage 0.
        c.outcome(0, &outcome(0, "give_way", 0.4), &mut out);
        assert_eq!(times(&out), [2.0, 2.5, 3.0]);
        assert!(out.iter().all(|r| r.outcome_credit == Some(0.0)));
        assert_eq!(c.waiting(), 0);
        // Next episode of the family scores 1.0 against the baseline 0.4.
        out.clear();
        c.hold(rollout(0, 2, 0.5, Some(0)), &mut out);
        c.outcome(0, &outcome(2, "give_way", 1.0), &mut out);
        assert!((out[0].outcome_credit.unwrap() - 0.6).abs() < 1e-6);
        // baseline 0.4 + 0.5·0.6 = 0.7; another family has its own.
        assert!((c.baseline("give_way").unwrap() - 0.7).abs() < 1e-9);
        assert_eq!(c.baseline("merging"), None);
        assert_eq!(c.stats.credited, 4);
        assert_eq!(c.stats.uncredited, 4);
    }

    #[test]
    fn episodes_without_an_outcome_are_released_uncredited() {
        let mut c = OutcomeCredit::new(OutcomeConfig::default());
        let mut out = Vec::new();
        c.hold(rollout(3, 0, 0.0, Some(0)), &mut out);
        c.hold(rollout(3, 4, 0.0, Some(0)), &mut out);
        assert!(out.is_empty());
        // A third episode of world 3: the first one's outcome is not coming.
        c.hold(rollout(3, 8, 0.0, Some(0)), &mut out);
        assert_eq!(out.len(), 1);
        assert_eq!(out[0].origin.unwrap().episode, 0);
        assert!(out[0].outcome_credit.is_none());
        // Another world's outcome for the same episode id credits nothing here.
        out.clear();
        c.outcome(5, &outcome(4, "merging", 0.2), &mut out);
        assert!(out.is_empty());
        assert_eq!(c.stats.unmatched, 1);
        // A late outcome of episode 4 still finds it.
        c.outcome(3, &outcome(4, "merging", 0.2), &mut out);
        assert_eq!(out.len(), 1);
        assert_eq!(c.waiting(), 1);
    }

    #[test]
    fn impossible_episodes_and_unnamed_modes_credit_nothing() {
        let mut c = OutcomeCredit::new(OutcomeConfig::default());
        let mut out = Vec::new();
        c.hold(rollout(0, 0, 0.0, None), &mut out);
        c.hold(rollout(0, 0, 0.5, Some(2)), &mut out);
        let mut o = outcome(0, "overtaking", 0.0);
        o.impossible = Some(serde_json::json!({"why": "blocked"}));
        c.outcome(0, &o, &mut out);
        assert_eq!(out.len(), 2);
        assert!(out.iter().all(|r| r.outcome_credit.is_none()));
        // A rollout that does not say where it came from passes straight through.
        out.clear();
        let mut e = Experience::empty_for_tests();
        e.origin = None;
        assert!(!c.hold(e, &mut out));
        assert_eq!(out.len(), 1);
    }

    #[test]
    fn bad_windows_and_rates_are_refused() {
        assert!(OutcomeConfig::default().check().is_ok());
        for (horizon_s, baseline_rate) in [(-1.0, 0.05), (f32::NAN, 0.05), (3.0, 0.0), (3.0, 1.5)] {
            let e = OutcomeConfig {
                horizon_s,
                baseline_rate,
            }
            .check()
            .unwrap_err();
            assert!(
                e.contains("horizon_s") || e.contains("baseline_rate"),
                "{e}"
            );
        }
    }

    #[test]
    fn episode_json_is_read_and_bad_scores_refused() {
        let o = EpisodeOutcome::parse(
            br#"{"episode_id":7,"world":1,"family":"merging","scene":"x","driving_score":0.25,"impossible":null,"end":"timeout"}"#,
        )
        .unwrap();
        assert_eq!((o.episode_id, o.family.as_str()), (7, "merging"));
        assert!(o.impossible.is_none());
        assert!(EpisodeOutcome::parse(b"{\"episode_id\":1}").is_err());
        assert!(EpisodeOutcome::parse(b"not json").is_err());
    }
}
