//! diver's PADG against its independent PyTorch peer (`planner/peer/padg_torch.py`): the same
//! weights (the shipped IL checkpoint and a seeded init), the same scene tensors and noise must
//! give the same modes, scores, chain and log-probs within 1e-4. Needs `pip install torch`;
//! without it the test prints SKIP (a failure when `DIVER_REQUIRE_TORCH=1`).

#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is how a test reports

use std::path::Path;

use diver_padg::synthetic::{SyntheticSizes, synthetic_scene};
use diver_padg::{Anchors, PadgConfig, SamplerConfig, SceneInputs};
use diver_planner::torch_peer::run_torch_if_installed;
use diver_planner::{Planner, PlannerConfig, SelectionLimits, SelectionWeights};

const TOLERANCE: f32 = 1e-4;

fn planner(checkpoint: Option<&Path>, modes: usize, eta: f64, anchor_noise: bool) -> Planner {
    let model = PadgConfig {
        modes,
        ..PadgConfig::default()
    };
    let anchors = Anchors::default_fan(model.modes, model.horizon, model.dt);
    let cfg = PlannerConfig {
        model,
        sampler: SamplerConfig {
            eta,
            anchor_noise,
            ..SamplerConfig::default()
        },
        weights: SelectionWeights::default(),
        limits: SelectionLimits::default(),
        seed: 11,
        forward_only: false,
        drive: diver_planner::Drive::Sampled,
    };
    Planner::new(cfg, anchors, checkpoint).unwrap()
}

/// Synthetic scenes, one with an agent placed where some waypoints leave every camera view.
fn scenes(cfg: &PadgConfig, n: usize) -> Vec<SceneInputs> {
    (0..n)
        .map(|i| synthetic_scene(cfg, &SyntheticSizes::default(), 40 + i as u64))
        .collect()
}

fn check(planner: &Planner, scenes: &[SceneInputs], label: &str) {
    let dir = tempfile::TempDir::new().unwrap();
    let (weights, case, out) = (
        dir.path().join("weights.safetensors"),
        dir.path().join("case.safetensors"),
        dir.path().join("torch.safetensors"),
    );
    planner.write_weights(&weights).unwrap();
    let seeds: Vec<u64> = (0..scenes.len() as u64).map(|i| 1000 + i).collect();
    let peer_case = planner.peer_case(scenes, &seeds).unwrap();
    peer_case.write(&case).unwrap();
    let Some(theirs) =
        run_torch_if_installed(&weights, &case, &out, 1).unwrap_or_else(|e| panic!("{label}: {e}"))
    else {
        eprintln!("SKIP: torch is missing: pip install torch");
        return;
    };
    let diffs = peer_case.max_abs_diff(&theirs).unwrap();
    eprintln!("{label}: max |diver - torch| {diffs:?}");
    assert_eq!(diffs.len(), 4);
    for (name, d) in diffs {
        assert!(
            d <= TOLERANCE,
            "{label}: `{name}` differs by {d} > {TOLERANCE}"
        );
    }
}

fn il_checkpoint() -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/padg-il.safetensors")
}

#[test]
fn il_checkpoint_matches_torch_deterministic_and_stochastic() {
    let ckpt = il_checkpoint();
    // (η, anchor noise): the deployed deterministic planner (no anchor noise), the same with
    // DiffusionDrive's noised anchors, and GRPO's stochastic rollouts.
    for (eta, noise) in [(0.0, false), (0.0, true), (1.0, true)] {
        let p = planner(Some(&ckpt), PadgConfig::default().modes, eta, noise);
        let cfg = p.config().model.clone();
        let label = format!("IL, eta {eta}, anchor noise {noise}");
        check(&p, &scenes(&cfg, 1), &format!("{label}, batch 1"));
        check(&p, &scenes(&cfg, 3), &format!("{label}, batch 3"));
    }
}

#[test]
fn seeded_init_with_twenty_modes_matches_torch() {
    // the bench's configuration: M = 20, seeded weights
    let p = planner(None, 20, 0.0, true);
    let cfg = p.config().model.clone();
    check(&p, &scenes(&cfg, 2), "seeded, M = 20, batch 2");
}
