//! r_CL in the running pipeline (real processes, real worlds): the learner subscribes to the
//! `episode` topic, holds each rollout until its episode ends, and trains on the executed mode's
//! credit; its heartbeats keep a learner-paced perception stepping while every rollout waits for
//! an outcome (without them the two waited on each other until perception's quiet timeout).

#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is how a test reports

mod common;

use std::time::Duration;

use common::*;

/// Planner, learner with r_CL over whole episodes (`learner.json` beside this file), two
/// learner-paced worlds.
const LAUNCH: &str = r#"
[[node]]
name = "planner"
cmd = "planner"
args = ["--stochastic", "--seed", "0", "--checkpoint", "models/padg-diver.safetensors"]
env = { RAYON_NUM_THREADS = "1" }

[[node]]
name = "rewarder"
cmd = "rewarder"
args = ["--init-weights", "models/padg-diver.safetensors", "--seed", "0", "--buffer", "128", "--learner-config", "LEARNER_JSON"]
env = { RAYON_NUM_THREADS = "1" }
depends_on = ["planner"]
stop_timeout_s = 20

[[node]]
name = "perception"
cmd = "perception"
args = ["--worlds", "2", "--scenario", "all", "--split", "train", "--seed", "0", "--learner-paced"]
depends_on = ["planner", "rewarder"]
"#;

#[test]
fn episode_outcomes_are_credited_while_perception_is_paced_by_the_learner() {
    let scratch = tmpdir("outcome_credit");
    let dir = scratch.path();
    let learner = dir.join("learner.json");
    std::fs::write(
        &learner,
        r#"{"rewards":{"lambda_cl":1.0,"outcome":{"horizon_s":30.0}}}"#,
    )
    .unwrap();
    let launch = dir.join("launch.toml");
    std::fs::write(
        &launch,
        LAUNCH.replace("LEARNER_JSON", &learner.display().to_string()),
    )
    .unwrap();
    let session = dir.join("s");
    let mut run = launch_for("outcome_credit", &launch, "30s", &session);
    let status = run
        .wait_exit(Duration::from_secs(150))
        .expect("launch did not end");
    let log = run.seen.join("\n");
    assert!(status.success(), "{log}");
    // Perception never had to step without the learner's word.
    assert_eq!(run.count("no learner metrics lately"), 0, "{log}");

    // The learner's own account: outcomes heard, rollouts credited, none dropped.
    let stopped = run
        .seen
        .iter()
        .find(|l| l.contains("rewarder stopped"))
        .unwrap_or_else(|| panic!("no rewarder stop line in\n{log}"));
    let count = |key: &str| -> u64 {
        stopped
            .split(&format!("{key}: "))
            .nth(1)
            .and_then(|s| s.split(|c: char| !c.is_ascii_digit()).next())
            .and_then(|n| n.parse().ok())
            .unwrap_or_else(|| panic!("no {key} in {stopped}"))
    };
    assert!(count("outcomes") >= 2, "{stopped}");
    assert!(count("credited") >= 8, "{stopped}");
    assert_eq!(count("skipped"), 0, "{stopped}");

    // The curves: batches with credit have a finite r_CL in [−1, 1]; the others NaN.
    let csv = std::fs::read_to_string(session.join("learner/metrics.csv")).unwrap();
    let mut lines = csv.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let col = |name: &str| header.iter().position(|h| *h == name).unwrap();
    let (r_cl, credited) = (col("r_cl"), col("credited"));
    let rows: Vec<Vec<f64>> = lines
        .map(|l| {
            l.split(',')
                .map(|v| v.parse().unwrap_or(f64::NAN))
                .collect()
        })
        .collect();
    assert!(rows.len() >= 10, "{} updates", rows.len());
    let with_credit: Vec<&Vec<f64>> = rows.iter().filter(|r| r[credited] > 0.0).collect();
    assert!(!with_credit.is_empty(), "no credited batch in\n{csv}");
    for r in &with_credit {
        assert!(r[r_cl].is_finite() && r[r_cl].abs() <= 1.0, "{r:?}");
    }
    for r in rows.iter().filter(|r| r[credited] == 0.0) {
        assert!(r[r_cl].is_nan(), "{r:?}");
    }
}
