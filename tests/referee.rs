//! The independent referee: `diver eval --export` writes closed-loop episodes as CommonRoad
//! files, and `tests/referee/check.py` re-checks them with `commonroad-io` and
//! `commonroad-drivability-checker` (collision verdicts must agree on every episode, road
//! compliance with diver's off-road verdict on ≥ 95 %, files load without warnings).

#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is how a test reports

mod common;

#[test]
fn commonroad_drivability_checker_agrees_with_diver_on_exported_episodes() {
    if !common::require_python(&["commonroad", "commonroad_dc", "numpy"]) {
        return;
    }
    let scratch = common::tmpdir("referee");
    let dir = scratch.path().join("export");
    let ck = concat!(env!("CARGO_MANIFEST_DIR"), "/models/padg-il.safetensors");
    // Two seeds of each family on `test`, exported to `out`.
    let export = |out: &std::path::Path, extra: &[&str]| {
        common::stdout_of_success(
            common::diver("referee")
                .env("DIVER_DATA", common::data_dir())
                .args(["eval", "--split", "test", "--driver", "planner"])
                .args(["--episodes", "2", "--open-loop", "0"])
                .args(["--episode-timeout", "12", "--checkpoint", ck])
                .args(extra)
                .arg("--export")
                .arg(out),
        )
    };
    let rows_json = scratch.path().join("rows.json");
    let rows_arg = rows_json.to_str().unwrap();
    export(&dir, &["--driver", "expert", "--json", rows_arg]);
    let index: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("index.json")).unwrap()).unwrap();
    // 7 families × 2 seeds × 2 drivers.
    assert_eq!(index.as_array().unwrap().len(), 28, "{index}");
    // Each entry carries its episode's score and success, and they make up the report's rows
    // (so two exports of the same seeds can be paired episode by episode).
    let rows: serde_json::Value =
        serde_json::from_slice(&std::fs::read(scratch.path().join("rows.json")).unwrap()).unwrap();
    for row in rows.as_array().unwrap() {
        let driver = row["driver"].as_str().unwrap();
        let mine: Vec<&serde_json::Value> = index
            .as_array()
            .unwrap()
            .iter()
            .filter(|e| e["driver"] == driver)
            .collect();
        assert_eq!(mine.len(), 14, "{driver}");
        let n = mine.len() as f64;
        let mean = |k: &str| mine.iter().map(|e| e[k].as_f64().unwrap()).sum::<f64>() / n;
        let cl = &row["closed_loop"];
        let score = cl["driving_score"].as_f64().unwrap();
        assert!(
            (mean("driving_score") - score).abs() < 1e-9,
            "{driver}: {score}"
        );
        let rc = cl["route_completion"].as_f64().unwrap();
        assert!(
            (mean("route_completion") - rc).abs() < 1e-9,
            "{driver}: {rc}"
        );
        let successes = mine.iter().filter(|e| e["success"] == true).count() as f64;
        let rate = cl["success_rate"].as_f64().unwrap();
        assert!((successes / n - rate).abs() < 1e-9, "{driver}: {rate}");
    }
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/referee/check.py");
    let out = std::process::Command::new("python3")
        .arg(script)
        .arg(&dir)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "referee disagrees:\n{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(stdout.contains("28 episodes"), "{stdout}");

    // `diver eval compare`: the same seeds under another selection and the drivable area's
    // boundary as the scenes' road edges, paired episode by episode.
    let other = scratch.path().join("export-off-centre");
    let out = export(
        &other,
        &[
            "--planner-args",
            "--edge-check off-centre",
            "--map-edges",
            "drivable",
        ],
    );
    // The shipped IL trained on the lane bounds: said, not refused.
    assert!(
        out.contains("trained on road edges lane-bounds, evaluated with --map-edges drivable"),
        "{out}"
    );
    let compare_rows =
        |base: &std::path::Path, with: &std::path::Path, extra: &[&str]| -> serde_json::Value {
            let json = scratch.path().join("compare.json");
            common::stdout_of_success(
                common::diver("referee")
                    .args(["eval", "compare", "--base"])
                    .arg(base)
                    .arg("--other")
                    .arg(with)
                    .args(extra)
                    .arg("--json")
                    .arg(&json),
            );
            serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap()
        };
    // The expert row is only in the first export: left out; the planner's 14 episodes pair, and
    // the mean difference is the difference of the two exports' means.
    let compare = |base: &std::path::Path, with: &std::path::Path| compare_rows(base, with, &[]);
    let rows = compare(&dir, &other);
    let rows = rows.as_array().unwrap();
    assert_eq!(rows.len(), 1, "{rows:?}");
    assert_eq!(rows[0]["episodes"], 14, "{rows:?}");
    let mean_of = |d: &std::path::Path| {
        let v: serde_json::Value =
            serde_json::from_slice(&std::fs::read(d.join("index.json")).unwrap()).unwrap();
        let s: Vec<f64> = v
            .as_array()
            .unwrap()
            .iter()
            .filter(|e| e["driver"] == "planner")
            .map(|e| e["driving_score"].as_f64().unwrap())
            .collect();
        s.iter().sum::<f64>() / s.len() as f64
    };
    let d = &rows[0]["driving_score"];
    assert!(
        (d["diff"].as_f64().unwrap() - (mean_of(&other) - mean_of(&dir))).abs() < 1e-9,
        "{d}"
    );
    assert!(
        (d["base"].as_f64().unwrap() - mean_of(&dir)).abs() < 1e-9,
        "{d}"
    );
    assert!(d["se_by_map"].as_f64().unwrap() >= 0.0, "{d}");
    // The maps are the planner's episodes' distinct scene files.
    let scenes: std::collections::BTreeSet<String> = index
        .as_array()
        .unwrap()
        .iter()
        .filter(|e| e["driver"] == "planner")
        .map(|e| e["scene"].as_str().unwrap().to_string())
        .collect();
    assert_eq!(rows[0]["maps"], scenes.len(), "{rows:?}");
    // An export against itself: both rows, every difference zero.
    let same = compare(&dir, &dir);
    let same = same.as_array().unwrap();
    assert_eq!(same.len(), 2, "{same:?}");
    for r in same {
        for k in [
            "driving_score",
            "success",
            "collision",
            "off_road",
            "timeout",
        ] {
            assert_eq!(r[k]["diff"], 0.0, "{k}: {r}");
        }
    }
    // Two rows of one export paired with each other: the expert against the planner.
    let planner_row = rows[0]["row"].as_str().unwrap().to_string();
    let pair = format!("{planner_row}=expert");
    let crossed = compare_rows(&dir, &dir, &["--pair", &pair]);
    let crossed = crossed.as_array().unwrap();
    assert_eq!(crossed.len(), 1, "{crossed:?}");
    assert_eq!(crossed[0]["episodes"], 14, "{crossed:?}");
    let mean_driver = |driver: &str| {
        let s: Vec<f64> = index
            .as_array()
            .unwrap()
            .iter()
            .filter(|e| e["driver"] == driver)
            .map(|e| e["driving_score"].as_f64().unwrap())
            .collect();
        s.iter().sum::<f64>() / s.len() as f64
    };
    let d = crossed[0]["driving_score"]["diff"].as_f64().unwrap();
    assert!(
        (d - (mean_driver("expert") - mean_driver("planner"))).abs() < 1e-9,
        "{crossed:?}"
    );
    let err = common::failure(
        common::diver("referee")
            .args(["eval", "compare", "--base"])
            .arg(&dir)
            .arg("--other")
            .arg(&dir)
            .args(["--pair", "planner-nothere=expert"]),
    );
    assert!(err.contains("planner-nothere"), "{err}");
    let err = common::failure(
        common::diver("referee")
            .args(["eval", "compare", "--base"])
            .arg(scratch.path().join("nowhere"))
            .arg("--other")
            .arg(&dir),
    );
    assert!(err.contains("index.json"), "{err}");
}
