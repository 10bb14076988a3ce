//! The remote path: a real launch (synthetic source → bridge) watched over zenoh from Python
//! and from `diver monitor`; the bridge is read-only.

#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is how a test reports

mod common;

use std::time::Duration;

use common::*;
use diver_bus::{Bus, BusOptions, topics};
use zenoh::Wait;

/// The bench launch file on `port`, in a scratch folder that lives as long as the returned guard.
fn bench_launch(test: &str, port: u16) -> (tempfile::TempDir, std::path::PathBuf) {
    let scratch = tmpdir(test);
    let path = scratch.path().join("launch.toml");
    let text = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/examples/launch/bench.toml"
    ))
    .unwrap()
    .replace("tcp/127.0.0.1:7447", &format!("tcp/127.0.0.1:{port}"));
    std::fs::write(&path, text).unwrap();
    (scratch, path)
}

#[test]
fn python_client_and_monitor_receive_over_zenoh() {
    let port = free_port();
    let (_scratch, path) = bench_launch("pyclient", port);
    let mut launch = Running::spawn({
        let mut c = diver("pyclient");
        c.arg("launch")
            .arg(&path)
            .arg("--session-dir")
            .arg(path.parent().unwrap().join("s"));
        c
    });
    launch.wait_for("bridge listening", Duration::from_secs(30));
    let endpoint = format!("tcp/127.0.0.1:{port}");
    // diver monitor: the dashboard sees the topic and the live nodes.
    let text = stdout_of_success(diver("pyclient").args([
        "monitor",
        "--connect",
        &endpoint,
        "--for",
        "3s",
    ]));
    let last = text.rsplit("diver monitor").next().unwrap_or("");
    assert!(last.contains("scene"), "{text}");
    assert!(
        last.contains("nodes alive:") && last.contains("source") && last.contains("sink"),
        "{text}"
    );
    // diver monitor echo decodes the tensors.
    let out = diver("pyclient")
        .args([
            "monitor",
            "--connect",
            &endpoint,
            "--for",
            "10s",
            "echo",
            "scene",
            "--once",
        ])
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(text.contains("x            F32  [6, 2]"), "{text}");
    if require_python(&["zenoh", "numpy", "safetensors"]) {
        let text = stdout_of_success(
            std::process::Command::new("python3")
                .arg(concat!(env!("CARGO_MANIFEST_DIR"), "/examples/monitor.py"))
                .args(["--connect", &endpoint, "--count", "3", "--timeout", "20"]),
        );
        assert!(
            text.contains("scene seq=")
                && text.contains("x float32 [6, 2]")
                && text.contains("data uint8 [4096]"),
            "{text}"
        );
    }
    kill(launch.child.id() as i32, 2);
    let status = launch
        .wait_exit(Duration::from_secs(15))
        .expect("launch did not stop");
    assert!(status.success());
}

#[test]
fn remote_put_never_reaches_the_bus() {
    let port = free_port();
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let bus = Bus::with_options(
        "test_readonly",
        BusOptions {
            prefix: Some(prefix("readonly")),
            ..BusOptions::default()
        },
    )
    .unwrap();
    let mut sub = bus.subscriber(&topics::SCENE).unwrap();
    let mut bridge = Running::spawn({
        let mut c = diver("readonly");
        c.args(["bridge", "--endpoint", &endpoint, "--topic", "scene=0"]);
        c
    });
    bridge.wait_for("bridge listening", Duration::from_secs(30));
    let session = zenoh::open(diver_zenoh_config(&endpoint)).wait().unwrap();
    std::thread::sleep(Duration::from_millis(500));
    for _ in 0..20 {
        session.put("diver/scene", vec![0u8; 4096]).wait().unwrap();
        session.put("diver/weights", vec![1u8; 64]).wait().unwrap();
    }
    let got = sub.recv_timeout(Duration::from_millis(1500)).unwrap();
    assert!(got.is_none(), "a remote put reached the bus");
    assert_eq!(sub.stats().received + sub.stats().rejected, 0);
    drop(session);
}

fn diver_zenoh_config(endpoint: &str) -> zenoh::Config {
    let mut c = zenoh::Config::default();
    c.insert_json5("mode", "\"peer\"").unwrap();
    c.insert_json5("scouting/multicast/enabled", "false")
        .unwrap();
    c.insert_json5("connect/endpoints", &format!("[\"{endpoint}\"]"))
        .unwrap();
    c
}

/// The live Foxglove view: a real pipeline (perception → planner, and `diver viz`) watched by
/// an independent Python client speaking the Foxglove WebSocket protocol, which subscribes and
/// decodes a SceneUpdate of the world and one of its modes, and a camera image; every `/viz`
/// channel the shipped layout shows is advertised.
#[test]
fn foxglove_client_decodes_a_live_scene_update() {
    if !require_python(&["websockets", "foxglove_schemas_protobuf"]) {
        return;
    }
    let port = free_port();
    let scratch = tmpdir("foxglove");
    let launch = scratch.path().join("launch.toml");
    let root = env!("CARGO_MANIFEST_DIR");
    std::fs::write(
        &launch,
        format!(
            r#"
[session]
dir = "{dir}/s"
seed = 0

[[node]]
name = "planner"
cmd = "planner"
args = ["--seed", "0", "--checkpoint", "{root}/models/padg-il.safetensors"]
restart = "on-failure"

[[node]]
name = "viz"
cmd = "viz"
args = ["--port", "{port}", "--max-hz", "5"]
restart = "on-failure"

[[node]]
name = "perception"
cmd = "perception"
args = ["--worlds", "1", "--scenario", "all", "--seed", "3", "--rate", "5"]
restart = "on-failure"
depends_on = ["planner", "viz"]
"#,
            dir = scratch.path().display()
        ),
    )
    .unwrap();
    let mut run = Running::spawn({
        let mut c = diver("foxglove");
        c.arg("launch").arg(&launch).env("DIVER_DATA", data_dir());
        c
    });
    run.wait_for("foxglove server listening", Duration::from_secs(60));
    let out = std::process::Command::new("python3")
        .arg(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/tests/foxglove/live_client.py"
        ))
        .arg(format!("ws://127.0.0.1:{port}"))
        .args([
            "/viz/w0/scene",
            "/viz/w0/plan",
            "/viz/w0/cam0",
            "--timeout",
            "90",
        ])
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stdout).into_owned();
    kill(run.child.id() as i32, 2);
    let status = run.wait_exit(Duration::from_secs(20));
    assert!(
        out.status.success(),
        "{text}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_str(text.trim()).unwrap();
    assert_eq!(v["subprotocol"], "foxglove.sdk.v1", "{v}");
    let scene = &v["decoded"]["/viz/w0/scene"];
    assert_eq!(scene["schema"], "foxglove.SceneUpdate", "{v}");
    assert!(
        scene["entities"].as_u64().unwrap() >= 2,
        "ego and agents: {v}"
    );
    assert!(scene["cubes"].as_u64().unwrap() >= 1, "{v}");
    let plan = &v["decoded"]["/viz/w0/plan"];
    assert!(plan["lines"].as_u64().unwrap() >= 2, "the M modes: {v}");
    let cam = &v["decoded"]["/viz/w0/cam0"];
    assert!(
        cam["width"].as_u64().unwrap() > 0 && cam["bytes"].as_u64().unwrap() > 0,
        "{v}"
    );
    // The shipped layout only names channels the server serves.
    let layout = std::fs::read_to_string(format!("{root}/docs/foxglove-layout.json")).unwrap();
    let advertised: Vec<&str> = v["advertised"]
        .as_array()
        .unwrap()
        .iter()
        .filter_map(|t| t.as_str())
        .collect();
    let layout: serde_json::Value = serde_json::from_str(&layout).unwrap();
    let mut named = Vec::new();
    collect_viz_topics(&layout, &mut named);
    assert!(named.len() >= 5, "{named:?}");
    for t in &named {
        assert!(
            advertised.contains(&t.as_str()),
            "layout names {t}, not served: {advertised:?}"
        );
    }
    assert!(
        status.is_some_and(|s| s.success()),
        "launch did not stop cleanly"
    );
}

/// Every `/viz/...` topic a layout's panels name (map, lanes, scene, plan, cameras).
fn collect_viz_topics(v: &serde_json::Value, out: &mut Vec<String>) {
    match v {
        serde_json::Value::String(s) if s.starts_with("/viz/") => out.push(s.clone()),
        serde_json::Value::Object(m) => {
            for (k, x) in m {
                if k.starts_with("/viz/") {
                    out.push(k.clone());
                }
                collect_viz_topics(x, out);
            }
        }
        serde_json::Value::Array(a) => a.iter().for_each(|x| collect_viz_topics(x, out)),
        _ => {}
    }
}
