//! The sampler settings a `plan` frame was drawn with, as the frame carries them, so that the
//! learner can refuse rollouts whose per-step σ it would recompute differently (issue #12): a
//! learner with another η, std floor, final-step rule, truncation or step count computes
//! ratios π_θ/π_θold against densities the planner never sampled from.
//!
//! The planner writes the row next to `plan_info` (planner/src/process.rs::write_plan); the
//! rewarder reads it (rewarder/src/rollout.rs). It lives in this shared crate because both
//! process crates need the same name and layout and may not depend on each other.

use diver_bus::{TensorSpec, schema};

use crate::config::SamplerConfig;

/// Tensor of the `plan` frame holding [`encode`]'s row (declared in the bus schema).
pub const PLAN_SAMPLER: &str = schema::plan::SAMPLER.name;

/// Columns of [`PLAN_SAMPLER`]: η, std floor, final-mean (0/1), truncation step, steps.
pub const PLAN_SAMPLER_LEN: usize = schema::plan::SAMPLER_COLUMNS;

/// The `plan` frame's tensor spec of the sampler row.
pub fn spec() -> TensorSpec {
    TensorSpec::new(
        PLAN_SAMPLER,
        schema::plan::SAMPLER.dtype,
        &[PLAN_SAMPLER_LEN],
    )
}

/// The row a planner publishes for its sampler.
pub fn encode(s: &SamplerConfig) -> [f32; PLAN_SAMPLER_LEN] {
    [
        s.eta as f32,
        s.std_floor as f32,
        if s.final_mean { 1.0 } else { 0.0 },
        s.trunc_step as f32,
        s.steps as f32,
    ]
}

/// The sampler a row describes; `None` for a row of the wrong length or with values that are
/// no sampler (negative, non-finite, fractional counts).
pub fn decode(row: &[f32]) -> Option<SamplerConfig> {
    let &[eta, std_floor, final_mean, trunc, steps] = row else {
        return None;
    };
    let count = |v: f32| (v.is_finite() && v >= 0.0 && v.fract() == 0.0).then_some(v as usize);
    if !(eta.is_finite() && eta >= 0.0 && std_floor.is_finite() && std_floor >= 0.0) {
        return None;
    }
    Some(SamplerConfig {
        eta: f64::from(eta),
        std_floor: f64::from(std_floor),
        final_mean: final_mean != 0.0,
        trunc_step: count(trunc)?,
        steps: count(steps)?,
        // Not in the row: no step's density depends on the starting state's noise.
        ..SamplerConfig::default()
    })
}

/// What differs between the sampler a rollout was drawn with and the learner's (`None`: the
/// same, compared at the row's f32 precision).
pub fn mismatch(planner: &SamplerConfig, learner: &SamplerConfig) -> Option<String> {
    let (p, l) = (encode(planner), encode(learner));
    let names = ["eta", "std_floor", "final_mean", "trunc_step", "steps"];
    let diffs: Vec<String> = names
        .iter()
        .zip(p.iter().zip(&l))
        .filter(|(_, (a, b))| (*a - *b).abs() > 1e-6 * a.abs().max(b.abs()).max(1.0))
        .map(|(n, (a, b))| format!("{n} {a} (planner) vs {b} (learner)"))
        .collect();
    (!diffs.is_empty()).then(|| diffs.join(", "))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_and_mismatch() {
        let s = SamplerConfig {
            eta: 1.0,
            ..SamplerConfig::default()
        };
        let back = decode(&encode(&s));
        assert_eq!(back.map(|b| mismatch(&b, &s)), Some(None));
        let other = SamplerConfig {
            final_mean: false,
            std_floor: 0.1,
            ..s
        };
        let why = mismatch(&other, &s).unwrap_or_default();
        assert!(
            why.contains("final_mean") && why.contains("std_floor"),
            "{why}"
        );
        assert!(!why.contains("eta"), "{why}");
        assert!(decode(&[1.0, 0.04, 1.0, 8.5, 2.0]).is_none());
        assert!(decode(&[f32::NAN, 0.04, 1.0, 8.0, 2.0]).is_none());
        assert!(decode(&[1.0, 0.04]).is_none());
    }
}
