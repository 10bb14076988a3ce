//! Every shared CommonRoad file parses and yields a usable road map.

#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is how a test reports

use std::path::PathBuf;

use diver_perception::commonroad::{read_scenario, scenario_files};
use diver_perception::map::RoadMap;

fn data() -> PathBuf {
    std::env::var_os("DIVER_DATA").map_or_else(
        || PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../../shared/data")),
        Into::into,
    )
}

#[test]
fn all_shared_commonroad_files_parse() {
    let files =
        scenario_files(&data().join("commonroad")).unwrap_or_else(|e| panic!("listing data: {e}"));
    assert!(
        files.len() >= 150,
        "expected the shared data set, found {} files",
        files.len()
    );
    // Two threads: the machine has two cores.
    let (a, b) = files.split_at(files.len() / 2);
    let check = |part: &[PathBuf]| -> Vec<String> {
        let mut failures = Vec::new();
        for f in part {
            match read_scenario(f) {
                Ok(sc) => match RoadMap::from_scenario(&sc) {
                    Ok(m) => {
                        assert!(!m.lanes.is_empty());
                        if f.to_string_lossy().contains("ngsim")
                            && f.to_string_lossy().contains("_T-")
                        {
                            assert!(
                                sc.dynamic_obstacles
                                    .iter()
                                    .any(|o| !o.trajectory.is_empty()),
                                "{f:?}"
                            );
                        }
                    }
                    Err(e) => failures.push(e.to_string()),
                },
                Err(e) => failures.push(e.to_string()),
            }
        }
        failures
    };
    let (fa, fb) = std::thread::scope(|s| {
        let h = s.spawn(|| check(a));
        let fb = check(b);
        (
            h.join().unwrap_or_else(|_| vec!["thread panicked".into()]),
            fb,
        )
    });
    let all: Vec<_> = fa.into_iter().chain(fb).collect();
    assert!(
        all.is_empty(),
        "{} files failed:\n{}",
        all.len(),
        all.join("\n")
    );
}

/// Known facts of one NGSIM US-101 map: 18 → 16 (successor), 42 → 40, 18 | 42 neighbours.
#[test]
fn lane_graph_of_a_known_map() {
    let f = data().join("commonroad/ngsim/US101/USA_US101-10_1_T-1.xml");
    let sc = read_scenario(&f).unwrap_or_else(|e| panic!("{e}"));
    let map = RoadMap::from_scenario(&sc).unwrap_or_else(|e| panic!("{e}"));
    let i = |id: i64| map.graph.index_of[&id];
    assert!(map.graph.successors[i(18)].contains(&i(16)));
    assert!(map.graph.successors[i(42)].contains(&i(40)));
    assert_eq!(map.graph.right[i(18)], Some(i(42)));
    assert_eq!(map.graph.left[i(42)], Some(i(18)));
    let route = map
        .graph
        .route(i(18), i(40))
        .unwrap_or_else(|| panic!("18 → 40 unroutable"));
    assert_eq!(route.len(), 3);
    assert!(map.graph.reachable(i(18))[i(40)]);
    // Lane widths are plausible for a freeway (2.5 – 6 m).
    let w = map.lanes[i(18)].mean_width();
    assert!((2.5..6.0).contains(&w), "width {w}");
}
