//! Every shared CommonRoad file parses and yields a usable road map.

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
