//! Scene frames → the model's bus-free inputs (`diver_padg::SceneInputs`) and the rewards' view
//! of the scene ([`RewardScene`]).

use diver_padg::{HostTensor, SceneInputs};

use crate::geometry::{Agent, OrientedBox, Point};
use crate::rewards::RewardScene;

/// Copies a validated scene frame into [`SceneInputs`] (the planner's own conversion, so
/// learner and planner read frames identically).
pub use diver_padg::scene_inputs_from_frame as scene_inputs;

/// Number of valid reference GTs of a scene frame (`info` slot N_REF_VALID), bounded by the
/// tensor.
pub use diver_bus::schema::scene::n_ref_valid;

/// Valid points of each `[N, P, 3]` (x, y, valid) polyline; empty polylines dropped.
fn polylines(t: &HostTensor<f32>) -> Vec<Vec<Point>> {
    let p = t.shape.get(1).copied().unwrap_or(0).max(1);
    t.data
        .chunks_exact(3 * p)
        .map(|line| {
            line.chunks_exact(3)
                .filter(|q| q[2] > 0.5)
                .map(|q| [q[0], q[1]])
                .collect::<Vec<_>>()
        })
        .filter(|line| !line.is_empty())
        .collect()
}

/// The rewards' view of a scene; waypoints are `dt` seconds apart.
pub fn reward_scene(s: &SceneInputs, dt: f32) -> RewardScene {
    let agents = s
        .agents
        .data
        .chunks_exact(10)
        .filter(|a| a[8] > 0.5)
        .map(|a| Agent {
            pose: OrientedBox {
                center: [a[0], a[1]],
                yaw: a[2],
                length: a[5],
                width: a[6],
            },
            velocity: [a[3], a[4]],
        })
        .collect();
    let prev_plan = s.prev_plan_valid.then(|| {
        s.prev_plan
            .data
            .chunks_exact(2)
            .map(|p| [p[0], p[1]])
            .collect()
    });
    RewardScene {
        agents,
        lanes: polylines(&s.map_lanes),
        edges: polylines(&s.map_edges),
        prev_plan,
        ego_speed: s.ego[3],
        ego_length: s.ego[6],
        ego_width: s.ego[7],
        target: s.target,
        dt,
    }
}

/// Reference GTs of a scene as (flattened [K, T, 2], valid count ≥ 1): the single GT stands in
/// when perception found no reference.
pub fn references(s: &SceneInputs, n_valid: usize) -> (Vec<f32>, usize) {
    let k = s.ref_gts.shape.first().copied().unwrap_or(0);
    let n = n_valid.min(k);
    if n == 0 {
        (s.gt.data.clone(), 1)
    } else {
        (s.ref_gts.data.clone(), n)
    }
}
