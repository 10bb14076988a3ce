//! Constructed cases on a synthetic straight 3-lane road: lane-graph routing, collision and
//! off-road detection, the expert's references, and a camera render of a known vehicle.

#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is how a test reports

use std::sync::Arc;

use diver_geom::{P2, Se2, metrics};
use diver_perception::expert::{ExpertConfig, plan};
use diver_perception::map::{Edge, RoadMap, synthetic::straight_road};
use diver_perception::scenarios::Family;
use diver_perception::sensors::cameras::VEHICLE;
use diver_perception::sensors::{CameraRig, GroundCache, RigConfig};
use diver_perception::world::{Agent, Idm, Route, VehicleState, World, WorldConfig};

fn road() -> Arc<RoadMap> {
    Arc::new(
        RoadMap::from_scenario(&straight_road(3, 300.0, 3.5, 3)).unwrap_or_else(|e| panic!("{e}")),
    )
}

/// Ego in the middle lane (y = 3.5) at x = 20, 10 m/s, with `agents`.
fn world(map: Arc<RoadMap>, agents: Vec<Agent>) -> World {
    let lanes: Vec<usize> = [101, 102, 103]
        .iter()
        .map(|id| map.graph.index_of[id])
        .collect();
    let path = map
        .path_centerline(&lanes)
        .unwrap_or_else(|| unreachable!());
    let ego = VehicleState {
        pose: Se2::new(20.0, 3.5, 0.0),
        speed: 10.0,
        ..Default::default()
    };
    World::new(
        WorldConfig::default(),
        map,
        Family::CarFollowing,
        0,
        0,
        ego,
        agents,
        Route {
            lanes,
            path,
            speed: 12.0,
        },
        0,
        None,
    )
}

fn agent_at(map: &RoadMap, lane_ids: &[i64], s: f64, speed: f64, id: i64) -> Agent {
    let lanes = lane_ids.iter().map(|l| map.graph.index_of[l]).collect();
    Agent::reactive(
        id,
        map,
        lanes,
        s,
        speed,
        Idm {
            v0: speed,
            ..Idm::default()
        },
        None,
    )
    .unwrap_or_else(|| unreachable!())
}

#[test]
fn lane_graph_routes_with_lane_changes() {
    let map = road();
    let idx = |id: i64| map.graph.index_of[&id];
    // Lane 0 segment 1 → lane 2 segment 3 needs two left changes and two successor edges.
    let route = map
        .graph
        .route(idx(1), idx(203))
        .unwrap_or_else(|| panic!("no route"));
    let edges: Vec<Edge> = route.iter().skip(1).map(|r| r.1).collect();
    assert_eq!(edges.iter().filter(|e| **e == Edge::ChangeLeft).count(), 2);
    assert_eq!(edges.iter().filter(|e| **e == Edge::Successor).count(), 2);
    assert_eq!(route.last().map(|r| r.0), Some(idx(203)));
    // No way back against the driving direction.
    assert!(map.graph.route(idx(3), idx(1)).is_none());
    let reach = map.graph.reachable(idx(102));
    assert!(reach[idx(3)] && reach[idx(203)] && !reach[idx(1)] && !reach[idx(201)]);
}

#[test]
fn collision_and_off_road_are_detected() {
    let map = road();
    // An agent 3 m ahead in the same lane overlaps the 4.6 m ego box.
    let w = world(
        map.clone(),
        vec![agent_at(&map, &[101, 102, 103], 23.0, 0.0, 1)],
    );
    assert_eq!(w.colliding_agent(), Some(0));
    // 6 m ahead it does not; the neighbour lane at the same x does not either.
    let w = world(
        map.clone(),
        vec![
            agent_at(&map, &[101, 102, 103], 26.0, 0.0, 1),
            agent_at(&map, &[201, 202, 203], 20.0, 0.0, 2),
        ],
    );
    assert_eq!(w.colliding_agent(), None);
    assert!(!w.is_off_road(&w.ego_box()));
    // Road spans y ∈ [-1.75, 8.75]: at y = 9.5 the centre is off; at y = 8.5 two corners are.
    let mut off = w.clone();
    off.ego.pose = Se2::new(50.0, 9.5, 0.0);
    assert!(off.is_off_road(&off.ego_box()));
    off.ego.pose = Se2::new(50.0, 8.5, 0.0);
    assert!(off.is_off_road(&off.ego_box()));
    off.ego.pose = Se2::new(50.0, 7.5, 0.0);
    assert!(!off.is_off_road(&off.ego_box()));
    // Driving into a stopped car ends the episode with a collision.
    let mut crash = world(
        map.clone(),
        vec![agent_at(&map, &[101, 102, 103], 40.0, 0.0, 1)],
    );
    let straight: Vec<P2> = (1..=6).map(|k| P2::new(5.0 * k as f64, 0.0)).collect();
    let mut end = None;
    for _ in 0..10 {
        crash.set_plan(&straight);
        end = crash.advance();
        if end.is_some() {
            break;
        }
    }
    assert_eq!(end, Some(diver_perception::world::EndReason::Collision));
    // The moving ego ran into a standing car: the ego's fault, in nuPlan's classes.
    let class = crash.summary(0, "test").collision;
    assert_eq!(
        class,
        Some(diver_perception::world::CollisionClass {
            contact: diver_geom::contact::Contact::StoppedAgent,
            at_fault: true
        })
    );
}

#[test]
fn expert_references_are_distinct_and_collision_free() {
    let map = road();
    // A slow car 25 m ahead in the ego lane and one in the right lane.
    let w = world(
        map.clone(),
        vec![
            agent_at(&map, &[101, 102, 103], 45.0, 3.0, 1),
            agent_at(&map, &[1, 2, 3], 35.0, 8.0, 2),
        ],
    );
    let cfg = ExpertConfig::default();
    let out = plan(&w, &cfg);
    assert!(out.n_valid >= 6, "only {} valid references", out.n_valid);
    assert!(out.gt_feasible && out.gt_from_lattice);
    let refs = &out.refs[..out.n_valid];
    for i in 0..refs.len() {
        for j in i + 1..refs.len() {
            let d = metrics::max_pointwise_distance(&refs[i], &refs[j]);
            assert!(
                d >= cfg.min_distinct,
                "refs {i} and {j} only {d:.2} m apart"
            );
        }
    }
    // Collision-free against the agents' predicted boxes (ego frame, eval box convention too).
    let preds = w.agent_predictions(w.cfg.plan_dt, w.cfg.horizon);
    for r in refs {
        let per_step: Vec<Vec<_>> = (0..w.cfg.horizon)
            .map(|k| {
                preds
                    .iter()
                    .map(|p| {
                        let b = p[k];
                        diver_geom::OrientedBox::new(
                            w.ego.pose.to_local(b.center),
                            w.ego.pose.yaw_to_local(b.yaw),
                            b.length,
                            b.width,
                        )
                    })
                    .collect()
            })
            .collect();
        assert!(
            metrics::collisions_per_step(r, &per_step)
                .iter()
                .all(|c| !c),
            "reference collides: {r:?}"
        );
    }
    // Several manoeuvres, not one manoeuvre's variants: more than one target lane is used.
    let lanes: std::collections::HashSet<_> = out
        .candidates
        .iter()
        .filter(|c| c.feasible())
        .map(|c| c.manoeuvre.lane)
        .collect();
    assert!(lanes.len() >= 2);
}

#[test]
fn camera_render_shows_a_vehicle_where_it_projects() {
    let map = road();
    let w = world(
        map.clone(),
        vec![agent_at(&map, &[101, 102, 103], 35.0, 0.0, 1)],
    );
    let rig = CameraRig::new(&RigConfig::default());
    let (nc, n) = (rig.len(), rig.pixels());
    let mut rgb = vec![0u8; nc * n * 3];
    let mut depth = vec![0f32; nc * n];
    rig.render(&w, &mut GroundCache::default(), &mut rgb, &mut depth);
    // The agent's rear face centre, 1 m up: 15 m ahead minus half its length.
    let front = &rig.cameras[1];
    let p = diver_geom::nalgebra::Vector3::new(15.0 - 2.25 + 0.01, 0.0, 1.0);
    let (u, v, z) = front.project(p).unwrap_or_else(|| panic!("not in view"));
    let k = n + v as usize * front.width + u as usize;
    assert_eq!(&rgb[3 * k..3 * k + 3], &VEHICLE);
    assert!(
        (depth[k] as f64 - z).abs() < 0.5,
        "depth {} vs {z}",
        depth[k]
    );
    // The bottom row of the front camera sees the road.
    let bottom = n + (front.height - 1) * front.width + front.width / 2;
    assert_ne!(&rgb[3 * bottom..3 * bottom + 3], &VEHICLE);
    assert!(depth[bottom] < 20.0);
}

/// nuPlan's "ego in multiple lanes": a car across the marking between two lanes spans them, one
/// across the joint of two lanelets of the same lane does not.
#[test]
fn a_box_across_a_lane_marking_spans_lanes() {
    use diver_geom::OrientedBox;
    let map = road();
    // Lane 1 is centred at y = 3.5; its lanelets join at x = 100 (three 100 m segments).
    let corners = |x: f64, y: f64| OrientedBox::new(P2::new(x, y), 0.0, 4.5, 1.9).corners();
    assert!(!map.spans_lanes(&corners(50.0, 3.5)));
    assert!(
        !map.spans_lanes(&corners(100.0, 3.5)),
        "lanelets end to end"
    );
    assert!(
        map.spans_lanes(&corners(50.0, 5.25)),
        "across the left marking"
    );
    assert!(
        map.spans_lanes(&corners(100.0, 1.75)),
        "across a marking at a joint"
    );
    // A box half off the road is the drivable-area test's business, not this one's.
    assert!(!map.spans_lanes(&corners(50.0, 9.0)));
}
