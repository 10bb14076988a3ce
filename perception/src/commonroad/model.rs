//! What a CommonRoad scenario holds, as read from XML (world frame, metres, radians, steps).

use std::path::PathBuf;

use diver_geom::P2;

#[derive(Debug, Clone)]
pub struct Scenario {
    pub file: PathBuf,
    pub benchmark_id: String,
    /// Seconds per time step.
    pub dt: f64,
    pub tags: Vec<String>,
    pub lanelets: Vec<Lanelet>,
    pub dynamic_obstacles: Vec<DynamicObstacle>,
    pub static_obstacles: Vec<StaticObstacle>,
    pub planning_problems: Vec<PlanningProblem>,
    /// What the reader skipped or approximated, one line each naming the element (shapes other
    /// than rectangles, obstacles it cannot use, elements diver does not model).
    pub ignored: Vec<String>,
}

/// A lanelet: both bounds run in the driving direction.
#[derive(Debug, Clone)]
pub struct Lanelet {
    pub id: i64,
    pub left: Bound,
    pub right: Bound,
    pub predecessors: Vec<i64>,
    pub successors: Vec<i64>,
    pub adjacent_left: Option<Adjacency>,
    pub adjacent_right: Option<Adjacency>,
    pub types: Vec<String>,
}

#[derive(Debug, Clone)]
pub struct Bound {
    pub points: Vec<P2>,
    pub marking: Option<String>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Adjacency {
    pub id: i64,
    pub same_direction: bool,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct State {
    pub time_step: i64,
    pub position: P2,
    pub orientation: f64,
    pub velocity: f64,
    pub acceleration: Option<f64>,
}

#[derive(Debug, Clone)]
pub struct DynamicObstacle {
    pub id: i64,
    /// CommonRoad obstacle type (car, truck, bus, bicycle, pedestrian, …).
    pub kind: String,
    pub length: f64,
    pub width: f64,
    pub initial: State,
    /// Recorded states after the initial one, consecutive time steps (empty for `_S-` files).
    pub trajectory: Vec<State>,
}

impl DynamicObstacle {
    /// The recorded state at `step`, if the obstacle exists then.
    pub fn state_at(&self, step: i64) -> Option<State> {
        if step == self.initial.time_step {
            return Some(self.initial);
        }
        let first = self.trajectory.first()?.time_step;
        let i = usize::try_from(step - first).ok()?;
        self.trajectory.get(i).copied()
    }

    /// Last time step with a recorded state.
    pub fn last_step(&self) -> i64 {
        self.trajectory
            .last()
            .map_or(self.initial.time_step, |s| s.time_step)
    }
}

#[derive(Debug, Clone)]
pub struct StaticObstacle {
    pub id: i64,
    pub kind: String,
    pub length: f64,
    pub width: f64,
    pub state: State,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Interval {
    pub lo: f64,
    pub hi: f64,
}

impl Interval {
    pub fn mid(&self) -> f64 {
        0.5 * (self.lo + self.hi)
    }
}

#[derive(Debug, Clone)]
pub enum GoalPosition {
    Rectangle {
        center: P2,
        length: f64,
        width: f64,
        orientation: f64,
    },
    Lanelets(Vec<i64>),
    Polygon(Vec<P2>),
    Circle {
        center: P2,
        radius: f64,
    },
}

#[derive(Debug, Clone)]
pub struct GoalState {
    pub position: Option<GoalPosition>,
    pub time: Interval,
    pub velocity: Option<Interval>,
    pub orientation: Option<Interval>,
}

#[derive(Debug, Clone)]
pub struct PlanningProblem {
    pub id: i64,
    pub initial: State,
    pub goals: Vec<GoalState>,
}
