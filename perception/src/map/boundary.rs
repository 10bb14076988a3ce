//! The drivable area's boundary: the parts of the road-edge candidates (lane bounds with no
//! same-direction neighbour) that do not run across another lane.
//!
//! Why: a junction's connector lanelets overlap, so each connector's outer bound crosses the
//! junction through its neighbours' polygons. Taken as road edges those bounds fence the
//! junction off: the planner's lane compliance calls a plan that drives through it "across a
//! road edge", and the model's edge tokens draw walls where the expert drives. On the junction
//! maps of the data 16–63 % of the candidates' length lies inside another lanelet (a
//! highway's 0 %); what is left is where the road ends, plus the bound shared with an
//! oncoming lane (it lies on that lane's polygon, not inside it), which stays an edge for
//! lane discipline.

use diver_geom::{P2, Polyline, V2, point_in_polygon};

use super::drivable::DrivableArea;
use super::lanes::Lane;

/// Spacing (m) of the samples along a bound at which it is tested.
pub const SAMPLE_STEP: f64 = 0.5;
/// How far (m) inside another lane's polygon a sample must lie to count as drivable road:
/// adjacent lanelets share their bounds only up to rounding in the source data (see
/// [`super::drivable::EDGE_TOLERANCE`]), so a bound lying on a neighbour's polygon is not inside it.
pub const INSIDE_MARGIN: f64 = 0.3;

/// Directions of the probes around a sample (the margin's disk, approximated by 8 points).
const PROBES: usize = 8;

/// Whether `p` lies inside a lane other than `owner`.
fn in_another(lanes: &[Lane], area: &DrivableArea, owner: usize, p: P2) -> bool {
    area.candidates(p)
        .iter()
        .any(|&j| j != owner && point_in_polygon(p, &lanes[j].polygon))
}

/// Whether `p` lies more than [`INSIDE_MARGIN`] inside the union of the lanes other than
/// `owner`: `p` and the points [`INSIDE_MARGIN`] around it all lie in one of them. The union,
/// not each lane alone: a junction's connectors tile it, and a bound crossing the seam between
/// two of them is within the margin of either's polygon while deep inside the road.
fn inside_others(lanes: &[Lane], area: &DrivableArea, owner: usize, p: P2) -> bool {
    in_another(lanes, area, owner, p)
        && (0..PROBES).all(|k| {
            let a = std::f64::consts::TAU * k as f64 / PROBES as f64;
            in_another(
                lanes,
                area,
                owner,
                p + V2::new(a.cos(), a.sin()) * INSIDE_MARGIN,
            )
        })
}

/// Bisection steps that place a piece's end between two samples (0.5 m / 2⁶ < 1 cm).
const BISECT: usize = 6;

/// The pieces of `bound` (a bound of lane `owner`) that are not inside another lane, in order
/// along the bound. The bound is tested every [`SAMPLE_STEP`]; where the test changes between
/// two samples the piece's end is found by bisection, so a piece's length is not biased by the
/// sampling (what `tests/road_boundary.rs` compares against shapely).
pub fn outside_pieces(
    lanes: &[Lane],
    area: &DrivableArea,
    owner: usize,
    bound: &Polyline,
) -> Vec<Polyline> {
    let len = bound.length();
    let n = ((len / SAMPLE_STEP).ceil() as usize).max(1);
    let s_at = |i: usize| len * i as f64 / n as f64;
    let interior = |s: f64| inside_others(lanes, area, owner, bound.point_at(s));
    // The arc length where the test turns between `a` (state `at_a`) and `b`.
    let crossing = |mut a: f64, mut b: f64, at_a: bool| {
        for _ in 0..BISECT {
            let m = 0.5 * (a + b);
            if interior(m) == at_a {
                a = m;
            } else {
                b = m;
            }
        }
        0.5 * (a + b)
    };
    let mut pieces = Vec::new();
    let mut start: Option<f64> = None;
    let mut prev = true;
    for i in 0..=n {
        let now = interior(s_at(i));
        match (now, start) {
            (false, None) => {
                start = Some(if i == 0 {
                    0.0
                } else {
                    crossing(s_at(i - 1), s_at(i), prev)
                });
            }
            (true, Some(s0)) => {
                pieces.extend(bound.slice(s0, crossing(s_at(i - 1), s_at(i), prev)));
                start = None;
            }
            _ => {}
        }
        prev = now;
    }
    if let Some(s0) = start {
        pieces.extend(bound.slice(s0, len));
    }
    pieces
}

/// The drivable boundary of the road-edge candidates `(owner lane, bound)`.
pub fn drivable_boundary<'a>(
    lanes: &[Lane],
    area: &DrivableArea,
    candidates: impl IntoIterator<Item = (usize, &'a Polyline)>,
) -> Vec<Polyline> {
    candidates
        .into_iter()
        .flat_map(|(owner, bound)| outside_pieces(lanes, area, owner, bound))
        .collect()
}
