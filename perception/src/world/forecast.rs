//! The world's own forecast of its agents over one plan horizon: a copy of the world run
//! ahead, the ego tracking the plan it last adopted. Replayed agents then follow their log
//! exactly (what `diver eval`'s open-loop collision check replays), reactive ones do what
//! their IDM / MOBIL / give-way / braking rules do when the ego keeps to that plan.
//!
//! The rewards use it in place of a constant-velocity extrapolation of the detections
//! (issue #12): r_safe and r_NC scored against straight lines punish modes for agents that
//! will have turned, braked or given way, and miss the ones that will cut in.

use diver_geom::Se2;

use super::World;

/// One agent's forecast: where it is now and at `plan_dt`, 2·`plan_dt`, … (`None` while it
/// is not in the world, e.g. a replayed track that ends or has not begun).
#[derive(Debug, Clone, PartialEq)]
pub struct AgentForecast {
    /// Index into `World::agents`.
    pub index: usize,
    pub length: f64,
    pub width: f64,
    pub poses: Vec<Option<Se2>>,
}

impl AgentForecast {
    /// Smallest distance (m) from `p` to the agent over the forecast.
    fn nearest_approach(&self, p: diver_geom::P2) -> f64 {
        self.poses
            .iter()
            .flatten()
            .map(|q| (q.position() - p).norm())
            .fold(f64::INFINITY, f64::min)
    }
}

/// The forecast (now, then `periods` planning periods) of every agent that is in the world
/// at any of those times, nearest to the ego first (nearest over the horizon: an agent about
/// to appear next to the ego ranks by where it will be), at most `limit`.
pub fn agent_forecast(world: &World, periods: usize, limit: usize) -> Vec<AgentForecast> {
    let mut ahead = world.untraced_copy();
    let mut out: Vec<AgentForecast> = world
        .agents
        .iter()
        .enumerate()
        .map(|(index, a)| AgentForecast {
            index,
            length: a.length,
            width: a.width,
            poses: {
                let mut v = Vec::with_capacity(periods + 1);
                v.push(a.active.then_some(a.pose));
                v
            },
        })
        .collect();
    for _ in 0..periods {
        for _ in 0..ahead.cfg.substeps() {
            ahead.substep();
        }
        for (f, a) in out.iter_mut().zip(&ahead.agents) {
            f.poses.push(a.active.then_some(a.pose));
        }
    }
    let ego = world.ego.pose.position();
    let mut ranked: Vec<(f64, AgentForecast)> = out
        .into_iter()
        .map(|f| (f.nearest_approach(ego), f))
        .filter(|(d, _)| d.is_finite())
        .collect();
    ranked.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.index.cmp(&b.1.index)));
    ranked.truncate(limit);
    ranked.into_iter().map(|(_, f)| f).collect()
}
