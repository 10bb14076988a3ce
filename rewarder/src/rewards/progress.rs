//! r_EP, progress against the expert: how far a mode gets toward the route target, as a share
//! of how far the expert's plan for the same scene gets, capped at 1.
//!
//! Why (issue #12): the drivable-boundary imitation models lose their closed-loop score to
//! time-outs, not to collisions — at give-way lines they plan going modes but execute creeping
//! ones (the executed plan's first waypoint 0.11 m ahead against the expert's 0.30 m), and none
//! of the paper's per-plan rewards sees that: r_safe, r_LK and r_TC are as good or better for a
//! mode that stands still. PDMS's EP is relative to the group's best mode, so it pulls every
//! mode to the fastest one, which at a junction is the one that runs into the crossing car.
//! Measured against the expert instead, a mode earns nothing for going further than the expert
//! would (the cap), and where the expert itself stands (its plan below `min_m`) every mode
//! scores 1: there is nothing to catch up with, so the term cannot push through a give-way line
//! the expert waits at. Measured (README, "Five more GRPO runs from round 8"): with λ_EP = 0.5
//! GRPO raised the term by 0.03 and the time-outs on `val` did not fall; it stays off by default.

use super::RewardScene;
use super::pdms::progress;
use crate::geometry::Point;

/// r_EP of `mode`: 1 without an expert plan or where the expert's progress is below `min_m`,
/// else `progress(mode) / progress(expert)` clamped to [0, 1].
pub fn reward(scene: &RewardScene, mode: &[Point], min_m: f32) -> f32 {
    let Some(expert) = scene.expert_plan.as_deref() else {
        return 1.0;
    };
    let reference = progress(scene, expert);
    if reference.is_nan() || reference < min_m {
        return 1.0;
    }
    let r = (progress(scene, mode) / reference).clamp(0.0, 1.0);
    if r.is_finite() { r } else { 0.0 }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn along_x(total_m: f32) -> Vec<Point> {
        (1..=6).map(|k| [total_m * k as f32 / 6.0, 0.0]).collect()
    }

    fn scene(expert_m: Option<f32>) -> RewardScene {
        RewardScene {
            target: [40.0, 0.0],
            expert_plan: expert_m.map(along_x),
            dt: 0.5,
            ..RewardScene::default()
        }
    }

    #[test]
    fn a_mode_lagging_the_expert_earns_its_share() {
        let s = scene(Some(8.0));
        assert_eq!(reward(&s, &along_x(8.0), 1.0), 1.0);
        assert!((reward(&s, &along_x(2.0), 1.0) - 0.25).abs() < 1e-6);
        assert_eq!(reward(&s, &along_x(0.0), 1.0), 0.0);
    }

    /// Going further than the expert earns nothing more: the term pulls laggards up to the
    /// expert, not every mode to the fastest (PDMS's EP).
    #[test]
    fn going_further_than_the_expert_is_capped() {
        let s = scene(Some(8.0));
        assert_eq!(reward(&s, &along_x(20.0), 1.0), 1.0);
    }

    /// Where the expert waits (its plan goes less than `min_m`) standing is not punished.
    #[test]
    fn a_standing_expert_asks_for_no_progress() {
        let s = scene(Some(0.4));
        assert_eq!(reward(&s, &along_x(0.0), 1.0), 1.0);
        assert_eq!(reward(&scene(None), &along_x(0.0), 1.0), 1.0);
    }

    /// A mode that backs away from the target scores 0, not a negative share.
    #[test]
    fn reversing_scores_zero() {
        let s = scene(Some(8.0));
        assert_eq!(reward(&s, &along_x(-3.0), 1.0), 0.0);
    }
}
