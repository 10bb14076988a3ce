//! One rollout in bus-free host form: what the learner trains on, whether it came from the bus
//! (a scene frame + the plan that answers it) or from the learner's own sampling (offline GRPO,
//! the benchmark).

use diver_padg::{SamplerConfig, SceneInputs};

use crate::geometry::Point;
use crate::rewards::{ModeReward, RewardScene};
use crate::rollout::{Rollout, RolloutError};
use crate::scene;

/// A scene, the M modes planned for it and the denoising chain that produced them.
#[derive(Debug, Clone)]
pub struct Experience {
    pub scene: SceneInputs,
    /// Valid reference GTs in `scene.ref_gts`.
    pub n_ref_valid: usize,
    pub reward_scene: RewardScene,
    /// M modes, T waypoints each, metres.
    pub modes: Vec<Vec<Point>>,
    /// `[S+1, M, T, 2]` normalised states x_{τ0} … x_{τS}.
    pub chain: Vec<f32>,
    /// `[S, M]` per-step log-probs under the weights that sampled the chain.
    pub log_probs: Vec<f32>,
    /// `[S+1]` diffusion timesteps of the chain.
    pub timesteps: Vec<usize>,
    pub weights_version: u64,
    /// The sampler the chain was drawn with, as the plan frame says (`None`: it did not say);
    /// the learner refuses rollouts whose sampler differs from its own.
    pub sampler: Option<SamplerConfig>,
    /// Per-mode rewards, when whoever ingested the rollout already scored it (the learner's
    /// receive thread publishes them) under the learner's reward configuration.
    pub rewards: Option<Vec<ModeReward>>,
}

impl Experience {
    /// Modes M, waypoints T, steps S.
    pub fn dims(&self) -> (usize, usize, usize) {
        let m = self.modes.len();
        let t = self.modes.first().map_or(0, Vec::len);
        (m, t, self.timesteps.len().saturating_sub(1))
    }

    /// Reads a validated bus rollout; `dt` is the waypoint spacing.
    pub fn from_rollout(r: &Rollout, dt: f32) -> Result<Self, RolloutError> {
        let sv = r.scene_view()?;
        let bad = |source| RolloutError::Frame {
            which: "scene",
            source,
        };
        let scene = scene::scene_inputs(&sv).map_err(bad)?;
        let n_ref_valid = scene::n_ref_valid(&sv).map_err(bad)?;
        let timesteps = r
            .timesteps()?
            .into_iter()
            .map(|t| {
                usize::try_from(t)
                    .map_err(|_| RolloutError::Inconsistent(format!("negative timestep {t}")))
            })
            .collect::<Result<Vec<_>, _>>()?;
        let mut reward_scene = scene::reward_scene(&scene, dt);
        let t = scene.gt.shape.first().copied().unwrap_or(0);
        scene::attach_world_forecast(&mut reward_scene, &sv, t).map_err(bad)?;
        Ok(Self {
            reward_scene,
            scene,
            n_ref_valid,
            modes: r.modes()?,
            chain: r.chain()?,
            log_probs: r.log_probs()?,
            timesteps,
            weights_version: r.weights_version(),
            sampler: r.sampler()?,
            rewards: None,
        })
    }
}
