//! Whether an episode's routes can be driven at all. A lane sequence from the graph can double
//! back (a successor link drawn the wrong way, a back chain through a lane of the opposite
//! direction): the ego is then asked to turn on the spot, and a reactive agent on such a path
//! comes head-on at a waiting ego. Such a build is an impossible episode, so it is refused and
//! the builder draws another placement instead of counting a failure no driver could avoid.

use diver_geom::Polyline;

use crate::world::{Behaviour, World};

/// Sample spacing (m) and half window (m) of the curvature estimate.
const STEP: f64 = 0.5;
const HALF_WINDOW: f64 = 1.5;
/// Allowance over the bicycle's tightest curvature: centerlines are polylines, so the windowed
/// estimate of a curve the vehicle can follow reads somewhat above its true curvature.
const SLACK: f64 = 1.3;

/// Largest |curvature| (1/m) of `path` between arc lengths `from` and its end.
pub fn max_curvature(path: &Polyline, from: f64) -> f64 {
    let n = ((path.length() - from) / STEP).max(0.0) as usize;
    (0..=n)
        .map(|i| path.curvature_at(from + i as f64 * STEP, HALF_WINDOW).abs())
        .fold(0.0, f64::max)
}

/// The ego's route (from its start) and every reactive agent's path stay within what the
/// bicycle can turn.
pub fn routes_drivable(w: &World) -> bool {
    let vp = &w.cfg.vehicle;
    let limit = SLACK * vp.max_steer.tan() / vp.wheelbase;
    let ego_s = w.route.path.project(w.ego.pose.position()).s;
    if w.recorded_ego.is_none() && max_curvature(&w.route.path, ego_s) > limit {
        return false;
    }
    w.agents.iter().all(|a| match &a.behaviour {
        Behaviour::Reactive { path, s, .. } => max_curvature(path, *s) <= limit,
        Behaviour::Replay { .. } => true,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use diver_geom::P2;

    #[test]
    fn a_u_turn_is_over_the_limit_and_a_wide_arc_is_not() {
        let arc = |r: f64, sweep: f64| {
            Polyline::new((0..=60).map(|i| {
                let a = sweep * i as f64 / 60.0;
                P2::new(r * a.sin(), r * (1.0 - a.cos()))
            }))
            .unwrap_or_else(|| unreachable!())
        };
        let limit = SLACK * 0.6f64.tan() / 2.8;
        assert!(max_curvature(&arc(20.0, 1.5), 0.0) < limit);
        let back = Polyline::new([P2::new(0.0, 0.0), P2::new(20.0, 0.0), P2::new(0.0, 0.5)])
            .unwrap_or_else(|| unreachable!());
        assert!(max_curvature(&back, 0.0) > limit);
    }
}
