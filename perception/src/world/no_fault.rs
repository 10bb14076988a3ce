//! Episodes whose failure no driver could have avoided, labelled instead of counted as the
//! driver's failure: the ego driven into from behind, or the time limit reached while queued
//! behind another vehicle (a lead that stopped for good on a road with no free lane, or one
//! slower than the route's length allows in the time limit). Success rates are reported over
//! all episodes and over the episodes where success was possible.

use diver_geom::contact::{self, Contact, Mover};
use serde::Serialize;

use super::{EndReason, World};

/// Why success was not possible.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Impossible {
    /// The colliding vehicle came from behind (its centre behind the ego's rear bumper).
    RearEnded,
    /// No placement of this seed had routes within the bicycle's curvature (a lane sequence
    /// that doubles back); any ending but the goal is then not the driver's failure.
    UndrivableRoute,
    /// Time-out with a vehicle ahead in the ego's lane (within `QUEUE_AHEAD_M`): the ego was
    /// held up by traffic, not by its own hesitation.
    HeldUp,
}

/// How far ahead (m) a vehicle in the ego's lane counts as holding it up.
const QUEUE_AHEAD_M: f64 = 30.0;
/// Half-width (m) of the ego's lane corridor for that test.
const QUEUE_HALF_WIDTH_M: f64 = 1.8;

/// The label for a world whose episode has ended (`None`: success was possible).
pub fn impossible(w: &World) -> Option<Impossible> {
    let pose = w.ego.pose;
    let end = w.stats.end?;
    if w.undrivable_route && end != EndReason::GoalReached {
        return Some(Impossible::UndrivableRoute);
    }
    match end {
        EndReason::Collision => {
            let eb = w.ego_box();
            let hit = w
                .agents
                .iter()
                .find(|a| a.active && a.bbox().overlaps(&eb))?;
            let rel = pose.to_local(hit.pose.position());
            (rel.x < -0.5 * w.cfg.vehicle.length).then_some(Impossible::RearEnded)
        }
        EndReason::Timeout => w
            .agents
            .iter()
            .filter(|a| a.active)
            .map(|a| pose.to_local(a.pose.position()))
            .any(|r| r.x > 0.0 && r.x < QUEUE_AHEAD_M && r.y.abs() < QUEUE_HALF_WIDTH_M)
            .then_some(Impossible::HeldUp),
        _ => None,
    }
}

/// How the collision that ended an episode came about, in nuPlan's classes
/// ([`diver_geom::contact`]), and whether the ego caused it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct CollisionClass {
    /// Serialised as `stopped_ego`, `stopped_agent`, `rear`, `front` or `lateral`.
    #[serde(serialize_with = "contact_name")]
    pub contact: Contact,
    pub at_fault: bool,
}

fn contact_name<S: serde::Serializer>(c: &Contact, s: S) -> Result<S::Ok, S::Error> {
    s.serialize_str(c.name())
}

/// The class of the collision an episode ended in (`None` for any other ending). Both
/// vehicles are seen at the step the overlap was found, from their box centres.
pub fn collision_class(w: &World) -> Option<CollisionClass> {
    if w.stats.end? != EndReason::Collision {
        return None;
    }
    let eb = w.ego_box();
    let hit = w
        .agents
        .iter()
        .find(|a| a.active && a.bbox().overlaps(&eb))?;
    let ego = Mover {
        bbox: eb,
        reference: eb.center,
        speed: w.ego.speed,
    };
    let ab = hit.bbox();
    let agent = Mover {
        bbox: ab,
        reference: ab.center,
        speed: hit.speed,
    };
    let kind: Contact = contact::classify(&ego, &agent);
    Some(CollisionClass {
        contact: kind,
        at_fault: kind.at_fault(w.map.lane_violation(&eb.corners())),
    })
}
