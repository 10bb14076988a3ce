//! Which recorded vehicle each open-loop mode meets, and whether the ego is at fault, in
//! nuPlan's collision classes ([`diver_geom::contact`]).
//!
//! The open-loop metric replays logs: a mode slower than the log is run into by the logged
//! follower, one that stops is run into while standing. `mode_collision_free` counts those
//! against the mode; the at-fault share counts only the contacts the ego causes, as nuPlan and
//! NAVSIM do, so a report can say which end of the speed range a checkpoint's collisions come
//! from.

use diver_geom::contact::{self, Contact, Mover};
use diver_geom::{OrientedBox, P2, Se2};
use diver_perception::map::RoadMap;

/// A recorded vehicle at one waypoint time (ego frame at t0).
#[derive(Debug, Clone, Copy)]
pub struct RecordedBox {
    /// Index of the vehicle in the world, so a contact is counted once per vehicle.
    pub agent: usize,
    pub bbox: OrientedBox,
    /// Its logged speed (m/s).
    pub speed: f64,
}

/// What one mode meets over the horizon.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ModeContacts {
    /// The class of its earliest contact (`None`: collision-free).
    pub first: Option<Contact>,
    /// Whether any vehicle's first contact with it is the ego's fault.
    pub at_fault: bool,
}

/// Classifies every vehicle's first contact with `mode` (T ego-frame waypoints at `dt`, 2`dt`,
/// …, and their evaluation boxes, `metrics::ego_boxes(mode)`); `agents[k]` are the recorded boxes at waypoint k; `pose` is the ego frame in the world,
/// for the lane tests on `map`.
pub fn mode_contacts(
    mode: &[P2],
    boxes: &[OrientedBox],
    agents: &[Vec<RecordedBox>],
    dt: f64,
    pose: &Se2,
    map: &RoadMap,
) -> ModeContacts {
    let mut met: Vec<usize> = Vec::new();
    let mut out = ModeContacts {
        first: None,
        at_fault: false,
    };
    let mut prev = P2::origin();
    for ((p, eb), step) in mode.iter().zip(boxes).zip(agents) {
        let speed = (p - prev).norm() / dt;
        prev = *p;
        let ego = Mover {
            bbox: *eb,
            reference: *p,
            speed,
        };
        for a in step {
            if met.contains(&a.agent) || !eb.overlaps(&a.bbox) {
                continue;
            }
            met.push(a.agent);
            let other = Mover {
                bbox: a.bbox,
                reference: a.bbox.center,
                speed: a.speed,
            };
            let kind = contact::classify(&ego, &other);
            let corners = eb.corners().map(|c| pose.to_world(c));
            out.first.get_or_insert(kind);
            out.at_fault |= kind.at_fault(map.lane_violation(&corners));
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use diver_geom::metrics::ego_boxes;
    use diver_perception::map::synthetic::straight_road;

    fn contacts(m: &[P2], a: &[Vec<RecordedBox>], pose: &Se2, map: &RoadMap) -> ModeContacts {
        mode_contacts(m, &ego_boxes(m), a, 0.5, pose, map)
    }

    /// Ego at the origin of a 3-lane road's middle lane (y = 3.5 in the world), facing +x.
    fn setup() -> (RoadMap, Se2) {
        let map = RoadMap::from_scenario(&straight_road(3, 300.0, 3.5, 3))
            .unwrap_or_else(|e| panic!("{e}"));
        (map, Se2::new(50.0, 3.5, 0.0))
    }

    /// A mode at constant `speed` (m/s) along y = `lat`, six waypoints at 0.5 s.
    fn mode(speed: f64, lat: f64) -> Vec<P2> {
        (1..=6)
            .map(|k| P2::new(speed * 0.5 * k as f64, lat))
            .collect()
    }

    /// A car at `x0 + speed·t` along y = `lat` at the mode's waypoint times.
    fn car(agent: usize, x0: f64, lat: f64, speed: f64) -> Vec<RecordedBox> {
        (1..=6)
            .map(|k| RecordedBox {
                agent,
                bbox: OrientedBox::new(P2::new(x0 + speed * 0.5 * k as f64, lat), 0.0, 4.5, 1.9),
                speed,
            })
            .collect()
    }

    fn steps(cars: &[Vec<RecordedBox>]) -> Vec<Vec<RecordedBox>> {
        (0..6)
            .map(|k| cars.iter().map(|c| c[k]).collect())
            .collect()
    }

    #[test]
    fn a_slow_mode_is_run_into_and_a_fast_one_runs_into_the_leader() {
        let (map, pose) = setup();
        let follower = car(0, -9.0, 0.0, 10.0);
        let leader = car(1, 14.0, 0.0, 10.0);
        let agents = steps(&[follower, leader]);
        // At the log's speed the mode meets neither.
        let logged = contacts(&mode(10.0, 0.0), &agents, &pose, &map);
        assert_eq!(logged.first, None);
        assert!(!logged.at_fault);
        // Far slower: the follower runs into it from behind, not the ego's fault.
        let slow = contacts(&mode(2.0, 0.0), &agents, &pose, &map);
        assert_eq!(slow.first, Some(Contact::Rear));
        assert!(!slow.at_fault);
        // Far faster: into the leader's back.
        let fast = contacts(&mode(18.0, 0.0), &agents, &pose, &map);
        assert_eq!(fast.first, Some(Contact::Front));
        assert!(fast.at_fault);
    }

    #[test]
    fn a_side_contact_is_the_egos_fault_only_across_lanes() {
        let (map, _) = setup();
        // A car level with the ego, 1.6 m to its left, both at 10 m/s: with the ego 0.5 m left
        // of its lane's centre the contact is inside its lane; 1.25 m left, its box lies across
        // the marking.
        let beside = steps(&[car(0, 0.0, 1.6, 10.0)]);
        let in_lane = Se2::new(50.0, 3.5 + 0.5, 0.0);
        let c = contacts(&mode(10.0, 0.0), &beside, &in_lane, &map);
        assert_eq!(c.first, Some(Contact::Lateral));
        assert!(!c.at_fault);
        let across = Se2::new(50.0, 3.5 + 1.25, 0.0);
        let c = contacts(&mode(10.0, 0.0), &beside, &across, &map);
        assert_eq!(c.first, Some(Contact::Lateral));
        assert!(c.at_fault);
    }
}
