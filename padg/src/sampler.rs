//! Truncated DDIM sampling from anchors (DiffusionDrive) and the per-step policy density of the
//! stochastic sampler used for RL (DDPO / DiffusionDriveV2 style, docs/ARCHITECTURE.md §5).
//!
//! Step i maps `x_{τ_i}` to `x_{τ_{i+1}} = μθ(x_{τ_i}) + σ_i·ξ` with `μθ` the DDIM mean of the
//! clipped x0-prediction and `σ_i = max(η·σ_DDIM, std_floor)`; η = 0 takes the mean. The
//! log-prob of a step is the Gaussian log-density of the stored `x_{τ_{i+1}}` under
//! `N(μθ, σ_i²)`, summed over waypoints and coordinates. All noise comes from the caller's
//! ChaCha8Rng, drawn row-major: first `ε` of `x_T` `[B, M, T, 2]`, then `ξ` of each step that
//! draws. With `final_mean` (the default) the last step takes its mean even when stochastic:
//! what is driven carries no floor noise, and that step draws nothing from the generator.

use candle_core::{D, Device, Result, Tensor};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

use crate::config::SamplerConfig;
use crate::model::{EncodedGuidance, Padg, SceneContext};
use crate::schedule::{DdimSchedule, StepCoefficients};

/// One rollout of the sampler for B scenes.
#[derive(Debug, Clone)]
pub struct Rollout {
    /// Final trajectories in ego-frame metres `[B, M, T, 2]`
    pub modes: Tensor,
    /// Per-mode scores of the last denoising step `[B, M]`
    pub scores: Tensor,
    /// Normalised states `x_{τ_0} … x_{τ_S}` `[S+1, B, M, T, 2]`
    pub chain: Tensor,
    /// Per-step log-probabilities `[S, B, M]`
    pub log_probs: Tensor,
    /// `τ_0 = trunc_step > … > τ_S = 0`; `τ_S` is the clean state
    pub timesteps: Vec<usize>,
}

/// Standard-normal noise of `shape` from the seeded generator.
pub fn gaussian_noise(rng: &mut ChaCha8Rng, shape: &[usize], device: &Device) -> Result<Tensor> {
    let n = shape.iter().product();
    let data: Vec<f32> = (0..n)
        .map(|_| rng.sample::<f32, _>(StandardNormal))
        .collect();
    Tensor::from_vec(data, shape, device)
}

fn schedule_of(model: &Padg) -> Result<DdimSchedule> {
    DdimSchedule::new(&model.config().diffusion).map_err(|e| candle_core::Error::Msg(e.to_string()))
}

/// Gaussian log-density of `x` under `N(mu, std²)`, summed over the last two dims:
/// `[.., T, 2]` → `[..]`.
pub fn step_log_prob(x: &Tensor, mu: &Tensor, std: f64) -> Result<Tensor> {
    let z = ((x - mu)? / std)?;
    let per_coord =
        (z.sqr()? * -0.5)?.affine(1.0, -std.ln() - 0.5 * (2.0 * std::f64::consts::PI).ln())?;
    per_coord.sum(D::Minus1)?.sum(D::Minus1)
}

impl Padg {
    /// `μθ(x_t)` of one DDIM step (coefficients `c` of the step `t → prev`) and the scores.
    fn step_mean(
        &self,
        ctx: &SceneContext,
        guidance: &EncodedGuidance,
        x_t: &Tensor,
        t: usize,
        c: &StepCoefficients,
    ) -> Result<(Tensor, Tensor)> {
        let t_batch = vec![t; ctx.batch];
        let (x0, scores) = self.denoise_guided(ctx, guidance, x_t, &t_batch)?;
        let x0 = x0.clamp(-1.0f32, 1.0f32)?;
        let mu = ((x0 * c.x0_coef)? + (x_t * c.xt_coef)?)?;
        Ok((mu, scores))
    }

    /// Truncated DDIM rollout from the context's anchors (deterministic for η = 0); all noise
    /// from one generator, row-major over the batch.
    pub fn sample(
        &self,
        ctx: &SceneContext,
        sampler: &SamplerConfig,
        rng: &mut ChaCha8Rng,
    ) -> Result<Rollout> {
        let device = ctx.anchors.device().clone();
        self.sample_with(ctx, sampler, &mut |shape: &[usize]| {
            gaussian_noise(rng, shape, &device)
        })
    }

    /// [`Padg::sample`] with one generator per scene: scene b's noise comes from `rngs[b]`
    /// alone, so a scene plans the same whether batched or not (up to float reassociation), and
    /// with B = 1 this equals `sample`.
    pub fn sample_per_scene(
        &self,
        ctx: &SceneContext,
        sampler: &SamplerConfig,
        rngs: &mut [ChaCha8Rng],
    ) -> Result<Rollout> {
        if rngs.len() != ctx.batch {
            candle_core::bail!("{} generators for a batch of {}", rngs.len(), ctx.batch);
        }
        let device = ctx.anchors.device().clone();
        self.sample_with(ctx, sampler, &mut |shape: &[usize]| {
            let per_scene = &shape[1..];
            let parts = rngs
                .iter_mut()
                .map(|rng| gaussian_noise(rng, per_scene, &device))
                .collect::<Result<Vec<_>>>()?;
            Tensor::stack(&parts, 0)
        })
    }

    fn sample_with(
        &self,
        ctx: &SceneContext,
        sampler: &SamplerConfig,
        noise: &mut dyn FnMut(&[usize]) -> Result<Tensor>,
    ) -> Result<Rollout> {
        let schedule = schedule_of(self)?;
        let timesteps = schedule
            .inference_timesteps(sampler)
            .map_err(|e| candle_core::Error::Msg(e.to_string()))?;
        let anchors = &ctx.anchors;
        let guidance = self.encode_guidance(ctx, anchors, None)?;
        let shape = anchors.dims().to_vec();
        let a0 = schedule.alpha_cumprod(Some(timesteps[0]));
        // ε is drawn either way, so the steps' draws (and a peer's noise inputs) line up
        // with and without anchor noise.
        let eps = noise(&shape)?;
        let mut x = (anchors * a0.sqrt())?;
        if sampler.anchor_noise {
            x = (x + (eps * (1.0 - a0).sqrt())?)?;
        }
        let mut chain = vec![x.clone()];
        let mut log_probs = Vec::with_capacity(sampler.steps);
        let mut scores = None;
        let last = timesteps.len() - 1;
        for i in 0..last {
            let prev = (i + 1 < last).then(|| timesteps[i + 1]);
            let c = schedule.step(timesteps[i], prev, sampler);
            let (mu, s) = self.step_mean(ctx, &guidance, &x, timesteps[i], &c)?;
            let std = c.std;
            let next = if sampler.draws_at(i, last) {
                (&mu + (noise(&shape)? * std)?)?
            } else {
                mu.clone()
            };
            log_probs.push(step_log_prob(&next, &mu, std)?);
            chain.push(next.clone());
            scores = Some(s);
            x = next;
        }
        let scores = scores.ok_or_else(|| candle_core::Error::Msg("sampler ran no step".into()))?;
        Ok(Rollout {
            modes: self.denormalise(&x)?,
            scores,
            chain: Tensor::stack(&chain, 0)?,
            log_probs: Tensor::stack(&log_probs, 0)?,
            timesteps,
        })
    }

    /// Log-probabilities `[S, B, M]` of a stored chain `[S+1, B, M, T, 2]` under the current
    /// weights, differentiable w.r.t. them (recomputes `μθ` for every stored `x_t`).
    pub fn chain_log_prob(
        &self,
        ctx: &SceneContext,
        chain: &Tensor,
        timesteps: &[usize],
        sampler: &SamplerConfig,
    ) -> Result<Tensor> {
        let schedule = schedule_of(self)?;
        let states = chain.dim(0)?;
        if timesteps.len() != states || states < 2 {
            candle_core::bail!(
                "{} timesteps for a chain of {states} states",
                timesteps.len()
            );
        }
        let guidance = self.encode_guidance(ctx, &ctx.anchors, None)?;
        let last = states - 1;
        let log_probs = (0..last)
            .map(|i| {
                let prev = (i + 1 < last).then(|| timesteps[i + 1]);
                let x_t = chain.get(i)?;
                let c = schedule.step(timesteps[i], prev, sampler);
                let (mu, _) = self.step_mean(ctx, &guidance, &x_t, timesteps[i], &c)?;
                step_log_prob(&chain.get(i + 1)?, &mu, c.std)
            })
            .collect::<Result<Vec<_>>>()?;
        Tensor::stack(&log_probs, 0)
    }
}
