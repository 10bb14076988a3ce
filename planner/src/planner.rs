//! The planner proper, free of the bus: PADG on one scene (or a batch), selection, and the
//! atomic weight swap. `diver replay --verify planner` calls [`Planner::plan`] on recorded scenes
//! with the published seed and must get the published plan bit for bit.

use std::path::Path;

use candle_core::{Device, Tensor};
use candle_nn::VarMap;
use diver_padg::{
    Anchors, Padg, PadgConfig, SamplerConfig, SceneBatch, SceneInputs, apply_weights, build_seeded,
    config_for_weights, load_weights_from_safetensors, read_checkpoint,
};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use thiserror::Error;

use crate::selection::{
    ModeScore, SelectionLimits, SelectionScene, SelectionWeights, select_with_fallback,
};

#[derive(Debug, Error)]
pub enum PlannerError {
    #[error(transparent)]
    Padg(#[from] diver_padg::PadgError),
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
    #[error("weights version {got} is not newer than the live version {live}")]
    StaleWeights { got: u64, live: u64 },
    #[error("{0}")]
    Config(String),
}

/// Where the live weights came from.
#[derive(Debug, Clone, PartialEq)]
pub enum WeightsOrigin {
    /// `PadgConfig` initialisation from this seed
    SeededInit(u64),
    Checkpoint(String),
    /// a `weights` message of this version
    Message(u64),
}

/// One plan, laid out as the `plan` frame's tensors.
#[derive(Debug, Clone, PartialEq)]
pub struct PlanOutput {
    /// `[M, T, 2]` ego frame, metres
    pub modes: Vec<f32>,
    /// `[M]`
    pub scores: Vec<f32>,
    pub chosen: usize,
    /// `[T, 2]` the executed plan: mode `chosen`, or its braked copy when the chosen mode
    /// collided and braking was safer (`brake`)
    pub trajectory: Vec<f32>,
    /// The braking fallback, when it replaced the chosen mode (see
    /// [`crate::selection::select_with_fallback`])
    pub brake: Option<crate::selection::BrakeFallback>,
    /// `[M]` selection components
    pub selection: Vec<ModeScore>,
    /// `[S+1, M, T, 2]` normalised x_T … x_0
    pub chain: Vec<f32>,
    /// `[S, M]`
    pub log_probs: Vec<f32>,
    /// `[S+1]`
    pub timesteps: Vec<i32>,
    pub seed: u64,
    pub stochastic: bool,
    pub weights_version: u64,
    /// The sampler the chain was drawn with (published so the learner can refuse a mismatch).
    pub sampler: SamplerConfig,
    /// The geometric checks selection ran with (their collision-check part is published, so
    /// a replay re-plans a recording with the checks it ran with).
    pub limits: SelectionLimits,
}

impl PlanOutput {
    pub fn n_modes(&self) -> usize {
        self.scores.len()
    }

    pub fn horizon(&self) -> usize {
        self.trajectory.len() / 2
    }

    pub fn steps(&self) -> usize {
        self.timesteps.len().saturating_sub(1)
    }
}

/// How the planner runs.
#[derive(Debug, Clone, PartialEq)]
pub struct PlannerConfig {
    pub model: PadgConfig,
    pub sampler: SamplerConfig,
    pub weights: SelectionWeights,
    pub limits: SelectionLimits,
    /// base seed; frame seeds derive from it (see [`Planner::frame_seed`])
    pub seed: u64,
    /// Project every decoded mode so that it never steps backwards
    /// ([`crate::forward_only`]) before selection and publishing.
    pub forward_only: bool,
}

pub struct Planner {
    cfg: PlannerConfig,
    varmap: VarMap,
    model: Padg,
    anchors: Anchors,
    weights_version: u64,
    origin: WeightsOrigin,
    /// The road-edge set the checkpoint says it trained on (`diver.map_edges`).
    trained_edges: Option<String>,
    device: Device,
}

/// SplitMix64 finaliser: decorrelates consecutive frame seeds.
fn splitmix64(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

fn to_vec(t: &Tensor) -> Result<Vec<f32>, PlannerError> {
    Ok(t.flatten_all()?.to_vec1::<f32>()?)
}

impl Planner {
    /// Builds the model from `cfg.seed` (seeded init) and, if given, loads a checkpoint.
    pub fn new(
        cfg: PlannerConfig,
        anchors: Anchors,
        checkpoint: Option<&Path>,
    ) -> Result<Self, PlannerError> {
        if anchors.horizon() != cfg.model.horizon {
            return Err(PlannerError::Config(format!(
                "anchors have {} waypoints, the model plans {}",
                anchors.horizon(),
                cfg.model.horizon
            )));
        }
        let device = Device::Cpu;
        let mut cfg = cfg;
        let bytes = match checkpoint {
            Some(path) => Some(read_checkpoint(path)?),
            None => None,
        };
        if let Some(bytes) = &bytes {
            // A checkpoint from before the scene's route existed has no route token.
            cfg.model = config_for_weights(&cfg.model, bytes);
            if !cfg.model.route_token {
                tracing::info!("the checkpoint predates the scene's route: planning without it");
            }
        }
        let (varmap, model) = build_seeded(&cfg.model, cfg.seed, &device)?;
        let origin = match (checkpoint, &bytes) {
            (Some(path), Some(bytes)) => {
                let weights = load_weights_from_safetensors(bytes, &varmap)?;
                apply_weights(&varmap, &weights)?;
                WeightsOrigin::Checkpoint(path.display().to_string())
            }
            _ => WeightsOrigin::SeededInit(cfg.seed),
        };
        let trained_edges = bytes
            .as_deref()
            .and_then(diver_padg::weights::trained_map_edges);
        Ok(Self {
            cfg,
            varmap,
            model,
            anchors,
            weights_version: 0,
            origin,
            trained_edges,
            device,
        })
    }

    pub fn config(&self) -> &PlannerConfig {
        &self.cfg
    }

    pub fn weights_version(&self) -> u64 {
        self.weights_version
    }

    pub fn origin(&self) -> &WeightsOrigin {
        &self.origin
    }

    /// The road-edge set the weights were trained on: the checkpoint's `diver.map_edges`, else
    /// `lane-bounds` (every checkpoint from before the option, and a seeded init).
    pub fn trained_edges(&self) -> &str {
        self.trained_edges
            .as_deref()
            .unwrap_or(diver_bus::schema::scene::EDGE_SETS[0])
    }

    pub fn varmap(&self) -> &VarMap {
        &self.varmap
    }

    pub fn model(&self) -> &Padg {
        &self.model
    }

    pub fn anchors(&self) -> &Anchors {
        &self.anchors
    }

    /// The seed of the frame with this scene sequence number: a pure function of the base seed
    /// and the sequence, published in `plan_info` (slot SEED).
    pub fn frame_seed(&self, scene_sequence: u64) -> u64 {
        splitmix64(self.cfg.seed ^ splitmix64(scene_sequence))
    }

    /// Validates and installs new weights, or leaves the live ones untouched and says why.
    /// Validation happens entirely before the first variable is written.
    pub fn swap_weights(&mut self, safetensors: &[u8], version: u64) -> Result<(), PlannerError> {
        if version <= self.weights_version {
            return Err(PlannerError::StaleWeights {
                got: version,
                live: self.weights_version,
            });
        }
        let weights = load_weights_from_safetensors(safetensors, &self.varmap)?;
        apply_weights(&self.varmap, &weights)?;
        self.weights_version = version;
        self.origin = WeightsOrigin::Message(version);
        Ok(())
    }

    /// Plans one scene with the given seed.
    pub fn plan(&self, scene: &SceneInputs, seed: u64) -> Result<PlanOutput, PlannerError> {
        let mut plans = self.plan_batch(std::slice::from_ref(scene), &[seed])?;
        plans
            .pop()
            .ok_or_else(|| PlannerError::Config("empty plan batch".into()))
    }

    /// Plans B scenes in one model batch; scene b draws its noise from `seeds[b]` alone, so a
    /// batched plan equals the same scenes planned one by one up to float reassociation.
    pub fn plan_batch(
        &self,
        scenes: &[SceneInputs],
        seeds: &[u64],
    ) -> Result<Vec<PlanOutput>, PlannerError> {
        if scenes.len() != seeds.len() || scenes.is_empty() {
            return Err(PlannerError::Config(format!(
                "{} scenes for {} seeds",
                scenes.len(),
                seeds.len()
            )));
        }
        let batch = SceneBatch::from_inputs(&self.cfg.model, scenes, &self.anchors, &self.device)?;
        let ctx = self.model.encode_scene(&batch)?;
        let sampler = &self.cfg.sampler;
        let mut rngs: Vec<ChaCha8Rng> = seeds
            .iter()
            .map(|&s| ChaCha8Rng::seed_from_u64(s))
            .collect();
        let rollout = self.model.sample_per_scene(&ctx, sampler, &mut rngs)?;
        let m = ctx.modes;
        let t = self.cfg.model.horizon;
        let modes = to_vec(&rollout.modes)?;
        let scores = to_vec(&rollout.scores)?;
        let chain = to_vec(&rollout.chain)?;
        let log_probs = to_vec(&rollout.log_probs)?;
        let s = rollout.timesteps.len() - 1;
        let b = scenes.len();
        let per_mode = t * 2;
        let timesteps: Vec<i32> = rollout.timesteps.iter().map(|&v| v as i32).collect();
        let mut out = Vec::with_capacity(b);
        for (bi, scene) in scenes.iter().enumerate() {
            let mut scene_modes = modes[bi * m * per_mode..(bi + 1) * m * per_mode].to_vec();
            if self.cfg.forward_only {
                scene_modes
                    .chunks_exact_mut(per_mode)
                    .for_each(crate::forward_only::project);
            }
            let scene_scores = scores[bi * m..(bi + 1) * m].to_vec();
            let geometry = SelectionScene::new(scene, self.cfg.model.dt);
            let limits = self.cfg.limits.at_speed(scene.ego[3]);
            let (chosen, selection, brake) = select_with_fallback(
                &geometry,
                &scene_modes,
                &scene_scores,
                &self.cfg.weights,
                &limits,
            );
            let mut scene_chain = Vec::with_capacity((s + 1) * m * per_mode);
            for k in 0..=s {
                let base = (k * b + bi) * m * per_mode;
                scene_chain.extend_from_slice(&chain[base..base + m * per_mode]);
            }
            let mut scene_lp = Vec::with_capacity(s * m);
            for k in 0..s {
                let base = (k * b + bi) * m;
                scene_lp.extend_from_slice(&log_probs[base..base + m]);
            }
            out.push(PlanOutput {
                trajectory: brake.as_ref().map_or_else(
                    || scene_modes[chosen * per_mode..(chosen + 1) * per_mode].to_vec(),
                    |b| b.trajectory.clone(),
                ),
                brake,
                modes: scene_modes,
                scores: scene_scores,
                chosen,
                selection,
                chain: scene_chain,
                log_probs: scene_lp,
                timesteps: timesteps.clone(),
                seed: seeds[bi],
                stochastic: sampler.stochastic(),
                weights_version: self.weights_version,
                sampler: *sampler,
                limits,
            });
        }
        Ok(out)
    }
}
