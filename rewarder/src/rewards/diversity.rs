//! Diversity reward r_div (paper §"Diversity Reward"), per mode so that it fits per-trajectory
//! GRPO: r_div(τ̂ₘ) = 1/(M−1) Σ_{j≠m} ‖τ̂ₘ − τ̂ⱼ‖₂. Its mean over the modes is exactly the paper's
//! scene-level 2/(M(M−1)) Σ_{i<j} ‖τ̂ᵢ − τ̂ⱼ‖₂.

use crate::geometry::Point;

/// ‖a − b‖₂ of two trajectories seen as (T·2)-vectors.
pub fn trajectory_distance(a: &[Point], b: &[Point]) -> f32 {
    a.iter()
        .zip(b)
        .map(|(p, q)| (p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2))
        .sum::<f32>()
        .sqrt()
}

/// Per-mode r_div; 0 for a single mode.
pub fn per_mode(modes: &[Vec<Point>]) -> Vec<f32> {
    let m = modes.len();
    if m < 2 {
        return vec![0.0; m];
    }
    let mut sums = vec![0.0f32; m];
    for i in 0..m {
        for j in i + 1..m {
            let d = trajectory_distance(&modes[i], &modes[j]);
            sums[i] += d;
            sums[j] += d;
        }
    }
    sums.iter().map(|s| s / (m - 1) as f32).collect()
}

/// The paper's scene-level r_div: mean pairwise distance.
pub fn scene_level(modes: &[Vec<Point>]) -> f32 {
    let m = modes.len();
    if m < 2 {
        return 0.0;
    }
    let mut sum = 0.0;
    for i in 0..m {
        for j in i + 1..m {
            sum += trajectory_distance(&modes[i], &modes[j]);
        }
    }
    2.0 * sum / (m * (m - 1)) as f32
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hand_computed() {
        // Three 2-waypoint modes: a = 0, b offset by (3, 4) at both waypoints, c = a.
        let a = vec![[0.0, 0.0], [1.0, 0.0]];
        let b = vec![[3.0, 4.0], [4.0, 4.0]];
        let c = a.clone();
        // ‖a−b‖ = sqrt(25 + 25) = 5√2, ‖a−c‖ = 0, ‖b−c‖ = 5√2.
        let s = 5.0 * 2f32.sqrt();
        let r = per_mode(&[a.clone(), b.clone(), c.clone()]);
        assert!((r[0] - s / 2.0).abs() < 1e-5);
        assert!((r[1] - s).abs() < 1e-5);
        assert!((r[2] - s / 2.0).abs() < 1e-5);
        let scene = scene_level(&[a, b, c]);
        assert!((scene - 2.0 * s / 3.0).abs() < 1e-5);
        assert!((r.iter().sum::<f32>() / 3.0 - scene).abs() < 1e-5);
        assert_eq!(per_mode(&[vec![[1.0, 1.0]]]), vec![0.0]);
    }
}
