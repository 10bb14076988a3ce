//! Shared fixtures: a small PADG and seeded synthetic scenes.

#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is how a test reports
#![allow(dead_code)]

use candle_core::Device;
use candle_nn::VarMap;
use diver_padg::synthetic::{SyntheticSizes, synthetic_scene};
use diver_padg::{Anchors, Padg, PadgConfig, SceneBatch, SceneContext, build_seeded};

pub fn small_config(modes: usize) -> PadgConfig {
    PadgConfig {
        d_model: 32,
        n_heads: 2,
        modes,
        ..PadgConfig::default()
    }
}

pub fn small_sizes() -> SyntheticSizes {
    SyntheticSizes {
        agents: 6,
        lanes: 4,
        edges: 2,
        cameras: 3,
        height: 24,
        width: 48,
        ref_gts: 6,
    }
}

pub struct Fixture {
    pub cfg: PadgConfig,
    pub varmap: VarMap,
    pub model: Padg,
    pub batch: SceneBatch,
}

pub fn fixture(modes: usize, batch: usize, seed: u64) -> Fixture {
    let cfg = small_config(modes);
    let (varmap, model) = build_seeded(&cfg, seed, &Device::Cpu).expect("model builds");
    let scenes: Vec<_> = (0..batch)
        .map(|i| synthetic_scene(&cfg, &small_sizes(), seed * 100 + i as u64))
        .collect();
    let anchors = Anchors::default_fan(modes, cfg.horizon, cfg.dt);
    let batch = SceneBatch::from_inputs(&cfg, &scenes, &anchors, &Device::Cpu).expect("batch");
    Fixture {
        cfg,
        varmap,
        model,
        batch,
    }
}

impl Fixture {
    pub fn context(&self) -> SceneContext {
        self.model.encode_scene(&self.batch).expect("encode")
    }
}
