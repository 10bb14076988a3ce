//! Builds the `scene` frame of a world; its layout (tensor names, dtypes, shapes, `info` slots)
//! is `diver_bus::schema::scene`.

use diver_bus::schema::scene as schema;
use diver_geom::P2;
use rand_chacha::ChaCha8Rng;

use crate::expert::ExpertOutput;
use crate::map::EdgeSet;
use crate::sensors::{
    CameraRig, DetectionModel, GroundCache, Tracker, map_tokens, route_command, route_tokens,
};
use crate::world::World;
use crate::world::forecast::agent_forecast;

/// Fixed tensor sizes of a scene frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SceneConfig {
    /// Agent slots (padded with valid = 0).
    pub na: usize,
    /// Agent history samples (oldest first), `hist_every` world steps apart.
    pub h: usize,
    pub hist_every: usize,
    pub nl: usize,
    pub ne: usize,
    /// Points per map polyline.
    pub p: usize,
    pub map_radius: f64,
    /// Which road edges the `map_edges` tokens carry.
    pub edges: EdgeSet,
    /// Build `agent_future` (the world run ahead over the horizon: the frame's largest cost
    /// after the cameras); only the rewarder reads it.
    pub agent_future: bool,
}

impl Default for SceneConfig {
    fn default() -> Self {
        Self {
            na: 32,
            h: 5,
            hist_every: 1,
            nl: 16,
            ne: 16,
            p: 20,
            map_radius: 60.0,
            edges: EdgeSet::default(),
            agent_future: true,
        }
    }
}

#[derive(Debug, Clone, PartialEq)]
pub enum TensorData {
    F32(Vec<f32>),
    I32(Vec<i32>),
    U8(Vec<u8>),
}

#[derive(Debug, Clone, PartialEq)]
pub struct Tensor {
    pub name: &'static str,
    pub shape: Vec<usize>,
    pub data: TensorData,
}

/// One world's frame for one planning step.
#[derive(Debug, Clone, PartialEq)]
pub struct SceneFrame {
    pub world: usize,
    pub sim_time_ns: i64,
    pub tensors: Vec<Tensor>,
}

/// `info` slots (the bus schema's).
pub use diver_bus::schema::scene::info;

fn flat(ps: &[P2]) -> Vec<f32> {
    ps.iter().flat_map(|p| [p.x as f32, p.y as f32]).collect()
}

impl SceneFrame {
    pub fn tensor(&self, name: &str) -> Option<&Tensor> {
        self.tensors.iter().find(|t| t.name == name)
    }

    pub fn f32(&self, name: &str) -> Option<&[f32]> {
        match &self.tensor(name)?.data {
            TensorData::F32(v) => Some(v),
            _ => None,
        }
    }

    pub fn i32(&self, name: &str) -> Option<&[i32]> {
        match &self.tensor(name)?.data {
            TensorData::I32(v) => Some(v),
            _ => None,
        }
    }

    pub fn u8(&self, name: &str) -> Option<&[u8]> {
        match &self.tensor(name)?.data {
            TensorData::U8(v) => Some(v),
            _ => None,
        }
    }

    /// Builds the frame of `world` (index `world_idx`) with the expert's output.
    #[allow(clippy::too_many_arguments)]
    pub fn build(
        world: &World,
        world_idx: usize,
        expert: &ExpertOutput,
        cfg: &SceneConfig,
        rig: &CameraRig,
        ground: &mut GroundCache,
        detector: &DetectionModel,
        rng: &mut ChaCha8Rng,
        tracker: &mut Tracker,
        done: bool,
    ) -> SceneFrame {
        let t = world.cfg.horizon;
        let e = &world.ego;
        let vp = &world.cfg.vehicle;
        let f = |n: &'static str, shape: Vec<usize>, v: Vec<f32>| Tensor {
            name: n,
            shape,
            data: TensorData::F32(v),
        };
        let ego = vec![
            e.pose.x as f32,
            e.pose.y as f32,
            e.pose.yaw as f32,
            e.speed as f32,
            e.accel as f32,
            e.steer as f32,
            vp.length as f32,
            vp.width as f32,
        ];
        let route_s = world.route_s();
        let (cmd, target) = route_command(world, route_s);
        let det = detector.detect(world, rng, tracker, cfg.na, cfg.h, cfg.hist_every);
        let mt = map_tokens(
            &world.map,
            cfg.edges,
            &e.pose,
            cfg.nl,
            cfg.ne,
            cfg.p,
            cfg.map_radius,
        );
        let nc = rig.len();
        let (hh, ww) = rig.cameras.first().map_or((0, 0), |c| (c.height, c.width));
        let mut rgb = vec![0u8; nc * hh * ww * 3];
        let mut depth = vec![0f32; nc * hh * ww];
        rig.render(world, ground, &mut rgb, &mut depth);
        let cam_k: Vec<f32> = rig.cameras.iter().flat_map(|c| c.k_row_major()).collect();
        let cam_t: Vec<f32> = rig.cameras.iter().flat_map(|c| c.t_row_major()).collect();
        let (prev, prev_valid) = prev_plan(world);
        let k = expert.refs.len();
        let refs: Vec<f32> = expert.refs.iter().flat_map(|r| flat(r)).collect();
        let mut info = vec![0i32; info::LEN];
        info[info::FAMILY] = world.family.id();
        info[info::SCENE] = world.scene_index as i32;
        info[info::EPISODE] = world.episode_id as i32;
        info[info::STEP] = world.planning_steps as i32;
        info[info::WORLD] = world_idx as i32;
        info[info::PREV_PLAN_VALID] = i32::from(prev_valid);
        info[info::EPISODE_DONE] = i32::from(done);
        info[info::N_REF_VALID] = expert.n_valid as i32;
        let mut tensors = vec![
            f(schema::EGO.name, vec![schema::ego::LEN], ego),
            Tensor {
                name: schema::COMMAND.name,
                shape: vec![1],
                data: TensorData::I32(vec![cmd as i32]),
            },
            f(
                schema::TARGET.name,
                vec![2],
                vec![target.x as f32, target.y as f32],
            ),
            f(
                schema::AGENTS.name,
                vec![cfg.na, schema::agent::LEN],
                det.agents,
            ),
            f(schema::AGENT_HIST.name, vec![cfg.na, cfg.h, 3], det.hist),
            f(schema::MAP_LANES.name, vec![cfg.nl, cfg.p, 3], mt.lanes),
            f(schema::MAP_EDGES.name, vec![cfg.ne, cfg.p, 3], mt.edges),
            Tensor {
                name: schema::MAP_EDGE_SET.name,
                shape: vec![1],
                data: TensorData::I32(vec![cfg.edges.code()]),
            },
            f(
                schema::ROUTE.name,
                vec![cfg.p, 3],
                route_tokens(world, route_s, cfg.p),
            ),
            Tensor {
                name: schema::CAMERAS.name,
                shape: vec![nc, hh, ww, 3],
                data: TensorData::U8(rgb),
            },
            f(schema::DEPTH.name, vec![nc, hh, ww], depth),
            f(schema::CAM_K.name, vec![nc, 3, 3], cam_k),
            f(schema::CAM_T.name, vec![nc, 4, 4], cam_t),
            f(schema::GT.name, vec![t, 2], flat(&expert.gt)),
            f(schema::REF_GTS.name, vec![k, t, 2], refs),
            f(schema::PREV_PLAN.name, vec![t, 2], flat(&prev)),
        ];
        if cfg.agent_future {
            tensors.push(f(
                schema::AGENT_FUTURE.name,
                vec![cfg.na, t + 1, schema::future::LEN],
                agent_future(world, cfg.na),
            ));
        }
        tensors.push(Tensor {
            name: schema::INFO.name,
            shape: vec![info::LEN],
            data: TensorData::I32(info),
        });
        SceneFrame {
            world: world_idx,
            sim_time_ns: (world.t * 1e9).round() as i64,
            tensors,
        }
    }
}

/// `agent_future`: the world's forecast ([`crate::world::forecast`]) of the `na` agents
/// nearest over the horizon, in the ego frame now; padded rows and absent times are 0.
fn agent_future(world: &World, na: usize) -> Vec<f32> {
    use schema::future as col;
    let t = world.cfg.horizon;
    let pose = world.ego.pose;
    let n = t + 1;
    let mut out = vec![0f32; na * n * col::LEN];
    for (row, f) in agent_forecast(world, t, na).iter().enumerate() {
        for (k, p) in f.poses.iter().enumerate() {
            let Some(p) = p else { continue };
            let c = pose.to_local(p.position());
            let at = (row * n + k) * col::LEN;
            out[at + col::X] = c.x as f32;
            out[at + col::Y] = c.y as f32;
            out[at + col::YAW] = pose.yaw_to_local(p.yaw) as f32;
            out[at + col::LENGTH] = f.length as f32;
            out[at + col::WIDTH] = f.width as f32;
            out[at + col::VALID] = 1.0;
        }
    }
    out
}

/// The previously executed plan, time-aligned to now (waypoint k of the old plan at
/// t_old + k·dt becomes waypoint k − n_elapsed), in the current ego frame; the tail past the old
/// horizon is extrapolated at the old plan's final velocity.
fn prev_plan(world: &World) -> (Vec<P2>, bool) {
    let t = world.cfg.horizon;
    let Some((t_old, pts)) = &world.executed_plan else {
        return (vec![P2::origin(); t], false);
    };
    let shift = ((world.t - t_old) / world.cfg.plan_dt).round() as usize;
    if shift == 0 || shift >= t || pts.len() != t {
        return (vec![P2::origin(); t], false);
    }
    let last = pts[t - 1];
    let vel = if t >= 2 {
        pts[t - 1] - pts[t - 2]
    } else {
        diver_geom::V2::zeros()
    };
    let out = (1..=t)
        .map(|k| {
            let j = k + shift;
            let p = if j <= t {
                pts[j - 1]
            } else {
                last + vel * (j - t) as f64
            };
            world.ego.pose.to_local(p)
        })
        .collect();
    (out, true)
}
