//! Lane-keeping reward r_LK (paper §"Lane Keeping Reward"): arrᵢ = 𝟙[𝓛(x̂ᵢ) − τ_LK > 0], l_arr the
//! longest run of ones, r_LK = 1 − 𝟙[l_arr − δ_LK > 0].

use crate::geometry::{Point, point_polyline_distance};

/// Longest run of consecutive waypoints farther than `tau` from every lane centerline.
pub fn off_lane_run(traj: &[Point], lanes: &[Vec<Point>], tau: f32) -> usize {
    let mut best = 0;
    let mut run = 0;
    for p in traj {
        let d = lanes
            .iter()
            .map(|l| point_polyline_distance(*p, l))
            .fold(f32::INFINITY, f32::min);
        if d - tau > 0.0 {
            run += 1;
            best = best.max(run);
        } else {
            run = 0;
        }
    }
    best
}

/// r_LK from the run length; a scene without lanes gives no evidence of leaving one (1).
pub fn reward_from_run(run: usize, delta: usize, no_lanes: bool) -> f32 {
    if no_lanes || run <= delta { 1.0 } else { 0.0 }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn run_length_rule() {
        let lanes = vec![vec![[-10.0, 0.0], [100.0, 0.0]]];
        let at = |ys: &[f32]| -> Vec<Point> {
            ys.iter()
                .enumerate()
                .map(|(k, y)| [k as f32 * 2.0, *y])
                .collect()
        };
        // 0.5 exactly is not "> τ": arr = [0,1,1,0,1,1,1,1] → l = 4 ≤ δ → r = 1.
        let t = at(&[0.5, 0.6, 2.0, 0.1, 0.9, 1.0, 3.0, 0.7]);
        assert_eq!(off_lane_run(&t, &lanes, 0.5), 4);
        assert_eq!(reward_from_run(4, 4, false), 1.0);
        // arr = [1,1,1,1,1,0] → l = 5 > δ → r = 0.
        let t = at(&[1.0, 1.0, 1.0, 1.0, 1.0, 0.0]);
        assert_eq!(off_lane_run(&t, &lanes, 0.5), 5);
        assert_eq!(reward_from_run(5, 4, false), 0.0);
        // A waypoint near a second lane breaks the run.
        let two = vec![lanes[0].clone(), vec![[-10.0, 3.5], [100.0, 3.5]]];
        let t = at(&[1.0, 1.0, 3.4, 1.0, 1.0, 1.0]);
        assert_eq!(off_lane_run(&t, &two, 0.5), 3);
        assert_eq!(reward_from_run(9, 4, true), 1.0);
    }
}
