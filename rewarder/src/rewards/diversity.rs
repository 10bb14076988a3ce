//! Diversity reward r_div (paper §"Diversity Reward"), per mode so that it fits per-trajectory
//! GRPO: r_div(τ̂ₘ) = 1/(M−1) Σ_{j≠m} ‖τ̂ₘ − τ̂ⱼ‖₂. Its mean over the modes is exactly the paper's
//! scene-level 2/(M(M−1)) Σ_{i<j} ‖τ̂ᵢ − τ̂ⱼ‖₂.
//!
//! The raw term is in metres (20–40 m for 6 modes of 3 s), while r_safe ∈ [−1, 0] and
//! r_LK ∈ {0, 1}: weighted with the paper's λ the total reward was almost only r_div (issue #12).
//! [`per_mode_normalised`] divides it, as the paper's Div^(t) metric does, by the mean
//! trajectory magnitude (1/M) Σₘ ‖τ̂ₘ‖₂ and caps it at 1, so r_div ∈ [0, 1], is scale-invariant
//! (a slow scene is as diverse as a fast one with the same shape) and means what the
//! evaluation measures. The ε of the denominator is a length (1 m per waypoint by default), not
//! the metric's 1e-6: a stopped ego's sub-metre jitter must not read as full diversity.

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

/// ‖τ‖₂ of a trajectory seen as a (T·2)-vector (its magnitude from the ego origin).
pub fn trajectory_norm(a: &[Point]) -> f32 {
    a.iter()
        .map(|p| p[0] * p[0] + p[1] * p[1])
        .sum::<f32>()
        .sqrt()
}

/// Per-mode r_div in [0, 1]: `per_mode` / (ε·√T + mean ‖τ̂ₘ‖₂), capped at 1; `eps_m` is the
/// ε per waypoint in metres.
pub fn per_mode_normalised(modes: &[Vec<Point>], eps_m: f32) -> Vec<f32> {
    let m = modes.len();
    if m == 0 {
        return Vec::new();
    }
    let t = modes.iter().map(Vec::len).max().unwrap_or(0) as f32;
    let mean_norm = modes.iter().map(|x| trajectory_norm(x)).sum::<f32>() / m as f32;
    let denom = eps_m.max(0.0) * t.sqrt() + mean_norm;
    per_mode(modes)
        .into_iter()
        .map(|d| {
            if denom > 0.0 {
                (d / denom).min(1.0)
            } else {
                0.0
            }
        })
        .collect()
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

    /// Straight modes at `speed` m/s fanned by `spread` m of lateral offset per second.
    fn fan(modes: usize, speed: f32, spread: f32) -> Vec<Vec<Point>> {
        (0..modes)
            .map(|m| {
                let side = m as f32 - (modes as f32 - 1.0) / 2.0;
                (1..=6)
                    .map(|k| {
                        let t = k as f32 * 0.5;
                        [speed * t, side * spread * t]
                    })
                    .collect()
            })
            .collect()
    }

    #[test]
    fn normalised_is_in_unit_range_and_scale_invariant() {
        // Identical modes: 0. Modes in opposite directions: capped at 1. Raw values are metres.
        assert!(
            per_mode_normalised(&fan(6, 10.0, 0.0), 1.0)
                .iter()
                .all(|r| *r == 0.0)
        );
        let mut opposite = fan(3, 10.0, 0.0);
        opposite.extend(fan(3, -10.0, 0.0));
        let wide = per_mode_normalised(&opposite, 1.0);
        assert!(wide.iter().all(|r| *r == 1.0), "{wide:?}");
        let raw = per_mode(&fan(6, 10.0, 4.0));
        assert!(
            raw.iter().all(|r| *r > 1.0),
            "raw r_div is in metres: {raw:?}"
        );
        let small = per_mode_normalised(&fan(6, 10.0, 1.0), 0.0);
        let large = per_mode_normalised(&fan(6, 30.0, 3.0), 0.0);
        for (a, b) in small.iter().zip(&large) {
            assert!((0.0..=1.0).contains(a) && *a > 0.0 && *a < 1.0, "{a}");
            assert!((a - b).abs() < 1e-5, "same shape, 3× the scale: {a} vs {b}");
        }
        // A stopped ego's sub-metre jitter is not full diversity (ε is a length).
        let jitter = per_mode_normalised(&fan(6, 0.0, 0.05), 1.0);
        assert!(jitter.iter().all(|r| *r < 0.5), "{jitter:?}");
        assert!(per_mode_normalised(&[], 1.0).is_empty());
    }
}
