//! Truncated DDIM schedule (DiffusionDrive, docs/ARCHITECTURE.md §5): 1000 training steps with scaled-linear
//! betas, x0-prediction, inference from anchors noised to `trunc_step`.

use crate::config::{DiffusionConfig, SamplerConfig};
use crate::error::PadgError;

/// `ᾱ_t` for every training step, plus the DDIM step coefficients derived from it.
#[derive(Debug, Clone)]
pub struct DdimSchedule {
    alphas_cumprod: Vec<f64>,
}

/// Coefficients of one DDIM transition `x_t → x_prev` with x0-prediction:
/// `μ = x0_coef · x̂0 + xt_coef · x_t`, `x_prev ~ N(μ, std²)`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepCoefficients {
    pub x0_coef: f64,
    pub xt_coef: f64,
    /// Policy std `max(η·σ_DDIM, std_floor)` (normalised units).
    pub std: f64,
}

impl DdimSchedule {
    /// Scaled-linear betas: `β = linspace(√β_start, √β_end, N)²`.
    pub fn new(cfg: &DiffusionConfig) -> Result<Self, PadgError> {
        if cfg.train_steps < 2 {
            return Err(PadgError::Config(format!(
                "diffusion needs at least 2 train steps, got {}",
                cfg.train_steps
            )));
        }
        let (s, e) = (cfg.beta_start.sqrt(), cfg.beta_end.sqrt());
        let n = cfg.train_steps;
        let mut prod = 1.0;
        let alphas_cumprod = (0..n)
            .map(|i| {
                let sqrt_beta = s + (e - s) * i as f64 / (n - 1) as f64;
                prod *= 1.0 - sqrt_beta * sqrt_beta;
                prod
            })
            .collect();
        Ok(Self { alphas_cumprod })
    }

    pub fn train_steps(&self) -> usize {
        self.alphas_cumprod.len()
    }

    /// `ᾱ_t`; the sampler's clean end state is `None` with `ᾱ = 1` (diffusers `set_alpha_to_one`).
    pub fn alpha_cumprod(&self, t: Option<usize>) -> f64 {
        t.map_or(1.0, |t| {
            self.alphas_cumprod[t.min(self.alphas_cumprod.len() - 1)]
        })
    }

    /// Inference timesteps `τ_0 = trunc_step > … > τ_S = 0`; the last entry is the clean state.
    pub fn inference_timesteps(&self, sampler: &SamplerConfig) -> Result<Vec<usize>, PadgError> {
        let (t0, s) = (sampler.trunc_step, sampler.steps);
        if s == 0 || s > t0 || t0 >= self.train_steps() {
            return Err(PadgError::Config(format!(
                "need 1 ≤ steps ({s}) ≤ trunc_step ({t0}) < train steps ({})",
                self.train_steps()
            )));
        }
        Ok((0..=s)
            .map(|i| ((t0 * (s - i)) as f64 / s as f64).round() as usize)
            .collect())
    }

    /// DDIM transition from `t` to `prev` (`None` = clean) with η and std floor:
    /// `σ_DDIM = √((1-ᾱ_prev)/(1-ᾱ_t)) · √(1-ᾱ_t/ᾱ_prev)`,
    /// `μ = √ᾱ_prev x̂0 + √(1-ᾱ_prev-(ησ_DDIM)²) · ε̂`, `ε̂ = (x_t - √ᾱ_t x̂0)/√(1-ᾱ_t)`.
    pub fn step(&self, t: usize, prev: Option<usize>, sampler: &SamplerConfig) -> StepCoefficients {
        let a_t = self.alpha_cumprod(Some(t));
        let a_prev = self.alpha_cumprod(prev);
        let sigma_ddim =
            ((1.0 - a_prev) / (1.0 - a_t)).sqrt() * (1.0 - a_t / a_prev).max(0.0).sqrt();
        let sigma = sampler.eta * sigma_ddim;
        let dir = (1.0 - a_prev - sigma * sigma).max(0.0).sqrt();
        let eps_scale = dir / (1.0 - a_t).sqrt();
        StepCoefficients {
            x0_coef: a_prev.sqrt() - eps_scale * a_t.sqrt(),
            xt_coef: eps_scale,
            std: sigma.max(sampler.std_floor),
        }
    }
}

/// Log-density of `x` under `N(μ, std²)` for one scalar: the Gaussian the stochastic step draws
/// from (summed over waypoints by the sampler).
pub fn gaussian_log_density(x: f64, mu: f64, std: f64) -> f64 {
    let z = (x - mu) / std;
    -0.5 * z * z - std.ln() - 0.5 * (2.0 * std::f64::consts::PI).ln()
}
