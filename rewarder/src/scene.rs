//! Scene frames → the model's bus-free inputs (`diver_padg::SceneInputs`) and the rewards' view
//! of the scene ([`RewardScene`]).

use diver_padg::{HostTensor, SceneInputs};

use diver_bus::{BusError, FrameView, schema};

use crate::geometry::{Agent, Forecast, OrientedBox, Point};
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
        .map(|a| {
            Agent::constant_velocity(
                OrientedBox {
                    center: [a[0], a[1]],
                    yaw: a[2],
                    length: a[5],
                    width: a[6],
                },
                [a[3], a[4]],
            )
        })
        .collect();
    let prev_plan = s.prev_plan_valid.then(|| {
        s.prev_plan
            .data
            .chunks_exact(2)
            .map(|p| [p[0], p[1]])
            .collect()
    });
    let expert_plan = Some(s.gt.data.chunks_exact(2).map(|p| [p[0], p[1]]).collect());
    RewardScene {
        agents,
        forecast: None,
        expert_plan,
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

/// Adds the world's agent forecast of a scene frame (`agent_future`, `t` waypoints) to its
/// reward scene; a frame without one leaves `forecast` empty. Returns whether it had one.
pub fn attach_world_forecast(
    rs: &mut RewardScene,
    v: &FrameView<'_>,
    t: usize,
) -> Result<bool, BusError> {
    let Some(f) = schema::scene::agent_future(v, t)? else {
        return Ok(false);
    };
    rs.forecast = Some(forecast_agents(f.data, t + 1, rs.dt));
    Ok(true)
}

/// Agents of an `agent_future` tensor (`samples` = T + 1 rows of [`schema::scene::future`]
/// columns per agent, `dt` apart); rows never valid are padding and dropped. An agent's
/// `pose` is its first valid box, its velocity the first step's displacement (for readers
/// that want one; the rewards use the boxes).
pub fn forecast_agents(data: &[f32], samples: usize, dt: f32) -> Vec<Agent> {
    use schema::scene::future as col;
    data.chunks_exact(samples.max(1) * col::LEN)
        .filter_map(|row| {
            let boxes: Vec<Option<OrientedBox>> = row
                .chunks_exact(col::LEN)
                .map(|c| {
                    (c[col::VALID] > 0.5).then_some(OrientedBox {
                        center: [c[col::X], c[col::Y]],
                        yaw: c[col::YAW],
                        length: c[col::LENGTH],
                        width: c[col::WIDTH],
                    })
                })
                .collect();
            let pose = boxes.iter().flatten().next().copied()?;
            let velocity = match (
                boxes.first().copied().flatten(),
                boxes.get(1).copied().flatten(),
            ) {
                (Some(a), Some(b)) => [
                    (b.center[0] - a.center[0]) / dt,
                    (b.center[1] - a.center[1]) / dt,
                ],
                _ => [0.0, 0.0],
            };
            Some(Agent {
                pose,
                velocity,
                future: Some(Forecast { dt, boxes }),
            })
        })
        .collect()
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

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]

    use diver_bus::schema::scene::{self as schema_scene, SceneSizes, future as col};
    use diver_bus::{FrameLayout, OwnedFrame, TensorsMut};

    use super::*;

    fn sizes() -> SceneSizes {
        SceneSizes {
            agents: 3,
            history: 2,
            lanes: 1,
            edges: 1,
            points: 2,
            cameras: 1,
            image_h: 1,
            image_w: 1,
            waypoints: 2,
            refs: 1,
        }
    }

    /// A frame laid out with every tensor carries the world's forecast into the reward scene
    /// (padding rows dropped, absent samples absent); one written from host inputs, without
    /// `agent_future`, leaves the reward scene on its detections.
    #[test]
    fn the_world_forecast_is_read_from_the_frame() {
        let full = schema_scene::SCHEMA.layout(&sizes()).unwrap();
        let mut f = OwnedFrame::with_layout(&FrameLayout::new(&full).unwrap());
        {
            let fut = f.f32_mut(schema_scene::AGENT_FUTURE.name).unwrap();
            // Agent row 0: there now and at 0.5 s, gone at 1.0 s. Row 1: appears at 1.0 s.
            let mut put = |row: usize, k: usize, x: f32| {
                let at = (row * 3 + k) * col::LEN;
                fut[at + col::X] = x;
                fut[at + col::LENGTH] = 4.0;
                fut[at + col::WIDTH] = 2.0;
                fut[at + col::VALID] = 1.0;
            };
            put(0, 0, 10.0);
            put(0, 1, 14.0);
            put(1, 2, 30.0);
        }
        let mut rs = RewardScene {
            dt: 0.5,
            ..RewardScene::default()
        };
        assert!(attach_world_forecast(&mut rs, &f.view(true).unwrap(), 2).unwrap());
        let agents = rs.forecast.as_ref().unwrap();
        assert_eq!(agents.len(), 2, "the padding row is dropped");
        assert_eq!(agents[0].velocity, [8.0, 0.0]);
        assert_eq!(agents[0].at(0.5).map(|b| b.center), Some([14.0, 0.0]));
        assert_eq!(agents[0].at(1.0), None);
        assert_eq!(agents[1].at(0.0), None);
        assert_eq!(agents[1].at(1.0).map(|b| b.center), Some([30.0, 0.0]));

        let host = schema_scene::layout(&sizes()).unwrap();
        assert!(
            host.iter()
                .all(|t| t.name != schema_scene::AGENT_FUTURE.name)
        );
        let f = OwnedFrame::with_layout(&FrameLayout::new(&host).unwrap());
        let mut rs = RewardScene::default();
        assert!(!attach_world_forecast(&mut rs, &f.view(true).unwrap(), 2).unwrap());
        assert!(rs.forecast.is_none());
        // A forecast for another horizon is refused, not misread.
        let f = OwnedFrame::with_layout(&FrameLayout::new(&full).unwrap());
        assert!(attach_world_forecast(&mut rs, &f.view(true).unwrap(), 5).is_err());
    }
}
