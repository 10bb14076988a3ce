//! The drivable area's boundary (`perception/src/map/boundary.rs`): on a plain road it is the
//! road's two edges; at a junction the connector bounds across it are gone and what is left
//! lies where the drivable area ends. The share removed is checked against shapely by
//! `tests/road_boundary.rs` at the repository root.

#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is how a test reports

use std::path::PathBuf;

use diver_geom::{P2, Polyline, V2};
use diver_perception::commonroad::read_scenario;
use diver_perception::map::synthetic::straight_road;
use diver_perception::map::{EdgeSet, RoadMap};
use diver_perception::sensors::map_tokens;

fn data() -> PathBuf {
    std::env::var_os("DIVER_DATA").map_or_else(
        || PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../../shared/data")),
        Into::into,
    )
}

fn length(pls: &[Polyline]) -> f64 {
    pls.iter().map(Polyline::length).sum()
}

/// Points every `step` metres along each polyline.
fn samples(pls: &[Polyline], step: f64) -> Vec<P2> {
    pls.iter()
        .flat_map(|p| {
            let n = (p.length() / step).ceil().max(1.0) as usize;
            (0..=n).map(move |i| p.point_at(p.length() * i as f64 / n as f64))
        })
        .collect()
}

#[test]
fn a_straight_road_keeps_both_edges_whole() {
    let map = RoadMap::from_scenario(&straight_road(3, 300.0, 3.5, 3)).unwrap();
    assert!(!map.edges.is_empty());
    // Consecutive lanelets of one lane meet end to end: nothing of either outer bound runs
    // inside another lanelet, so the boundary is the edges (each piece as long as its bound).
    assert_eq!(map.boundary.len(), map.edges.len());
    assert!((length(&map.boundary) - length(&map.edges)).abs() < 1e-6);
    assert_eq!(map.edge_polylines(EdgeSet::LaneBounds), &map.edges[..]);
    assert_eq!(map.edge_polylines(EdgeSet::Drivable), &map.boundary[..]);
}

#[test]
fn a_junction_loses_its_connector_bounds_and_keeps_its_rim() {
    let f = data().join("commonroad/maps/INTERACTION/USA_Intersection-3.xml");
    let map = RoadMap::from_scenario(&read_scenario(&f).unwrap()).unwrap();
    let (edges, boundary) = (length(&map.edges), length(&map.boundary));
    let removed = 1.0 - boundary / edges;
    assert!(
        (0.25..0.5).contains(&removed),
        "{removed:.3} of {edges:.0} m removed"
    );
    // Every boundary piece lies on a candidate edge.
    for p in samples(&map.boundary, 2.0) {
        let d = map
            .edges
            .iter()
            .map(|e| e.distance_to(p))
            .fold(f64::MAX, f64::min);
        assert!(d < 1e-6, "boundary point {p:?} off every edge by {d}");
    }
    // What was removed is road on both sides: a quarter metre either side of it (inside the
    // removal's 0.3 m margin) is drivable.
    let kept = |p: P2| map.boundary.iter().any(|b| b.distance_to(p) < 0.75);
    let mut checked = 0;
    for e in &map.edges {
        let n = (e.length() / 2.0).ceil() as usize;
        for i in 1..n {
            let s = e.length() * i as f64 / n as f64;
            let p = e.point_at(s);
            if kept(p) {
                continue;
            }
            let normal: V2 = e.normal_at(s);
            assert!(
                map.is_drivable(p + normal * 0.25) && map.is_drivable(p - normal * 0.25),
                "removed edge point {p:?} borders off-road"
            );
            checked += 1;
        }
    }
    assert!(checked > 100, "only {checked} removed points checked");
    // The map's edge tokens follow the set.
    let pose = diver_geom::Se2::new(
        map.lanes[0].centerline.point_at(0.0).x,
        map.lanes[0].centerline.point_at(0.0).y,
        map.lanes[0].centerline.heading_at(0.0),
    );
    let tokens = |set| map_tokens(&map, set, &pose, 16, 16, 20, 60.0).edges;
    let (drivable, bounds) = (tokens(EdgeSet::Drivable), tokens(EdgeSet::LaneBounds));
    assert!(
        drivable.chunks(3).any(|c| c[2] > 0.5),
        "no valid drivable edge token"
    );
    assert_ne!(drivable, bounds);
}
