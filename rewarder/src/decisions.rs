//! Which imitation scenes hold one of the expert's decisions: it pulls out (on a straight
//! navigation command, its plan ends more than [`PULL_OUT_M`] sideways) or it sets off (below
//! [`SLOW_MPS`], its plan reaches more than [`GO_GAIN_M`] beyond where the current speed would
//! carry it). `diver train il --oversample-decisions K` shows those scenes K times as often. A
//! turn ends sideways too, but it follows the route rather than deciding anything: with turns
//! counted, a quarter of an expert shard's scenes were "decisions" (8.5 % without them; 32 % of
//! the recipe's expert + DAgger mix, whose DAgger states often stand where the expert sets off).
//!
//! Why (issue #12): in overtaking and give way many of the shipped IL's episodes time out where
//! the expert goes — it follows the slow car instead of passing, stands at the give-way line.
//! On the expert's own states its modes contain the expert's plan, passing included, but those
//! frames are a small share of the expert's driving, most of which is lane keeping; seeing them
//! more often is meant to make the model (and its score head) weigh them more.

use diver_padg::SceneInputs;

/// Lateral offset (m, ego frame) of the plan's last waypoint that counts as pulling out.
pub const PULL_OUT_M: f32 = 2.0;
/// Speed (m/s) below which a plan that gains [`GO_GAIN_M`] on constant speed sets off.
pub const SLOW_MPS: f32 = 5.0;
/// Distance (m) beyond constant speed over the plan's horizon: 3 m in 3 s is a mean
/// acceleration of 0.67 m/s².
pub const GO_GAIN_M: f32 = 3.0;
/// The navigation command of a straight route (`SceneInputs::command`: 0 left, 1 straight,
/// 2 right).
pub const STRAIGHT: i32 = 1;
/// Whether the expert's GT of `s`, waypoints `dt` seconds apart (the model configuration's
/// `dt`, which the scene's GT shares), pulls out or sets off.
pub fn is_decision(s: &SceneInputs, dt: f32) -> bool {
    let gt = &s.gt.data;
    if gt.len() < 2 || !gt.iter().all(|v| v.is_finite()) {
        return false;
    }
    let waypoints = gt.len() / 2;
    let (x, y) = (gt[2 * waypoints - 2], gt[2 * waypoints - 1]);
    let speed = s.ego[3];
    let pulls_out = s.command == STRAIGHT && y.abs() > PULL_OUT_M;
    let sets_off = speed < SLOW_MPS && x - speed.max(0.0) * waypoints as f32 * dt > GO_GAIN_M;
    pulls_out || sets_off
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is how a test reports

    use super::*;
    use diver_padg::HostTensor;

    const DT: f32 = 0.5;

    fn scene(speed: f32, gt: &[(f32, f32)]) -> SceneInputs {
        let mut s = diver_padg::synthetic::synthetic_scene(
            &diver_padg::PadgConfig::default(),
            &diver_padg::synthetic::SyntheticSizes::default(),
            0,
        );
        s.ego[3] = speed;
        s.command = STRAIGHT;
        s.gt = HostTensor {
            data: gt.iter().flat_map(|&(x, y)| [x, y]).collect(),
            shape: vec![gt.len(), 2],
        };
        s
    }

    fn straight(speed: f32, accel: f32) -> Vec<(f32, f32)> {
        (1..=6)
            .map(|k| {
                let t = k as f32 * DT;
                (speed * t + 0.5 * accel * t * t, 0.0)
            })
            .collect()
    }

    #[test]
    fn lane_keeping_and_following_are_not_decisions() {
        assert!(!is_decision(&scene(12.0, &straight(12.0, 0.0)), DT));
        assert!(!is_decision(&scene(12.0, &straight(12.0, 1.5)), DT));
        assert!(!is_decision(&scene(3.0, &straight(3.0, 0.3)), DT));
        assert!(!is_decision(&scene(0.0, &straight(0.0, 0.0)), DT));
        let drift: Vec<(f32, f32)> = straight(10.0, 0.0)
            .into_iter()
            .map(|(x, _)| (x, 0.05 * x))
            .collect();
        assert!(!is_decision(&scene(10.0, &drift), DT), "1.5 m sideways");
        let turn: Vec<(f32, f32)> = straight(8.0, 0.0)
            .into_iter()
            .enumerate()
            .map(|(k, (x, _))| (x, 0.8 * (k + 1) as f32))
            .collect();
        for command in [0, 2] {
            let mut s = scene(8.0, &turn);
            s.command = command;
            assert!(!is_decision(&s, DT), "a turn on command {command}");
        }
    }

    #[test]
    fn pulling_out_and_setting_off_are() {
        let pull: Vec<(f32, f32)> = straight(8.0, 0.0)
            .into_iter()
            .enumerate()
            .map(|(k, (x, _))| (x, 0.5 * (k + 1) as f32))
            .collect();
        assert!(is_decision(&scene(8.0, &pull), DT), "3 m to the left");
        let right: Vec<(f32, f32)> = pull.iter().map(|&(x, y)| (x, -y)).collect();
        assert!(is_decision(&scene(8.0, &right), DT), "3 m to the right");
        assert!(
            is_decision(&scene(0.0, &straight(0.0, 1.0)), DT),
            "4.5 m from rest"
        );
        assert!(is_decision(&scene(4.0, &straight(4.0, 1.0)), DT));
    }

    #[test]
    fn a_broken_gt_is_not_a_decision() {
        let mut s = scene(8.0, &straight(8.0, 0.0));
        s.gt.data[11] = f32::NAN;
        assert!(!is_decision(&s, DT));
        let s = scene(0.0, &[]);
        assert!(!is_decision(&s, DT));
    }
}
