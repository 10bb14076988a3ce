//! The drivable area's boundary against an independent measurement: for junction, roundabout
//! and highway maps, the share of the road-edge candidates' length that `diver scenarios show`
//! says runs inside another lane (`perception/src/map/boundary.rs`) matches what
//! `perception/tests/py/edges_inside.py` measures with commonroad-io and shapely (the union of
//! the other lanelets' polygons shrunk by the same 0.3 m).

#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is how a test reports

mod common;

use std::process::Command;

/// diver's "X % of the edges' length runs inside another lane" of one file.
fn diver_share(file: &str) -> f64 {
    let out =
        common::stdout_of_success(common::diver("road-boundary").args(["scenarios", "show", file]));
    let line = out
        .lines()
        .find(|l| l.starts_with("road edges "))
        .unwrap_or_else(|| panic!("no road-edge line in:\n{out}"));
    let pct = line
        .split('(')
        .nth(1)
        .and_then(|r| r.split(" %").next())
        .unwrap_or_else(|| panic!("no share in {line:?}"));
    pct.trim().parse::<f64>().unwrap() / 100.0
}

#[test]
fn the_removed_share_matches_shapely() {
    if !common::require_python(&["commonroad", "shapely"]) {
        return;
    }
    let data = common::data_dir();
    let files: Vec<String> = [
        "maps/INTERACTION/USA_Intersection-3.xml",
        "maps/INTERACTION/CHN_Roundabout-1.xml",
        "maps/INTERACTION/USA_Roundabout-1.xml",
        "ngsim/US101/USA_US101-10_1_T-1.xml",
    ]
    .iter()
    .map(|f| format!("{data}/commonroad/{f}"))
    .collect();
    let script = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/perception/tests/py/edges_inside.py"
    );
    let out = Command::new("python3")
        .arg(script)
        .args(&files)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{script}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let rows: Vec<serde_json::Value> = String::from_utf8_lossy(&out.stdout)
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(rows.len(), files.len());
    let mut junction_shares = 0;
    for (f, r) in files.iter().zip(&rows) {
        let shapely = r["inside_m"].as_f64().unwrap() / r["edges_m"].as_f64().unwrap().max(1e-9);
        let ours = diver_share(f);
        // diver tests the bound every 0.5 m (ends placed by bisection) against 8 probes on the
        // 0.3 m circle, shapely buffers the union exactly: 0.0–0.9 percentage points apart on
        // these maps (up to 2.3 on the junction maps of `diver scenarios show`).
        assert!(
            (ours - shapely).abs() < 0.03,
            "{f}: diver {ours:.3}, shapely {shapely:.3}"
        );
        if shapely > 0.2 {
            junction_shares += 1;
        }
    }
    // The two junction maps lose a third of their candidates; the highway nothing.
    assert_eq!(junction_shares, 2, "{rows:?}");
    assert!(diver_share(&files[3]) < 0.01);
}
