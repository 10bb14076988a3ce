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
    ModeScore, SelectionLimits, SelectionScene, SelectionWeights, select, select_with_fallback,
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
    /// collided and braking was safer (`brake`); with `drives_deterministic`, the
    /// deterministic plan of the scene (or its braked copy)
    pub trajectory: Vec<f32>,
    /// The braking fallback, when it replaced the chosen mode (see
    /// [`crate::selection::select_with_fallback`]); with `drives_deterministic` its `mode`
    /// indexes the deterministic plan's modes, which are not published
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
    /// `trajectory` is the deterministic planner's plan of the scene, not a mode of `modes`
    /// (see [`Drive::Deterministic`]); `chosen` is then the mode nearest it.
    pub drives_deterministic: bool,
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

/// Which plan the world drives (`diver planner --execute`).
///
/// Why a choice: GRPO needs a stochastic group, and a world that drives one of its modes
/// drives a different planner than the one evaluated and deployed. On `val` the drivable
/// recipe's round-8 IL drives 0.580 stochastic against 0.816 deterministic, and a third of the
/// training episodes leave the road, states the deterministic planner rarely reaches (issue
/// #12). With [`Drive::Deterministic`] the world drives what `diver eval` measures while the
/// learner's group is sampled around it from the same scene.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Drive {
    /// Mode `chosen` of the sampled modes (or its braked copy).
    #[default]
    Sampled,
    /// The deterministic planner's plan of the same scene (η = 0 from the anchors themselves,
    /// selected with the same weights and fallback; projected never to step backwards when
    /// `forward_only`), while the published modes, chain and log-probs stay the stochastic
    /// group. A deterministic sampler has no group to publish: then the same as `Sampled`.
    Deterministic { forward_only: bool },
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
    /// Which plan the world drives.
    pub drive: Drive,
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

/// The mode of `modes` (`[M, T, 2]`) nearest `traj` (`[T, 2]`) by mean waypoint distance: the
/// group member that stands for a driven plan that is not one of them. A mode with a
/// non-finite waypoint is never nearest (unless every mode has one: then 0).
pub fn nearest_mode(modes: &[f32], traj: &[f32]) -> usize {
    let per = traj.len().max(1);
    modes
        .chunks_exact(per)
        .enumerate()
        .map(|(i, m)| {
            let d: f32 = m
                .chunks_exact(2)
                .zip(traj.chunks_exact(2))
                .map(|(a, b)| ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt())
                .sum();
            (i, if d.is_finite() { d } else { f32::INFINITY })
        })
        .min_by(|a, b| a.1.total_cmp(&b.1).then(a.0.cmp(&b.0)))
        .map_or(0, |(i, _)| i)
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
        // The deterministic plan the world drives, decoded from the same scene encoding. Its
        // generators are fresh copies of the frame seeds: a deterministic sampler's one draw
        // (ε, unused without anchor noise) leaves the group's draws as a `Sampled` planner's.
        let driven = match self.cfg.drive {
            Drive::Deterministic { forward_only } if sampler.stochastic() => {
                let mut det_rngs: Vec<ChaCha8Rng> = seeds
                    .iter()
                    .map(|&s| ChaCha8Rng::seed_from_u64(s))
                    .collect();
                let det =
                    self.model
                        .sample_per_scene(&ctx, &sampler.deterministic(), &mut det_rngs)?;
                Some((to_vec(&det.modes)?, to_vec(&det.scores)?, forward_only))
            }
            _ => None,
        };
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
            // Selection with its braking fallback on the modes the world drives; the driven
            // plan is the chosen mode, or its braked copy.
            let drive = |modes: &[f32], scores: &[f32]| {
                let (chosen, rows, brake) =
                    select_with_fallback(&geometry, modes, scores, &self.cfg.weights, &limits);
                let mode = &modes[chosen * per_mode..(chosen + 1) * per_mode];
                let trajectory = brake
                    .as_ref()
                    .map_or_else(|| mode.to_vec(), |b| b.trajectory.clone());
                (chosen, rows, brake, trajectory)
            };
            let (chosen, selection, brake, trajectory) = match &driven {
                None => drive(&scene_modes, &scene_scores),
                Some((det_modes, det_scores, forward_only)) => {
                    let mut det_modes =
                        det_modes[bi * m * per_mode..(bi + 1) * m * per_mode].to_vec();
                    if *forward_only {
                        det_modes
                            .chunks_exact_mut(per_mode)
                            .for_each(crate::forward_only::project);
                    }
                    let (det_chosen, _, det_brake, trajectory) =
                        drive(&det_modes, &det_scores[bi * m..(bi + 1) * m]);
                    let det_mode = &det_modes[det_chosen * per_mode..(det_chosen + 1) * per_mode];
                    // The group is not driven: its rows only (no braked copies to search).
                    let (_, rows) = select(
                        &geometry,
                        &scene_modes,
                        &scene_scores,
                        &self.cfg.weights,
                        &limits,
                    );
                    (
                        nearest_mode(&scene_modes, det_mode),
                        rows,
                        det_brake,
                        trajectory,
                    )
                }
            };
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
                trajectory,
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
                drives_deterministic: driven.is_some(),
            });
        }
        Ok(out)
    }
}
