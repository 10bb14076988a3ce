//! A world around a pseudo-ego for any CommonRoad file with recorded traffic (what a user brings
//! to `diver eval --scenarios`): the longest-lived car becomes the ego, its log is the GT and the
//! route; every other obstacle replays as recorded (pedestrians and bicycles included), and a
//! static obstacle stands where it is for the whole episode. Nothing is chosen at random, so the
//! same file always gives the same episode.

use std::sync::Arc;

use super::catalog::Loaded;
use super::family::Family;
use crate::commonroad::{DynamicObstacle, State};
use crate::world::{Agent, Route, World, WorldConfig};

/// Obstacle types that can stand in for the ego.
const EGO_KINDS: [&str; 4] = ["car", "taxi", "priorityVehicle", "truck"];

/// The world, the obstacle that became the ego, and what the caller should tell the user.
#[derive(Debug)]
pub struct PseudoEgo {
    pub world: World,
    pub ego_obstacle: i64,
    pub notes: Vec<String>,
}

/// Builds the world; an `Err` says in one line why this file cannot be evaluated.
pub fn pseudo_ego_world(
    loaded: &Loaded,
    idx: usize,
    cfg: &WorldConfig,
) -> Result<PseudoEgo, String> {
    let sc = &loaded.scenario;
    let mut notes = Vec::new();
    let substeps = cfg.plan_dt / sc.dt;
    if (substeps - substeps.round()).abs() > 1e-6 || substeps.round() < 1.0 {
        return Err(format!(
            "timeStepSize {} s does not divide the planning period {} s",
            sc.dt, cfg.plan_dt
        ));
    }
    let mut cfg = WorldConfig { dt: sc.dt, ..*cfg };
    for pp in &sc.planning_problems {
        notes.push(format!(
            "planningProblem {} not used: diver evaluates around a recorded pseudo-ego",
            pp.id
        ));
    }
    let need_hist = (1.0 / sc.dt).round() as i64;
    let need_future = (cfg.horizon as f64 * cfg.plan_dt / sc.dt).round() as i64;
    let ego = sc
        .dynamic_obstacles
        .iter()
        .filter(|o| EGO_KINDS.contains(&o.kind.as_str()))
        .filter(|o| o.last_step() - o.initial.time_step >= need_hist + need_future)
        .max_by_key(|o| (o.last_step() - o.initial.time_step, -o.id))
        .ok_or_else(|| {
            format!(
                "no car with {} s of history and {} s of recorded future to act as pseudo-ego",
                need_hist as f64 * sc.dt,
                need_future as f64 * sc.dt
            )
        })?;
    notes.push(format!(
        "pseudo-ego: dynamicObstacle {} ({}, {:.1} s recorded), the longest-lived car",
        ego.id,
        ego.kind,
        (ego.last_step() - ego.initial.time_step) as f64 * sc.dt
    ));
    let track = Arc::new(ego.clone());
    let t0 = ego.initial.time_step + need_hist;
    track.state_at(t0).ok_or("pseudo-ego track has a gap")?;
    let (ego_state, path) =
        super::build::ego_on_track(&track, t0).ok_or("pseudo-ego does not move")?;
    let span = (track.last_step() - t0) as f64 * sc.dt;
    cfg.timeout_s = cfg.timeout_s.min(span);
    let mut agents: Vec<Agent> = sc
        .dynamic_obstacles
        .iter()
        .filter(|o| o.id != ego.id)
        .map(|o| Agent::replay(Arc::new(o.clone()), t0))
        .collect();
    // A static obstacle replays as a track that holds its pose from t0 to the end.
    let end = track.last_step() + need_future;
    for s in &sc.static_obstacles {
        let hold = |k: i64| State {
            time_step: k,
            velocity: 0.0,
            acceleration: None,
            ..s.state
        };
        let obstacle = DynamicObstacle {
            id: s.id,
            kind: s.kind.clone(),
            length: s.length,
            width: s.width,
            initial: hold(t0.min(s.state.time_step)),
            trajectory: (t0.min(s.state.time_step) + 1..=end).map(hold).collect(),
        };
        agents.push(Agent::replay(Arc::new(obstacle), t0));
    }
    let lanes = loaded
        .map
        .locate(ego_state.pose.position(), ego_state.pose.yaw)
        .map(|lp| vec![lp.lane])
        .unwrap_or_default();
    let speed = (path.length() / span.max(sc.dt)).max(1.0);
    let world = World::new(
        cfg,
        loaded.map.clone(),
        Family::Recorded,
        idx,
        0,
        ego_state,
        agents,
        Route { lanes, path, speed },
        t0,
        Some(track),
    );
    if let Some(i) = world.colliding_agent() {
        return Err(format!(
            "the pseudo-ego overlaps obstacle {} at its first state",
            world.agents[i].id
        ));
    }
    if world.is_off_road(&world.ego_box()) {
        return Err("the pseudo-ego starts off the drivable area".into());
    }
    Ok(PseudoEgo {
        world,
        ego_obstacle: ego.id,
        notes,
    })
}
