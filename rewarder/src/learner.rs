//! The learner: PADG as a stochastic policy trained with GRPO plus the matching loss
//! (paper §"Planning Loss": L_total = λ_match·L_match + λ_RL·L_RL), an AdamW whose state is
//! checkpointed, and a frozen reference policy π_ref (the initial / imitation weights).
//!
//! One update, top to bottom:
//! 1. rewards r(τ̂ₘ) of every mode; advantages normalised within each scene's group of M·G modes;
//! 2. the scenes are encoded once; for every stored chain state x_{τᵢ} the current weights give
//!    the step mean μ_θ (and π_ref gives μ_ref); log π_θ(x_{τᵢ₊₁} | x_{τᵢ}) is the Gaussian
//!    density of the stored next state, the published log-prob is π_θold's;
//! 3. L_RL from [`crate::grpo`]; L_match from the Hungarian matching of the x̂₀-predictions of
//!    noised anchors to the reference GTs; plus a score cross-entropy toward the GT-nearest mode
//!    (the planning head's classification target, weight `score_weight`);
//! 4. backward, global-norm clipping, AdamW at the scheduled rate; β adapts to the KL target.
//!
//! Rollouts whose plan frame names another sampler than the learner's (η, std floor,
//! final-step rule, truncation, steps) or none are refused before step 1 (logged, counted in
//! [`UpdateReport::refused_total`]): their published log-probs are densities under σ's the
//! learner would not recompute, so their ratios would be meaningless. With the sampler's
//! `final_mean` the last denoising step is not an action and is left out of the ratio.

use std::path::{Path, PathBuf};

use candle_core::{D, DType, Device, Tensor};
use candle_nn::VarMap;
use diver_geom::metrics::{DivReport, div_report};
use diver_geom::nalgebra::Point2;
use diver_padg::{
    Anchors, DdimSchedule, Padg, PadgConfig, SamplerConfig, SceneBatch, SceneContext, SceneInputs,
    build_seeded, sampler_info,
};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};

use crate::checkpoint::{self, CheckpointMeta, RngState};
use crate::experience::Experience;
use crate::grpo::{self, GrpoConfig, GrpoStats};
use crate::matching;
use crate::optim::{AdamW, AdamWConfig, clip_grad_norm};
use crate::rewards::{self, ModeReward, RewardConfig};
use crate::scene;
use crate::schedule::LrSchedule;
use crate::{Error, Result};

/// Everything the learner is configured with besides the model itself.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default)]
pub struct LearnerConfig {
    pub grpo: GrpoConfig,
    pub rewards: RewardConfig,
    pub adamw: AdamWConfig,
    pub schedule: LrSchedule,
    /// Global ℓ₂ norm the gradients are clipped to.
    pub max_grad_norm: f64,
    /// Weight of the mode-score cross-entropy in GRPO updates (0: not computed). Positive by
    /// default: the planner selects its executed mode by these scores, and a score head left
    /// untrained while GRPO moves the modes stops pointing at the good one (issue #12).
    pub score_weight: f32,
    /// Weight of the mode-score cross-entropy in imitation updates.
    pub imitation_score_weight: f32,
    /// Weight of a second score cross-entropy in imitation updates, on the *inference path*:
    /// the deterministic sampler from the anchors, its modes' GT-nearest as the target (0: off,
    /// the default). The matching loss trains the score head on queries made from noised
    /// reference GTs, one of which is the expert's own; the planner scores modes grown from the
    /// anchors, and picked one 6.9 m (ADE) from the GT where its best mode was 1.7 m away.
    pub imitation_inference_score_weight: f32,
    /// Probability that a scene's reference branch in the matching loss is the anchors (the
    /// inference path) instead of its noised reference GTs: see `diver_padg::training`.
    pub ref_dropout: f32,
    /// How many times a waypoint's squared lateral error counts in L_match (1: the paper's
    /// loss; see `matching::matching_loss_weighted`).
    pub matching_lateral_weight: f32,
    /// The planner's stochastic sampler (must match it: σ of every step comes from here).
    pub sampler: SamplerConfig,
}

impl Default for LearnerConfig {
    fn default() -> Self {
        Self {
            grpo: GrpoConfig::default(),
            rewards: RewardConfig::default(),
            adamw: AdamWConfig::default(),
            schedule: LrSchedule::default(),
            max_grad_norm: 1.0,
            score_weight: 0.1,
            imitation_score_weight: 0.1,
            imitation_inference_score_weight: 0.0,
            ref_dropout: 0.0,
            matching_lateral_weight: 1.0,
            sampler: SamplerConfig {
                eta: 1.0,
                ..SamplerConfig::default()
            },
        }
    }
}

/// Which imitation loss an imitation update uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
pub enum ImitationKind {
    /// The paper's Hungarian matching loss against the reference GTs.
    Matching,
    /// The ablation's baseline: L1 of the best mode to the single GT.
    L1,
}

/// Mean of every reward term over a batch.
#[derive(Debug, Clone, Copy, Default, Serialize, PartialEq)]
pub struct RewardMeans {
    pub div: f32,
    pub safe: f32,
    pub tc: f32,
    pub lk: f32,
    pub pdms: f32,
    /// r_EP (computed whatever its weight: how far the modes lag the expert).
    pub ep: f32,
    pub total: f32,
    /// Mean r_CL of the credited rollouts' executed modes (0 when none was credited).
    pub cl: f32,
    /// Rollouts of the batch that carried an episode-outcome credit.
    pub credited: usize,
}

impl RewardMeans {
    pub fn of(rows: &[Vec<ModeReward>]) -> Self {
        let n = rows.iter().map(Vec::len).sum::<usize>().max(1) as f32;
        let sum = |f: fn(&ModeReward) -> f32| rows.iter().flatten().map(f).sum::<f32>() / n;
        Self {
            div: sum(|r| r.div),
            safe: sum(|r| r.safe),
            tc: sum(|r| r.tc),
            lk: sum(|r| r.lk),
            pdms: sum(|r| r.pdms),
            ep: sum(|r| r.ep),
            total: sum(|r| r.total),
            cl: 0.0,
            credited: 0,
        }
    }

    /// [`Self::of`], plus the mean credit of the rollouts that carry one.
    pub fn of_batch(rows: &[Vec<ModeReward>], batch: &[Experience]) -> Self {
        let credits: Vec<f32> = batch.iter().filter_map(|e| e.outcome_credit).collect();
        Self {
            cl: credits.iter().sum::<f32>() / credits.len().max(1) as f32,
            credited: credits.len(),
            ..Self::of(rows)
        }
    }
}

/// Div^(t) at 1 s, 2 s, 3 s and their mean, averaged over scenes.
#[derive(Debug, Clone, Copy, Default, Serialize, PartialEq)]
pub struct DivMetrics {
    pub at_1s: f64,
    pub at_2s: f64,
    pub at_3s: f64,
    pub mean: f64,
}

impl DivMetrics {
    /// Mean Div^(t) of each scene's modes (metres, ego frame).
    pub fn of(scenes: &[&[Vec<[f32; 2]>]], dt: f32) -> Self {
        let n = scenes.len().max(1) as f64;
        let mut out = Self::default();
        for modes in scenes {
            let pts: Vec<Vec<Point2<f64>>> = modes
                .iter()
                .map(|m| {
                    m.iter()
                        .map(|p| Point2::new(f64::from(p[0]), f64::from(p[1])))
                        .collect()
                })
                .collect();
            let r: DivReport = div_report(&pts, f64::from(dt));
            out.at_1s += r.at_1s / n;
            out.at_2s += r.at_2s / n;
            out.at_3s += r.at_3s / n;
            out.mean += r.mean / n;
        }
        out
    }
}

/// Inference-path validation: what `diver planner` would plan (deterministic, η = 0, from
/// the anchors), not the training path's x̂₀ of noised references (issue #12).
#[derive(Debug, Clone, Copy, Default, Serialize, PartialEq)]
pub struct InferenceMetrics {
    /// Mean over scenes of the smallest mode ADE to the expert GT (m).
    pub min_ade: f64,
    /// Mean over scenes of the ADE of the highest-scored mode (the one the planner executes).
    pub top_ade: f64,
    pub div: DivMetrics,
    pub scenes: usize,
}

/// What one GRPO update did.
#[derive(Debug, Clone, Copy, Default, Serialize, PartialEq)]
pub struct UpdateReport {
    pub step: u64,
    pub lr: f64,
    pub loss_total: f32,
    pub loss_match: f32,
    pub loss_score: f32,
    pub loss_rl: f32,
    #[serde(flatten)]
    pub grpo: GrpoStats,
    pub grad_norm: f64,
    /// The KL coefficient this update used (adapted afterwards toward the KL target).
    pub beta: f32,
    /// Rollouts of this batch refused for a sampler mismatch, and since the learner started.
    pub refused: u64,
    pub refused_total: u64,
    pub rewards: RewardMeans,
    pub div: DivMetrics,
    /// Mean number of weight versions the rollouts lag behind the learner.
    pub staleness: f64,
    pub batch: usize,
    /// Scenes L_match and the score loss were computed on, and whether they were replayed
    /// from the IL's cache (otherwise they are the rollouts' own scenes).
    pub match_scenes: usize,
    pub replayed: bool,
}

/// What one imitation update did.
#[derive(Debug, Clone, Copy, Default, Serialize, PartialEq)]
pub struct ImitationReport {
    pub step: u64,
    pub lr: f64,
    pub loss_total: f32,
    pub loss_imitation: f32,
    pub loss_score: f32,
    pub grad_norm: f64,
}

/// The policy, its frozen reference, the optimiser and the RNG.
pub struct Learner {
    cfg: LearnerConfig,
    model_cfg: PadgConfig,
    anchors: Anchors,
    schedule: DdimSchedule,
    device: Device,
    varmap: VarMap,
    model: Padg,
    ref_varmap: VarMap,
    reference: Padg,
    opt: AdamW,
    rng: ChaCha8Rng,
    weights_version: u64,
    /// The adaptive KL coefficient.
    beta: f32,
    /// Rollouts refused for a sampler mismatch since the start.
    refused: u64,
    /// Written into every weights file this learner saves (not into the bus payload).
    provenance: Option<crate::Provenance>,
}

/// A scene and its valid-reference count, the unit of imitation training.
pub type ImitationScene = (SceneInputs, usize);

/// Mean squared magnitude ‖τ_ref‖² (m²) of the valid reference GTs of `scenes`, plus 1 m² so
/// that a stopped ego's references do not blow the ratio up: the denominator that makes
/// L_match a relative error for the online objective.
pub fn reference_scale(scenes: &[ImitationScene]) -> f32 {
    let (mut sum, mut n) = (0.0f64, 0usize);
    for (s, n_ref) in scenes {
        let (refs, nv) = scene::references(s, *n_ref);
        let per = s.gt.data.len().max(1);
        for r in refs.chunks_exact(per).take(nv) {
            sum += r.iter().map(|v| f64::from(*v).powi(2)).sum::<f64>();
            n += 1;
        }
    }
    (sum / n.max(1) as f64) as f32 + 1.0
}

impl Learner {
    /// A fresh learner: weights from `seed`, π_ref a copy of them.
    pub fn new(
        model_cfg: PadgConfig,
        anchors: Anchors,
        cfg: LearnerConfig,
        seed: u64,
    ) -> Result<Self> {
        if anchors.modes() != model_cfg.modes || anchors.horizon() != model_cfg.horizon {
            return Err(Error::Shape(format!(
                "anchors are {}×{}, model plans {}×{}",
                anchors.modes(),
                anchors.horizon(),
                model_cfg.modes,
                model_cfg.horizon
            )));
        }
        if !(0.0..=1.0).contains(&cfg.ref_dropout) {
            return Err(Error::Config(format!(
                "ref_dropout is a probability in [0, 1], got {}",
                cfg.ref_dropout
            )));
        }
        let s = &cfg.sampler;
        if s.stochastic() && s.actions(s.steps) == 0 {
            return Err(Error::Shape(format!(
                "a stochastic sampler with final_mean needs ≥ 2 steps to have an action (has {})",
                s.steps
            )));
        }
        let device = Device::Cpu;
        let (varmap, model) = build_seeded(&model_cfg, seed, &device)?;
        let (ref_varmap, reference) = build_seeded(&model_cfg, seed, &device)?;
        let opt = AdamW::new(&varmap, cfg.adamw.clone())?;
        let schedule = DdimSchedule::new(&model_cfg.diffusion)?;
        let rng = ChaCha8Rng::seed_from_u64(seed ^ 0x6c65_6172_6e65_7231);
        Ok(Self {
            beta: cfg.grpo.beta,
            refused: 0,
            cfg,
            model_cfg,
            anchors,
            schedule,
            device,
            varmap,
            model,
            ref_varmap,
            reference,
            opt,
            rng,
            weights_version: 0,
            provenance: None,
        })
    }

    /// Starts from given weights (e.g. an imitation checkpoint); π_ref becomes the same weights.
    pub fn load_initial_weights(&mut self, bytes: &[u8]) -> Result<()> {
        let w = diver_padg::load_weights_from_safetensors(bytes, &self.varmap)?;
        checkpoint::apply(&self.varmap, &w)?;
        checkpoint::apply(&self.ref_varmap, &w)?;
        Ok(())
    }

    /// π_ref ← the current weights: the imitation result becomes the policy the KL keeps
    /// GRPO near when imitation and RL run in one learner.
    pub fn reset_reference(&mut self) -> Result<()> {
        let current: std::collections::HashMap<String, Tensor> =
            crate::optim::sorted_vars(&self.varmap)?
                .into_iter()
                .map(|(name, var)| (name, var.as_tensor().detach()))
                .collect();
        checkpoint::apply(&self.ref_varmap, &current)
    }

    /// Restores weights, π_ref, optimiser, step, version and RNG from a checkpoint: `path` is
    /// one checkpoint folder (read strictly), or a checkpoints folder, whose newest readable
    /// checkpoint is used (see [`Learner::resume_newest`]).
    pub fn resume(
        model_cfg: PadgConfig,
        anchors: Anchors,
        cfg: LearnerConfig,
        path: &Path,
    ) -> Result<Self> {
        if path.join("state.json").is_file() {
            let ck = checkpoint::load(path)?;
            return Self::from_checkpoint(model_cfg, anchors, cfg, ck);
        }
        Ok(Self::resume_newest(model_cfg, anchors, cfg, path)?.0)
    }

    /// Resumes from the newest checkpoint under `dir` that can be read and fits this model;
    /// damaged ones are skipped (with a warning naming each) for the one before. Returns the
    /// learner and the folder it resumed from.
    pub fn resume_newest(
        model_cfg: PadgConfig,
        anchors: Anchors,
        cfg: LearnerConfig,
        dir: &Path,
    ) -> Result<(Self, PathBuf)> {
        let (l, path, _skipped) = checkpoint::load_newest(dir, |ck| {
            Self::from_checkpoint(model_cfg.clone(), anchors.clone(), cfg.clone(), ck)
        })?;
        Ok((l, path))
    }

    /// A learner in the state a checkpoint holds.
    pub fn from_checkpoint(
        model_cfg: PadgConfig,
        anchors: Anchors,
        cfg: LearnerConfig,
        ck: checkpoint::Checkpoint,
    ) -> Result<Self> {
        let mut l = Self::new(model_cfg, anchors, cfg, 0)?;
        checkpoint::apply(&l.varmap, &ck.weights)?;
        checkpoint::apply(&l.ref_varmap, &ck.reference)?;
        l.opt.load_state(&ck.optimizer, ck.meta.step)?;
        l.rng = ck.meta.rng.restore()?;
        l.weights_version = ck.meta.weights_version;
        if let Some(beta) = ck.meta.beta {
            l.beta = beta;
        }
        tracing::info!(path = %ck.path.display(), step = ck.meta.step, version = ck.meta.weights_version, "resumed learner");
        Ok(l)
    }

    /// Writes a checkpoint under `dir`; returns its folder.
    pub fn save_checkpoint(&self, dir: &Path) -> Result<PathBuf> {
        let meta = CheckpointMeta {
            step: self.step(),
            weights_version: self.weights_version,
            rng: RngState::capture(&self.rng),
            model_config: serde_json::json!({ "padg": self.model_cfg, "learner": self.cfg }),
            files: Vec::new(),
            beta: Some(self.beta),
        };
        let metadata = Some(self.file_metadata()?);
        checkpoint::save(
            dir,
            &self.varmap,
            &self.ref_varmap,
            &self.opt,
            &meta,
            metadata.as_ref(),
        )
    }

    /// Names where the training data came from; every weights file saved from now on says so.
    pub fn set_provenance(&mut self, provenance: crate::Provenance) {
        self.provenance = Some(provenance);
    }

    /// The policy weights as a safetensors file for a user: [`Self::weights_safetensors`] with
    /// the provenance metadata.
    pub fn weights_file(&self) -> Result<Vec<u8>> {
        Ok(diver_padg::weights_to_safetensors_with(
            &self.varmap,
            Some(self.file_metadata()?),
        )?)
    }

    /// Provenance (when set) and the anchors the weights plan with.
    fn file_metadata(&self) -> Result<std::collections::HashMap<String, String>> {
        let mut md = self
            .provenance
            .as_ref()
            .map(crate::Provenance::metadata)
            .unwrap_or_default();
        md.insert(
            diver_padg::anchors::ANCHORS_METADATA_KEY.to_string(),
            self.anchors.to_metadata()?,
        );
        Ok(md)
    }

    pub fn config(&self) -> &LearnerConfig {
        &self.cfg
    }

    pub fn model_config(&self) -> &PadgConfig {
        &self.model_cfg
    }

    pub fn varmap(&self) -> &VarMap {
        &self.varmap
    }

    /// Updates taken.
    pub fn step(&self) -> u64 {
        self.opt.step_count()
    }

    pub fn weights_version(&self) -> u64 {
        self.weights_version
    }

    /// Makes the next version published greater than `published`: versions published after the
    /// last checkpoint (and lost with a crash) are never reused, so a running planner, which
    /// only accepts newer versions, takes the resumed learner's weights.
    pub fn continue_versions_after(&mut self, published: u64) {
        self.weights_version = self.weights_version.max(published);
    }

    /// Marks the current weights as a new version (when they are published).
    pub fn bump_weights_version(&mut self) -> u64 {
        self.weights_version += 1;
        self.weights_version
    }

    /// The policy weights as safetensors bytes (the `weights` payload).
    pub fn weights_safetensors(&self) -> Result<Vec<u8>> {
        Ok(diver_padg::weights_to_safetensors(&self.varmap)?)
    }

    /// Per-mode rewards of one rollout (the ones scored at ingest, else computed now), with
    /// the episode-outcome credit r_CL on its executed mode when it has one.
    pub fn rewards(&self, e: &Experience) -> Vec<ModeReward> {
        let mut rows = e
            .rewards
            .clone()
            .unwrap_or_else(|| rewards::score_modes(&self.cfg.rewards, &e.reward_scene, &e.modes));
        if let (Some(credit), Some(chosen)) = (e.outcome_credit, e.origin.and_then(|o| o.chosen)) {
            rewards::credit_outcome(&self.cfg.rewards, &mut rows, chosen, credit);
        }
        rows
    }

    fn batch(&self, scenes: &[SceneInputs]) -> Result<SceneBatch> {
        Ok(SceneBatch::from_inputs(
            &self.model_cfg,
            scenes,
            &self.anchors,
            &self.device,
        )?)
    }

    /// G stochastic rollouts of each scene under the current weights (offline GRPO, benchmark);
    /// the G rollouts of a scene are consecutive, forming one group.
    pub fn sample_rollouts(
        &mut self,
        scenes: &[ImitationScene],
        samplings: usize,
    ) -> Result<Vec<Experience>> {
        let repeated: Vec<&ImitationScene> = scenes
            .iter()
            .flat_map(|s| std::iter::repeat_n(s, samplings))
            .collect();
        let inputs: Vec<SceneInputs> = repeated.iter().map(|(s, _)| s.clone()).collect();
        let ctx = self.model.encode_scene(&self.batch(&inputs)?)?;
        let r = self.model.sample(&ctx, &self.cfg.sampler, &mut self.rng)?;
        let (m, t) = (self.model_cfg.modes, self.model_cfg.horizon);
        let s = r.timesteps.len() - 1;
        let modes = r.modes.detach().flatten_all()?.to_vec1::<f32>()?;
        let chain = r
            .chain
            .detach()
            .transpose(0, 1)?
            .contiguous()?
            .flatten_all()?
            .to_vec1::<f32>()?;
        let logp = r
            .log_probs
            .detach()
            .transpose(0, 1)?
            .contiguous()?
            .flatten_all()?
            .to_vec1::<f32>()?;
        let per_mode = t * 2;
        Ok(repeated
            .iter()
            .enumerate()
            .map(|(i, (scene_in, n_ref))| Experience {
                reward_scene: scene::reward_scene(scene_in, self.model_cfg.dt),
                scene: scene_in.clone(),
                n_ref_valid: *n_ref,
                modes: modes[i * m * per_mode..(i + 1) * m * per_mode]
                    .chunks_exact(per_mode)
                    .map(|w| w.chunks_exact(2).map(|p| [p[0], p[1]]).collect())
                    .collect(),
                chain: chain[i * (s + 1) * m * per_mode..(i + 1) * (s + 1) * m * per_mode].to_vec(),
                log_probs: logp[i * s * m..(i + 1) * s * m].to_vec(),
                timesteps: r.timesteps.clone(),
                weights_version: self.weights_version,
                sampler: Some(self.cfg.sampler),
                rewards: None,
                origin: None,
                outcome_credit: None,
            })
            .collect())
    }

    /// μ of every step of a stored chain `[S+1, B, M, T, 2]` under `model`: `[S, B, M, T, 2]`,
    /// and the per-step σ `[S]`. This is the step of `Padg::sample` (DDIM mean of the clipped
    /// x̂₀-prediction, σ = max(η·σ_DDIM, floor)); a test checks it against `chain_log_prob`.
    fn step_means(
        &self,
        model: &Padg,
        ctx: &SceneContext,
        chain: &Tensor,
        timesteps: &[usize],
    ) -> Result<(Tensor, Tensor)> {
        let last = timesteps.len() - 1;
        let guidance = model.encode_guidance(ctx, &ctx.anchors, None)?;
        let mut means = Vec::with_capacity(last);
        let mut stds = Vec::with_capacity(last);
        for i in 0..last {
            let prev = (i + 1 < last).then(|| timesteps[i + 1]);
            let x_t = chain.get(i)?;
            let (x0, _) =
                model.denoise_guided(ctx, &guidance, &x_t, &vec![timesteps[i]; ctx.batch])?;
            let x0 = x0.clamp(-1.0f32, 1.0f32)?;
            let c = self.schedule.step(timesteps[i], prev, &self.cfg.sampler);
            means.push(((x0 * c.x0_coef)? + (x_t * c.xt_coef)?)?);
            stds.push(c.std as f32);
        }
        Ok((
            Tensor::stack(&means, 0)?,
            Tensor::from_vec(stds, last, &self.device)?,
        ))
    }

    /// The stored chains `[S+1, B, M, T, 2]` and published log-probs `[S, B, M]` of rollouts
    /// whose dims the caller has checked to agree, step-major as `step_means` wants them.
    fn stored_chains(&self, batch: &[Experience]) -> Result<(Tensor, Tensor)> {
        let (m, t, s) = batch.first().map_or((0, 0, 0), Experience::dims);
        let b = batch.len();
        let chain: Vec<f32> = batch.iter().flat_map(|e| e.chain.iter().copied()).collect();
        let chain = Tensor::from_vec(chain, (b, s + 1, m, t, 2), &self.device)?
            .transpose(0, 1)?
            .contiguous()?;
        let old: Vec<f32> = batch
            .iter()
            .flat_map(|e| e.log_probs.iter().copied())
            .collect();
        let old = Tensor::from_vec(old, (b, s, m), &self.device)?
            .transpose(0, 1)?
            .contiguous()?;
        Ok((chain, old))
    }

    /// The current adaptive KL coefficient β.
    pub fn beta(&self) -> f32 {
        self.beta
    }

    /// Rollouts refused for a sampler mismatch since the start.
    pub fn refused_rollouts(&self) -> u64 {
        self.refused
    }

    /// Why a rollout may not be trained on: its plan named no sampler, or another one.
    pub fn sampler_mismatch(&self, e: &Experience) -> Option<String> {
        match &e.sampler {
            None => Some("the plan frame names no sampler".into()),
            Some(s) => sampler_info::mismatch(s, &self.cfg.sampler),
        }
    }

    /// The rollouts of `batch` that may be trained on: a group of G (one scene) goes whole
    /// when any of its rollouts has a sampler mismatch. Refusals are logged and counted.
    fn admit(&mut self, batch: &[Experience]) -> (Vec<usize>, u64) {
        let g = self.cfg.grpo.samplings.max(1);
        let mut keep = Vec::with_capacity(batch.len());
        let mut refused = 0u64;
        for (gi, group) in batch.chunks(g).enumerate() {
            let why = group.iter().find_map(|e| self.sampler_mismatch(e));
            match why {
                None => keep.extend(gi * g..gi * g + group.len()),
                Some(why) => {
                    refused += group.len() as u64;
                    tracing::warn!(
                        rollouts = group.len(),
                        refused_total = self.refused + refused,
                        "refused rollouts with another sampler: {why}"
                    );
                }
            }
        }
        self.refused += refused;
        (keep, refused)
    }

    /// One GRPO update on a batch of rollouts (B·G of them; each consecutive run of G shares
    /// a scene and forms one group with its M modes). Rollouts drawn with another sampler
    /// are refused first; a batch with none left is an error (nothing is updated).
    pub fn grpo_update(&mut self, batch: &[Experience]) -> Result<UpdateReport> {
        self.grpo_update_with(batch, None)
    }

    /// [`Self::grpo_update`] with L_match and the score loss computed on `replay`, imitation
    /// scenes drawn from the IL's own data (`diver rewarder --replay-cache`), instead of on the
    /// rollouts' scenes. The rollouts of an online batch are the last seconds of a couple of
    /// worlds: imitation on them alone (session 34's D3, no GRPO term) drove the deterministic
    /// planner worse on `val`, as any non-i.i.d. stream would; the paper's L_match is over the
    /// training set, which a shuffled replay of the cache is.
    pub fn grpo_update_with(
        &mut self,
        batch: &[Experience],
        replay: Option<&[ImitationScene]>,
    ) -> Result<UpdateReport> {
        let (keep, refused) = self.admit(batch);
        if keep.is_empty() && !batch.is_empty() {
            return Err(Error::Refused(format!(
                "all {} rollouts of the batch had another sampler ({} refused so far)",
                batch.len(),
                self.refused
            )));
        }
        let admitted: Vec<Experience>;
        let batch = if refused == 0 {
            batch
        } else {
            admitted = keep.iter().map(|&i| batch[i].clone()).collect();
            &admitted
        };
        let mut report = self.grpo_update_admitted(batch, replay)?;
        report.refused = refused;
        report.refused_total = self.refused;
        Ok(report)
    }

    fn grpo_update_admitted(
        &mut self,
        batch: &[Experience],
        replay: Option<&[ImitationScene]>,
    ) -> Result<UpdateReport> {
        let first = batch
            .first()
            .ok_or_else(|| Error::Shape("empty GRPO batch".into()))?;
        let (m, t, s) = first.dims();
        let g = self.cfg.grpo.samplings.max(1);
        if !batch.len().is_multiple_of(g) {
            return Err(Error::Shape(format!(
                "{} rollouts do not split into groups of {g}",
                batch.len()
            )));
        }
        for e in batch {
            if e.dims() != (m, t, s)
                || e.timesteps != first.timesteps
                || e.chain.len() != (s + 1) * m * t * 2
                || e.log_probs.len() != s * m
            {
                return Err(Error::Shape(
                    "rollouts of one batch differ in M, T, S or timesteps".into(),
                ));
            }
        }
        if m != self.model_cfg.modes || t != self.model_cfg.horizon {
            return Err(Error::Shape(format!(
                "rollouts are {m}×{t}, model plans {}×{}",
                self.model_cfg.modes, self.model_cfg.horizon
            )));
        }
        let b = batch.len();

        // 1. Rewards and group-normalised advantages.
        let rewards: Vec<Vec<ModeReward>> = batch.iter().map(|e| self.rewards(e)).collect();
        let totals: Vec<f32> = rewards.iter().flatten().map(|r| r.total).collect();
        let adv = grpo::group_advantages(&totals, m * g, self.cfg.grpo.adv_eps)?;
        let adv = Tensor::from_vec(adv, (b, m), &self.device)?;

        // 2. Log-probs of the stored chains under π_θ, and the KL to π_ref.
        let scenes: Vec<SceneInputs> = batch.iter().map(|e| e.scene.clone()).collect();
        let scene_batch = self.batch(&scenes)?;
        let ctx = self.model.encode_scene(&scene_batch)?;
        let (chain, old) = self.stored_chains(batch)?;
        let (mean, sigma) = self.step_means(&self.model, &ctx, &chain, &first.timesteps)?;
        let ref_ctx = self.reference.encode_scene(&scene_batch)?;
        let (mean_ref, _) =
            self.step_means(&self.reference, &ref_ctx, &chain.detach(), &first.timesteps)?;
        let next = chain.narrow(0, 1, s)?;
        let log_probs = grpo::gaussian_log_prob(&next, &mean, &sigma)?;
        let kl = grpo::gaussian_kl_same_sigma(&mean, &mean_ref.detach(), &sigma)?;
        // Only the steps that drew noise are actions: a final mean step is left out of the
        // ratio (its stored state is the mean, not a sample); its KL still counts.
        let actions = self.cfg.sampler.actions(s);
        let (log_probs, old) = (log_probs.narrow(0, 0, actions)?, old.narrow(0, 0, actions)?);

        // 3. L_RL, L_match and the score loss.
        let beta = self.beta;
        let grpo_cfg = GrpoConfig {
            beta,
            ..self.cfg.grpo.clone()
        };
        let (l_rl, stats) = grpo::grpo_loss(&grpo_cfg, &log_probs, &old, &adv, &kl)?;
        let replay = replay.filter(|r| !r.is_empty());
        let imitation: Vec<ImitationScene> = match replay {
            Some(r) => r.to_vec(),
            None => batch
                .iter()
                .map(|e| (e.scene.clone(), e.n_ref_valid))
                .collect(),
        };
        let (l_match, l_score) = if self.cfg.grpo.lambda_match > 0.0 || self.cfg.score_weight > 0.0
        {
            let replay_ctx;
            let match_ctx = match replay {
                Some(_) => {
                    let inputs: Vec<SceneInputs> =
                        imitation.iter().map(|(s, _)| s.clone()).collect();
                    replay_ctx = self.model.encode_scene(&self.batch(&inputs)?)?;
                    &replay_ctx
                }
                None => &ctx,
            };
            let (l, score) = self.matching_terms(match_ctx, &imitation)?;
            let scale = reference_scale(&imitation);
            (l.affine(1.0 / f64::from(scale), 0.0)?, score)
        } else {
            let zero = Tensor::new(0f32, &self.device)?;
            (zero.clone(), zero)
        };
        let total = (grpo::total_loss(&self.cfg.grpo, &l_match, &l_rl)?
            + l_score.affine(f64::from(self.cfg.score_weight), 0.0)?)?;

        // 4. Backward, clip, AdamW; β toward the KL target.
        let (lr, grad_norm) = self.apply_gradients(&total)?;
        self.beta = grpo::adapt_beta(&self.cfg.grpo, beta, stats.kl);
        let mode_sets: Vec<&[Vec<[f32; 2]>]> = batch.iter().map(|e| e.modes.as_slice()).collect();
        let staleness = batch
            .iter()
            .map(|e| self.weights_version.saturating_sub(e.weights_version) as f64)
            .sum::<f64>()
            / b as f64;
        Ok(UpdateReport {
            step: self.step(),
            lr,
            loss_total: total.to_scalar::<f32>()?,
            loss_match: l_match.to_scalar::<f32>()?,
            loss_score: l_score.to_scalar::<f32>()?,
            loss_rl: l_rl.to_scalar::<f32>()?,
            grpo: stats,
            grad_norm,
            beta,
            refused: 0,
            refused_total: self.refused,
            rewards: RewardMeans::of_batch(&rewards, batch),
            div: DivMetrics::of(&mode_sets, self.model_cfg.dt),
            staleness,
            batch: b,
            match_scenes: imitation.len(),
            replayed: replay.is_some(),
        })
    }

    /// One imitation update (`diver train il`).
    pub fn imitation_update(
        &mut self,
        scenes: &[ImitationScene],
        kind: ImitationKind,
    ) -> Result<ImitationReport> {
        let inputs: Vec<SceneInputs> = scenes.iter().map(|(s, _)| s.clone()).collect();
        let ctx = self.model.encode_scene(&self.batch(&inputs)?)?;
        let (l_imitation, l_score) = match kind {
            ImitationKind::Matching => self.matching_terms(&ctx, scenes)?,
            ImitationKind::L1 => self.baseline_terms(&ctx, scenes)?,
        };
        let mut total =
            (&l_imitation + l_score.affine(f64::from(self.cfg.imitation_score_weight), 0.0)?)?;
        let w_inference = self.cfg.imitation_inference_score_weight;
        if w_inference > 0.0 {
            let l = self.inference_score_loss(&ctx, scenes)?;
            total = (total + l.affine(f64::from(w_inference), 0.0)?)?;
        }
        let (lr, grad_norm) = self.apply_gradients(&total)?;
        Ok(ImitationReport {
            step: self.step(),
            lr,
            loss_total: total.to_scalar::<f32>()?,
            loss_imitation: l_imitation.to_scalar::<f32>()?,
            loss_score: l_score.to_scalar::<f32>()?,
            grad_norm,
        })
    }

    /// The imitation losses without an update (validation curves).
    pub fn imitation_loss(
        &mut self,
        scenes: &[ImitationScene],
        kind: ImitationKind,
    ) -> Result<f32> {
        let inputs: Vec<SceneInputs> = scenes.iter().map(|(s, _)| s.clone()).collect();
        let ctx = self.model.encode_scene(&self.batch(&inputs)?)?;
        let (l, _) = match kind {
            ImitationKind::Matching => self.matching_terms(&ctx, scenes)?,
            ImitationKind::L1 => self.baseline_terms(&ctx, scenes)?,
        };
        Ok(l.to_scalar::<f32>()?)
    }

    /// Backward, global-norm clip and one AdamW step; a non-finite gradient skips the update.
    fn apply_gradients(&mut self, total: &Tensor) -> Result<(f64, f64)> {
        let mut grads = total.backward()?;
        let norm = clip_grad_norm(&mut grads, self.opt.vars(), self.cfg.max_grad_norm)?;
        if !norm.is_finite() {
            return Err(Error::NonFinite(format!("gradient norm {norm}")));
        }
        let lr = self.cfg.schedule.lr(self.opt.step_count());
        self.opt.step(&grads, lr)?;
        Ok((lr, norm))
    }

    /// Reference GTs of each scene: ordered one-to-one with the anchors (Hungarian, so that
    /// reference m guides mode m) for the reference branch, and padded to a common K for the
    /// matching loss.
    fn reference_tensors(
        &self,
        scenes: &[ImitationScene],
    ) -> Result<(Tensor, Tensor, Vec<usize>, Tensor)> {
        let (m, t) = (self.model_cfg.modes, self.model_cfg.horizon);
        let per = t * 2;
        let k = scenes
            .iter()
            .map(|(s, n)| {
                scene::references(s, *n)
                    .1
                    .max(s.ref_gts.shape.first().copied().unwrap_or(0))
            })
            .max()
            .unwrap_or(1)
            .max(1);
        let mut ordered = Vec::with_capacity(scenes.len() * m * per);
        let mut padded = vec![0.0f32; scenes.len() * k * per];
        let mut n_valid = Vec::with_capacity(scenes.len());
        let mut gt = Vec::with_capacity(scenes.len() * per);
        for (i, (s, n)) in scenes.iter().enumerate() {
            let (refs, nv) = scene::references(s, *n);
            let anchors = self.anchors.for_command(s.command);
            let order = matching::order_references(anchors, &refs, nv, m, t)?;
            for r in order {
                ordered.extend_from_slice(&refs[r * per..(r + 1) * per]);
            }
            padded[i * k * per..i * k * per + nv * per].copy_from_slice(&refs[..nv * per]);
            n_valid.push(nv);
            gt.extend_from_slice(&s.gt.data);
        }
        let dev = &self.device;
        Ok((
            Tensor::from_vec(ordered, (scenes.len(), m, t, 2), dev)?,
            Tensor::from_vec(padded, (scenes.len(), k, t, 2), dev)?,
            n_valid,
            Tensor::from_vec(gt, (scenes.len(), t, 2), dev)?,
        ))
    }

    /// L_match (metres²) and the score loss of x̂₀-predictions of noised anchors.
    fn matching_terms(
        &mut self,
        ctx: &SceneContext,
        scenes: &[ImitationScene],
    ) -> Result<(Tensor, Tensor)> {
        let (ordered, padded, n_valid, gt) = self.reference_tensors(scenes)?;
        let out = self.model.matching_outputs(
            ctx,
            &ordered,
            f64::from(self.cfg.ref_dropout),
            &mut self.rng,
        )?;
        let l_match = matching::matching_loss_weighted(
            &out.x0,
            &padded,
            &n_valid,
            self.cfg.matching_lateral_weight,
        )?
        .loss;
        let nearest = matching::nearest_mode(&out.x0, &gt)?;
        Ok((l_match, matching::score_loss(&out.scores, &nearest)?))
    }

    /// The single-GT baseline: x̂₀ of noised anchors with the anchors as reference, L1 of the
    /// best mode (metres) and the score loss toward it.
    fn baseline_terms(
        &mut self,
        ctx: &SceneContext,
        scenes: &[ImitationScene],
    ) -> Result<(Tensor, Tensor)> {
        let t_max = self
            .model_cfg
            .diffusion
            .train_t_max
            .clamp(1, self.schedule.train_steps());
        let steps: Vec<usize> = (0..ctx.batch)
            .map(|_| self.rng.random_range(0..t_max))
            .collect();
        let shape = ctx.anchors.dims().to_vec();
        let (a, na): (Vec<f32>, Vec<f32>) = steps
            .iter()
            .map(|&s| {
                let ac = self.schedule.alpha_cumprod(Some(s));
                (ac.sqrt() as f32, (1.0 - ac).sqrt() as f32)
            })
            .unzip();
        let per_scene = |v: Vec<f32>| Tensor::from_vec(v, (ctx.batch, 1, 1, 1), &self.device);
        let n: usize = shape.iter().product();
        let eps: Vec<f32> = (0..n)
            .map(|_| self.rng.sample::<f32, _>(StandardNormal))
            .collect();
        let eps = Tensor::from_vec(eps, shape.as_slice(), &self.device)?;
        let x_t =
            (ctx.anchors.broadcast_mul(&per_scene(a)?)? + eps.broadcast_mul(&per_scene(na)?)?)?;
        let (x0, scores) = self.model.denoise(ctx, &x_t, &steps, &ctx.anchors, None)?;
        let x0 = self.model.denormalise(&x0)?;
        let gt: Vec<f32> = scenes
            .iter()
            .flat_map(|(s, _)| s.gt.data.iter().copied())
            .collect();
        let gt = Tensor::from_vec(gt, (scenes.len(), self.model_cfg.horizon, 2), &self.device)?;
        let l1 = matching::best_mode_l1(&x0, &gt)?;
        let best: Vec<usize> = l1.targets.iter().map(|v| v[0]).collect();
        Ok((l1.loss, matching::score_loss(&scores, &best)?))
    }

    /// Score cross-entropy on the inference path: the deterministic sampler from the anchors,
    /// un-noised (what the planner runs by default), the target its mode nearest the GT.
    fn inference_score_loss(
        &mut self,
        ctx: &SceneContext,
        scenes: &[ImitationScene],
    ) -> Result<Tensor> {
        let sampler = self.cfg.sampler.deterministic();
        let r = self.model.sample(ctx, &sampler, &mut self.rng)?;
        let t = self.model_cfg.horizon;
        let gt: Vec<f32> = scenes.iter().flat_map(|(s, _)| s.gt.data.clone()).collect();
        let gt = Tensor::from_vec(gt, (scenes.len(), t, 2), &self.device)?;
        let nearest = matching::nearest_mode(&r.modes, &gt)?;
        matching::score_loss(&r.scores, &nearest)
    }

    /// [`InferenceMetrics`] of `scenes` (in chunks of 16), from a fixed seed so that two
    /// calls on the same weights agree.
    pub fn inference_metrics(&self, scenes: &[ImitationScene]) -> Result<InferenceMetrics> {
        let sampler = self.cfg.sampler.deterministic();
        let mut rng = ChaCha8Rng::seed_from_u64(0x7661_6c69_6461_7465);
        let (m, t) = (self.model_cfg.modes, self.model_cfg.horizon);
        let mut out = InferenceMetrics::default();
        let mut all_modes: Vec<Vec<Vec<[f32; 2]>>> = Vec::with_capacity(scenes.len());
        for chunk in scenes.chunks(16) {
            let inputs: Vec<SceneInputs> = chunk.iter().map(|(s, _)| s.clone()).collect();
            let ctx = self.model.encode_scene(&self.batch(&inputs)?)?;
            let r = self.model.sample(&ctx, &sampler, &mut rng)?;
            let modes = r.modes.detach().flatten_all()?.to_vec1::<f32>()?;
            let scores = r.scores.detach().flatten_all()?.to_vec1::<f32>()?;
            for (i, (s, _)) in chunk.iter().enumerate() {
                let ade = |k: usize| -> f64 {
                    let base = (i * m + k) * t * 2;
                    (0..t)
                        .map(|w| {
                            let (dx, dy) = (
                                modes[base + 2 * w] - s.gt.data[2 * w],
                                modes[base + 2 * w + 1] - s.gt.data[2 * w + 1],
                            );
                            f64::from((dx * dx + dy * dy).sqrt())
                        })
                        .sum::<f64>()
                        / t as f64
                };
                let ades: Vec<f64> = (0..m).map(ade).collect();
                let top = (0..m)
                    .max_by(|a, b| scores[i * m + a].total_cmp(&scores[i * m + b]))
                    .unwrap_or(0);
                out.min_ade += ades.iter().copied().fold(f64::INFINITY, f64::min);
                out.top_ade += ades[top];
                all_modes.push(
                    (0..m)
                        .map(|k| {
                            let base = (i * m + k) * t * 2;
                            modes[base..base + t * 2]
                                .chunks_exact(2)
                                .map(|p| [p[0], p[1]])
                                .collect()
                        })
                        .collect(),
                );
            }
        }
        let n = scenes.len().max(1) as f64;
        out.min_ade /= n;
        out.top_ade /= n;
        out.scenes = scenes.len();
        let sets: Vec<&[Vec<[f32; 2]>]> = all_modes.iter().map(Vec::as_slice).collect();
        out.div = DivMetrics::of(&sets, self.model_cfg.dt);
        Ok(out)
    }

    /// Mean squared difference of current and published log-probs of rollouts sampled under
    /// the current weights: ≈ 0 when learner and planner agree on model and sampler.
    pub fn log_prob_mismatch(&self, batch: &[Experience]) -> Result<f32> {
        let first = batch
            .first()
            .ok_or_else(|| Error::Shape("empty batch".into()))?;
        let s = first.dims().2;
        let scenes: Vec<SceneInputs> = batch.iter().map(|e| e.scene.clone()).collect();
        let ctx = self.model.encode_scene(&self.batch(&scenes)?)?;
        let (chain, old) = self.stored_chains(batch)?;
        let (mean, sigma) = self.step_means(&self.model, &ctx, &chain, &first.timesteps)?;
        let lp = grpo::gaussian_log_prob(&chain.narrow(0, 1, s)?, &mean, &sigma)?;
        Ok(lp
            .sub(&old)?
            .sqr()?
            .mean_all()?
            .to_dtype(DType::F32)?
            .to_scalar::<f32>()?)
    }

    /// `Padg::chain_log_prob` of rollouts (tests compare it with the learner's own step means).
    pub fn padg_chain_log_prob(&self, batch: &[Experience]) -> Result<Tensor> {
        let first = batch
            .first()
            .ok_or_else(|| Error::Shape("empty batch".into()))?;
        let scenes: Vec<SceneInputs> = batch.iter().map(|e| e.scene.clone()).collect();
        let ctx = self.model.encode_scene(&self.batch(&scenes)?)?;
        let (chain, _) = self.stored_chains(batch)?;
        Ok(self
            .model
            .chain_log_prob(&ctx, &chain, &first.timesteps, &self.cfg.sampler)?
            .sum(D::Minus1)?)
    }
}
