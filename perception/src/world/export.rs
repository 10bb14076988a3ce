//! A finished, traced episode as a CommonRoad scenario: the map lanelets the world used, every
//! agent as it actually moved (one obstacle per stretch of presence), and the ego's driven
//! trajectory as the last obstacle. Time step 0 is the episode's first state.

use std::collections::HashSet;

use crate::commonroad::Scenario;
use crate::commonroad::export::{ExportObstacle, scenario_xml};

use super::World;

/// The file and the ego's obstacle id in it.
#[derive(Debug, Clone)]
pub struct ExportedEpisode {
    pub xml: String,
    pub ego_id: i64,
    /// Time steps written (trace length).
    pub steps: usize,
}

impl World {
    /// The traced episode as CommonRoad XML; `None` without a trace ([`World::start_trace`]).
    pub fn export_commonroad(
        &self,
        scenario: &Scenario,
        benchmark_id: &str,
    ) -> Option<ExportedEpisode> {
        let trace = self.trace.as_ref()?;
        let used: HashSet<i64> = self.map.lanes.iter().map(|l| l.id).collect();
        let lanelets: Vec<_> = scenario
            .lanelets
            .iter()
            .filter(|l| used.contains(&l.id))
            .collect();
        let mut obstacles = Vec::new();
        for (i, a) in self.agents.iter().enumerate() {
            let mut run: Option<ExportObstacle> = None;
            for (k, st) in trace.iter().enumerate() {
                match st.agents.get(i).copied().flatten() {
                    Some(s) => run
                        .get_or_insert_with(|| ExportObstacle {
                            kind: a.kind.clone(),
                            length: a.length,
                            width: a.width,
                            first_step: k as i64,
                            states: Vec::new(),
                        })
                        .states
                        .push((s.pose, s.speed)),
                    None => obstacles.extend(run.take()),
                }
            }
            obstacles.extend(run);
        }
        obstacles.push(ExportObstacle {
            kind: "car".into(),
            length: self.cfg.vehicle.length,
            width: self.cfg.vehicle.width,
            first_step: 0,
            states: trace.iter().map(|s| (s.ego, s.ego_speed)).collect(),
        });
        let dt = self.cfg.dt;
        let out = scenario_xml(benchmark_id, dt, &lanelets, &obstacles);
        Some(ExportedEpisode {
            xml: out.xml,
            ego_id: out.obstacle_ids.last().copied().unwrap_or(0),
            steps: trace.len(),
        })
    }
}
