//! Trajectory-consistency reward r_TC (paper §"Trajectory Consistency Reward"):
//! r_TC = −(1/T) Σₖ ‖x̂_{t,k} − x̂_{t−1,k}‖₂ against the previously executed plan, already
//! time-aligned and expressed in the current ego frame by perception (`prev_plan`).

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
    }
}
