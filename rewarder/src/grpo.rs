//! Group Relative Policy Optimisation for the diffusion planner (paper §"Reinforcement Learning
//! for Trajectory Planning"), read top to bottom like its equations:
//!
//! 1. group = the M modes (× G repeated samplings) of one scene; Aᵢ = (rᵢ − mean)/(std + ε);
//! 2. every denoising step of a mode's chain is an action (DDPO): the ratio of step s is
//!    wₛ = π_θ(x_{s+1} | x_s) / π_θold(x_{s+1} | x_s), with π_θold's log-prob the one the planner
//!    published and π_θ's recomputed by the learner under its current weights;
//! 3. L_RL = −mean(min(w·A, clip(w, 1 − ε, 1 + ε)·A)) + β·KL(π_θ ‖ π_ref), π_ref the frozen
//!    imitation policy. Each step is Gaussian with the same σₛ under both policies, so
//!    KL = Σ_waypoints ‖μ_θ − μ_ref‖² / (2σₛ²), exact rather than sampled;
//! 4. L_total = λ_match·L_match + λ_RL·L_RL, L_match normalised by the references' squared
//!    magnitude (scale-free like Div^(t); the learner computes it) so that λ_match = 1 weighs
//!    it as the O(1) surrogate;
//! 5. β adapts to a KL target (PPO's adaptive KL penalty): the fixed β = 0.01 let the policy
//!    drift from KL 0.1 to 41 per step in 180 s (issue #12), scattering the modes.

use candle_core::{D, DType, Tensor};
use serde::{Deserialize, Serialize};

use crate::{Error, Result};

/// GRPO hyperparameters, named once.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default)]
pub struct GrpoConfig {
    /// Ratio clip ε.
    pub clip_eps: f32,
    /// Initial KL coefficient β (the coefficient itself when `kl_target` is 0).
    pub beta: f32,
    /// Target of the mean per-step KL(π_θ ‖ π_ref); after each update β is multiplied by
    /// `beta_factor` when the KL was above `kl_band`·target and divided by it when below
    /// target/`kl_band` (PPO's adaptive KL). 0 keeps β fixed.
    pub kl_target: f32,
    pub kl_band: f32,
    pub beta_factor: f32,
    /// Bounds of the adaptive β.
    pub beta_min: f32,
    pub beta_max: f32,
    /// ε of the advantage normalisation (keeps constant-reward groups at A = 0).
    pub adv_eps: f32,
    /// Weight of the normalised matching loss in online updates: the paper's hybrid objective
    /// keeps the modes on feasible references while GRPO spreads them (λ_match = 0 let r_div
    /// grow by scattering, issue #12). The raw L_match is in m² (about 40 after imitation);
    /// the learner divides it by the mean squared magnitude of the references, so it is a
    /// relative error (≈ 0.02 after imitation) and 1 is a weight on the scale of L_RL.
    pub lambda_match: f32,
    pub lambda_rl: f32,
    /// Repeated samplings G per scene (group size M·G); the online learner sees G = 1.
    pub samplings: usize,
}

impl Default for GrpoConfig {
    fn default() -> Self {
        Self {
            clip_eps: 0.2,
            beta: 0.01,
            kl_target: 1.0,
            kl_band: 1.5,
            beta_factor: 1.5,
            beta_min: 1e-4,
            beta_max: 10.0,
            adv_eps: 1e-4,
            lambda_match: 1.0,
            lambda_rl: 1.0,
            samplings: 1,
        }
    }
}

/// Aᵢ = (rᵢ − mean_g)/(std_g + ε) over consecutive groups of `group` rewards (population std).
pub fn group_advantages(rewards: &[f32], group: usize, eps: f32) -> Result<Vec<f32>> {
    if group == 0 || !rewards.len().is_multiple_of(group) {
        return Err(Error::Shape(format!(
            "{} rewards do not split into groups of {group}",
            rewards.len()
        )));
    }
    let mut out = Vec::with_capacity(rewards.len());
    for g in rewards.chunks_exact(group) {
        let n = g.len() as f32;
        let mean = g.iter().sum::<f32>() / n;
        let var = g.iter().map(|r| (r - mean).powi(2)).sum::<f32>() / n;
        let std = var.sqrt();
        let denom = std + eps;
        // A constant group carries no preference: A = 0 (never 0/0).
        out.extend(
            g.iter()
                .map(|r| if denom > 0.0 { (r - mean) / denom } else { 0.0 }),
        );
    }
    Ok(out)
}

/// log N(x; μ, σ²) summed over the waypoints: x, μ [S, B, N, T, 2], σ [S] → [S, B, N].
pub fn gaussian_log_prob(x: &Tensor, mean: &Tensor, sigma: &Tensor) -> Result<Tensor> {
    let (s, _, _, t, c) = x.dims5()?;
    let sigma = sigma.reshape((s, 1, 1, 1, 1))?;
    let z = x.sub(mean)?.broadcast_div(&sigma)?;
    let quad = z.sqr()?.sum(D::Minus1)?.sum(D::Minus1)?.affine(-0.5, 0.0)?; // [S, B, N]
    let dim = (t * c) as f64;
    let norm = sigma
        .reshape((s, 1, 1))?
        .log()?
        .affine(-dim, -0.5 * dim * (2.0 * std::f64::consts::PI).ln())?;
    Ok(quad.broadcast_add(&norm)?)
}

/// KL(N(μ_θ, σ²) ‖ N(μ_ref, σ²)) = Σ ‖μ_θ − μ_ref‖² / (2σ²): μ [S, B, N, T, 2], σ [S] → [S, B, N].
pub fn gaussian_kl_same_sigma(mean: &Tensor, mean_ref: &Tensor, sigma: &Tensor) -> Result<Tensor> {
    let s = mean.dims5()?.0;
    let two_var = sigma.sqr()?.affine(2.0, 0.0)?.reshape((s, 1, 1))?;
    let sq = mean.sub(mean_ref)?.sqr()?.sum(D::Minus1)?.sum(D::Minus1)?;
    Ok(sq.broadcast_div(&two_var)?)
}

/// What one GRPO loss evaluation reports besides the differentiable loss.
#[derive(Debug, Clone, Copy, Default, Serialize, PartialEq)]
pub struct GrpoStats {
    /// −mean(min(w·A, clip(w)·A)).
    pub policy_loss: f32,
    /// Mean per-step KL to π_ref.
    pub kl: f32,
    /// Fraction of steps whose ratio left [1 − ε, 1 + ε].
    pub clip_fraction: f32,
    pub ratio_mean: f32,
}

/// L_RL and its statistics. `log_probs` (differentiable) and `old_log_probs` [S, B, N] of the
/// steps that are actions; `advantages` [B, N]; `kl` [S', B, N] (differentiable) of every
/// step, S' ≥ S (a final mean step is no action but its KL to π_ref still counts).
pub fn grpo_loss(
    cfg: &GrpoConfig,
    log_probs: &Tensor,
    old_log_probs: &Tensor,
    advantages: &Tensor,
    kl: &Tensor,
) -> Result<(Tensor, GrpoStats)> {
    if log_probs.dims() != old_log_probs.dims()
        || log_probs.rank() != kl.rank()
        || log_probs.dims().get(1..) != kl.dims().get(1..)
    {
        return Err(Error::Shape(format!(
            "grpo: log_probs {:?}, old {:?}, kl {:?}",
            log_probs.dims(),
            old_log_probs.dims(),
            kl.dims()
        )));
    }
    let eps = f64::from(cfg.clip_eps);
    let ratio = log_probs.sub(&old_log_probs.detach())?.exp()?; // [S, B, N]
    let adv = advantages.detach().unsqueeze(0)?; // [1, B, N]
    let unclipped = ratio.broadcast_mul(&adv)?;
    let clipped = ratio.clamp(1.0 - eps, 1.0 + eps)?.broadcast_mul(&adv)?;
    let policy = unclipped.minimum(&clipped)?.mean_all()?.neg()?;
    let kl_mean = kl.mean_all()?;
    let loss = (&policy + kl_mean.affine(f64::from(cfg.beta), 0.0)?)?;

    let host = |t: &Tensor| t.detach().to_dtype(DType::F32);
    let ratio_host = host(&ratio)?.flatten_all()?.to_vec1::<f32>()?;
    let clipped_n = ratio_host
        .iter()
        .filter(|w| (*w - 1.0).abs() > cfg.clip_eps)
        .count();
    let n = ratio_host.len().max(1) as f32;
    let stats = GrpoStats {
        policy_loss: host(&policy)?.to_scalar::<f32>()?,
        kl: host(&kl_mean)?.to_scalar::<f32>()?,
        clip_fraction: clipped_n as f32 / n,
        ratio_mean: ratio_host.iter().sum::<f32>() / n,
    };
    Ok((loss, stats))
}

/// β after an update whose mean per-step KL was `kl` (PPO's adaptive KL penalty); unchanged
/// inside the band, when `kl_target` is 0, or when `kl` is not finite.
pub fn adapt_beta(cfg: &GrpoConfig, beta: f32, kl: f32) -> f32 {
    if cfg.kl_target <= 0.0 || !kl.is_finite() {
        return beta;
    }
    let band = cfg.kl_band.max(1.0);
    let factor = cfg.beta_factor.max(1.0);
    let next = if kl > cfg.kl_target * band {
        beta * factor
    } else if kl < cfg.kl_target / band {
        beta / factor
    } else {
        beta
    };
    next.clamp(cfg.beta_min, cfg.beta_max.max(cfg.beta_min))
}

/// L_total = λ_match·L_match + λ_RL·L_RL.
pub fn total_loss(cfg: &GrpoConfig, l_match: &Tensor, l_rl: &Tensor) -> Result<Tensor> {
    Ok((l_match.affine(f64::from(cfg.lambda_match), 0.0)?
        + l_rl.affine(f64::from(cfg.lambda_rl), 0.0)?)?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;
    use rand_distr::{Distribution, StandardNormal};

    #[test]
    fn constant_group_has_zero_advantage() {
        let a = group_advantages(&[0.7; 12], 6, 1e-4).unwrap();
        assert!(a.iter().all(|x| *x == 0.0 && x.is_finite()));
        let a = group_advantages(&[0.0; 4], 4, 0.0).unwrap();
        assert!(a.iter().all(|x| x.is_finite()), "{a:?}");
        let a = group_advantages(&[1.0, 3.0, 5.0, 5.0], 2, 0.0).unwrap();
        assert_eq!(a, vec![-1.0, 1.0, 0.0, 0.0]);
        assert!(group_advantages(&[1.0; 5], 2, 0.0).is_err());
    }

    #[test]
    fn log_prob_matches_closed_form_and_kl_vanishes_for_identical_policies() {
        let dev = Device::Cpu;
        let x = Tensor::from_vec(vec![1.0f32, 2.0, 0.0, 0.5], (1, 1, 1, 2, 2), &dev).unwrap();
        let mu = Tensor::from_vec(vec![0.0f32, 2.0, 1.0, 0.5], (1, 1, 1, 2, 2), &dev).unwrap();
        let sigma = Tensor::from_vec(vec![0.5f32], 1, &dev).unwrap();
        let lp = gaussian_log_prob(&x, &mu, &sigma)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        let want = -0.5 * (4.0 + 4.0) - 4.0 * 0.5f32.ln() - 2.0 * (2.0 * std::f32::consts::PI).ln();
        assert!((lp[0] - want).abs() < 1e-5, "{} vs {want}", lp[0]);
        let kl = gaussian_kl_same_sigma(&mu, &mu, &sigma)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        assert_eq!(kl, vec![0.0]);
        let kl = gaussian_kl_same_sigma(&x, &mu, &sigma)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        assert!((kl[0] - 2.0 / 0.5).abs() < 1e-5);
    }

    /// A tiny Gaussian policy: μ_θ(x) = W·x + b per waypoint, fixed σ, in f64 so that central
    /// differences are accurate.
    struct TinyPolicy {
        w: Var,
        b: Var,
    }

    impl TinyPolicy {
        fn means(&self, x_t: &Tensor) -> Tensor {
            let dims = x_t.dims().to_vec();
            let flat = x_t.reshape(((), 2)).unwrap();
            let wt = self.w.as_tensor().t().unwrap();
            flat.matmul(&wt)
                .unwrap()
                .broadcast_add(self.b.as_tensor())
                .unwrap()
                .reshape(dims)
                .unwrap()
        }
    }

    fn randn(rng: &mut ChaCha8Rng, n: usize) -> Vec<f64> {
        (0..n).map(|_| StandardNormal.sample(rng)).collect()
    }

    struct Rollout {
        x_t: Tensor,
        x_next: Tensor,
        sigma: Tensor,
        old: Tensor,
        reference: Tensor,
        adv: Tensor,
    }

    /// The full surrogate (ratios, clip, KL) through the same code the learner uses.
    fn loss_at(policy: &TinyPolicy, r: &Rollout, cfg: &GrpoConfig) -> (Tensor, GrpoStats) {
        let mu = policy.means(&r.x_t);
        let lp = gaussian_log_prob(&r.x_next, &mu, &r.sigma).unwrap();
        let kl = gaussian_kl_same_sigma(&mu, &r.reference, &r.sigma).unwrap();
        grpo_loss(cfg, &lp, &r.old, &r.adv, &kl).unwrap()
    }

    #[test]
    fn surrogate_gradients_match_finite_differences() {
        let dev = Device::Cpu;
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let (s, b, n, t) = (2usize, 2usize, 4usize, 3usize);
        let cfg = GrpoConfig {
            clip_eps: 0.2,
            beta: 0.1,
            ..GrpoConfig::default()
        };
        let w = Var::from_vec(vec![0.9f64, 0.05, -0.1, 1.1], (2, 2), &dev).unwrap();
        let bias = Var::from_vec(vec![0.02f64, -0.03], 2, &dev).unwrap();
        let policy = TinyPolicy { w, b: bias };
        let shape = (s, b, n, t, 2);
        let numel = s * b * n * t * 2;
        let x_t = Tensor::from_vec(randn(&mut rng, numel), shape, &dev).unwrap();
        let sigma = Tensor::from_vec(vec![0.3f64, 0.2], s, &dev).unwrap();
        // x_{t-1} comes from a perturbed "old" policy, so some ratios are clipped and some not.
        let mu_old = policy.means(&x_t).affine(1.0, 0.03).unwrap().detach();
        let noise = Tensor::from_vec(randn(&mut rng, numel), shape, &dev).unwrap();
        let scaled = noise
            .broadcast_mul(&sigma.reshape((s, 1, 1, 1, 1)).unwrap())
            .unwrap();
        let x_next = (&mu_old + scaled).unwrap().detach();
        let old = gaussian_log_prob(&x_next, &mu_old, &sigma).unwrap();
        let reference = policy.means(&x_t).affine(1.0, -0.05).unwrap().detach();
        let rewards: Vec<f32> = randn(&mut rng, b * n).iter().map(|r| *r as f32).collect();
        let adv: Vec<f64> = group_advantages(&rewards, n, 1e-4)
            .unwrap()
            .iter()
            .map(|a| f64::from(*a))
            .collect();
        let adv = Tensor::from_vec(adv, (b, n), &dev).unwrap();
        let r = Rollout {
            x_t,
            x_next,
            sigma,
            old,
            reference,
            adv,
        };

        let (loss, stats) = loss_at(&policy, &r, &cfg);
        assert!(
            stats.clip_fraction > 0.0 && stats.clip_fraction < 1.0,
            "{stats:?}"
        );
        assert!(stats.kl > 0.0);
        let grads = loss.backward().unwrap();
        for var in [&policy.w, &policy.b] {
            let g = grads
                .get(var.as_tensor())
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1::<f64>()
                .unwrap();
            let base = var
                .as_tensor()
                .flatten_all()
                .unwrap()
                .to_vec1::<f64>()
                .unwrap();
            for i in 0..base.len() {
                let h = 1e-6;
                let eval = |delta: f64| {
                    let mut v = base.clone();
                    v[i] += delta;
                    var.set(&Tensor::from_vec(v, var.shape(), &dev).unwrap())
                        .unwrap();
                    loss_at(&policy, &r, &cfg).0.to_scalar::<f64>().unwrap()
                };
                let fd = (eval(h) - eval(-h)) / (2.0 * h);
                var.set(&Tensor::from_vec(base.clone(), var.shape(), &dev).unwrap())
                    .unwrap();
                assert!(
                    (fd - g[i]).abs() < 1e-6 * (1.0 + fd.abs()),
                    "param {i}: fd {fd} vs autograd {}",
                    g[i]
                );
            }
        }
    }

    #[test]
    fn beta_adapts_to_the_kl_target() {
        let cfg = GrpoConfig {
            beta: 0.1,
            kl_target: 1.0,
            ..GrpoConfig::default()
        };
        assert!((adapt_beta(&cfg, 0.1, 41.0) - 0.15).abs() < 1e-7);
        assert!((adapt_beta(&cfg, 0.1, 0.1) - 0.1 / 1.5).abs() < 1e-7);
        assert_eq!(adapt_beta(&cfg, 0.1, 1.2), 0.1);
        assert_eq!(adapt_beta(&cfg, 0.1, f32::NAN), 0.1);
        assert_eq!(adapt_beta(&cfg, 10.0, 1e6), cfg.beta_max);
        let fixed = GrpoConfig {
            kl_target: 0.0,
            ..cfg
        };
        assert_eq!(adapt_beta(&fixed, 0.1, 41.0), 0.1);
        // A KL that stays high keeps raising β geometrically until the bound.
        let mut b = 0.01;
        for _ in 0..30 {
            b = adapt_beta(&cfg, b, 5.0);
        }
        assert_eq!(b, cfg.beta_max);
    }

    #[test]
    fn on_policy_ratio_is_one_and_kl_zero() {
        let dev = Device::Cpu;
        let lp = Tensor::from_vec(vec![-1.0f32, -2.0, -3.0, -4.0], (1, 1, 4), &dev).unwrap();
        let adv = Tensor::from_vec(vec![1.0f32, -1.0, 0.5, -0.5], (1, 4), &dev).unwrap();
        let kl = lp.zeros_like().unwrap();
        let (loss, stats) = grpo_loss(&GrpoConfig::default(), &lp, &lp, &adv, &kl).unwrap();
        assert_eq!(stats.ratio_mean, 1.0);
        assert_eq!(stats.clip_fraction, 0.0);
        assert_eq!(stats.kl, 0.0);
        assert!(loss.to_scalar::<f32>().unwrap().abs() < 1e-7);
    }
}
