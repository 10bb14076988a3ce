//! Ground classes (off-road, road, lane marking) on a world-frame raster, computed tile by tile
//! on first sight and cached, so ray casting costs one lookup per ground pixel.

use std::collections::HashMap;

use diver_geom::P2;

use crate::map::RoadMap;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
pub enum GroundClass {
    OffRoad = 0,
    Road = 1,
    Marking = 2,
}

/// Raster resolution (m per cell) and tile size (cells).
const RES: f64 = 0.25;
const TILE: usize = 64;

#[derive(Debug, Clone, Default)]
pub struct GroundCache {
    tiles: HashMap<(i32, i32), Box<[u8]>>,
}

impl GroundCache {
    pub fn classify(&mut self, map: &RoadMap, p: P2) -> GroundClass {
        let (cx, cy) = ((p.x / RES).floor() as i64, (p.y / RES).floor() as i64);
        let t = TILE as i64;
        let key = (cx.div_euclid(t) as i32, cy.div_euclid(t) as i32);
        let tile = self
            .tiles
            .entry(key)
            .or_insert_with(|| build_tile(map, key));
        match tile[(cy.rem_euclid(t) as usize) * TILE + cx.rem_euclid(t) as usize] {
            2 => GroundClass::Marking,
            1 => GroundClass::Road,
            _ => GroundClass::OffRoad,
        }
    }

    pub fn tiles(&self) -> usize {
        self.tiles.len()
    }
}

/// Rasterises one tile: lane polygons by scanline fill (cell centres inside → road), then lane
/// bounds by walking them at half-cell steps (→ marking). Cost is O(cells + edges) per lane,
/// not O(cells × vertices) as point queries would be.
fn build_tile(map: &RoadMap, (tx, ty): (i32, i32)) -> Box<[u8]> {
    let mut out = vec![0u8; TILE * TILE].into_boxed_slice();
    let size = TILE as f64 * RES;
    let origin = P2::new(tx as f64 * size, ty as f64 * size);
    let far = origin + diver_geom::V2::new(size, size);
    let mut lanes: Vec<usize> = Vec::new();
    let mut y = origin.y;
    while y <= far.y + 10.0 {
        let mut x = origin.x;
        while x <= far.x + 10.0 {
            lanes.extend(map.drivable.candidates(P2::new(x.min(far.x), y.min(far.y))));
            x += 10.0;
        }
        y += 10.0;
    }
    lanes.sort_unstable();
    lanes.dedup();
    lanes.retain(|&i| {
        let (lo, hi) = map.lanes[i].bbox;
        lo.x <= far.x && hi.x >= origin.x && lo.y <= far.y && hi.y >= origin.y
    });
    let mut xs: Vec<f64> = Vec::new();
    for &li in &lanes {
        let poly = &map.lanes[li].polygon;
        let n = poly.len();
        for j in 0..TILE {
            let yc = origin.y + (j as f64 + 0.5) * RES;
            xs.clear();
            for k in 0..n {
                let (a, b) = (poly[k], poly[(k + 1) % n]);
                if (a.y > yc) != (b.y > yc) {
                    xs.push(a.x + (yc - a.y) * (b.x - a.x) / (b.y - a.y));
                }
            }
            xs.sort_by(f64::total_cmp);
            for pair in xs.chunks_exact(2) {
                let i0 = ((pair[0] - origin.x) / RES - 0.5).ceil().max(0.0) as usize;
                let i1 = ((pair[1] - origin.x) / RES - 0.5).floor();
                if i1 < 0.0 {
                    continue;
                }
                for i in i0..=(i1 as usize).min(TILE - 1) {
                    out[j * TILE + i] = 1;
                }
            }
        }
    }
    for &li in &lanes {
        for bound in [&map.lanes[li].left, &map.lanes[li].right] {
            let steps = (bound.length() / (0.5 * RES)).ceil() as usize;
            for k in 0..=steps {
                let p = bound.point_at(k as f64 * 0.5 * RES);
                let (i, j) = ((p.x - origin.x) / RES, (p.y - origin.y) / RES);
                if i >= 0.0 && j >= 0.0 && (i as usize) < TILE && (j as usize) < TILE {
                    out[j as usize * TILE + i as usize] = 2;
                }
            }
        }
    }
    out
}
