//! The whole pipeline as a user runs it: the default launch.toml (recorder, planner, rewarder,
//! perception on the real data, bridge) for a short session; then the recording is described,
//! and the planner is verified against it bit for bit.

#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is how a test reports

mod common;

use std::time::Duration;

use common::*;

#[test]
fn default_launch_trains_online_records_and_replays_bit_identically() {
    let data = data_dir();
    let scratch = tmpdir("pipeline");
    let dir = scratch.path();
    let port = free_port();
    let text = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/launch.toml"))
        .unwrap()
        .replace("tcp/127.0.0.1:7447", &format!("tcp/127.0.0.1:{port}"))
        .replace("\"--publish-every\", \"4\"", "\"--publish-every\", \"2\"");
    let path = dir.join("launch.toml");
    std::fs::write(&path, text).unwrap();
    let session = dir.join("s");
    let mut run = Running::spawn({
        let mut c = diver("pipeline");
        c.env("DIVER_DATA", &data)
            .current_dir(env!("CARGO_MANIFEST_DIR"))
            .arg("launch")
            .arg(&path)
            .arg("--for")
            .arg("25s")
            .arg("--session-dir")
            .arg(&session);
        c
    });
    let status = run
        .wait_exit(Duration::from_secs(120))
        .expect("launch did not end");
    assert!(status.success(), "{}", run.seen.join("\n"));
    // The learner's weights reached the planner, which swapped them in between frames.
    assert!(
        run.count("weights v2 applied") == 1,
        "{}",
        run.seen.join("\n")
    );
    assert!(run.count("perception stopped") == 1);
    let mcap = session.join("session.mcap");
    let out = stdout_of_success(diver("pipeline").arg("info").arg(&mcap).arg("--json"));
    let info: serde_json::Value = serde_json::from_str(&out).unwrap();
    let text = info.to_string();
    for topic in [
        "\"scene\"",
        "\"plan\"",
        "\"weights\"",
        "\"rewards\"",
        "\"metrics\"",
        "foxglove.SceneUpdate",
    ] {
        assert!(text.contains(topic), "{topic} missing from {text}");
    }
    let stdout = stdout_of_success(
        diver("pipeline")
            .arg("replay")
            .arg(&mcap)
            .args(["--verify", "planner"]),
    );
    assert!(stdout.contains(" 0 mismatches"), "{stdout}");
    let compared: u64 = stdout
        .split("verify planner: ")
        .nth(1)
        .and_then(|s| s.split_whitespace().next())
        .and_then(|n| n.parse().ok())
        .unwrap();
    assert!(compared >= 50, "only {compared} frames compared");
    assert!(session.join("learner/metrics.csv").is_file());

    // The online learner's checkpoint records the perception node's split (launch.toml runs
    // `--split train`), and imitation on the recorded session reads it from the recording.
    let ck_dir = session.join("learner/checkpoints");
    let latest = std::fs::read_to_string(ck_dir.join("latest")).unwrap();
    let meta = |p: &std::path::Path| {
        let bytes = std::fs::read(p).unwrap();
        let (_, m) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
        m.metadata().clone().unwrap_or_default()
    };
    let online = meta(&ck_dir.join(latest.trim()).join("weights.safetensors"));
    assert_eq!(online.get("diver.split").map(String::as_str), Some("train"));
    assert_eq!(online.get("diver.data_sha256").map(String::len), Some(64));
    assert!(
        online
            .get("diver.command")
            .is_some_and(|c| c.contains("rewarder")),
        "{online:?}"
    );
    stdout_of_success(
        diver("pipeline")
            .args(["train", "il", "--steps", "1", "--batch", "2", "--session"])
            .arg(&mcap)
            .arg("--out")
            .arg(dir.join("il")),
    );
    let il = meta(&dir.join("il/weights.safetensors"));
    assert_eq!(
        il.get("diver.split").map(String::as_str),
        Some("train"),
        "{il:?}"
    );
    assert_ne!(il.get("diver.data_sha256"), online.get("diver.data_sha256"));
    // Offline GRPO on the session: same split, same (session) data hash as imitation on it.
    stdout_of_success(
        diver("pipeline")
            .args([
                "train",
                "grpo",
                "--steps",
                "1",
                "--samplings",
                "2",
                "--session",
            ])
            .arg(&mcap)
            .arg("--out")
            .arg(dir.join("grpo")),
    );
    let grpo = meta(&dir.join("grpo/weights.safetensors"));
    assert_eq!(grpo.get("diver.split").map(String::as_str), Some("train"));
    assert_eq!(grpo.get("diver.data_sha256"), il.get("diver.data_sha256"));
    assert!(
        grpo.get("diver.command")
            .is_some_and(|c| c.contains("train grpo")),
        "{grpo:?}"
    );
}
