//! The closed-loop world: the ego (kinematic bicycle + tracking controller) follows the chosen
//! plan, agents replay or react, and every planning step the episode is checked and scored.

pub mod agents;
pub mod controller;
pub mod episode;
pub mod export;
pub mod forecast;
pub mod give_way;
pub mod no_fault;
pub mod trace;
pub mod vehicle;

use std::collections::VecDeque;
use std::sync::Arc;

use diver_geom::{OrientedBox, P2, Polyline, Se2};

use crate::commonroad::DynamicObstacle;
use crate::map::RoadMap;
pub use agents::{Agent, Behaviour, Idm, Mobil, Obstacle};
pub use controller::{Controller, ControllerParams, Reference, pursuit_steer};
pub use episode::{EndReason, EpisodeStats, EpisodeSummary};
pub use export::ExportedEpisode;
pub use no_fault::{CollisionClass, Impossible};
pub use trace::{AgentState, TraceStep};
pub use vehicle::{BicycleParams, Control, VehicleState};

/// Timing and vehicle settings shared by all worlds.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WorldConfig {
    /// Simulation step (s).
    pub dt: f64,
    /// Planning period (s): one scene frame and one plan per period.
    pub plan_dt: f64,
    /// Waypoints per plan (spaced `plan_dt`): 6 × 0.5 s = 3 s by default.
    pub horizon: usize,
    pub timeout_s: f64,
    pub vehicle: BicycleParams,
    pub controller: ControllerParams,
}

impl Default for WorldConfig {
    fn default() -> Self {
        Self {
            dt: 0.1,
            plan_dt: 0.5,
            horizon: 6,
            timeout_s: 30.0,
            vehicle: BicycleParams::default(),
            controller: ControllerParams::default(),
        }
    }
}

impl WorldConfig {
    pub fn substeps(&self) -> usize {
        (self.plan_dt / self.dt).round().max(1.0) as usize
    }

    /// Simulation steps a plan spans (`horizon` waypoints `plan_dt` apart): a recorded world
    /// ends this long before its recording does, so that the logged future of a full plan
    /// exists.
    pub fn horizon_steps(&self) -> i64 {
        (self.horizon as f64 * self.plan_dt / self.dt).round() as i64
    }
}

/// The lane route the ego should follow to its goal.
#[derive(Debug, Clone)]
pub struct Route {
    pub lanes: Vec<usize>,
    /// Reference path to the goal (centerlines, with lane-change links).
    pub path: Polyline,
    /// Desired cruise speed (m/s).
    pub speed: f64,
}

/// Remaining route distance under which the goal counts as reached.
pub const GOAL_TOLERANCE_M: f64 = 5.0;

/// One world (an episode in progress).
#[derive(Debug, Clone)]
pub struct World {
    pub cfg: WorldConfig,
    pub map: Arc<RoadMap>,
    pub family: crate::scenarios::Family,
    /// Index of the map/scene file in the catalog.
    pub scene_index: usize,
    pub scene_name: String,
    pub seed: u64,
    pub episode_id: u64,
    pub ego: VehicleState,
    pub agents: Vec<Agent>,
    pub route: Route,
    pub t: f64,
    /// Recording time step (replayed agents index their tracks with it).
    pub step: i64,
    /// Recorded track of the pseudo-ego on NGSIM scenes (its future is the GT).
    pub recorded_ego: Option<Arc<DynamicObstacle>>,
    pub stats: EpisodeStats,
    pub controller: Controller,
    reference: Option<Reference>,
    route_s0: f64,
    /// Past ego poses, newest last.
    pub ego_history: VecDeque<Se2>,
    /// The last executed plan (world frame, positions at plan time + k·plan_dt, k = 1..T) and
    /// the time it was issued.
    pub executed_plan: Option<(f64, Vec<P2>)>,
    prev_accel: f64,
    pub planning_steps: u64,
    /// Every simulation step, when [`World::start_trace`] was called (export only).
    pub trace: Option<Vec<TraceStep>>,
    /// Set by the scenario builder when no placement had routes the bicycle can turn (the
    /// episode is then labelled impossible).
    pub undrivable_route: bool,
}

impl World {
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        cfg: WorldConfig,
        map: Arc<RoadMap>,
        family: crate::scenarios::Family,
        scene_index: usize,
        seed: u64,
        ego: VehicleState,
        agents: Vec<Agent>,
        route: Route,
        start_step: i64,
        recorded_ego: Option<Arc<DynamicObstacle>>,
    ) -> World {
        let route_s0 = route.path.project(ego.pose.position()).s;
        // A recorded world ends `horizon` before its recording (`EndReason::EndOfRecording`),
        // so no driver can cover the logged route's last stretch: its completion counts
        // against how far the logged vehicle itself got by then, as nuPlan's ego progress
        // counts against the logged expert's.
        let reachable_m = recorded_ego
            .as_ref()
            .and_then(|track| track.state_at(track.last_step() - cfg.horizon_steps()))
            .map(|end| (route.path.project(end.position).s - route_s0).max(1.0));
        let stats = EpisodeStats {
            route_length_m: (route.path.length() - route_s0).max(1.0),
            reachable_m,
            ..Default::default()
        };
        World {
            cfg,
            scene_name: map.name.clone(),
            map,
            family,
            scene_index,
            seed,
            episode_id: 0,
            ego,
            agents,
            route,
            t: 0.0,
            step: start_step,
            recorded_ego,
            stats,
            controller: Controller::new(cfg.controller),
            reference: None,
            route_s0,
            ego_history: VecDeque::new(),
            executed_plan: None,
            prev_accel: 0.0,
            planning_steps: 0,
            trace: None,
            undrivable_route: false,
        }
    }

    pub fn ego_box(&self) -> OrientedBox {
        self.ego.bbox(&self.cfg.vehicle)
    }

    /// Adopts a plan: `plan_ego` holds T ego-frame waypoints at `plan_dt`, 2·`plan_dt`, …
    pub fn set_plan(&mut self, plan_ego: &[P2]) {
        let pose = self.ego.pose;
        let world: Vec<P2> = plan_ego.iter().map(|p| pose.to_world(*p)).collect();
        let mut pts = vec![pose.position()];
        pts.extend(world.iter().copied());
        self.reference = Some(Reference::new(self.t, self.cfg.plan_dt, pts));
        self.executed_plan = Some((self.t, world));
    }

    /// All vehicles except agent `skip` (the ego first), as IDM sees them.
    fn obstacles(&self, skip: Option<usize>) -> Vec<Obstacle> {
        let ego = Obstacle {
            center: self.ego.pose.position(),
            speed: self.ego.speed,
            length: self.cfg.vehicle.length,
            width: self.cfg.vehicle.width,
        };
        std::iter::once(ego)
            .chain(
                self.agents
                    .iter()
                    .enumerate()
                    .filter(|(i, a)| a.active && Some(*i) != skip)
                    .map(|(_, a)| Obstacle {
                        center: a.pose.position(),
                        speed: a.speed,
                        length: a.length,
                        width: a.width,
                    }),
            )
            .collect()
    }

    /// Whether the ego box leaves the drivable area: its centre, or two or more corners, off the road.
    pub fn is_off_road(&self, b: &OrientedBox) -> bool {
        !self.map.is_drivable(b.center)
            || b.corners()
                .iter()
                .filter(|c| !self.map.is_drivable(**c))
                .count()
                >= 2
    }

    /// Index of an active agent whose box overlaps the ego's.
    pub fn colliding_agent(&self) -> Option<usize> {
        let eb = self.ego_box();
        self.agents
            .iter()
            .position(|a| a.active && a.bbox().overlaps(&eb))
    }

    /// Smallest box-to-box distance (m) from the ego to an active agent (∞ with none).
    pub fn nearest_agent_gap(&self) -> f64 {
        let eb = self.ego_box();
        self.agents
            .iter()
            .filter(|a| a.active)
            .map(|a| a.bbox().distance_to_box(&eb))
            .fold(f64::INFINITY, f64::min)
    }

    /// Arc length along the route of the ego's foot point (one projection of the pose).
    pub fn route_s(&self) -> f64 {
        self.route.path.project(self.ego.pose.position()).s
    }

    /// Route progress (m) of the current pose.
    pub fn route_progress(&self) -> f64 {
        self.route_s() - self.route_s0
    }

    /// Advances one planning period (`plan_dt`); returns why the episode ended, if it did.
    pub fn advance(&mut self) -> Option<EndReason> {
        if let Some(end) = self.stats.end {
            return Some(end);
        }
        self.planning_steps += 1;
        for _ in 0..self.cfg.substeps() {
            self.substep();
            if let Some(end) = self.check_end() {
                self.stats.end = Some(end);
                return Some(end);
            }
        }
        None
    }

    /// One simulation step: the ego tracks its plan (brakes without one), every agent moves.
    /// No end check: [`World::advance`] makes it, a forecast ([`forecast`]) runs through.
    fn substep(&mut self) {
        let dt = self.cfg.dt;
        self.ego_history.push_back(self.ego.pose);
        while self.ego_history.len() > agents::HISTORY_STEPS {
            self.ego_history.pop_front();
        }
        let u = match &self.reference {
            Some(r) => self
                .controller
                .control(&self.ego, r, self.t, &self.cfg.vehicle, dt),
            None => Control {
                accel: -self.cfg.vehicle.max_brake.min(4.0),
                steer: 0.0,
            },
        };
        self.ego.step(u, &self.cfg.vehicle, dt);
        let jerk = (self.ego.accel - self.prev_accel) / dt;
        self.prev_accel = self.ego.accel;
        let lat =
            self.ego.speed * self.ego.speed * (self.ego.steer.tan() / self.cfg.vehicle.wheelbase);
        self.stats.record_comfort(self.ego.accel, jerk, lat);
        self.step += 1;
        let ego = give_way::Mover {
            center: self.ego.pose.position(),
            heading: self.ego.pose.yaw,
            speed: self.ego.speed,
            length: self.cfg.vehicle.length,
            width: self.cfg.vehicle.width,
        };
        for i in 0..self.agents.len() {
            self.agents[i].push_history();
            let others = self.obstacles(Some(i));
            let map = self.map.clone();
            self.agents[i].step(&map, self.t, self.step, dt, &others, Some(&ego));
        }
        self.t += dt;
        self.stats.progress_m = self.stats.progress_m.max(self.route_progress());
        if self.trace.is_some() {
            let snap = self.snapshot();
            if let Some(tr) = &mut self.trace {
                tr.push(snap);
            }
        }
    }

    /// A copy of the world without its trace, for looking ahead (a traced episode's trace
    /// grows with every step and a forecast needs none of it).
    fn untraced_copy(&self) -> World {
        World {
            cfg: self.cfg,
            map: self.map.clone(),
            family: self.family,
            scene_index: self.scene_index,
            scene_name: self.scene_name.clone(),
            seed: self.seed,
            episode_id: self.episode_id,
            ego: self.ego,
            agents: self.agents.clone(),
            route: self.route.clone(),
            t: self.t,
            step: self.step,
            recorded_ego: self.recorded_ego.clone(),
            stats: self.stats.clone(),
            controller: self.controller.clone(),
            reference: self.reference.clone(),
            route_s0: self.route_s0,
            ego_history: self.ego_history.clone(),
            executed_plan: self.executed_plan.clone(),
            prev_accel: self.prev_accel,
            planning_steps: self.planning_steps,
            trace: None,
            undrivable_route: self.undrivable_route,
        }
    }

    fn check_end(&mut self) -> Option<EndReason> {
        if self.colliding_agent().is_some() {
            self.stats.collisions += 1;
            return Some(EndReason::Collision);
        }
        if self.is_off_road(&self.ego_box()) {
            self.stats.offroad += 1;
            return Some(EndReason::OffRoad);
        }
        if self.stats.route_length_m - self.stats.progress_m < GOAL_TOLERANCE_M {
            return Some(EndReason::GoalReached);
        }
        if let Some(track) = &self.recorded_ego
            && self.step + self.cfg.horizon_steps() > track.last_step()
        {
            return Some(EndReason::EndOfRecording);
        }
        if self.t >= self.cfg.timeout_s - 1e-9 {
            return Some(EndReason::Timeout);
        }
        None
    }

    /// The episode summary for the `episode` topic.
    pub fn summary(&self, world: usize, driver: &str) -> EpisodeSummary {
        let s = &self.stats;
        EpisodeSummary {
            episode_id: self.episode_id,
            world,
            family: self.family.name().to_string(),
            scene: self.scene_name.clone(),
            seed: self.seed,
            driver: driver.to_string(),
            end: s.end.unwrap_or(EndReason::Timeout),
            duration_s: self.t,
            route_completion: if s.end == Some(EndReason::GoalReached) {
                1.0
            } else {
                s.route_completion()
            },
            progress_m: s.progress_m,
            collisions: s.collisions,
            offroad: s.offroad,
            comfort: s.comfort(),
            driving_score: s.driving_score(),
            success: s.success(),
            impossible: no_fault::impossible(self),
            collision: no_fault::collision_class(self),
        }
    }

    /// Predicted agent boxes at `dt`, 2dt, … (n steps), one Vec per active agent.
    pub fn agent_predictions(&self, dt: f64, n: usize) -> Vec<Vec<OrientedBox>> {
        self.agents
            .iter()
            .filter(|a| a.active)
            .map(|a| {
                a.predict(self.step, self.cfg.dt, dt, n)
                    .iter()
                    .map(|p| OrientedBox::from_pose(p, a.length, a.width, 0.0))
                    .collect()
            })
            .collect()
    }
}
