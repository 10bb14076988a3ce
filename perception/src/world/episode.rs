//! Per-episode bookkeeping and scoring: route completion, infractions, progress and comfort,
//! combined like the CARLA leaderboard's driving score (completion × infraction penalties).

use serde::{Deserialize, Serialize};

/// Why an episode ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EndReason {
    Collision,
    OffRoad,
    GoalReached,
    Timeout,
    /// A recorded scene ran out of recorded traffic.
    EndOfRecording,
}

/// Penalty multipliers per infraction (CARLA leaderboard values for vehicles / off-road).
pub const COLLISION_PENALTY: f64 = 0.60;
pub const OFFROAD_PENALTY: f64 = 0.70;
/// Comfort limits (nuPlan-style): longitudinal accel, jerk, lateral accel.
pub const MAX_COMFORT_ACCEL: f64 = 4.0;
pub const MAX_COMFORT_JERK: f64 = 8.0;
pub const MAX_COMFORT_LAT_ACCEL: f64 = 4.0;

#[derive(Debug, Clone, Default, Serialize)]
pub struct EpisodeStats {
    pub steps: u64,
    pub progress_m: f64,
    pub route_length_m: f64,
    /// On a recorded world, how far along the route the logged vehicle got by the step the
    /// episode ends at the latest (`EndReason::EndOfRecording`): the completion's
    /// denominator there (`None`: `route_length_m`).
    pub reachable_m: Option<f64>,
    pub collisions: u32,
    pub offroad: u32,
    pub comfortable_steps: u64,
    pub min_ttc_s: Option<f64>,
    pub end: Option<EndReason>,
}

/// The summary published on the `episode` topic.
#[derive(Debug, Clone, Serialize)]
pub struct EpisodeSummary {
    pub episode_id: u64,
    pub world: usize,
    pub family: String,
    pub scene: String,
    pub seed: u64,
    pub driver: String,
    pub end: EndReason,
    pub duration_s: f64,
    pub route_completion: f64,
    pub progress_m: f64,
    pub collisions: u32,
    pub offroad: u32,
    pub comfort: f64,
    pub driving_score: f64,
    pub success: bool,
    /// Set where no driver could have succeeded (see `no_fault`).
    pub impossible: Option<super::no_fault::Impossible>,
    /// For an episode that ended in a collision: how it came about and whether the ego caused
    /// it (nuPlan's at-fault rule).
    pub collision: Option<super::no_fault::CollisionClass>,
}

impl EpisodeStats {
    /// Records one world step's kinematics for the comfort term.
    pub fn record_comfort(&mut self, accel: f64, jerk: f64, lat_accel: f64) {
        self.steps += 1;
        if accel.abs() <= MAX_COMFORT_ACCEL
            && jerk.abs() <= MAX_COMFORT_JERK
            && lat_accel.abs() <= MAX_COMFORT_LAT_ACCEL
        {
            self.comfortable_steps += 1;
        }
    }

    /// Progress over the route's length, or on a recorded world over the logged vehicle's
    /// progress by the end of its recording ([`Self::reachable_m`]), at most 1.
    pub fn route_completion(&self) -> f64 {
        let length = self.reachable_m.unwrap_or(self.route_length_m);
        if length <= 0.0 {
            return 0.0;
        }
        (self.progress_m / length).clamp(0.0, 1.0)
    }

    pub fn comfort(&self) -> f64 {
        if self.steps == 0 {
            1.0
        } else {
            self.comfortable_steps as f64 / self.steps as f64
        }
    }

    /// Route completion × ∏ penalty^count.
    pub fn driving_score(&self) -> f64 {
        let penalty = COLLISION_PENALTY.powi(self.collisions as i32)
            * OFFROAD_PENALTY.powi(self.offroad as i32);
        let completion = if self.end == Some(EndReason::GoalReached) {
            1.0
        } else {
            self.route_completion()
        };
        completion * penalty
    }

    pub fn success(&self) -> bool {
        matches!(
            self.end,
            Some(EndReason::GoalReached | EndReason::EndOfRecording)
        ) && self.collisions == 0
            && self.offroad == 0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn score_combines_completion_and_penalties() {
        let mut s = EpisodeStats {
            route_length_m: 100.0,
            progress_m: 50.0,
            ..Default::default()
        };
        s.end = Some(EndReason::Timeout);
        assert!((s.driving_score() - 0.5).abs() < 1e-12);
        s.collisions = 1;
        s.end = Some(EndReason::Collision);
        assert!((s.driving_score() - 0.3).abs() < 1e-12);
        assert!(!s.success());
        let ok = EpisodeStats {
            route_length_m: 100.0,
            progress_m: 96.0,
            end: Some(EndReason::GoalReached),
            ..Default::default()
        };
        assert!(ok.success() && (ok.driving_score() - 1.0).abs() < 1e-12);
    }
}
