//! Reactive agents give way to the ego where their paths cross or merge.
//!
//! IDM alone only sees a vehicle once its centre is inside the agent's lane corridor
//! ([`super::agents::leader_follower`]), so a crossing or merging agent drove on into an ego that
//! was already in the conflict zone, or was stopped with its nose in the agent's lane: the
//! expert's own diagnosis (`perception/examples/expert_diag.rs`) found most of its merging and
//! give-way collisions were agents at 5–10 m/s hitting an ego at 0–3 m/s from the side. Traffic
//! simulators handle this with a junction model (SUMO's right-of-way at internal junctions,
//! nuPlan's IDM agents that stop for occupied paths); here the rule is first come, first served:
//! the ego's box, extrapolated at constant velocity for [`HORIZON_S`], is checked against the
//! agent's path ahead, and when the ego reaches a point of that path before the agent does, the
//! agent treats that point as a stopped vehicle. An agent that could not stop there at
//! [`MAX_YIELD_DECEL`] goes on (it is committed; the ego has to wait), so no agent brakes
//! harder than a real driver would to give way, and the one that arrives first is never asked
//! to wait for the other (no mutual deadlock).

use diver_geom::{P2, Polyline};

/// How far ahead (s) the ego's motion is extrapolated.
pub const HORIZON_S: f64 = 4.0;
/// Extrapolation step (s).
const STEP_S: f64 = 0.25;
/// The strongest braking (m/s²) an agent accepts to give way.
pub const MAX_YIELD_DECEL: f64 = 6.0;
/// Look-ahead along the agent's path (m).
const LOOK_AHEAD_M: f64 = 60.0;

/// The vehicle an agent gives way to, with its heading (a crossing vehicle's footprint across
/// a lane is its length, not its width).
#[derive(Debug, Clone, Copy)]
pub struct Mover {
    pub center: P2,
    pub heading: f64,
    pub speed: f64,
    pub length: f64,
    pub width: f64,
}

/// The virtual lead `(bumper gap m, speed m/s)` the agent follows to give way to `ego`, if the
/// ego reaches the agent's path ahead before the agent does and the agent can still slow down
/// for it: the point where the ego's box enters the path, moving at the ego's speed along the
/// path (≈ 0 for a crossing ego, ≈ its speed for a merging one). An ego already inside the
/// corridor is IDM's ordinary leader and gives `None`.
///
/// `s` is the agent's arc length, `own_len` its length, `speed` its speed, `half_width` the
/// half-width of its corridor.
pub fn yield_gap(
    path: &Polyline,
    s: f64,
    own_len: f64,
    speed: f64,
    half_width: f64,
    ego: &Mover,
) -> Option<(f64, f64)> {
    let (dx, dy) = (ego.heading.cos(), ego.heading.sin());
    let steps = (HORIZON_S / STEP_S).round() as usize;
    for k in 0..=steps {
        let tau = k as f64 * STEP_S;
        let c = P2::new(
            ego.center.x + dx * ego.speed * tau,
            ego.center.y + dy * ego.speed * tau,
        );
        let pr = path.project(c);
        let ds = pr.s - s;
        if ds <= 0.0 || ds > LOOK_AHEAD_M {
            continue;
        }
        // The ego box's extent across and along the agent's path at that point.
        let rel = diver_geom::wrap_angle(ego.heading - path.heading_at(pr.s));
        let (sin, cos) = (rel.sin().abs(), rel.cos().abs());
        let across = 0.5 * (ego.length * sin + ego.width * cos);
        let along = 0.5 * (ego.length * cos + ego.width * sin);
        if pr.distance > half_width + across {
            continue;
        }
        if k == 0 && pr.distance <= half_width + 0.5 * ego.width {
            // Centre already in the corridor: IDM's ordinary leader.
            return None;
        }
        let gap = ds - 0.5 * own_len - along;
        // Who gets there first: the agent's front reaches the ego's footprint at `t_agent`.
        let t_agent = gap.max(0.0) / speed.max(0.1);
        if tau > t_agent || gap <= 0.0 {
            // The agent is there first, or already at the point: it goes on.
            return None;
        }
        let lead_speed = (ego.speed * rel.cos()).max(0.0);
        let needed = (speed * speed - lead_speed * lead_speed).max(0.0) / (2.0 * gap);
        return (needed <= MAX_YIELD_DECEL).then_some((gap, lead_speed));
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;

    fn road() -> Polyline {
        Polyline::new([P2::new(0.0, 0.0), P2::new(200.0, 0.0)]).unwrap_or_else(|| unreachable!())
    }

    fn ego(x: f64, y: f64, heading: f64, speed: f64) -> Mover {
        Mover {
            center: P2::new(x, y),
            heading,
            speed,
            length: 4.5,
            width: 1.9,
        }
    }

    #[test]
    fn stops_for_an_ego_already_in_its_lane_ahead_across_it() {
        // Ego stopped across the agent's lane 30 m ahead, centre 2.5 m off the centreline (its
        // nose in the lane): IDM's corridor misses it, the give-way rule does not.
        let g = yield_gap(&road(), 10.0, 4.5, 8.0, 1.2, &ego(40.0, 2.5, 1.57, 0.0));
        let (g, v) = g.unwrap_or_else(|| panic!("no yield"));
        assert!((g - (30.0 - 2.25 - 0.95)).abs() < 0.05, "{g}");
        assert_eq!(v, 0.0);
    }

    #[test]
    fn yields_to_a_crossing_ego_that_arrives_first_only() {
        // Ego 6 m from the crossing at 6 m/s (there in 1 s); the agent is 40 m away at 8 m/s.
        let first = ego(50.0, -6.0, std::f64::consts::FRAC_PI_2, 6.0);
        assert!(yield_gap(&road(), 10.0, 4.5, 8.0, 1.2, &first).is_some());
        // Agent 8 m from the crossing: it is there first and goes on.
        assert!(yield_gap(&road(), 42.0, 4.5, 8.0, 1.2, &first).is_none());
    }

    #[test]
    fn follows_a_merging_ego_at_its_speed_and_leaves_a_lead_to_idm() {
        // Ego 2.6 m to the side, converging at 0.1 rad, 5 m ahead: it enters the lane ahead.
        let merging = ego(20.0, 2.6, -0.1, 8.0);
        let (gap, v) =
            yield_gap(&road(), 10.0, 4.5, 8.0, 1.2, &merging).unwrap_or_else(|| panic!("no yield"));
        assert!(
            gap > 0.0 && (v - 8.0 * 0.1f64.cos()).abs() < 1e-9,
            "{gap} {v}"
        );
        let lead = ego(30.0, 0.2, 0.0, 8.0);
        assert!(yield_gap(&road(), 10.0, 4.5, 8.0, 1.2, &lead).is_none());
    }

    #[test]
    fn ignores_an_ego_in_the_next_lane_and_one_behind() {
        let beside = ego(30.0, 3.5, 0.0, 8.0);
        assert!(yield_gap(&road(), 10.0, 4.5, 8.0, 1.2, &beside).is_none());
        let behind = ego(2.0, 0.0, 0.0, 12.0);
        assert!(yield_gap(&road(), 10.0, 4.5, 8.0, 1.2, &behind).is_none());
    }

    #[test]
    fn a_committed_agent_does_not_brake_beyond_its_limit() {
        // 14 m/s, 9 m to the conflict: stopping needs > 10 m/s², so it goes on.
        let close = ego(21.0, 2.0, 1.57, 0.0);
        assert!(yield_gap(&road(), 10.0, 4.5, 14.0, 1.2, &close).is_none());
    }
}
