//! One rollout as the learner sees it: a scene frame and the plan frame that answers it, copied
//! out of shared memory, validated (finite values, pairing here; shapes by the bus schema's
//! checks) and read into plain vectors.

use diver_bus::{FrameView, OwnedFrame, schema};

use crate::geometry::Point;

/// Why a frame pair was rejected.
#[derive(Debug, thiserror::Error)]
pub enum RolloutError {
    #[error("invalid {which} frame: {source}")]
    Frame {
        which: &'static str,
        source: diver_bus::BusError,
    },
    #[error(
        "plan (reply_to {reply_to}, frame {plan_frame}) does not answer scene (seq {scene_seq}, frame {scene_frame})"
    )]
    Unpaired {
        reply_to: u64,
        plan_frame: u64,
        scene_seq: u64,
        scene_frame: u64,
    },
    #[error("inconsistent rollout: {0}")]
    Inconsistent(String),
    /// A second plan for a scene already trained on (perception re-sent the scene and the
    /// planner answered it again): ignored so that no rollout is trained on twice.
    #[error("duplicate plan for scene {reply_to} of world {frame}: already paired")]
    Duplicate { reply_to: u64, frame: u64 },
}

type Result<T> = std::result::Result<T, RolloutError>;

/// Sizes of one rollout.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RolloutDims {
    /// Modes M, waypoints T, stochastic denoising steps S.
    pub modes: usize,
    pub waypoints: usize,
    pub steps: usize,
}

/// A validated (scene, plan) pair.
#[derive(Debug)]
pub struct Rollout {
    pub scene: OwnedFrame,
    pub plan: OwnedFrame,
    pub dims: RolloutDims,
}

fn view<'a>(frame: &'a OwnedFrame, which: &'static str) -> Result<FrameView<'a>> {
    frame
        .view(true)
        .map_err(|source| RolloutError::Frame { which, source })
}

fn shape_err(which: &'static str) -> impl FnOnce(diver_bus::BusError) -> RolloutError {
    move |source| RolloutError::Frame { which, source }
}

impl Rollout {
    /// Checks pairing (plan.reply_to = scene sequence, same frame id), finiteness of every float
    /// and the shapes the learner relies on (`schema::plan::check`, `schema::scene::check`).
    pub fn new(scene: OwnedFrame, plan: OwnedFrame) -> Result<Self> {
        let (sh, ph) = (scene.header(), plan.header());
        if ph.reply_to != sh.sequence || ph.frame_id != sh.frame_id {
            return Err(RolloutError::Unpaired {
                reply_to: ph.reply_to,
                plan_frame: ph.frame_id,
                scene_seq: sh.sequence,
                scene_frame: sh.frame_id,
            });
        }
        let dims = {
            let s = view(&scene, "scene")?;
            let p = view(&plan, "plan")?;
            let sizes = schema::plan::check(&p).map_err(shape_err("plan"))?;
            schema::scene::check(&s, sizes.waypoints).map_err(shape_err("scene"))?;
            if sizes.modes < 2 {
                return Err(RolloutError::Inconsistent(format!(
                    "{} modes: a group needs at least 2",
                    sizes.modes
                )));
            }
            RolloutDims {
                modes: sizes.modes,
                waypoints: sizes.waypoints,
                steps: sizes.steps,
            }
        };
        Ok(Self { scene, plan, dims })
    }

    /// The scene view (validated in [`Rollout::new`]).
    pub fn scene_view(&self) -> Result<FrameView<'_>> {
        view(&self.scene, "scene")
    }

    /// The plan view (validated in [`Rollout::new`]).
    pub fn plan_view(&self) -> Result<FrameView<'_>> {
        view(&self.plan, "plan")
    }

    fn plan_f32(&self, name: &str) -> Result<Vec<f32>> {
        Ok(self
            .plan_view()?
            .f32(name)
            .map_err(shape_err("plan"))?
            .data
            .to_vec())
    }

    /// The M planned modes (metres, ego frame).
    pub fn modes(&self) -> Result<Vec<Vec<Point>>> {
        let flat = self.plan_f32(schema::plan::MODES.name)?;
        Ok(flat
            .chunks_exact(2 * self.dims.waypoints)
            .map(|m| m.chunks_exact(2).map(|p| [p[0], p[1]]).collect())
            .collect())
    }

    /// The denoising chain x_T … x_0, [S+1, M, T, 2] flattened (normalised units).
    pub fn chain(&self) -> Result<Vec<f32>> {
        self.plan_f32(schema::plan::CHAIN.name)
    }

    /// Per-step log-probs under the planner's weights, [S, M] flattened.
    pub fn log_probs(&self) -> Result<Vec<f32>> {
        self.plan_f32(schema::plan::LOG_PROBS.name)
    }

    /// Diffusion timesteps of the chain, [S+1].
    pub fn timesteps(&self) -> Result<Vec<i32>> {
        Ok(self
            .plan_view()?
            .i32(schema::plan::TIMESTEPS.name)
            .map_err(shape_err("plan"))?
            .data
            .to_vec())
    }

    /// The sampler settings the plan says it was drawn with (`plan_sampler`); `None` when the
    /// plan has no such row (a planner from before it existed) or the row is no sampler.
    pub fn sampler(&self) -> Result<Option<diver_padg::SamplerConfig>> {
        let view = self.plan_view()?;
        Ok(view
            .f32(diver_padg::sampler_info::PLAN_SAMPLER)
            .ok()
            .and_then(|row| diver_padg::sampler_info::decode(row.data)))
    }

    /// The mode the planner executed (`chosen`); `None` when the plan has no such row.
    pub fn chosen(&self) -> Result<Option<i32>> {
        let view = self.plan_view()?;
        Ok(view
            .i32(schema::plan::CHOSEN.name)
            .ok()
            .and_then(|t| t.data.first().copied()))
    }

    /// Weights version the planner sampled with.
    pub fn weights_version(&self) -> u64 {
        self.plan.header().weights_version
    }
}
