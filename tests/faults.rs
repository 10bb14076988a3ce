//! Fault injection on the real default pipeline (issue: crash-safe pipeline). `diver bench
//! faults` runs `launch.toml` and SIGKILLs planner, rewarder, perception and recorder in turn
//! (the launcher restarts each), then SIGSTOPs the planner for longer than the plan timeout;
//! this test asserts on its JSON and opens every session file with the Python `mcap` reader.
//! The 10-minute version (RSS flatness) is `diver bench faults` with its defaults. The IPC
//! bench lives here too: one more root test binary would link candle and zenoh once more.

#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is how a test reports

mod common;

use std::time::Duration;

use common::*;

#[test]
fn kill_each_node_in_turn_loses_nothing_recorded_and_never_stalls() {
    let data = data_dir();
    let scratch = tmpdir("faults");
    let dir = scratch.path();
    let port = free_port();
    let text = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/launch.toml"))
        .unwrap()
        .replace("tcp/127.0.0.1:7447", &format!("tcp/127.0.0.1:{port}"));
    let launch = dir.join("launch.toml");
    std::fs::write(&launch, text).unwrap();
    let session = dir.join("s");
    let mut run = Running::spawn({
        let mut c = diver("faults");
        c.env("DIVER_DATA", &data)
            .current_dir(env!("CARGO_MANIFEST_DIR"))
            .args(["bench", "faults", "--json", "--for", "54s", "--every", "9s"])
            .args(["--stop-for", "3s", "--rss-warmup", "10s"])
            .arg("--launch")
            .arg(&launch)
            .arg("--session-dir")
            .arg(&session);
        c
    });
    let status = run
        .wait_exit(Duration::from_secs(240))
        .expect("bench faults did not end");
    let all = run.seen.join("\n");
    assert!(status.success(), "{all}");
    let json_start = all
        .find("{\n")
        .unwrap_or_else(|| panic!("no JSON in {all}"));
    let json_end = all
        .rfind("\n}")
        .unwrap_or_else(|| panic!("no JSON end in {all}"));
    let r: serde_json::Value = serde_json::from_str(&all[json_start..json_end + 2])
        .unwrap_or_else(|e| panic!("{e}: {all}"));
    let faults = r["faults"].as_array().unwrap();
    let injected: Vec<(&str, &str)> = faults
        .iter()
        .map(|f| (f["node"].as_str().unwrap(), f["signal"].as_str().unwrap()))
        .collect();
    assert_eq!(
        injected,
        [
            ("planner", "SIGKILL"),
            ("rewarder", "SIGKILL"),
            ("perception", "SIGKILL"),
            ("recorder", "SIGKILL"),
            ("planner", "SIGSTOP"),
        ],
        "{r:#}"
    );
    assert_eq!(r["launcher_exit"], 0, "{r:#}");
    // Every killed node came back, and plans flowed again within 2 s of each restart/SIGCONT.
    for f in faults {
        assert!(f["back_at_s"].is_number(), "never back: {f}\n{r:#}");
        if f["node"] != "rewarder" && f["node"] != "recorder" {
            let after = f["first_plan_after_s"]
                .as_f64()
                .unwrap_or_else(|| panic!("no plan after {f}\n{r:#}"));
            assert!(after <= 2.0, "plans resumed {after} s after {f}\n{r:#}");
        }
    }
    // Nothing published while the recorder was alive is missing from the session's files.
    assert_eq!(r["lost_while_recording"], 0, "{r:#}");
    let files = r["files"].as_array().unwrap();
    assert!(
        files.len() >= 2,
        "the restarted recorder must write a second file, not overwrite: {r:#}"
    );
    for f in files {
        assert!(f["messages"].as_u64().unwrap() > 0, "{f}");
    }
    // The learner resumed: newer versions after its restart, none refused by the planner.
    assert_eq!(r["weights_monotonic"], true, "{r:#}");
    assert_eq!(r["rejected_weights_logged"], 0, "{r:#}");
    assert!(r["weights_after_restart"][0].as_u64().unwrap() > 1, "{r:#}");
    assert!(
        r["topics"]["plan"]["messages"].as_u64().unwrap() > 100,
        "{r:#}"
    );
    // Each file opens in the independent Python reader, with the same frame count.
    if require_python(&["mcap"]) {
        for f in files {
            let path = f["file"].as_str().unwrap();
            let out = std::process::Command::new("python3")
                .arg("-c")
                .arg(
                    "import sys\nfrom mcap.reader import make_reader\n\
                     r = make_reader(open(sys.argv[1], 'rb'))\n\
                     s = r.get_summary()\n\
                     assert s is not None, 'no summary'\n\
                     n = sum(1 for _, c, _ in r.iter_messages() if c.message_encoding == 'diver.frame')\n\
                     print(n)",
                )
                .arg(path)
                .output()
                .unwrap();
            assert!(
                out.status.success(),
                "{path}: {}",
                String::from_utf8_lossy(&out.stderr)
            );
            let n: u64 = String::from_utf8_lossy(&out.stdout).trim().parse().unwrap();
            assert_eq!(n, f["messages"].as_u64().unwrap(), "{path}");
        }
    }
}

/// `diver bench ipc` measures diver's bus and, in the same run, the bare iceoryx2 floor, and
/// reports the two ratios the performance issue sets targets on.
#[test]
fn bench_ipc_reports_the_floor_of_the_same_run() {
    let out = stdout_of_success(diver("bench_ipc").args([
        "bench",
        "ipc",
        "--json",
        "--samples",
        "20",
        "--idle-secs",
        "0.2",
    ]));
    let v: serde_json::Value = serde_json::from_str(out.trim()).unwrap();
    for transport in ["iceoryx2", "floor", "zenoh"] {
        for size in ["1024", "16777216"] {
            let p50 = v[transport][size]["p50_us"].as_f64().unwrap_or(f64::NAN);
            assert!(p50 > 0.0 && p50 < 1e6, "{transport} {size}: {v}");
        }
    }
    let r = v["ratio_1k_over_floor"].as_f64().unwrap_or(f64::NAN);
    assert!(r > 0.0 && r.is_finite(), "{v}");
}

/// `diver bench pipeline`: the default launch unpaced, with the learner's accounting of what it
/// trained on read back from the recorded session and each node's CPU share from /proc.
#[test]
fn bench_pipeline_accounts_for_every_rollout() {
    let scratch = tmpdir("bench_pipeline");
    let out = stdout_of_success(
        diver("bench_pipeline")
            .current_dir(env!("CARGO_MANIFEST_DIR"))
            .env("DIVER_DATA", data_dir())
            .args([
                "bench", "pipeline", "--for", "20s", "--warmup", "6s", "--json",
            ])
            .arg("--session-dir")
            .arg(scratch.path().join("s")),
    );
    let v: serde_json::Value = serde_json::from_str(out.trim()).unwrap();
    let n = |k: &str| v[k].as_u64().unwrap();
    assert!(
        n("scenes") > 0 && n("rollouts_offered") > 0 && n("updates") > 0,
        "{v}"
    );
    assert_eq!(
        n("rollouts_trained")
            + n("rollouts_skipped")
            + n("rollouts_refused")
            + n("rollouts_waiting"),
        n("rollouts_offered"),
        "{v}"
    );
    assert!(!v["paced"].as_bool().unwrap(), "{v}");
    // launch.toml paces perception by the learner's backlog, not by a clock: whatever the
    // machine's speed, the learner trains on (nearly) every rollout.
    assert!(v["learner_paced"].as_bool().unwrap(), "{v}");
    assert!(v["trained_fraction"].as_f64().unwrap() >= 0.9, "{v}");
    for node in ["perception", "planner", "rewarder"] {
        let c = v["cpu_cores"][node].as_f64().unwrap_or(-1.0);
        assert!(c > 0.0 && c <= 2.05, "{node}: {v}");
    }
}
