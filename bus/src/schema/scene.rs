//! `scene`: one world's inputs for one planning step (perception → planner, rewarder, recorder).
//! Positions are metres; the ego pose and the map are world frame unless noted, trajectories
//! (`gt`, `ref_gts`, `prev_plan`) ego frame.

use super::{Dim, Size, Sizes, Slots, TensorDef, TopicSchema};
use crate::contract::DType;
use crate::error::Result;
use crate::frame::{FrameView, TensorSpec};
use crate::topics;

const T: Dim = Dim::Of(Size::Waypoints);

pub const EGO: TensorDef = TensorDef::new(
    "ego",
    DType::F32,
    &[Dim::Fixed(ego::LEN)],
    "x, y, yaw, speed, accel, steer, length, width (world frame)",
);
pub const COMMAND: TensorDef = TensorDef::new(
    "command",
    DType::I32,
    &[Dim::Fixed(1)],
    "route command (0 left, 1 straight, 2 right)",
);
pub const TARGET: TensorDef = TensorDef::new(
    "target",
    DType::F32,
    &[Dim::Fixed(2)],
    "route target point, ego frame",
);
pub const AGENTS: TensorDef = TensorDef::new(
    "agents",
    DType::F32,
    &[Dim::Of(Size::Agents), Dim::Fixed(agent::LEN)],
    "x, y, yaw, vx, vy, length, width, class, valid, id (ego frame)",
);
pub const AGENT_HIST: TensorDef = TensorDef::new(
    "agent_hist",
    DType::F32,
    &[Dim::Of(Size::Agents), Dim::Of(Size::History), Dim::Fixed(3)],
    "past x, y, valid of each agent, oldest first (ego frame)",
);
pub const MAP_LANES: TensorDef = TensorDef::new(
    "map_lanes",
    DType::F32,
    &[Dim::Of(Size::Lanes), Dim::Of(Size::Points), Dim::Fixed(3)],
    "lane centre polylines x, y, valid (ego frame)",
);
pub const MAP_EDGES: TensorDef = TensorDef::new(
    "map_edges",
    DType::F32,
    &[Dim::Of(Size::Edges), Dim::Of(Size::Points), Dim::Fixed(3)],
    "road edge polylines x, y, valid (ego frame)",
);
pub const MAP_EDGE_SET: TensorDef = TensorDef::new(
    "map_edge_set",
    DType::I32,
    &[Dim::Fixed(1)],
    "which road edges map_edges carries: 0 every lane bound without a same-direction neighbour \
     (a junction's connector bounds across it included), 1 the drivable area's boundary (those \
     bounds where they do not run inside another lane). Absent in frames recorded before it: 0",
);
/// The names of the [`MAP_EDGE_SET`] codes (index = code), as perception's `--map-edges` and
/// a checkpoint's `diver.map_edges` metadata spell them.
pub const EDGE_SETS: &[&str] = &["lane-bounds", "drivable"];
pub const ROUTE: TensorDef = TensorDef::new(
    "route",
    DType::F32,
    &[Dim::Of(Size::Points), Dim::Fixed(3)],
    "the ego's route centreline near it (from 5 m behind to 45 m ahead of its foot point, \
     evenly resampled), x, y, valid (ego frame): where the route turns, which the command and the \
     one target point 30 m ahead do not say at a slow junction turn",
);
pub const CAMERAS: TensorDef = TensorDef::new(
    "cameras",
    DType::U8,
    &[
        Dim::Of(Size::Cameras),
        Dim::Of(Size::ImageH),
        Dim::Of(Size::ImageW),
        Dim::Fixed(3),
    ],
    "RGB images",
);
pub const DEPTH: TensorDef = TensorDef::new(
    "depth",
    DType::F32,
    &[
        Dim::Of(Size::Cameras),
        Dim::Of(Size::ImageH),
        Dim::Of(Size::ImageW),
    ],
    "depth per pixel, metres",
);
pub const CAM_K: TensorDef = TensorDef::new(
    "cam_k",
    DType::F32,
    &[Dim::Of(Size::Cameras), Dim::Fixed(3), Dim::Fixed(3)],
    "camera intrinsics, row major",
);
pub const CAM_T: TensorDef = TensorDef::new(
    "cam_t",
    DType::F32,
    &[Dim::Of(Size::Cameras), Dim::Fixed(4), Dim::Fixed(4)],
    "camera-to-ego transforms, row major",
);
pub const GT: TensorDef = TensorDef::new(
    "gt",
    DType::F32,
    &[T, Dim::Fixed(2)],
    "the expert's trajectory (ego frame)",
);
pub const REF_GTS: TensorDef = TensorDef::new(
    "ref_gts",
    DType::F32,
    &[Dim::Of(Size::Refs), T, Dim::Fixed(2)],
    "reference GTs (the first info[N_REF_VALID] are valid), ego frame",
);
pub const PREV_PLAN: TensorDef = TensorDef::new(
    "prev_plan",
    DType::F32,
    &[T, Dim::Fixed(2)],
    "the previously executed plan, time-aligned to now (ego frame)",
);
pub const AGENT_FUTURE: TensorDef = TensorDef::new(
    "agent_future",
    DType::F32,
    &[
        Dim::Of(Size::Agents),
        Dim::Of(Size::WaypointsPlusOne),
        Dim::Fixed(future::LEN),
    ],
    "the world's own forecast of the agents nearest over the horizon at plan_dt·k, k = 0..T: x, y, yaw, \
     length, width, valid (ego frame; a copy of the world run ahead while the ego keeps its last \
     plan: replayed agents follow their log, reactive ones their own rules). Ground truth for \
     the rewards, never a model input",
);
pub const INFO: TensorDef = TensorDef::new(
    "info",
    DType::I32,
    &[Dim::Fixed(info::LEN)],
    "integer slots, see `info`",
);

/// Every tensor, in the order perception lays them out.
pub const TENSORS: &[TensorDef] = &[
    EGO,
    COMMAND,
    TARGET,
    AGENTS,
    AGENT_HIST,
    MAP_LANES,
    MAP_EDGES,
    MAP_EDGE_SET,
    ROUTE,
    CAMERAS,
    DEPTH,
    CAM_K,
    CAM_T,
    GT,
    REF_GTS,
    PREV_PLAN,
    AGENT_FUTURE,
    INFO,
];

pub const SCHEMA: TopicSchema = TopicSchema {
    topic: &topics::SCENE,
    tensors: TENSORS,
    slots: Some(Slots {
        tensor: INFO.name,
        names: &[
            ("FAMILY", "scenario family id"),
            ("SCENE", "scene index within the family"),
            ("EPISODE", "episode id"),
            ("STEP", "planning step within the episode"),
            ("WORLD", "world index (= header frame_id)"),
            ("PREV_PLAN_VALID", "1 when prev_plan holds a plan"),
            ("EPISODE_DONE", "1 on the last frame of an episode"),
            ("N_REF_VALID", "valid rows of ref_gts"),
        ],
    }),
};

/// Slots of `info`.
pub mod info {
    pub const FAMILY: usize = 0;
    pub const SCENE: usize = 1;
    pub const EPISODE: usize = 2;
    pub const STEP: usize = 3;
    pub const WORLD: usize = 4;
    pub const PREV_PLAN_VALID: usize = 5;
    pub const EPISODE_DONE: usize = 6;
    pub const N_REF_VALID: usize = 7;
    /// Slots in the tensor.
    pub const LEN: usize = 8;
}

/// Columns of `ego`.
pub mod ego {
    pub const X: usize = 0;
    pub const Y: usize = 1;
    pub const YAW: usize = 2;
    pub const SPEED: usize = 3;
    pub const ACCEL: usize = 4;
    pub const STEER: usize = 5;
    pub const LENGTH: usize = 6;
    pub const WIDTH: usize = 7;
    pub const LEN: usize = 8;
}

/// Columns of each `agents` row.
pub mod agent {
    pub const X: usize = 0;
    pub const Y: usize = 1;
    pub const YAW: usize = 2;
    pub const VX: usize = 3;
    pub const VY: usize = 4;
    pub const LENGTH: usize = 5;
    pub const WIDTH: usize = 6;
    pub const CLASS: usize = 7;
    pub const VALID: usize = 8;
    pub const ID: usize = 9;
    pub const LEN: usize = 10;
}

/// Columns of each `agent_future` sample.
pub mod future {
    pub const X: usize = 0;
    pub const Y: usize = 1;
    pub const YAW: usize = 2;
    pub const LENGTH: usize = 3;
    pub const WIDTH: usize = 4;
    /// 1 where the agent is there at that time (a replayed agent whose log ends is not).
    pub const VALID: usize = 5;
    pub const LEN: usize = 6;
}

/// The sizes of one scene frame.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct SceneSizes {
    pub agents: usize,
    pub history: usize,
    pub lanes: usize,
    pub edges: usize,
    pub points: usize,
    pub cameras: usize,
    pub image_h: usize,
    pub image_w: usize,
    pub waypoints: usize,
    pub refs: usize,
}

impl Sizes for SceneSizes {
    fn size(&self, s: Size) -> Option<usize> {
        Some(match s {
            Size::Agents => self.agents,
            Size::History => self.history,
            Size::Lanes => self.lanes,
            Size::Edges => self.edges,
            Size::Points => self.points,
            Size::Cameras => self.cameras,
            Size::ImageH => self.image_h,
            Size::ImageW => self.image_w,
            Size::Waypoints => self.waypoints,
            Size::WaypointsPlusOne => self.waypoints + 1,
            Size::Refs => self.refs,
            _ => return None,
        })
    }
}

/// Only the trajectory length known (what a learner pairing a scene with a plan checks).
struct Waypoints(usize);

impl Sizes for Waypoints {
    fn size(&self, s: Size) -> Option<usize> {
        match s {
            Size::Waypoints => Some(self.0),
            Size::WaypointsPlusOne => Some(self.0 + 1),
            _ => None,
        }
    }
}

/// The layout of a scene frame written without a world (host inputs: tests, benchmarks,
/// offline tools): every tensor but `agent_future`, which only a world can forecast and whose
/// readers fall back to the detections when it is absent. Perception lays out the full
/// `TENSORS` list.
pub fn layout(sizes: &SceneSizes) -> Result<Vec<TensorSpec>> {
    SCHEMA
        .tensors
        .iter()
        .filter(|t| t.name != AGENT_FUTURE.name)
        .map(|t| t.spec(sizes))
        .collect()
}

/// Checks the tensors the learner relies on (shapes, trajectories of `t` waypoints).
pub fn check(v: &FrameView<'_>, t: usize) -> Result<()> {
    let sizes = Waypoints(t);
    for def in [
        EGO, TARGET, AGENTS, MAP_LANES, MAP_EDGES, GT, REF_GTS, PREV_PLAN,
    ] {
        def.check::<f32>(v, &sizes)?;
    }
    INFO.check::<i32>(v, &sizes)?;
    Ok(())
}

/// Number of valid reference GTs (`info` slot N_REF_VALID), bounded by the tensor.
pub fn n_ref_valid(v: &FrameView<'_>) -> Result<usize> {
    let k = v.f32(REF_GTS.name)?.shape().first().copied().unwrap_or(0);
    let info = INFO.check::<i32>(v, &super::AnySize)?;
    Ok(usize::try_from(info.data[info::N_REF_VALID])
        .unwrap_or(0)
        .min(k))
}

/// The world's episode id of a scene frame (`info` slot EPISODE).
pub fn episode(v: &FrameView<'_>) -> Result<i64> {
    let info = INFO.check::<i32>(v, &super::AnySize)?;
    Ok(i64::from(info.data[info::EPISODE]))
}

/// The route of a scene frame (`[P, 3]`, `P` the map polylines' points); `None` for a frame
/// recorded before the tensor existed: its readers treat the route as absent (no valid point).
pub fn route<'a>(v: &FrameView<'a>) -> Result<Option<crate::frame::TensorView<'a, f32>>> {
    if !v.has(ROUTE.name) {
        return Ok(None);
    }
    ROUTE.check::<f32>(v, &super::AnySize).map(Some)
}

/// The road-edge set code of a scene frame's `map_edges` ([`MAP_EDGE_SET`]): 0 for a frame
/// recorded before the tensor existed, whose edges were the lane bounds.
pub fn map_edge_set(v: &FrameView<'_>) -> Result<i32> {
    if !v.has(MAP_EDGE_SET.name) {
        return Ok(0);
    }
    Ok(MAP_EDGE_SET
        .check::<i32>(v, &super::AnySize)?
        .data
        .first()
        .copied()
        .unwrap_or(0))
}

/// The world's agent forecast of a scene frame, checked against `t` waypoints; `None` for a
/// frame without one (recorded before the tensor existed): its readers fall back to a
/// constant-velocity forecast.
pub fn agent_future<'a>(
    v: &FrameView<'a>,
    t: usize,
) -> Result<Option<crate::frame::TensorView<'a, f32>>> {
    if !v.has(AGENT_FUTURE.name) {
        return Ok(None);
    }
    AGENT_FUTURE.check::<f32>(v, &Waypoints(t)).map(Some)
}
