//! Who ran into whom: nuPlan's collision classes (`no_ego_at_fault_collisions`), which NAVSIM's
//! PDM score uses for its no-at-fault-collision term.
//!
//! Against log replay the other vehicles do not react, so a plan slower than the log is run
//! into from behind by the logged follower, and a plan that stops is run into while standing.
//! Counting those as the plan's collisions punishes caution as much as recklessness; nuPlan and
//! NAVSIM count only the contacts the ego causes. The classes, in nuPlan's order of precedence:
//!
//! 1. the ego stands (speed ≤ [`STOPPED_SPEED`]): [`Contact::StoppedEgo`], not at fault;
//! 2. the other vehicle stands: [`Contact::StoppedAgent`], at fault;
//! 3. the other vehicle's centre is behind the ego (more than [`BEHIND_ANGLE_DEG`] from the
//!    ego's heading, seen from its reference point): [`Contact::Rear`], not at fault;
//! 4. the ego's front bumper (the segment between its front corners) touches the other box:
//!    [`Contact::Front`], at fault;
//! 5. otherwise [`Contact::Lateral`], at fault only where the ego straddles lanes or has left
//!    the drivable area (the caller knows the map and says which).

use crate::{OrientedBox, P2};

/// At or below this speed (m/s) a vehicle counts as standing (nuPlan's 5e-2).
pub const STOPPED_SPEED: f64 = 0.05;
/// An agent whose centre lies more than this angle (degrees) from the ego's heading, seen from
/// the ego's reference point, is behind it (nuPlan's `is_agent_behind`, 150°).
pub const BEHIND_ANGLE_DEG: f64 = 150.0;

/// How a contact between the ego and another vehicle came about.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Contact {
    StoppedEgo,
    StoppedAgent,
    Rear,
    Front,
    Lateral,
}

impl Contact {
    /// Every class, in the order reports list them.
    pub const ALL: [Contact; 5] = [
        Contact::StoppedEgo,
        Contact::StoppedAgent,
        Contact::Rear,
        Contact::Front,
        Contact::Lateral,
    ];

    /// Whether the ego caused the contact; `lane_violation` = the ego straddled lanes or was off
    /// the drivable area when it happened (decides a lateral contact).
    pub fn at_fault(self, lane_violation: bool) -> bool {
        match self {
            Contact::StoppedEgo | Contact::Rear => false,
            Contact::StoppedAgent | Contact::Front => true,
            Contact::Lateral => lane_violation,
        }
    }

    /// Position in [`Contact::ALL`], for tallies.
    pub fn index(self) -> usize {
        self as usize
    }

    pub fn name(self) -> &'static str {
        match self {
            Contact::StoppedEgo => "stopped_ego",
            Contact::StoppedAgent => "stopped_agent",
            Contact::Rear => "rear",
            Contact::Front => "front",
            Contact::Lateral => "lateral",
        }
    }
}

/// A vehicle at one instant: its box, the point its heading is measured from and its speed.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Mover {
    pub bbox: OrientedBox,
    /// The reference point (rear axle or trajectory point) the "behind" angle is seen from.
    pub reference: P2,
    pub speed: f64,
}

/// Classifies a contact between the ego and `agent` (their boxes are taken to overlap).
pub fn classify(ego: &Mover, agent: &Mover) -> Contact {
    if ego.speed <= STOPPED_SPEED {
        return Contact::StoppedEgo;
    }
    if agent.speed <= STOPPED_SPEED {
        return Contact::StoppedAgent;
    }
    if is_behind(ego, agent.bbox.center) {
        return Contact::Rear;
    }
    let c = ego.bbox.corners();
    // Corners run counter-clockwise from front-left, so 0 and 3 span the front bumper.
    if agent.bbox.intersects_segment(c[0], c[3]) {
        Contact::Front
    } else {
        Contact::Lateral
    }
}

/// Whether `p` lies more than [`BEHIND_ANGLE_DEG`] from the ego's heading; a point on the
/// reference itself is taken as ahead (nuPlan's arccos is undefined there).
fn is_behind(ego: &Mover, p: P2) -> bool {
    let d = p - ego.reference;
    let n = d.norm();
    if n < 1e-9 {
        return false;
    }
    let (s, c) = ego.bbox.yaw.sin_cos();
    let cos = (d.x * c + d.y * s) / n;
    cos.clamp(-1.0, 1.0).acos() > BEHIND_ANGLE_DEG.to_radians()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A 4 × 2 m vehicle whose reference point is its centre.
    fn car(x: f64, y: f64, yaw: f64, speed: f64) -> Mover {
        let bbox = OrientedBox::new(P2::new(x, y), yaw, 4.0, 2.0);
        Mover {
            bbox,
            reference: bbox.center,
            speed,
        }
    }

    #[test]
    fn nuplan_precedence_and_fault() {
        let ego = car(0.0, 0.0, 0.0, 5.0);
        // Into the back of a moving leader: the ego's bumper touches it.
        let leader = car(3.9, 0.0, 0.0, 3.0);
        assert_eq!(classify(&ego, &leader), Contact::Front);
        // A follower running into the ego.
        let follower = car(-3.9, 0.2, 0.0, 8.0);
        assert_eq!(classify(&ego, &follower), Contact::Rear);
        // Side by side, one drifting into the other.
        let beside = car(-0.5, 1.9, 0.0, 5.0);
        assert_eq!(classify(&ego, &beside), Contact::Lateral);
        // A standing ego is never at fault, whoever moves; a standing agent always is the ego's.
        assert_eq!(
            classify(&car(0.0, 0.0, 0.0, 0.0), &leader),
            Contact::StoppedEgo
        );
        assert_eq!(
            classify(&ego, &car(3.9, 0.0, 0.0, 0.0)),
            Contact::StoppedAgent
        );
        assert!(Contact::Front.at_fault(false));
        assert!(Contact::StoppedAgent.at_fault(false));
        assert!(!Contact::Rear.at_fault(true));
        assert!(!Contact::StoppedEgo.at_fault(true));
        assert!(!Contact::Lateral.at_fault(false));
        assert!(Contact::Lateral.at_fault(true));
        for (i, c) in Contact::ALL.iter().enumerate() {
            assert_eq!(c.index(), i, "{}", c.name());
        }
    }

    #[test]
    fn behind_is_measured_from_the_reference_along_the_heading() {
        // Facing +y: a vehicle at −y is behind, one at +x beside.
        let ego = car(0.0, 0.0, std::f64::consts::FRAC_PI_2, 5.0);
        assert!(is_behind(&ego, P2::new(0.3, -4.0)));
        assert!(!is_behind(&ego, P2::new(2.0, 0.0)));
        // 149° is not behind, 151° is.
        let at = |deg: f64| {
            let a = (90.0 + deg).to_radians();
            P2::new(a.cos(), a.sin()) * 5.0
        };
        assert!(!is_behind(&ego, at(149.0)));
        assert!(is_behind(&ego, at(151.0)));
    }

    #[test]
    fn a_crossing_vehicle_hit_with_the_bumper_is_the_egos_fault() {
        let ego = car(0.0, 0.0, 0.0, 10.0);
        let crossing = car(2.5, 0.0, std::f64::consts::FRAC_PI_2, 6.0);
        assert_eq!(classify(&ego, &crossing), Contact::Front);
        // The same vehicle crossing into the ego's flank from the side.
        let into_flank = car(-0.5, 1.9, -std::f64::consts::FRAC_PI_2, 6.0);
        assert_eq!(classify(&ego, &into_flank), Contact::Lateral);
    }
}
