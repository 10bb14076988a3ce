//! Trajectory-consistency reward r_TC (paper §"Trajectory Consistency Reward"):
//! r_TC = −(1/T) Σₖ ‖x̂_{t,k} − x̂_{t−1,k}‖₂ against the previously executed plan, already
//! time-aligned and expressed in the current ego frame by perception (`prev_plan`).

//!
//! Like r_div the raw term is in metres and unbounded; [`normalised`] divides the mean deviation
//! by ε + the previous plan's mean waypoint distance from the ego and caps at 1, so that
//! r_TC ∈ [−1, 0] sits on the scale of r_safe: −1 means "as far from the last plan as the last
//! plan reaches".

use crate::geometry::{Point, norm};

/// Negated mean waypoint distance to the previous plan (over the common length).
pub fn reward(traj: &[Point], prev: &[Point]) -> f32 {
    let n = traj.len().min(prev.len());
    if n == 0 {
        return 0.0;
    }
    let sum: f32 = traj
        .iter()
        .zip(prev)
        .map(|(a, b)| norm([a[0] - b[0], a[1] - b[1]]))
        .sum();
    -sum / n as f32
}

/// r_TC in [−1, 0]: [`reward`] / (ε + mean ‖prev_k‖), capped; `eps_m` in metres.
pub fn normalised(traj: &[Point], prev: &[Point], eps_m: f32) -> f32 {
    let n = traj.len().min(prev.len());
    if n == 0 {
        return 0.0;
    }
    let reach = prev[..n].iter().map(|p| norm(*p)).sum::<f32>() / n as f32;
    let denom = eps_m.max(0.0) + reach;
    if denom <= 0.0 {
        return 0.0;
    }
    (reward(traj, prev) / denom).max(-1.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hand_computed() {
        let prev = [[1.0, 0.0], [2.0, 0.0], [3.0, 0.0], [4.0, 0.0]];
        let traj = [[1.0, 0.0], [2.0, 1.0], [6.0, 4.0], [4.0, 0.0]];
        // Distances 0, 1, 5, 0 → mean 1.5.
        assert!((reward(&traj, &prev) + 1.5).abs() < 1e-6);
        assert_eq!(reward(&prev, &prev), 0.0);
        // Mean reach of prev = 2.5 m; with ε = 0.5: −1.5 / 3 = −0.5.
        assert!((normalised(&traj, &prev, 0.5) + 0.5).abs() < 1e-6);
        assert_eq!(normalised(&prev, &prev, 1.0), 0.0);
        let far: Vec<Point> = prev.iter().map(|p| [p[0], p[1] + 100.0]).collect();
        assert_eq!(normalised(&far, &prev, 1.0), -1.0);
    }
}
