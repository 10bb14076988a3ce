//! Evaluation metrics (docs/ARCHITECTURE.md §5): Div^(t), L2 and the ego-box collision rate, all on ego-frame
//! trajectories of T waypoints.

use crate::{OrientedBox, P2, Se2};

/// Evaluation ego box (SparseDrive/UniAD convention).
pub const EVAL_EGO_LENGTH: f64 = 4.084;
pub const EVAL_EGO_WIDTH: f64 = 1.85;
/// The box centre sits this far ahead of the trajectory point.
pub const EVAL_EGO_FORWARD_OFFSET: f64 = 0.5;

/// Diversity at step `t`: D(t) = mean over mode pairs ‖p_i(t) − p_j(t)‖,
/// Div(t) = min(1, D(t) / (1e-6 + mean_m ‖p_m(t)‖)).
pub fn div_at(modes: &[Vec<P2>], t: usize) -> f64 {
    let m = modes.len();
    if m < 2 {
        return 0.0;
    }
    let mut pair_sum = 0.0;
    let mut pairs = 0usize;
    for i in 0..m {
        for j in i + 1..m {
            pair_sum += (modes[i][t] - modes[j][t]).norm();
            pairs += 1;
        }
    }
    let scale = modes.iter().map(|mode| mode[t].coords.norm()).sum::<f64>() / m as f64;
    (pair_sum / pairs as f64 / (1e-6 + scale)).min(1.0)
}

/// Div at 1 s, 2 s, 3 s and their mean.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DivReport {
    pub at_1s: f64,
    pub at_2s: f64,
    pub at_3s: f64,
    pub mean: f64,
}

/// Index of the waypoint at `seconds` when waypoints sit at dt, 2dt, … (clamped).
pub fn step_at(seconds: f64, dt: f64, n: usize) -> usize {
    ((seconds / dt).round() as usize)
        .saturating_sub(1)
        .min(n.saturating_sub(1))
}

pub fn div_report(modes: &[Vec<P2>], dt: f64) -> DivReport {
    let n = modes.first().map_or(0, |m| m.len());
    let d = |s: f64| {
        if n == 0 {
            0.0
        } else {
            div_at(modes, step_at(s, dt, n))
        }
    };
    let (a, b, c) = (d(1.0), d(2.0), d(3.0));
    DivReport {
        at_1s: a,
        at_2s: b,
        at_3s: c,
        mean: (a + b + c) / 3.0,
    }
}

/// Per-waypoint L2 error.
pub fn l2_per_step(pred: &[P2], gt: &[P2]) -> Vec<f64> {
    pred.iter().zip(gt).map(|(p, g)| (p - g).norm()).collect()
}

/// L2 "at t" = mean of per-step errors up to and including step `t` (same averaging convention
/// as the collision rate).
pub fn l2_at(pred: &[P2], gt: &[P2], t: usize) -> f64 {
    mean_up_to(&l2_per_step(pred, gt), t)
}

/// Mean of `values[0..=t]`.
pub fn mean_up_to(values: &[f64], t: usize) -> f64 {
    let n = (t + 1).min(values.len());
    if n == 0 {
        return 0.0;
    }
    values[..n].iter().sum::<f64>() / n as f64
}

/// The tightest curvature (1/m) a car's heading can follow: a 4 m turning radius, about the
/// world's bicycle (tan(0.6 rad) / 2.8 m ≈ 0.244).
pub const MAX_CURVATURE: f64 = 0.25;

/// Headings along an ego-frame trajectory that starts at the origin facing +x, as a car would
/// hold them: each waypoint's heading is the direction of travel from the previous one, taken
/// modulo π (a car creeps backwards without turning about) and turned at most
/// [`MAX_CURVATURE`] × the distance moved (it does not spin on the spot). A stopped plan's
/// waypoint jitter of a few centimetres would otherwise swing the box round by up to 180°, into
/// the car behind a queue.
pub fn trajectory_yaws(traj: &[P2]) -> Vec<f64> {
    let mut prev = P2::origin();
    let mut yaw: f64 = 0.0;
    traj.iter()
        .map(|p| {
            let d = p - prev;
            let dist = d.norm();
            if dist > 1e-3 {
                let mut turn = crate::wrap_angle(d.y.atan2(d.x) - yaw);
                if turn.abs() > std::f64::consts::FRAC_PI_2 {
                    turn = crate::wrap_angle(turn + std::f64::consts::PI);
                }
                let most = MAX_CURVATURE * dist;
                yaw = crate::wrap_angle(yaw + turn.clamp(-most, most));
            }
            prev = *p;
            yaw
        })
        .collect()
}

/// Evaluation ego boxes along a trajectory.
pub fn ego_boxes(traj: &[P2]) -> Vec<OrientedBox> {
    traj.iter()
        .zip(trajectory_yaws(traj))
        .map(|(p, yaw)| {
            OrientedBox::from_pose(
                &Se2::new(p.x, p.y, yaw),
                EVAL_EGO_LENGTH,
                EVAL_EGO_WIDTH,
                EVAL_EGO_FORWARD_OFFSET,
            )
        })
        .collect()
}

/// Whether the ego box at each step overlaps any agent box at that step
/// (`agents[t]` = agent boxes at waypoint t, ego frame).
pub fn collisions_per_step(traj: &[P2], agents: &[Vec<OrientedBox>]) -> Vec<bool> {
    ego_boxes(traj)
        .iter()
        .zip(agents)
        .map(|(ego, boxes)| boxes.iter().any(|b| ego.overlaps(b)))
        .collect()
}

/// Collision rate "at t": mean of the per-step collision indicators up to and including `t`.
pub fn collision_rate_at(per_step: &[bool], t: usize) -> f64 {
    let v: Vec<f64> = per_step.iter().map(|&c| f64::from(u8::from(c))).collect();
    mean_up_to(&v, t)
}

/// Minimum over time-aligned waypoints of the distance between two trajectories' positions,
/// used to assert that reference trajectories are distinct manoeuvres.
pub fn max_pointwise_distance(a: &[P2], b: &[P2]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(p, q)| (p - q).norm())
        .fold(0.0, f64::max)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn straight(v: f64, lat: f64) -> Vec<P2> {
        (1..=6)
            .map(|k| P2::new(v * 0.5 * k as f64, lat * k as f64 / 6.0))
            .collect()
    }

    #[test]
    fn div_zero_for_identical_and_bounded() {
        let a = straight(10.0, 0.0);
        assert_eq!(div_at(&[a.clone(), a.clone()], 5), 0.0);
        // Two modes 3 m apart laterally at 30 m: D = 3, scale ≈ 30.04 → ≈ 0.0999.
        let b = straight(10.0, 3.0);
        let d = div_at(&[a.clone(), b.clone()], 5);
        let expect = 3.0 / (1e-6 + (30.0 + (900.0f64 + 9.0).sqrt()) / 2.0);
        assert!((d - expect).abs() < 1e-9);
        // Opposite directions saturate at 1.
        let c: Vec<P2> = a.iter().map(|p| P2::new(-p.x, p.y)).collect();
        assert_eq!(div_at(&[a.clone(), c], 5), 1.0);
        let r = div_report(&[a, b], 0.5);
        assert!((r.at_3s - expect).abs() < 1e-9 && r.mean < r.at_3s);
        assert_eq!(step_at(1.0, 0.5, 6), 1);
        assert_eq!(step_at(3.0, 0.5, 6), 5);
    }

    #[test]
    fn l2_averages_up_to_t() {
        let gt = straight(10.0, 0.0);
        let pred: Vec<P2> = gt
            .iter()
            .enumerate()
            .map(|(i, p)| P2::new(p.x + i as f64, p.y))
            .collect();
        assert_eq!(l2_per_step(&pred, &gt), vec![0.0, 1.0, 2.0, 3.0, 4.0, 5.0]);
        assert!((l2_at(&pred, &gt, 5) - 2.5).abs() < 1e-12);
        assert!((l2_at(&pred, &gt, 1) - 0.5).abs() < 1e-12);
    }

    #[test]
    fn collision_uses_shifted_ego_box() {
        let traj = straight(2.0, 0.0); // waypoints at x = 1, 2, …, 6
        // Agent box 1 m long centred at x = 3.8 (rear at 3.3): the unshifted ego box at the
        // first waypoint (front at 1 + 2.042 = 3.042) misses it, the shifted one (3.542) hits.
        let agent = OrientedBox::new(P2::new(3.8, 0.0), 0.0, 1.0, 1.0);
        let mut agents = vec![vec![]; 6];
        agents[0] = vec![agent];
        let per = collisions_per_step(&traj, &agents);
        assert_eq!(per, vec![true, false, false, false, false, false]);
        assert!((collision_rate_at(&per, 1) - 0.5).abs() < 1e-12);
        // Headings follow the chords of a drivable turn (radius 10 m, 5 m steps).
        let arc: Vec<P2> = (1..=4)
            .map(|k| {
                let a = 0.5 * k as f64;
                P2::new(10.0 * a.sin(), 10.0 * (1.0 - a.cos()))
            })
            .collect();
        let y = trajectory_yaws(&arc);
        let mut prev = P2::origin();
        for (p, yaw) in arc.iter().zip(&y) {
            let d = p - prev;
            assert!((yaw - d.y.atan2(d.x)).abs() < 1e-12, "{y:?}");
            prev = *p;
        }
    }

    #[test]
    fn a_standing_plan_keeps_its_heading() {
        // Jitter of a stopped plan: back 3 cm, sideways 2 cm, forward again.
        let jitter = [
            P2::new(-0.03, 0.0),
            P2::new(-0.03, 0.02),
            P2::new(0.01, 0.0),
        ];
        for yaw in trajectory_yaws(&jitter) {
            assert!(yaw.abs() <= MAX_CURVATURE * 0.05 + 1e-12, "{yaw}");
        }
        // Creeping backwards 1 m per waypoint: still facing forwards, the box not swung round.
        let reverse: Vec<P2> = (1..=3).map(|k| P2::new(-(k as f64), 0.0)).collect();
        assert!(trajectory_yaws(&reverse).iter().all(|y| y.abs() < 1e-12));
        let boxes = ego_boxes(&reverse);
        assert!((boxes[0].center.x - (-1.0 + EVAL_EGO_FORWARD_OFFSET)).abs() < 1e-12);
    }
}
