//! `diver rewarder --replay-cache` in the running pipeline (real processes, a real scene cache
//! made by `diver train cache`): the learner's updates take L_match over scenes replayed from
//! the cache while it trains on the worlds' rollouts; a cache of another split is refused
//! before anything trains on it.

#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is how a test reports

mod common;

use std::path::Path;
use std::time::Duration;

use common::*;

/// A tiny `split` cache of expert frames (two shards).
fn make_cache(split: &str, out: &Path) {
    stdout_of_success(
        diver("replay_cache")
            .env("DIVER_DATA", data_dir())
            .args(["train", "cache", "--split", split])
            .args([
                "--frames",
                "24",
                "--shard-frames",
                "12",
                "--seed",
                "5",
                "--out",
            ])
            .arg(out),
    );
}

fn launch_text(cache: &Path) -> String {
    format!(
        r#"
[[node]]
name = "planner"
cmd = "planner"
args = ["--stochastic", "--seed", "0", "--checkpoint", "models/padg-diver.safetensors"]
env = {{ RAYON_NUM_THREADS = "1" }}

[[node]]
name = "rewarder"
cmd = "rewarder"
args = ["--init-weights", "models/padg-diver.safetensors", "--seed", "0", "--publish-every", "2", "--replay-cache", "{}", "--replay-batch", "4", "--replay-buffer", "16"]
env = {{ RAYON_NUM_THREADS = "1" }}
depends_on = ["planner"]
stop_timeout_s = 20

[[node]]
name = "perception"
cmd = "perception"
args = ["--worlds", "2", "--scenario", "all", "--split", "train", "--seed", "0", "--learner-paced"]
depends_on = ["planner", "rewarder"]
"#,
        cache.display()
    )
}

#[test]
fn the_learner_replays_a_train_cache_and_refuses_a_val_one() {
    let scratch = tmpdir("replay_cache");
    let dir = scratch.path();
    let train = dir.join("cache-train");
    make_cache("train", &train);
    let launch = dir.join("launch.toml");
    std::fs::write(&launch, launch_text(&train)).unwrap();
    let session = dir.join("s");
    let mut run = launch_for("replay_cache", &launch, "20s", &session);
    let status = run
        .wait_exit(Duration::from_secs(120))
        .expect("launch did not end");
    let log = run.seen.join("\n");
    assert!(status.success(), "{log}");
    assert_eq!(
        run.count("L_match on scenes replayed from the IL's caches"),
        1,
        "{log}"
    );
    assert!(run.count("weights v2 applied") == 1, "{log}");
    // Updates were made and each drew its 4 replayed scenes from the 24 cached frames (the
    // stream goes round the cache again once it is read).
    let stopped = run
        .seen
        .iter()
        .find(|l| l.contains("replay stopped"))
        .unwrap_or_else(|| panic!("no replay summary: {log}"));
    let read: usize = stopped
        .split("scenes_read=")
        .nth(1)
        .and_then(|s| s.split_whitespace().next())
        .and_then(|s| s.parse().ok())
        .unwrap_or_else(|| panic!("no scenes_read in {stopped}"));
    assert!(read > 24, "{stopped}");
    assert!(stopped.contains("rejected=0"), "{stopped}");

    // Replaying `val` into training would tune on it: the learner refuses to start.
    let val = dir.join("cache-val");
    make_cache("val", &val);
    let err = failure(
        diver("replay_cache")
            .env("DIVER_DATA", data_dir())
            .env("DIVER_LAUNCH_FILE", &launch)
            .current_dir(env!("CARGO_MANIFEST_DIR"))
            .args([
                "rewarder",
                "--init-weights",
                "models/padg-diver.safetensors",
            ])
            .arg("--session-dir")
            .arg(dir.join("refused"))
            .arg("--replay-cache")
            .arg(&val),
    );
    assert!(
        err.contains("holds `val` scenes") && err.contains("`train`"),
        "{err}"
    );
}
