//! `diver planner --stochastic --execute deterministic` in the running pipeline (real
//! processes, real worlds): the worlds drive the deterministic planner's plan while the learner
//! trains on the stochastic group of the same scenes; the recording says so in every plan
//! (`plan_executed`), and `diver replay --verify planner` re-plans it bit for bit.

#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is how a test reports

mod common;

use std::time::Duration;

use common::*;
use diver_bus::schema;
use diver_recorder::{Frames, Recorded};

const LAUNCH: &str = r#"
[[node]]
name = "recorder"
cmd = "recorder"
args = ["--flush-ms", "200"]
stop_timeout_s = 10

[[node]]
name = "planner"
cmd = "planner"
args = ["--stochastic", "--execute", "deterministic", "--seed", "0", "--checkpoint", "models/padg-diver.safetensors"]
env = { RAYON_NUM_THREADS = "1" }
depends_on = ["recorder"]

[[node]]
name = "rewarder"
cmd = "rewarder"
args = ["--init-weights", "models/padg-diver.safetensors", "--seed", "0", "--publish-every", "2"]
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
fn worlds_drive_the_deterministic_plan_while_the_learner_trains_on_the_group() {
    let scratch = tmpdir("execute_deterministic");
    let dir = scratch.path();
    let launch = dir.join("launch.toml");
    std::fs::write(&launch, LAUNCH).unwrap();
    let session = dir.join("s");
    let mut run = launch_for("execute_deterministic", &launch, "20s", &session);
    let status = run
        .wait_exit(Duration::from_secs(120))
        .expect("launch did not end");
    let log = run.seen.join("\n");
    assert!(status.success(), "{log}");
    // The learner took the group's rollouts (its sampler check passed) and sent weights back.
    assert!(run.count("weights v2 applied") == 1, "{log}");
    assert_eq!(
        run.count("refused rollouts with another sampler"),
        0,
        "{log}"
    );

    let mcap = session.join("session.mcap");
    let (mut plans, mut apart) = (0, 0);
    for item in Frames::open(&mcap).unwrap() {
        let Recorded::Frame(f) = item.unwrap() else {
            continue;
        };
        if f.spec.name != diver_bus::topics::PLAN.name {
            continue;
        }
        let v = f.frame.view(false).unwrap();
        assert_eq!(schema::plan::executed(&v).unwrap(), Some(true));
        let info = v.i64(schema::plan::PLAN_INFO.name).unwrap().data;
        assert_eq!(info[schema::plan::info::STOCHASTIC], 1);
        let modes = v.f32(schema::plan::MODES.name).unwrap().data;
        let traj = v.f32(schema::plan::TRAJECTORY.name).unwrap().data;
        let chosen = v.i32(schema::plan::CHOSEN.name).unwrap().data[0] as usize;
        let per = traj.len();
        if traj != &modes[chosen * per..(chosen + 1) * per] {
            apart += 1;
        }
        plans += 1;
    }
    assert!(plans >= 50, "only {plans} plans recorded");
    assert!(
        apart * 2 > plans,
        "{apart} of {plans} driven plans differ from the group's nearest mode"
    );

    let stdout = stdout_of_success(
        diver("execute_deterministic")
            .arg("replay")
            .arg(&mcap)
            .args(["--verify", "planner"]),
    );
    assert!(stdout.contains(" 0 mismatches"), "{stdout}");
}
