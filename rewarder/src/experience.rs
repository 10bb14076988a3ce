//! One rollout in bus-free host form: what the learner trains on, whether it came from the bus
//! (a scene frame + the plan that answers it) or from the learner's own sampling (offline GRPO,
//! the benchmark).

use diver_bus::schema;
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
    /// Where in the closed loop the rollout came from (`None`: the learner's own sampling).
    pub origin: Option<Origin>,
    /// r_CL of the executed mode: its episode's driving score against its family's baseline
    /// (`crate::outcome`); `None` while uncredited.
    pub outcome_credit: Option<f32>,
}

/// A bus rollout's place in the closed loop: what the episode-outcome credit needs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Origin {
    /// The scene's world (frame id).
    pub world: u64,
    /// The world's episode id (the scene's `info` row).
    pub episode: i64,
    /// Sim time of the scene (ns).
    pub sim_time_ns: i64,
    /// The mode the planner executed, when the plan names a valid one.
    pub chosen: Option<usize>,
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
        let episode = schema::scene::episode(&sv).map_err(bad)?;
        let modes = r.modes()?;
        let chosen = r
            .chosen()?
            .and_then(|c| usize::try_from(c).ok())
            .filter(|&c| c < modes.len());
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
            modes,
            chain: r.chain()?,
            log_probs: r.log_probs()?,
            timesteps,
            weights_version: r.weights_version(),
            sampler: r.sampler()?,
            rewards: None,
            origin: Some(Origin {
                world: r.scene.header().frame_id,
                episode,
                sim_time_ns: r.scene.header().sim_time_ns,
                chosen,
            }),
            outcome_credit: None,
        })
    }

    /// An experience with no scene, modes or chain (tests of the bookkeeping around them).
    #[cfg(test)]
    pub(crate) fn empty_for_tests() -> Self {
        Self {
            scene: SceneInputs::default(),
            n_ref_valid: 0,
            reward_scene: RewardScene::default(),
            modes: Vec::new(),
            chain: Vec::new(),
            log_probs: Vec::new(),
            timesteps: Vec::new(),
            weights_version: 0,
            sampler: None,
            rewards: None,
            origin: None,
            outcome_credit: None,
        }
    }
}
