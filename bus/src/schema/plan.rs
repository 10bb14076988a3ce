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

pub const ANCHOR_NOISE: TensorDef = TensorDef::new(
    "plan_anchor_noise",
    DType::I32,
    &[Dim::Fixed(1)],
    "1 when the rollout started from the anchors noised to the truncation step, 0 when from \
     the anchors themselves; absent from plans recorded before it existed, all of them noised",
);

pub const SELECTION_CHECK: TensorDef = TensorDef::new(
    "plan_selection_check",
    DType::F32,
    &[Dim::Fixed(3)],
    "how selection checked the modes for collisions: the largest time step (s) between \
     checked points (0 = at the waypoints only), the agents' prediction (0 = constant \
     velocity, 1 = braking as their history shows) and the clearance kept from agents (m); \
     absent from plans recorded before it existed, all of them checked at the waypoints \
     without clearance",
);

pub const EDGE_CHECK: TensorDef = TensorDef::new(
    "plan_edge_check",
    DType::I32,
    &[Dim::Fixed(1)],
    "where selection's lane compliance asked the modes to keep clear of road edges: 0 = at \
     every waypoint, 1 = only where the ego body is not inside a lane; absent from plans \
     recorded before it existed, all of them 0",
);

pub const EXECUTED: TensorDef = TensorDef::new(
    "plan_executed",
    DType::I32,
    &[Dim::Fixed(1)],
    "which plan the world drives: 0 = mode `chosen` of `modes` (or its braked copy), 1 = the \
     deterministic planner's plan of the same scene, not among `modes`, which are the \
     stochastic group sampled for the learner (`chosen` is then the mode nearest the driven \
     one); absent from plans recorded before it existed, all of them 0",
);

/// Tensors of [`TENSORS`] that plans recorded before them lack; each one's reader says what
/// its absence means ([`anchor_noise`]: noised anchors, the only rollout there was;
/// [`selection_check`]: checked at the waypoints only; [`edge_check`]: at every waypoint;
/// [`executed`]: a mode of the plan was driven).
pub const ADDED_LATER: &[&str] = &[
    ANCHOR_NOISE.name,
    SELECTION_CHECK.name,
    EDGE_CHECK.name,
    EXECUTED.name,
];

/// Columns of `selection`.
pub const SELECTION_COLUMNS: usize = 5;
/// Columns of `plan_sampler` (encoded by `diver_padg::sampler_info`).
pub const SAMPLER_COLUMNS: usize = 5;

/// Every tensor, in the order writers lay them out.
pub const TENSORS: &[TensorDef] = &[
    MODES,
    SCORES,
    CHOSEN,
    TRAJECTORY,
    SELECTION,
    CHAIN,
    LOG_PROBS,
    TIMESTEPS,
    PLAN_INFO,
    SAMPLER,
    ANCHOR_NOISE,
    SELECTION_CHECK,
    EDGE_CHECK,
    EXECUTED,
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

/// Whether a plan's rollout started from noised anchors; `None` for a plan recorded before the
/// tensor existed (its planner always noised them). Not in `plan_sampler`: no step's density
/// depends on the starting state, so the learner has nothing to refuse on it; `diver replay
/// --verify planner` needs it to re-plan a recorded deterministic planner as it ran.
pub fn anchor_noise(v: &FrameView<'_>) -> Result<Option<bool>> {
    flag(v, &ANCHOR_NOISE)
}

/// A 0/1 tensor [`ADDED_LATER`]: `None` where the plan lacks it.
fn flag(v: &FrameView<'_>, def: &TensorDef) -> Result<Option<bool>> {
    if !v.has(def.name) {
        return Ok(None);
    }
    let t = def.check::<i32>(v, &super::AnySize)?;
    match t.data {
        [0] => Ok(Some(false)),
        [1] => Ok(Some(true)),
        other => Err(BusError::InvalidFrame(format!(
            "{} is {other:?}, not 0 or 1",
            def.name
        ))),
    }
}

/// Whether a plan's selection skipped the road-edge clearance where the ego body lies inside a
/// lane (`plan_edge_check`); `None` for a plan recorded before the tensor existed (it checked
/// the edges at every waypoint). `diver replay --verify planner` needs it to re-plan a
/// recording as it ran after the default changed.
pub fn edge_check(v: &FrameView<'_>) -> Result<Option<bool>> {
    flag(v, &EDGE_CHECK)
}

/// Whether the world drove the deterministic planner's plan of the scene rather than one of
/// the plan's (stochastic) modes (`plan_executed`; see `diver planner --execute`); `None` for
/// a plan recorded before the tensor existed (it drove mode `chosen`).
pub fn executed(v: &FrameView<'_>) -> Result<Option<bool>> {
    flag(v, &EXECUTED)
}

/// How a plan's selection checked its modes for collisions (`plan_selection_check`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SelectionCheck {
    /// Largest time step (s) between checked points; 0 = at the waypoints only.
    pub collision_check_dt: f32,
    /// Agents predicted braking as their history shows, not at constant velocity.
    pub predict_braking: bool,
    /// Clearance (m) kept from every agent box.
    pub collision_margin: f32,
}

impl SelectionCheck {
    pub fn row(&self) -> [f32; 3] {
        [
            self.collision_check_dt,
            f32::from(u8::from(self.predict_braking)),
            self.collision_margin,
        ]
    }
}

/// The recorded [`SelectionCheck`]; `None` for a plan recorded before the tensor existed (its
/// selection checked at the waypoints only, and predicted the agents as its flags said).
/// `diver replay --verify planner` needs it to re-plan a recording as it ran after a default
/// changed.
pub fn selection_check(v: &FrameView<'_>) -> Result<Option<SelectionCheck>> {
    if !v.has(SELECTION_CHECK.name) {
        return Ok(None);
    }
    let t = SELECTION_CHECK.check::<f32>(v, &super::AnySize)?;
    match t.data {
        [dt, p, m]
            if dt.is_finite()
                && *dt >= 0.0
                && (*p == 0.0 || *p == 1.0)
                && m.is_finite()
                && *m >= 0.0 =>
        {
            Ok(Some(SelectionCheck {
                collision_check_dt: *dt,
                predict_braking: *p == 1.0,
                collision_margin: *m,
            }))
        }
        other => Err(BusError::InvalidFrame(format!(
            "{} is {other:?}, not (a step ≥ 0 s, 0 or 1, a clearance ≥ 0 m)",
            SELECTION_CHECK.name
        ))),
    }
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::frame::{FrameLayout, OwnedFrame, TensorsMut};

    /// A small plan frame without the tensors named in `without`.
    fn frame_without(without: &[&str]) -> OwnedFrame {
        let sizes = PlanSizes {
            modes: 2,
            waypoints: 3,
            steps: 1,
        };
        let mut specs = layout(&sizes).unwrap();
        specs.retain(|s| !without.contains(&s.name.as_str()));
        OwnedFrame::with_layout(&FrameLayout::new(&specs).unwrap())
    }

    fn frame(with_flag: bool, value: i32) -> OwnedFrame {
        flagged(&ANCHOR_NOISE, with_flag, value)
    }

    /// A plan frame with the 0/1 tensor `def` set to `value`, or without it.
    fn flagged(def: &TensorDef, with_flag: bool, value: i32) -> OwnedFrame {
        let without = [def.name];
        let mut f = frame_without(if with_flag { &[] } else { &without });
        if with_flag {
            f.i32_mut(def.name).unwrap()[0] = value;
        }
        f
    }

    #[test]
    fn selection_check_reads_old_plans_as_unknown_and_refuses_bad_values() {
        let with = |row: Option<[f32; 3]>| {
            let f = match row {
                Some(r) => {
                    let mut f = frame_without(&[]);
                    f.f32_mut(SELECTION_CHECK.name).unwrap().copy_from_slice(&r);
                    f
                }
                None => frame_without(&[SELECTION_CHECK.name]),
            };
            selection_check(&f.view(false).unwrap())
        };
        assert_eq!(with(None).unwrap(), None);
        let c = SelectionCheck {
            collision_check_dt: 0.1,
            predict_braking: true,
            collision_margin: 0.25,
        };
        assert_eq!(with(Some(c.row())).unwrap(), Some(c));
        assert_eq!(
            with(Some([0.0, 0.0, 0.0]))
                .unwrap()
                .map(|c| c.predict_braking),
            Some(false)
        );
        for bad in [
            [0.1, 0.5, 0.0],
            [-1.0, 0.0, 0.0],
            [f32::NAN, 1.0, 0.0],
            [0.1, 1.0, -0.5],
        ] {
            let err = with(Some(bad)).unwrap_err().to_string();
            assert!(err.contains("plan_selection_check"), "{bad:?}: {err}");
        }
    }

    #[test]
    fn anchor_noise_reads_old_plans_as_unknown_and_refuses_other_values() {
        let read = |f: &OwnedFrame| anchor_noise(&f.view(false).unwrap());
        assert_eq!(read(&frame(false, 0)).unwrap(), None);
        assert_eq!(read(&frame(true, 0)).unwrap(), Some(false));
        assert_eq!(read(&frame(true, 1)).unwrap(), Some(true));
        let err = read(&frame(true, 2)).unwrap_err().to_string();
        assert!(err.contains("plan_anchor_noise"), "{err}");
    }

    #[test]
    fn edge_check_reads_old_plans_as_unknown_and_refuses_other_values() {
        let read = |f: &OwnedFrame| edge_check(&f.view(false).unwrap());
        assert_eq!(read(&flagged(&EDGE_CHECK, false, 0)).unwrap(), None);
        assert_eq!(read(&flagged(&EDGE_CHECK, true, 0)).unwrap(), Some(false));
        assert_eq!(read(&flagged(&EDGE_CHECK, true, 1)).unwrap(), Some(true));
        let err = read(&flagged(&EDGE_CHECK, true, -1))
            .unwrap_err()
            .to_string();
        assert!(err.contains("plan_edge_check"), "{err}");
    }

    #[test]
    fn executed_reads_old_plans_as_unknown_and_refuses_other_values() {
        let read = |f: &OwnedFrame| executed(&f.view(false).unwrap());
        assert_eq!(read(&flagged(&EXECUTED, false, 0)).unwrap(), None);
        assert_eq!(read(&flagged(&EXECUTED, true, 0)).unwrap(), Some(false));
        assert_eq!(read(&flagged(&EXECUTED, true, 1)).unwrap(), Some(true));
        let err = read(&flagged(&EXECUTED, true, 2)).unwrap_err().to_string();
        assert!(err.contains("plan_executed"), "{err}");
    }
}
