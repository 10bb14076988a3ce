//! Map tokens: lane centerlines and road edges near the ego, in the ego frame, resampled to P
//! points, nearest first, padded with valid = 0.

use diver_geom::{P2, Polyline, Se2};

use crate::map::{EdgeSet, RoadMap};

/// Window of a polyline kept around the ego's foot point (m behind, m ahead).
pub const BEHIND: f64 = 20.0;
pub const AHEAD: f64 = 60.0;

#[derive(Debug, Clone, PartialEq)]
pub struct MapTokens {
    /// [NL, P, 3] x, y, valid.
    pub lanes: Vec<f32>,
    /// [NE, P, 3] x, y, valid.
    pub edges: Vec<f32>,
}

/// The part of `pl` around the ego: [s − BEHIND, s + AHEAD] of the foot point, when the polyline
/// passes within `radius`.
fn window(pl: &Polyline, p: P2, radius: f64) -> Option<(f64, Polyline)> {
    let pr = pl.project(p);
    if pr.distance > radius {
        return None;
    }
    Some((pr.distance, pl.slice(pr.s - BEHIND, pr.s + AHEAD)?))
}

fn fill(out: &mut [f32], polys: Vec<(f64, Polyline)>, pose: &Se2, n: usize, p: usize) {
    let mut polys = polys;
    polys.sort_by(|a, b| a.0.total_cmp(&b.0));
    for (i, (_, pl)) in polys.iter().take(n).enumerate() {
        for (j, q) in pl.resample(p).iter().enumerate() {
            let l = pose.to_local(*q);
            let k = (i * p + j) * 3;
            out[k..k + 3].copy_from_slice(&[l.x as f32, l.y as f32, 1.0]);
        }
    }
}

pub fn map_tokens(
    map: &RoadMap,
    set: EdgeSet,
    pose: &Se2,
    nl: usize,
    ne: usize,
    p: usize,
    radius: f64,
) -> MapTokens {
    let here = pose.position();
    let near = |pl: &Polyline, bbox: Option<(P2, P2)>| {
        if let Some((lo, hi)) = bbox {
            let dx = (lo.x - here.x).max(here.x - hi.x).max(0.0);
            let dy = (lo.y - here.y).max(here.y - hi.y).max(0.0);
            if dx.hypot(dy) > radius {
                return None;
            }
        }
        window(pl, here, radius)
    };
    let lanes = map
        .lanes
        .iter()
        .filter_map(|l| near(&l.centerline, Some(l.bbox)))
        .collect();
    let edges = map
        .edge_polylines(set)
        .iter()
        .filter_map(|e| near(e, diver_geom::polygon::bounds(e.points())))
        .collect();
    let mut out = MapTokens {
        lanes: vec![0.0; nl * p * 3],
        edges: vec![0.0; ne * p * 3],
    };
    fill(&mut out.lanes, lanes, pose, nl, p);
    fill(&mut out.edges, edges, pose, ne, p);
    out
}

/// World-frame lanes and edges of the whole map for the `map` topic: ([NL, P, 3], [NE, P, 3]).
pub fn world_map(map: &RoadMap, set: EdgeSet, p: usize) -> (Vec<f32>, usize, Vec<f32>, usize) {
    let pack = |pls: &mut dyn Iterator<Item = &Polyline>| {
        let mut out = Vec::new();
        let mut n = 0;
        for pl in pls {
            for q in pl.resample(p) {
                out.extend_from_slice(&[q.x as f32, q.y as f32, 1.0]);
            }
            n += 1;
        }
        (out, n)
    };
    let (lanes, nl) = pack(&mut map.lanes.iter().map(|l| &l.centerline));
    let (edges, ne) = pack(&mut map.edge_polylines(set).iter());
    (lanes, nl, edges, ne)
}
