//! Constructed road networks with known geometry, for tests and benchmarks that must not
//! depend on a particular data file.

use diver_geom::P2;

use crate::commonroad::{Adjacency, Bound, Lanelet, Scenario};

/// `n_lanes` parallel lanes along +x (lane 0 rightmost at y = 0), each split into `segments`
/// lanelets of `length / segments` metres; lanelet ids are `100·lane + segment + 1`.
pub fn straight_road(n_lanes: usize, length: f64, width: f64, segments: usize) -> Scenario {
    let seg_len = length / segments as f64;
    let id = |lane: usize, seg: usize| (100 * lane + seg + 1) as i64;
    let mut lanelets = Vec::new();
    for lane in 0..n_lanes {
        let y_right = lane as f64 * width - 0.5 * width;
        for seg in 0..segments {
            let (x0, x1) = (seg as f64 * seg_len, (seg + 1) as f64 * seg_len);
            let line = |y: f64| Bound {
                points: vec![P2::new(x0, y), P2::new(0.5 * (x0 + x1), y), P2::new(x1, y)],
                marking: Some("dashed".into()),
            };
            lanelets.push(Lanelet {
                id: id(lane, seg),
                left: line(y_right + width),
                right: line(y_right),
                predecessors: if seg > 0 {
                    vec![id(lane, seg - 1)]
                } else {
                    vec![]
                },
                successors: if seg + 1 < segments {
                    vec![id(lane, seg + 1)]
                } else {
                    vec![]
                },
                adjacent_left: (lane + 1 < n_lanes).then(|| Adjacency {
                    id: id(lane + 1, seg),
                    same_direction: true,
                }),
                adjacent_right: (lane > 0).then(|| Adjacency {
                    id: id(lane - 1, seg),
                    same_direction: true,
                }),
                types: vec!["highway".into()],
            });
        }
    }
    Scenario {
        file: "synthetic/straight_road.xml".into(),
        benchmark_id: "synthetic".into(),
        dt: 0.1,
        tags: vec![],
        lanelets,
        dynamic_obstacles: vec![],
        static_obstacles: vec![],
        ignored: vec![],
        planning_problems: vec![],
    }
}
