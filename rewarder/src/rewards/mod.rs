//! The composite per-mode reward of paper §"Planning Loss for Diverse and Consistent
//! Trajectories": r(τ̂ₘ) = λ_div·r_div + λ_safe·r_safe + λ_TC·r_TC + λ_LK·r_LK (+ λ_PDMS·r_PDMS).
//!
//! Every term is on a unit scale before it is weighted (issue #12): r_div ∈ [0, 1] and
//! r_TC ∈ [−1, 0] are the metre-valued terms normalised by trajectory magnitude as the paper's
//! Div^(t) is (see `diversity`), r_safe ∈ [−1, 0], r_LK ∈ {0, 1}, r_PDMS ∈ [0, 1]. We normalise
//! instead of standardising each term within its group: GRPO already standardises the total,
//! and a per-term z-score would blow a near-constant term (one mode of six leaving its lane) up
//! to the same weight as a term that really varies, so λ would stop meaning anything.

pub mod consistency;
pub mod diversity;
pub mod lane_keeping;
pub mod pdms;
pub mod safety;

use serde::{Deserialize, Serialize};

use crate::geometry::{Agent, Point};
pub use pdms::{PdmsComponents, PdmsConfig};

/// Number of columns of the published `rewards` tensor: r_div, r_safe, r_tc, r_lk, r_pdms, total.
pub const REWARD_COLUMNS: usize = 6;

/// Reward weights and thresholds (paper defaults; λ_PDMS is the optional PDM-score term).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default)]
pub struct RewardConfig {
    pub lambda_div: f32,
    pub lambda_safe: f32,
    pub lambda_tc: f32,
    pub lambda_lk: f32,
    pub lambda_pdms: f32,
    /// Safety margin `d_thresh` (m) of r_safe.
    pub d_thresh: f32,
    /// Lane-keeping distance threshold τ_LK (m).
    pub tau_lk: f32,
    /// Lane-keeping run-length threshold δ_LK (waypoints).
    pub delta_lk: usize,
    /// Forecast agents with constant velocity to each waypoint's time in `D_safe`.
    pub predict_agents: bool,
    /// ε (m per waypoint) of the r_div and r_TC normalisations: lengths below it count as
    /// noise, so a stopped ego's jitter is not full diversity.
    pub norm_eps_m: f32,
    pub pdms: PdmsConfig,
}

impl Default for RewardConfig {
    fn default() -> Self {
        Self {
            lambda_div: 0.5,
            lambda_safe: 0.3,
            lambda_tc: 0.1,
            lambda_lk: 0.1,
            lambda_pdms: 0.0,
            d_thresh: 1.0,
            tau_lk: 0.5,
            delta_lk: 4,
            predict_agents: true,
            norm_eps_m: 1.0,
            pdms: PdmsConfig::default(),
        }
    }
}

/// What the rewards need to know about one scene, in the ego frame at planning time.
#[derive(Debug, Clone, Default)]
pub struct RewardScene {
    /// Valid agents only.
    pub agents: Vec<Agent>,
    /// Lane centerlines (valid points only).
    pub lanes: Vec<Vec<Point>>,
    /// Road boundaries (valid points only).
    pub edges: Vec<Vec<Point>>,
    /// The previously executed plan, time-aligned to the current waypoints, when there is one.
    pub prev_plan: Option<Vec<Point>>,
    /// Ego speed (m/s), length and width (m).
    pub ego_speed: f32,
    pub ego_length: f32,
    pub ego_width: f32,
    /// Route target point (ego frame); zero when unknown.
    pub target: Point,
    /// Waypoint spacing (s); waypoint k lies at (k + 1)·dt.
    pub dt: f32,
}

/// Every reward term of one mode, weighted total included (one row of the `rewards` tensor).
#[derive(Debug, Clone, Copy, Default, Serialize, PartialEq)]
pub struct ModeReward {
    pub div: f32,
    pub safe: f32,
    pub tc: f32,
    pub lk: f32,
    pub pdms: f32,
    pub total: f32,
    /// Longest run of waypoints farther than τ_LK from a lane centerline (input of r_LK).
    pub lk_run: usize,
    pub pdms_components: PdmsComponents,
}

impl ModeReward {
    /// The row `[r_div, r_safe, r_tc, r_lk, r_pdms, total]`.
    pub fn row(&self) -> [f32; REWARD_COLUMNS] {
        [self.div, self.safe, self.tc, self.lk, self.pdms, self.total]
    }
}

/// Rewards of all M modes of one scene (`modes[m]` has T waypoints).
pub fn score_modes(
    cfg: &RewardConfig,
    scene: &RewardScene,
    modes: &[Vec<Point>],
) -> Vec<ModeReward> {
    let div = diversity::per_mode_normalised(modes, cfg.norm_eps_m);
    let progress_ref = pdms::max_progress(scene, modes);
    modes
        .iter()
        .zip(div)
        .map(|(mode, div)| {
            let safe = safety::reward(scene, mode, cfg.d_thresh, cfg.predict_agents);
            let tc = scene.prev_plan.as_deref().map_or(0.0, |prev| {
                consistency::normalised(mode, prev, cfg.norm_eps_m)
            });
            let lk_run = lane_keeping::off_lane_run(mode, &scene.lanes, cfg.tau_lk);
            let lk = lane_keeping::reward_from_run(lk_run, cfg.delta_lk, scene.lanes.is_empty());
            let pdms_components = pdms::components(&cfg.pdms, scene, mode, progress_ref);
            let pdms = pdms_components.score();
            let total = cfg.lambda_div * div
                + cfg.lambda_safe * safe
                + cfg.lambda_tc * tc
                + cfg.lambda_lk * lk
                + cfg.lambda_pdms * pdms;
            ModeReward {
                div,
                safe,
                tc,
                lk,
                pdms,
                total,
                lk_run,
                pdms_components,
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn total_is_the_weighted_sum() {
        let cfg = RewardConfig {
            lambda_pdms: 0.2,
            ..RewardConfig::default()
        };
        let scene = RewardScene {
            lanes: vec![vec![[-10.0, 0.0], [50.0, 0.0]]],
            edges: vec![vec![[-10.0, -1.5], [50.0, -1.5]]],
            prev_plan: Some((1..=6).map(|k| [k as f32, 0.0]).collect()),
            ego_speed: 2.0,
            ego_length: 4.0,
            ego_width: 1.8,
            dt: 0.5,
            ..RewardScene::default()
        };
        let modes: Vec<Vec<Point>> = (0..3)
            .map(|m| (1..=6).map(|k| [k as f32, m as f32]).collect())
            .collect();
        for r in score_modes(&cfg, &scene, &modes) {
            let want = 0.5 * r.div + 0.3 * r.safe + 0.1 * r.tc + 0.1 * r.lk + 0.2 * r.pdms;
            assert!((r.total - want).abs() < 1e-6);
            assert_eq!(r.row()[5], r.total);
        }
    }

    /// Every term of every mode lies in its unit range on constructed scenes: a wide fan of
    /// modes (raw r_div ≈ 30 m), a parked car in the way, a previous plan far off, modes that
    /// leave the lane, and a stopped ego.
    #[test]
    fn every_term_is_in_its_unit_range() {
        use crate::geometry::OrientedBox;
        let parked = Agent {
            pose: OrientedBox {
                center: [12.0, 0.0],
                yaw: 0.0,
                length: 4.5,
                width: 1.9,
            },
            velocity: [0.0, 0.0],
        };
        let scene = |agents: Vec<Agent>, prev: Option<Vec<Point>>, speed: f32| RewardScene {
            agents,
            lanes: vec![vec![[-10.0, 0.0], [80.0, 0.0]]],
            edges: vec![
                vec![[-10.0, -1.8], [80.0, -1.8]],
                vec![[-10.0, 5.2], [80.0, 5.2]],
            ],
            prev_plan: prev,
            ego_speed: speed,
            ego_length: 4.5,
            ego_width: 1.9,
            target: [40.0, 0.0],
            dt: 0.5,
        };
        let fan = |speed: f32, spread: f32| -> Vec<Vec<Point>> {
            (0..6)
                .map(|m| {
                    (1..=6)
                        .map(|k| {
                            let t = k as f32 * 0.5;
                            [speed * t, (m as f32 - 2.5) * spread * t]
                        })
                        .collect()
                })
                .collect()
        };
        let cfg = RewardConfig {
            lambda_pdms: 0.1,
            ..RewardConfig::default()
        };
        let far_prev: Vec<Point> = (1..=6).map(|k| [k as f32, 60.0]).collect();
        // Three modes ahead, three reversing: farther apart than they reach.
        let mut opposite = fan(8.0, 0.0)[..3].to_vec();
        opposite.extend(fan(-8.0, 0.0)[..3].iter().cloned());
        assert!(
            diversity::scene_level(&fan(10.0, 6.0)) > 10.0,
            "raw r_div is metres"
        );
        let cases = [
            (
                scene(vec![parked], Some(far_prev.clone()), 10.0),
                fan(10.0, 6.0),
            ),
            (scene(vec![], None, 10.0), fan(10.0, 0.0)),
            (scene(vec![], None, 8.0), opposite),
            (scene(vec![parked], Some(far_prev), 0.0), fan(0.0, 0.3)),
            (
                scene(vec![], Some(fan(8.0, 0.0)[0].clone()), 8.0),
                fan(8.0, 1.0),
            ),
        ];
        let mut saw_full_div = false;
        let mut saw_unsafe = false;
        let mut saw_off_lane = false;
        let mut saw_inconsistent = false;
        for (scene, modes) in &cases {
            for r in score_modes(&cfg, scene, modes) {
                assert!((0.0..=1.0).contains(&r.div), "r_div {}", r.div);
                assert!((-1.0..=0.0).contains(&r.safe), "r_safe {}", r.safe);
                assert!((-1.0..=0.0).contains(&r.tc), "r_tc {}", r.tc);
                assert!(r.lk == 0.0 || r.lk == 1.0, "r_lk {}", r.lk);
                assert!((0.0..=1.0).contains(&r.pdms), "r_pdms {}", r.pdms);
                let bound = cfg.lambda_div + cfg.lambda_lk + cfg.lambda_pdms;
                assert!(r.total.abs() <= bound + cfg.lambda_safe + cfg.lambda_tc);
                saw_full_div |= r.div == 1.0;
                saw_unsafe |= r.safe < 0.0;
                saw_off_lane |= r.lk == 0.0;
                saw_inconsistent |= r.tc == -1.0;
            }
        }
        // The cases reach the ends of the ranges (the test is not vacuous).
        assert!(saw_full_div && saw_unsafe && saw_off_lane && saw_inconsistent);
    }
}
