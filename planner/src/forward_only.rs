//! The no-reversing projection of a decoded mode (`diver planner --reversing`).
//!
//! The worlds' bicycle cannot reverse (its speed is clipped at 0), so a mode whose waypoints
//! step backwards is a plan the vehicle cannot drive: the controller brakes and stands instead.
//! The shipped IL's modes do it where the ego stands in a queue: on the 36 `val` open-loop
//! samples that start standing, 161 of its 216 modes end more than 0.5 m behind the start
//! (median −2.4 m at 3 s; issue #12), and open-loop evaluation counts each such mode against
//! the car standing behind. The projection makes every published mode one the vehicle can
//! follow: a waypoint that lies behind the direction of travel (more than 90° from it) is
//! replaced by the last kept waypoint, i.e. the ego stands there; the direction of travel turns
//! with the distance moved, at most [`MAX_CURVATURE`] per metre as the evaluation box does, so
//! centimetre jitter of a standing mode cannot turn "forward" round.
//!
//! It runs on the decoded modes only: the denoising chain and its log-probs stay what the
//! sampler drew (the learner's ratio uses the chain). By default (`--reversing auto`) only the
//! deterministic planner projects: GRPO's rewards score the modes a stochastic planner
//! publishes, and scored after the projection a reversing sample reads as the standing plan it
//! becomes, so GRPO learnt to draw them and to stand (issue #12).

use diver_geom::metrics::MAX_CURVATURE;
use diver_geom::wrap_angle;

/// Steps shorter than this (m) keep the direction of travel as it is.
const MIN_STEP_M: f64 = 1e-3;

/// Projects one mode (`[T, 2]` flattened, ego frame, metres, starting from the ego at the
/// origin heading along +x) in place so that it never steps backwards.
pub fn project(mode: &mut [f32]) {
    let mut last = [0.0f64; 2];
    let mut yaw = 0.0f64;
    for p in mode.chunks_exact_mut(2) {
        let d = [f64::from(p[0]) - last[0], f64::from(p[1]) - last[1]];
        let dist = d[0].hypot(d[1]);
        if !dist.is_finite() {
            continue;
        }
        if dist > MIN_STEP_M {
            let turn = wrap_angle(d[1].atan2(d[0]) - yaw);
            if turn.abs() > std::f64::consts::FRAC_PI_2 {
                p[0] = last[0] as f32;
                p[1] = last[1] as f32;
                continue;
            }
            let most = MAX_CURVATURE * dist;
            yaw = wrap_angle(yaw + turn.clamp(-most, most));
        }
        last = [f64::from(p[0]), f64::from(p[1])];
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn flat(points: &[[f32; 2]]) -> Vec<f32> {
        points.iter().flatten().copied().collect()
    }

    #[test]
    fn a_reversing_mode_stands_at_the_start() {
        let mut m = flat(&[[-0.5, 0.0], [-1.5, 0.1], [-3.0, 0.2]]);
        project(&mut m);
        assert_eq!(m, vec![0.0; 6]);
    }

    #[test]
    fn a_forward_mode_is_unchanged_and_a_backward_step_stands() {
        let fwd = flat(&[[2.0, 0.0], [4.0, 0.3], [6.0, 1.0], [7.5, 2.0]]);
        let mut m = fwd.clone();
        project(&mut m);
        assert_eq!(m, fwd, "forward modes pass through");
        // A stopping mode whose last waypoint is a few centimetres behind the one before (26
        // of 71 chosen IL plans at its off-road endings did this), then moves on again.
        let mut m = flat(&[[2.0, 0.0], [3.0, 0.0], [2.95, 0.0], [3.5, 0.0]]);
        project(&mut m);
        assert_eq!(m, flat(&[[2.0, 0.0], [3.0, 0.0], [3.0, 0.0], [3.5, 0.0]]));
    }

    #[test]
    fn a_sharp_turn_keeps_going_forward() {
        // A quarter circle of radius 6 m (curvature 0.17 /m, within the bicycle's): every step
        // is forward along the turning heading, so nothing changes.
        let pts: Vec<[f32; 2]> = (1..=6)
            .map(|k| {
                let a = k as f64 * std::f64::consts::FRAC_PI_2 / 6.0;
                [(6.0 * a.sin()) as f32, (6.0 * (1.0 - a.cos())) as f32]
            })
            .collect();
        let want = flat(&pts);
        let mut m = want.clone();
        project(&mut m);
        assert_eq!(m, want);
    }

    #[test]
    fn standing_jitter_cannot_turn_forward_round() {
        // Centimetre jitter sideways and back, then a step of 1 m backwards: still backwards.
        let mut m = flat(&[[0.01, 0.02], [0.0, 0.04], [0.01, 0.02], [-1.0, 0.0]]);
        project(&mut m);
        assert_eq!(&m[6..], &[0.01, 0.02], "{m:?}");
    }
}
