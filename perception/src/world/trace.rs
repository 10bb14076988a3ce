//! An opt-in record of every simulation step of an episode (ego and agents as they actually
//! moved), so an episode can be exported and re-checked by tools diver did not write
//! (`diver eval --export`). Off by default: the planning loop never pays for it.

use diver_geom::Se2;

/// One agent at one simulation step (absent while the agent is not in the world).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AgentState {
    pub pose: Se2,
    pub speed: f64,
}

/// The world after one simulation step: the state that step's collision and off-road checks saw.
#[derive(Debug, Clone, PartialEq)]
pub struct TraceStep {
    /// Recording time step (`World::step`).
    pub step: i64,
    pub ego: Se2,
    pub ego_speed: f64,
    /// Indexed like `World::agents`; `None` where the agent was inactive.
    pub agents: Vec<Option<AgentState>>,
}

impl super::World {
    /// The current state as a trace step.
    pub fn snapshot(&self) -> TraceStep {
        TraceStep {
            step: self.step,
            ego: self.ego.pose,
            ego_speed: self.ego.speed,
            agents: self
                .agents
                .iter()
                .map(|a| {
                    a.active.then_some(AgentState {
                        pose: a.pose,
                        speed: a.speed,
                    })
                })
                .collect(),
        }
    }

    /// Starts recording every simulation step (the current state is the first entry).
    pub fn start_trace(&mut self) {
        self.trace = Some(vec![self.snapshot()]);
    }
}
