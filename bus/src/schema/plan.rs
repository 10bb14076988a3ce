//! `plan`: the planner's answer to one scene (planner → perception, rewarder, recorder). One
//! layout for every writer: the planner and the rewarder's offline frames (which used to leave
//! `selection` out, as the learner does not read it) lay plans out with [`layout`].

use super::{Dim, Size, Sizes, Slots, TensorDef, TopicSchema};
use crate::contract::DType;
use crate::error::{BusError, Result};
use crate::frame::{FrameView, TensorSpec};
use crate::topics;

const M: Dim = Dim::Of(Size::Modes);
const T: Dim = Dim::Of(Size::Waypoints);
const S: Dim = Dim::Of(Size::Steps);
const S1: Dim = Dim::Of(Size::StepsPlusOne);

pub const MODES: TensorDef = TensorDef::new(
    "modes",
    DType::F32,
    &[M, T, Dim::Fixed(2)],
    "the M planned trajectories, metres, ego frame",
);
pub const SCORES: TensorDef =
    TensorDef::new("scores", DType::F32, &[M], "selection score of each mode");
pub const CHOSEN: TensorDef = TensorDef::new(
    "chosen",
    DType::I32,
    &[Dim::Fixed(1)],
    "index of the executed mode",
);
pub const TRAJECTORY: TensorDef = TensorDef::new(
    "trajectory",
    DType::F32,
    &[T, Dim::Fixed(2)],
    "the executed trajectory (= modes[chosen]), ego frame",
);
pub const SELECTION: TensorDef = TensorDef::new(
    "selection",
    DType::F32,
    &[M, Dim::Fixed(SELECTION_COLUMNS)],
    "per-mode selection criteria (the planner's SelectionRow)",
);
pub const CHAIN: TensorDef = TensorDef::new(
    "chain",
    DType::F32,
    &[S1, M, T, Dim::Fixed(2)],
    "denoising chain x_T … x_0, normalised units",
);
pub const LOG_PROBS: TensorDef = TensorDef::new(
    "log_probs",
    DType::F32,
    &[S, M],
    "per-step log-probs under the sampling weights",
);
pub const TIMESTEPS: TensorDef = TensorDef::new(
    "timesteps",
    DType::I32,
    &[S1],
    "diffusion timesteps of the chain",
);
pub const PLAN_INFO: TensorDef = TensorDef::new(
    "plan_info",
    DType::I64,
    &[Dim::Fixed(info::LEN)],
    "integer slots, see `info`",
);

pub const SAMPLER: TensorDef = TensorDef::new(
    "plan_sampler",
    DType::F32,
    &[Dim::Fixed(SAMPLER_COLUMNS)],
    "the sampler it was drawn with: eta, std floor, final-mean (0/1), truncation step, steps; \
     the learner refuses a rollout whose sampler differs from its own",
);

/// Columns of `selection`.
pub const SELECTION_COLUMNS: usize = 5;
/// Columns of `plan_sampler` (encoded by `diver_padg::sampler_info`).
pub const SAMPLER_COLUMNS: usize = 5;

/// Every tensor, in the order writers lay them out.
pub const TENSORS: &[TensorDef] = &[
    MODES, SCORES, CHOSEN, TRAJECTORY, SELECTION, CHAIN, LOG_PROBS, TIMESTEPS, PLAN_INFO, SAMPLER,
];

pub const SCHEMA: TopicSchema = TopicSchema {
    topic: &topics::PLAN,
    tensors: TENSORS,
    slots: Some(Slots {
        tensor: PLAN_INFO.name,
        names: &[
            ("SEED", "sampling seed of this plan"),
            ("STOCHASTIC", "1 when sampled stochastically"),
            ("WEIGHTS_VERSION", "weights version that planned it"),
            ("SCENE_SEQUENCE", "sequence of the scene it answers"),
        ],
    }),
};

/// Slots of `plan_info`.
pub mod info {
    pub const SEED: usize = 0;
    pub const STOCHASTIC: usize = 1;
    pub const WEIGHTS_VERSION: usize = 2;
    pub const SCENE_SEQUENCE: usize = 3;
    pub const LEN: usize = 4;
}

/// The sizes of one plan frame: M modes, T waypoints, S stochastic steps.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PlanSizes {
    pub modes: usize,
    pub waypoints: usize,
    pub steps: usize,
}

impl Sizes for PlanSizes {
    fn size(&self, s: Size) -> Option<usize> {
        Some(match s {
            Size::Modes => self.modes,
            Size::Waypoints => self.waypoints,
            Size::Steps => self.steps,
            Size::StepsPlusOne => self.steps + 1,
            _ => return None,
        })
    }
}

/// The writer's layout of a plan frame.
pub fn layout(sizes: &PlanSizes) -> Result<Vec<TensorSpec>> {
    SCHEMA.layout(sizes)
}

/// The `plan_info` row.
pub fn plan_info(
    seed: u64,
    stochastic: bool,
    weights_version: u64,
    scene_sequence: u64,
) -> [i64; info::LEN] {
    let mut v = [0i64; info::LEN];
    v[info::SEED] = seed as i64;
    v[info::STOCHASTIC] = i64::from(stochastic);
    v[info::WEIGHTS_VERSION] = weights_version as i64;
    v[info::SCENE_SEQUENCE] = scene_sequence as i64;
    v
}

/// Checks what the learner relies on (modes, chain, log-probs and timesteps agree on M, T and
/// S ≥ 1) and returns the sizes.
pub fn check(v: &FrameView<'_>) -> Result<PlanSizes> {
    let modes = MODES.check::<f32>(v, &super::AnySize)?;
    let (m, t) = (modes.shape()[0], modes.shape()[1]);
    let chain = v.f32(CHAIN.name)?;
    chain.expect_shape(CHAIN.name, &[None, Some(m), Some(t), Some(2)])?;
    let steps = chain.shape()[0]
        .checked_sub(1)
        .filter(|s| *s > 0)
        .ok_or_else(|| BusError::InvalidFrame("chain has no denoising step".into()))?;
    let sizes = PlanSizes {
        modes: m,
        waypoints: t,
        steps,
    };
    LOG_PROBS.check::<f32>(v, &sizes)?;
    TIMESTEPS.check::<i32>(v, &sizes)?;
    Ok(sizes)
}
