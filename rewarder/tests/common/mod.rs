//! Shared fixtures: a tiny PADG and seeded synthetic scenes.

#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is how a test reports
#![allow(dead_code)]

use diver_padg::synthetic::{SyntheticSizes, synthetic_scene};
use diver_padg::{Anchors, PadgConfig};
use diver_rewarder::learner::{ImitationScene, Learner, LearnerConfig};

pub fn tiny_config() -> PadgConfig {
    PadgConfig {
        d_model: 16,
        n_heads: 2,
        modes: 4,
        n_decoder_layers: 1,
        image_channels: [4, 8, 8],
        ..PadgConfig::default()
    }
}

pub fn tiny_sizes() -> SyntheticSizes {
    SyntheticSizes {
        agents: 4,
        lanes: 3,
        edges: 2,
        cameras: 1,
        height: 16,
        width: 32,
        ref_gts: 6,
    }
}

pub fn scenes(n: usize, seed: u64) -> Vec<ImitationScene> {
    let cfg = tiny_config();
    (0..n)
        .map(|i| (synthetic_scene(&cfg, &tiny_sizes(), seed + i as u64), 6))
        .collect()
}

pub fn learner(seed: u64) -> Learner {
    let cfg = tiny_config();
    let anchors = Anchors::default_fan(cfg.modes, cfg.horizon, cfg.dt);
    let lc = LearnerConfig {
        schedule: diver_rewarder::schedule::LrSchedule {
            base_lr: 1e-3,
            warmup_steps: 2,
            ..Default::default()
        },
        ..LearnerConfig::default()
    };
    Learner::new(cfg, anchors, lc, seed).expect("tiny learner builds")
}

/// A scratch folder for one test, removed when it drops; set `DIVER_KEEP_TEST_DIRS=1` to keep it
/// for a post-mortem. (Each pipeline run writes ~150 MB; 100 leaked folders filled a CI disk.)
pub fn temp_dir(tag: &str) -> tempfile::TempDir {
    let mut d = tempfile::Builder::new()
        .prefix(&format!("diver-rewarder-{tag}-"))
        .tempdir()
        .expect("temp dir");
    d.disable_cleanup(std::env::var_os("DIVER_KEEP_TEST_DIRS").is_some());
    d
}
