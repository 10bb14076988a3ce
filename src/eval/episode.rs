//! One evaluation job: a closed-loop episode (the driver plans every period, the world executes
//! the chosen plan) or an open-loop sample (one plan for a recorded pseudo-ego at t0, compared
//! with its logged future). A planner-driven frame goes through exactly what the planner process
//! does with a `scene` frame: the same tensors, `Planner::plan` with η = 0, the planner's
//! selection as the executed plan.

use anyhow::Context;
use diver_bus::schema;
use diver_geom::contact::Contact;
use diver_geom::metrics::{
    DivReport, collision_rate_at, collisions_per_step, div_report, ego_boxes, l2_at, step_at,
};
use diver_geom::{OrientedBox, P2, Se2};
use diver_padg::{HostTensor, SceneInputs};
use diver_perception::expert::{ExpertConfig, ExpertOutput, plan as expert_plan};
use diver_perception::scenarios::{Catalog, Family, build, build_on_map, pseudo_ego_world};
use diver_perception::scene::{SceneConfig, SceneFrame, TensorData};
use diver_perception::sensors::{CameraRig, DetectionModel, GroundCache, Tracker};
use diver_perception::world::{
    Behaviour, EndReason, EpisodeSummary, ExportedEpisode, World, WorldConfig,
};
use diver_planner::Planner;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use super::contacts::{ModeContacts, RecordedBox, mode_contacts};

/// Who drives.
#[derive(Clone, Copy)]
pub enum Driver<'a> {
    Expert,
    Planner(&'a Planner),
}

impl Driver<'_> {
    pub fn name(&self) -> &'static str {
        match self {
            Driver::Expert => "expert",
            Driver::Planner(_) => "planner",
        }
    }
}

/// What to run.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Job {
    Closed {
        family: Family,
        seed: u64,
    },
    Open {
        seed: u64,
    },
    /// A user's file with traffic: closed loop around its pseudo-ego (catalog index).
    FileClosed {
        index: usize,
    },
    /// The same file's pseudo-ego at t0, open loop.
    FileOpen {
        index: usize,
    },
    /// A user's map without traffic: a scenario family on it.
    MapFamily {
        index: usize,
        family: Family,
        seed: u64,
    },
}

/// Builds the world a job starts from, with the family and seed its streams derive from.
pub fn start_world(setup: &Setup, job: Job) -> anyhow::Result<(World, Family, u64)> {
    let cfg = &setup.world;
    match job {
        Job::Closed { family, seed } => {
            Ok((build(setup.catalog, family, seed, cfg)?, family, seed))
        }
        Job::Open { seed } => Ok((
            build(setup.catalog, Family::Recorded, seed, cfg)?,
            Family::Recorded,
            seed,
        )),
        Job::FileClosed { index } | Job::FileOpen { index } => {
            let loaded = setup.catalog.load(index)?;
            let mut p = pseudo_ego_world(&loaded, index, cfg).map_err(anyhow::Error::msg)?;
            p.world.scene_name = setup.catalog.name(index);
            Ok((p.world, Family::Recorded, index as u64))
        }
        Job::MapFamily {
            index,
            family,
            seed,
        } => {
            let loaded = setup.catalog.load(index)?;
            let mut w = build_on_map(loaded.map.clone(), family, seed, cfg).with_context(|| {
                format!("no {} placement fits this map (seed {seed})", family.name())
            })?;
            w.scene_index = index;
            w.scene_name = setup.catalog.name(index);
            Ok((w, family, seed))
        }
    }
}

/// Everything a job needs besides the driver, shared read-only by all workers.
pub struct Setup<'a> {
    pub catalog: &'a Catalog,
    pub world: WorldConfig,
    pub scene: SceneConfig,
    pub expert: ExpertConfig,
    pub rig: &'a CameraRig,
    pub detector: DetectionModel,
    pub export: bool,
}

/// diver's own verdict on an exported episode, as the referee index records it.
#[derive(Debug, Clone, Serialize)]
pub struct Verdict {
    pub collision_step: Option<usize>,
    pub offroad_step: Option<usize>,
}

#[derive(Debug, Clone)]
pub struct ClosedResult {
    pub summary: EpisodeSummary,
    pub export: Option<(ExportedEpisode, Verdict)>,
}

/// One open-loop sample: the chosen plan against the log, and all M modes.
#[derive(Debug, Clone)]
pub struct OpenResult {
    /// L2 (m) and collision rate at 1, 2, 3 s (means up to t).
    pub l2: [f64; 3],
    pub collision: [f64; 3],
    pub div: DivReport,
    /// Modes on the drivable area and collision-free; on the drivable area; collision-free.
    pub feasible_modes: usize,
    pub on_road_modes: usize,
    pub collision_free_modes: usize,
    /// The same with only the contacts the ego causes (nuPlan's at-fault rule, [`contacts`]).
    pub feasible_at_fault_modes: usize,
    pub at_fault_free_modes: usize,
    /// Each mode's earliest contact, in the planner's mode (anchor) order.
    pub first_contact_by_mode: Vec<Option<Contact>>,
    pub modes: usize,
}

#[derive(Debug, Clone)]
pub enum JobResult {
    Closed(ClosedResult),
    Open(OpenResult),
}

/// SplitMix64, as perception uses for per-episode streams.
fn mix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

fn host_f32(frame: &SceneFrame, name: &str) -> anyhow::Result<HostTensor<f32>> {
    let t = frame
        .tensor(name)
        .with_context(|| format!("scene frame has no tensor {name}"))?;
    match &t.data {
        TensorData::F32(v) => Ok(HostTensor::new(v.clone(), &t.shape)),
        _ => anyhow::bail!("scene tensor {name} is not f32"),
    }
}

/// The frame the planner sees in `world` now, built the way perception builds it (cameras,
/// detections, map, the expert's GT and references).
pub(crate) fn planner_frame(
    setup: &Setup,
    world: &World,
    expert: &ExpertOutput,
    streams: &mut Streams,
) -> SceneFrame {
    SceneFrame::build(
        world,
        0,
        expert,
        &setup.scene,
        setup.rig,
        &mut streams.ground,
        &setup.detector,
        &mut streams.rng,
        &mut streams.tracker,
        false,
    )
}

/// The model inputs of a scene frame: the fields `scene_inputs_from_frame` reads off the bus.
pub fn scene_inputs(frame: &SceneFrame) -> anyhow::Result<SceneInputs> {
    let ego_v = frame
        .f32(schema::scene::EGO.name)
        .context("scene frame: ego")?;
    let mut ego = [0f32; 8];
    anyhow::ensure!(
        ego_v.len() == 8,
        "scene frame: ego has {} values",
        ego_v.len()
    );
    ego.copy_from_slice(ego_v);
    let target = frame
        .f32(schema::scene::TARGET.name)
        .context("scene frame: target")?;
    anyhow::ensure!(target.len() == 2, "scene frame: target");
    let command = frame
        .i32(schema::scene::COMMAND.name)
        .and_then(|c| c.first().copied())
        .context("scene frame: command")?;
    let info = frame
        .i32(schema::scene::INFO.name)
        .context("scene frame: info")?;
    let cams = frame
        .tensor(schema::scene::CAMERAS.name)
        .context("scene frame: cameras")?;
    let TensorData::U8(rgb) = &cams.data else {
        anyhow::bail!("scene tensor cameras is not u8");
    };
    let map_lanes = host_f32(frame, schema::scene::MAP_LANES.name)?;
    Ok(SceneInputs {
        ego,
        command,
        target: [target[0], target[1]],
        agents: host_f32(frame, schema::scene::AGENTS.name)?,
        agent_hist: host_f32(frame, schema::scene::AGENT_HIST.name)?,
        map_edges: host_f32(frame, schema::scene::MAP_EDGES.name)?,
        route: SceneInputs::route_or_absent(
            frame
                .tensor(schema::scene::ROUTE.name)
                .map(|_| host_f32(frame, schema::scene::ROUTE.name))
                .transpose()?,
            &map_lanes,
        ),
        map_lanes,
        cameras: HostTensor::new(rgb.clone(), &cams.shape),
        cam_k: host_f32(frame, schema::scene::CAM_K.name)?,
        cam_t: host_f32(frame, schema::scene::CAM_T.name)?,
        gt: host_f32(frame, schema::scene::GT.name)?,
        ref_gts: host_f32(frame, schema::scene::REF_GTS.name)?,
        prev_plan: host_f32(frame, schema::scene::PREV_PLAN.name)?,
        prev_plan_valid: info
            .get(schema::scene::info::PREV_PLAN_VALID)
            .is_some_and(|v| *v != 0),
    })
}

fn points(flat: &[f32]) -> Vec<P2> {
    flat.chunks_exact(2)
        .map(|c| P2::new(f64::from(c[0]), f64::from(c[1])))
        .collect()
}

/// Per-episode streams: the detection noise (as perception seeds it), the tracks, and the plan
/// seeds.
pub(crate) struct Streams {
    pub(crate) ground: GroundCache,
    pub(crate) rng: ChaCha8Rng,
    pub(crate) tracker: Tracker,
    pub(crate) key: u64,
}

impl Streams {
    pub(crate) fn new(family: Family, seed: u64) -> Streams {
        let key = mix(seed ^ ((family.id() as u64) << 56));
        Streams {
            ground: GroundCache::default(),
            rng: ChaCha8Rng::seed_from_u64(mix(key)),
            tracker: Tracker::default(),
            key,
        }
    }
}

/// One planning period's decision: the chosen plan (ego frame) and, for the planner, all modes.
fn decide(
    setup: &Setup,
    driver: Driver,
    world: &World,
    streams: &mut Streams,
) -> anyhow::Result<(ExpertOutput, Vec<P2>, Vec<Vec<P2>>)> {
    let expert = expert_plan(world, &setup.expert);
    match driver {
        Driver::Expert => {
            let gt = expert.gt.clone();
            let refs = expert.refs[..expert.n_valid.min(expert.refs.len())].to_vec();
            Ok((expert, gt, refs))
        }
        Driver::Planner(planner) => {
            let inputs = scene_inputs(&planner_frame(setup, world, &expert, streams))?;
            let seed = planner.frame_seed(streams.key.wrapping_add(world.planning_steps));
            let out = planner.plan(&inputs, seed)?;
            let t = out.horizon();
            let modes = out.modes.chunks_exact(t * 2).map(points).collect();
            Ok((expert, points(&out.trajectory), modes))
        }
    }
}

/// Runs one closed-loop episode to its end.
pub fn closed_loop(
    setup: &Setup,
    driver: Driver,
    job: Job,
    episode_id: u64,
) -> anyhow::Result<ClosedResult> {
    let (mut world, family, seed) = start_world(setup, job)?;
    world.episode_id = episode_id;
    if setup.export {
        world.start_trace();
    }
    let mut streams = Streams::new(family, seed);
    loop {
        let (_, chosen, _) = decide(setup, driver, &world, &mut streams)?;
        world.set_plan(&chosen);
        if world.advance().is_some() {
            break;
        }
    }
    let summary = world.summary(0, driver.name());
    let export = if setup.export {
        let loaded = setup.catalog.load(world.scene_index)?;
        let id = format!("ZAM_DiverEval-{}_1_T-1", episode_id + 1);
        world.export_commonroad(&loaded.scenario, &id).map(|e| {
            let last = e.steps.saturating_sub(1);
            let verdict = Verdict {
                collision_step: (summary.end == EndReason::Collision).then_some(last),
                offroad_step: (summary.end == EndReason::OffRoad).then_some(last),
            };
            (e, verdict)
        })
    } else {
        None
    };
    Ok(ClosedResult { summary, export })
}

/// The recorded boxes of the other vehicles at waypoint k = 1..T (ego frame at t0), with their
/// logged speeds; a vehicle not recorded at that time is absent.
fn recorded_agent_boxes(world: &World, frame: &Se2, horizon: usize) -> Vec<Vec<RecordedBox>> {
    let every = world.cfg.substeps() as i64;
    (1..=horizon as i64)
        .map(|k| {
            world
                .agents
                .iter()
                .enumerate()
                .filter_map(|(agent, a)| match &a.behaviour {
                    Behaviour::Replay { track } => {
                        track.state_at(world.step + k * every).map(|s| RecordedBox {
                            agent,
                            bbox: OrientedBox::new(
                                frame.to_local(s.position),
                                frame.yaw_to_local(s.orientation),
                                a.length,
                                a.width,
                            ),
                            speed: s.velocity,
                        })
                    }
                    Behaviour::Reactive { .. } => None,
                })
                .collect()
        })
        .collect()
}

/// One open-loop sample on a recorded scene: the world at t0 of the seed's pseudo-ego.
pub fn open_loop(setup: &Setup, driver: Driver, job: Job) -> anyhow::Result<OpenResult> {
    let (world, family, seed) = start_world(setup, job)?;
    let track = world
        .recorded_ego
        .clone()
        .context("recorded scene without a pseudo-ego track")?;
    let t = world.cfg.horizon;
    let dt = world.cfg.plan_dt;
    let every = world.cfg.substeps() as i64;
    let pose = world.ego.pose;
    let gt: Vec<P2> = (1..=t as i64)
        .map(|k| {
            track
                .state_at(world.step + k * every)
                .map(|s| pose.to_local(s.position))
                .context("pseudo-ego log shorter than the horizon")
        })
        .collect::<anyhow::Result<_>>()?;
    let recorded = recorded_agent_boxes(&world, &pose, t);
    let agents: Vec<Vec<OrientedBox>> = recorded
        .iter()
        .map(|step| step.iter().map(|r| r.bbox).collect())
        .collect();
    let mut streams = Streams::new(family, seed);
    let (_, chosen, modes) = decide(setup, driver, &world, &mut streams)?;
    let per = collisions_per_step(&chosen, &agents);
    let at = [1.0, 2.0, 3.0].map(|s| step_at(s, dt, t));
    let l2 = at.map(|i| l2_at(&chosen, &gt, i));
    let collision = at.map(|i| collision_rate_at(&per, i));
    // Both parts of feasibility per mode, so a report can say which one a checkpoint loses,
    // and how each mode's contacts came about (at fault or run into).
    let parts: Vec<(bool, ModeContacts)> = modes
        .iter()
        .map(|m| {
            let boxes = ego_boxes(m);
            let on_road = boxes.iter().all(|b| {
                let c = pose.to_world(b.center);
                let wb = OrientedBox::new(c, pose.yaw + b.yaw, b.length, b.width);
                !world.is_off_road(&wb)
            });
            (
                on_road,
                mode_contacts(m, &boxes, &recorded, dt, &pose, &world.map),
            )
        })
        .collect();
    let count =
        |f: &dyn Fn(bool, &ModeContacts) -> bool| parts.iter().filter(|(on, c)| f(*on, c)).count();
    Ok(OpenResult {
        l2,
        collision,
        div: div_report(&modes, dt),
        feasible_modes: count(&|on, c| on && c.first.is_none()),
        on_road_modes: count(&|on, _| on),
        collision_free_modes: count(&|_, c| c.first.is_none()),
        feasible_at_fault_modes: count(&|on, c| on && !c.at_fault),
        at_fault_free_modes: count(&|_, c| !c.at_fault),
        first_contact_by_mode: parts.iter().map(|(_, c)| c.first).collect(),
        modes: modes.len(),
    })
}

/// Runs a job.
pub fn run(setup: &Setup, driver: Driver, job: Job, index: u64) -> anyhow::Result<JobResult> {
    match job {
        Job::Open { .. } | Job::FileOpen { .. } => {
            open_loop(setup, driver, job).map(JobResult::Open)
        }
        _ => closed_loop(setup, driver, job, index).map(JobResult::Closed),
    }
}
