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
    common::stdout_of_success(
        common::diver("referee")
            .env("DIVER_DATA", common::data_dir())
            .args([
                "eval", "--split", "test", "--driver", "planner", "--driver", "expert",
            ])
            .args([
                "--episodes",
                "2",
                "--open-loop",
                "0",
                "--episode-timeout",
                "12",
            ])
            .args(["--checkpoint", ck, "--export"])
            .arg(&dir),
    );
    let index: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("index.json")).unwrap()).unwrap();
    // 7 families × 2 seeds × 2 drivers.
    assert_eq!(index.as_array().unwrap().len(), 28, "{index}");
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
}
