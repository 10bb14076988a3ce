//! The drivable area: the union of all lane polygons, queried through a uniform bucket grid
//! so that off-road checks and ray casting stay cheap on large maps.

use std::collections::HashMap;

use diver_geom::{P2, point_in_polygon};

use super::lanes::Lane;

/// Bucket edge length in metres.
const CELL: f64 = 10.0;
/// Points this close to a lane polygon's edge count as inside (adjacent lanelets share edges
/// only up to rounding in the source data).
pub const EDGE_TOLERANCE: f64 = 0.15;

#[derive(Debug, Clone, Default)]
pub struct DrivableArea {
    buckets: HashMap<(i32, i32), Vec<usize>>,
}

fn cell_of(p: P2) -> (i32, i32) {
    ((p.x / CELL).floor() as i32, (p.y / CELL).floor() as i32)
}

/// Distance from `p` to the closed ring `poly`.
fn ring_distance(p: P2, poly: &[P2]) -> f64 {
    let n = poly.len();
    (0..n)
        .map(|i| {
            let (a, b) = (poly[i], poly[(i + 1) % n]);
            let d = b - a;
            let t = ((p - a).dot(&d) / d.norm_squared().max(1e-12)).clamp(0.0, 1.0);
            (p - (a + d * t)).norm()
        })
        .fold(f64::MAX, f64::min)
}

impl DrivableArea {
    pub fn build(lanes: &[Lane]) -> Self {
        let mut buckets: HashMap<(i32, i32), Vec<usize>> = HashMap::new();
        for (i, l) in lanes.iter().enumerate() {
            let pad = P2::new(EDGE_TOLERANCE, EDGE_TOLERANCE);
            let (lo, hi) = (
                cell_of(l.bbox.0 - pad.coords),
                cell_of(l.bbox.1 + pad.coords),
            );
            for cx in lo.0..=hi.0 {
                for cy in lo.1..=hi.1 {
                    buckets.entry((cx, cy)).or_default().push(i);
                }
            }
        }
        Self { buckets }
    }

    /// Lanes whose bounding box may hold `p`.
    pub fn candidates(&self, p: P2) -> &[usize] {
        self.buckets.get(&cell_of(p)).map_or(&[], |v| v.as_slice())
    }

    /// Whether `p` lies on the road (inside some lane polygon, with tolerance).
    pub fn contains(&self, lanes: &[Lane], p: P2) -> bool {
        let c = self.candidates(p);
        c.iter().any(|&i| point_in_polygon(p, &lanes[i].polygon))
            || c.iter()
                .any(|&i| ring_distance(p, &lanes[i].polygon) <= EDGE_TOLERANCE)
    }

    /// Lanes whose polygon holds `p`.
    pub fn lanes_at<'a>(&'a self, lanes: &'a [Lane], p: P2) -> impl Iterator<Item = usize> + 'a {
        self.candidates(p)
            .iter()
            .copied()
            .filter(move |&i| point_in_polygon(p, &lanes[i].polygon))
    }
}
