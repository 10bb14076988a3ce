//! Model, learner configuration and anchors from the command line, shared by the learner
//! process, the offline trainers and the benchmark.

use std::path::PathBuf;

use anyhow::Context;
use diver_padg::{Anchors, PadgConfig};

use crate::learner::{Learner, LearnerConfig};

/// Where the model and its training configuration come from.
#[derive(clap::Args, Debug, Clone, Default)]
pub struct ModelArgs {
    /// PADG configuration (JSON); must match the planner's. Default: `PadgConfig::default()`.
    #[arg(long)]
    pub model_config: Option<PathBuf>,
    /// Learner configuration (JSON: rewards, grpo, adamw, schedule, sampler, ...).
    #[arg(long)]
    pub learner_config: Option<PathBuf>,
    /// Anchors file (from `diver train anchors`); must match the planner's. Default: a fan.
    #[arg(long)]
    pub anchors: Option<PathBuf>,
    /// Initial weights (safetensors, e.g. from `diver train il`) for the policy and π_ref.
    #[arg(long)]
    pub init_weights: Option<PathBuf>,
    /// Seed of the weight initialisation and of every draw of the learner.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Base learning rate (overrides the configuration).
    #[arg(long)]
    pub lr: Option<f64>,
    /// λ_match of the online hybrid objective (normalised matching loss; overrides the
    /// configuration, default 1).
    #[arg(long)]
    pub lambda_match: Option<f32>,
    /// λ_RL of the online hybrid objective (overrides the configuration, default 1).
    #[arg(long)]
    pub lambda_rl: Option<f32>,
    /// Target mean per-step KL to π_ref that β adapts to (0: fixed β; default 1).
    #[arg(long)]
    pub kl_target: Option<f32>,
    /// Initial KL coefficient β (overrides the configuration, default 0.01).
    #[arg(long)]
    pub beta: Option<f32>,
    /// Weight of the score-head cross-entropy in online updates (default 0.1).
    #[arg(long)]
    pub score_weight: Option<f32>,
    /// The planner draws noise at its last denoising step too (its `--final-noise`): the
    /// learner's sampler must say the same, or every rollout is refused.
    #[arg(long)]
    pub final_noise: bool,
    /// Reward weights `λ_div,λ_safe,λ_TC,λ_LK` (overrides the configuration's; the paper's
    /// default is 0.5,0.3,0.1,0.1). On the command line so that an ablation's rows differ in
    /// a flag that every weights file's `diver.command` metadata records.
    #[arg(long, value_delimiter = ',', num_args = 1)]
    pub reward_weights: Vec<f32>,
}

/// Loaded configuration.
#[derive(Debug, Clone)]
pub struct Setup {
    pub padg: PadgConfig,
    pub learner: LearnerConfig,
    pub anchors: Anchors,
    pub init_weights: Option<Vec<u8>>,
    pub seed: u64,
}

fn read_json<T: serde::de::DeserializeOwned>(path: &PathBuf) -> anyhow::Result<T> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    serde_json::from_slice(&bytes).with_context(|| format!("parsing {}", path.display()))
}

impl ModelArgs {
    /// The model configuration (`--model-config`, else the default), before the initial
    /// weights decide whether it has a route token: horizon and waypoint spacing, which every
    /// scene's GT shares, are known without reading the weights.
    pub fn padg_config(&self) -> anyhow::Result<PadgConfig> {
        Ok(self
            .model_config
            .as_ref()
            .map(read_json)
            .transpose()?
            .unwrap_or_default())
    }

    pub fn load(&self) -> anyhow::Result<Setup> {
        let padg = self.padg_config()?;
        let mut learner: LearnerConfig = self
            .learner_config
            .as_ref()
            .map(read_json)
            .transpose()?
            .unwrap_or_default();
        if let Some(lr) = self.lr {
            learner.schedule.base_lr = lr;
        }
        // 0 is allowed: a learner that runs every step and changes nothing (a control run).
        let lr = learner.schedule.base_lr;
        if !lr.is_finite() || lr < 0.0 {
            anyhow::bail!("the learning rate must be finite and ≥ 0, got {lr}");
        }
        let g = &mut learner.grpo;
        for (flag, slot) in [
            (self.lambda_match, &mut g.lambda_match),
            (self.lambda_rl, &mut g.lambda_rl),
            (self.kl_target, &mut g.kl_target),
            (self.beta, &mut g.beta),
        ] {
            if let Some(v) = flag {
                *slot = v;
            }
        }
        match self.reward_weights.as_slice() {
            [] => {}
            [div, safe, tc, lk] if [div, safe, tc, lk].iter().all(|v| v.is_finite()) => {
                let r = &mut learner.rewards;
                (r.lambda_div, r.lambda_safe, r.lambda_tc, r.lambda_lk) = (*div, *safe, *tc, *lk);
            }
            other => anyhow::bail!(
                "--reward-weights takes 4 finite values (div,safe,tc,lk), got {other:?}"
            ),
        }
        if !learner.rewards.lambda_cl.is_finite() {
            anyhow::bail!("rewards.lambda_cl must be finite");
        }
        learner
            .rewards
            .outcome
            .check()
            .map_err(|e| anyhow::anyhow!("rewards.outcome: {e}"))?;
        if let Some(w) = self.score_weight {
            learner.score_weight = w;
        }
        if self.final_noise {
            learner.sampler.final_mean = false;
        }
        let init_weights = self
            .init_weights
            .as_ref()
            .map(|p| std::fs::read(p).with_context(|| format!("reading {}", p.display())))
            .transpose()?;
        // Weights from before the scene's route existed have no route token.
        let padg = match &init_weights {
            Some(bytes) => {
                let padg = diver_padg::config_for_weights(&padg, bytes);
                if !padg.route_token {
                    tracing::info!("the initial weights predate the scene's route: no route token");
                }
                padg
            }
            None => padg,
        };
        // An anchors file wins; else the anchors the initial weights were trained with; else
        // the fan.
        let stored = match (&self.anchors, &init_weights) {
            (None, Some(bytes)) => {
                Anchors::from_safetensors(bytes).context("anchors of the initial weights")?
            }
            _ => None,
        };
        let anchors = match (&self.anchors, stored) {
            (Some(p), _) => {
                Anchors::load(p).with_context(|| format!("loading anchors {}", p.display()))?
            }
            (None, Some(a)) => a,
            (None, None) => Anchors::default_fan(padg.modes, padg.horizon, padg.dt),
        };
        Ok(Setup {
            padg,
            learner,
            anchors,
            init_weights,
            seed: self.seed,
        })
    }
}

impl Setup {
    /// A fresh learner from the seed, or from the initial weights when given.
    pub fn new_learner(&self) -> anyhow::Result<Learner> {
        let mut l = Learner::new(
            self.padg.clone(),
            self.anchors.clone(),
            self.learner.clone(),
            self.seed,
        )?;
        if let Some(w) = &self.init_weights {
            l.load_initial_weights(w)?;
        }
        Ok(l)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rewards::RewardConfig;

    #[derive(clap::Parser)]
    struct Cli {
        #[command(flatten)]
        model: ModelArgs,
    }

    fn parse(args: &[&str]) -> ModelArgs {
        <Cli as clap::Parser>::try_parse_from(std::iter::once("t").chain(args.iter().copied()))
            .unwrap()
            .model
    }

    /// `--reward-weights` sets exactly the four λ it names and leaves the rest of the reward
    /// configuration (thresholds, λ_PDMS) at the defaults; without it the paper's λ hold.
    #[test]
    fn reward_weights_flag_sets_the_four_lambdas() {
        let r = parse(&["--reward-weights", "0.5,0.3,0,0"])
            .load()
            .unwrap()
            .learner
            .rewards;
        assert_eq!(
            (r.lambda_div, r.lambda_safe, r.lambda_tc, r.lambda_lk),
            (0.5, 0.3, 0.0, 0.0)
        );
        let d = RewardConfig::default();
        assert_eq!((r.lambda_pdms, r.d_thresh), (d.lambda_pdms, d.d_thresh));
        assert_eq!(parse(&[]).load().unwrap().learner.rewards, d);
    }

    #[test]
    fn reward_weights_flag_refuses_a_wrong_count_or_nan() {
        for bad in ["0.5,0.3,0.1", "0.5,0.3,0.1,0.1,0", "0.5,NaN,0.1,0.1"] {
            let e = parse(&["--reward-weights", bad]).load().unwrap_err();
            assert!(e.to_string().contains("--reward-weights"), "{bad}: {e}");
        }
    }

    #[test]
    fn a_negative_or_non_finite_learning_rate_is_refused_and_zero_is_a_control() {
        for bad in ["-1e-5", "NaN", "inf"] {
            let e = parse(&[&format!("--lr={bad}")]).load().unwrap_err();
            assert!(e.to_string().contains("learning rate"), "{bad}: {e}");
        }
        let zero = parse(&["--lr", "0"]).load().unwrap().learner.schedule;
        assert_eq!(zero.base_lr, 0.0);
    }
}
