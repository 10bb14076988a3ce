//! Frames of the bus contract's shapes, a session written from them, and Python helpers.

#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is how a test reports
#![allow(dead_code)]

use std::path::Path;
use std::process::Command;

use diver_bus::{FrameLayout, OwnedFrame, TensorSpec, TensorsMut, TopicSpec, schema, topics};
use diver_recorder::{SessionWriter, WriterOptions};

pub const T: usize = 6;
pub const M: usize = 4;
pub const NA: usize = 4;
pub const NC: usize = 3;
pub const H: usize = 24;
pub const W: usize = 32;

fn frame(spec: &TopicSpec, specs: &[TensorSpec]) -> OwnedFrame {
    let layout = FrameLayout::new(specs).expect("test layout");
    let mut f = OwnedFrame::with_layout(&layout);
    f.header_mut().schema_id = spec.schema_id;
    f
}

/// A scene frame for world `world`, step `step` (values depend on both).
pub fn scene(world: u64, seq: u64, step: u64) -> OwnedFrame {
    let mut f = frame(
        &topics::SCENE,
        &[
            TensorSpec::f32(schema::scene::EGO.name, &[8]),
            TensorSpec::i32(schema::scene::COMMAND.name, &[1]),
            TensorSpec::f32(schema::scene::AGENTS.name, &[NA, 10]),
            TensorSpec::f32(schema::scene::MAP_LANES.name, &[3, 10, 3]),
            TensorSpec::f32(schema::scene::MAP_EDGES.name, &[2, 10, 3]),
            TensorSpec::u8(schema::scene::CAMERAS.name, &[NC, H, W, 3]),
            TensorSpec::f32(schema::scene::CAM_T.name, &[NC, 4, 4]),
            TensorSpec::f32(schema::scene::GT.name, &[T, 2]),
            TensorSpec::f32(schema::scene::REF_GTS.name, &[6, T, 2]),
            TensorSpec::i32(schema::scene::INFO.name, &[8]),
        ],
    );
    let s = step as f32;
    let h = f.header_mut();
    h.frame_id = world;
    h.sequence = seq;
    h.sim_time_ns = (step * 500_000_000) as i64;
    h.wall_time_ns = 1_700_000_000_000_000_000 + h.sim_time_ns;
    f.f32_mut(schema::scene::EGO.name)
        .unwrap()
        .copy_from_slice(&[
            s * 2.0,
            world as f32 * 10.0,
            0.1 * s,
            4.0,
            0.0,
            0.0,
            4.5,
            1.9,
        ]);
    f.i32_mut(schema::scene::COMMAND.name).unwrap()[0] = 1;
    for (i, a) in f
        .f32_mut(schema::scene::AGENTS.name)
        .unwrap()
        .chunks_exact_mut(10)
        .enumerate()
    {
        a.copy_from_slice(&[
            8.0 + 6.0 * i as f32,
            3.5 - i as f32,
            0.0,
            3.0,
            0.0,
            4.5,
            1.9,
            (i % 3) as f32,
            (i < 3) as u8 as f32,
            i as f32,
        ]);
    }
    for (l, lane) in f
        .f32_mut(schema::scene::MAP_LANES.name)
        .unwrap()
        .chunks_exact_mut(30)
        .enumerate()
    {
        for (p, pt) in lane.chunks_exact_mut(3).enumerate() {
            pt.copy_from_slice(&[
                -10.0 + 5.0 * p as f32,
                -3.5 + 3.5 * l as f32,
                (p < 8) as u8 as f32,
            ]);
        }
    }
    for (l, edge) in f
        .f32_mut(schema::scene::MAP_EDGES.name)
        .unwrap()
        .chunks_exact_mut(30)
        .enumerate()
    {
        for (p, pt) in edge.chunks_exact_mut(3).enumerate() {
            pt.copy_from_slice(&[-10.0 + 5.0 * p as f32, -5.25 + 10.5 * l as f32, 1.0]);
        }
    }
    for (i, px) in f
        .u8_mut(schema::scene::CAMERAS.name)
        .unwrap()
        .iter_mut()
        .enumerate()
    {
        *px = ((i as u64 + step * 7) % 251) as u8;
    }
    // Cameras looking forward, left and right, 1.5 m up (camera-from-ego).
    for (c, m) in f
        .f32_mut(schema::scene::CAM_T.name)
        .unwrap()
        .chunks_exact_mut(16)
        .enumerate()
    {
        let yaw = [0.0f32, 1.2, -1.2][c % 3];
        let (sn, cs) = yaw.sin_cos();
        // rows: camera x (right), y (down), z (forward) in ego coordinates
        let rows = [[sn, -cs, 0.0], [0.0, 0.0, -1.0], [cs, sn, 0.0]];
        let t = [0.0, 0.0, 1.5f32];
        for i in 0..3 {
            m[4 * i..4 * i + 3].copy_from_slice(&rows[i]);
            m[4 * i + 3] = -(rows[i][0] * t[0] + rows[i][1] * t[1] + rows[i][2] * t[2]);
        }
        m[15] = 1.0;
    }
    for (t, p) in f
        .f32_mut(schema::scene::GT.name)
        .unwrap()
        .chunks_exact_mut(2)
        .enumerate()
    {
        p.copy_from_slice(&[2.0 * (t + 1) as f32, 0.1 * s]);
    }
    for (k, p) in f
        .f32_mut(schema::scene::REF_GTS.name)
        .unwrap()
        .chunks_exact_mut(2)
        .enumerate()
    {
        let (m, t) = (k / T, k % T);
        p.copy_from_slice(&[
            2.0 * (t + 1) as f32,
            (m as f32 - 2.5) * 0.3 * (t + 1) as f32,
        ]);
    }
    f.i32_mut(schema::scene::INFO.name)
        .unwrap()
        .copy_from_slice(&[0, 0, 0, step as i32, world as i32, 0, 0, 6]);
    f
}

/// What a deterministic test planner answers to a scene: modes fanned around GT by the seed.
pub fn plan_for(scene: &OwnedFrame, weights_version: u64, seed: i64) -> OwnedFrame {
    let v = scene.view(false).unwrap();
    let gt = v.f32(schema::scene::GT.name).unwrap().data.to_vec();
    let mut f = frame(
        &topics::PLAN,
        &[
            TensorSpec::f32(schema::plan::MODES.name, &[M, T, 2]),
            TensorSpec::f32(schema::plan::SCORES.name, &[M]),
            TensorSpec::i32(schema::plan::CHOSEN.name, &[1]),
            TensorSpec::f32(schema::plan::TRAJECTORY.name, &[T, 2]),
            TensorSpec::i64(schema::plan::PLAN_INFO.name, &[4]),
        ],
    );
    let h = f.header_mut();
    h.frame_id = scene.header().frame_id;
    h.reply_to = scene.header().sequence;
    h.weights_version = weights_version;
    h.sim_time_ns = scene.header().sim_time_ns;
    let spread = ((seed % 7) as f32 + 1.0) * 0.1 + weights_version as f32 * 0.01;
    for (k, p) in f
        .f32_mut(schema::plan::MODES.name)
        .unwrap()
        .chunks_exact_mut(2)
        .enumerate()
    {
        let (m, t) = (k / T, k % T);
        p.copy_from_slice(&[
            gt[2 * t],
            gt[2 * t + 1] + (m as f32 - 1.5) * spread * (t + 1) as f32,
        ]);
    }
    f.f32_mut(schema::plan::SCORES.name)
        .unwrap()
        .copy_from_slice(&[0.1, 0.7, 0.4, 0.2]);
    f.i32_mut(schema::plan::CHOSEN.name).unwrap()[0] = 1;
    let chosen: Vec<f32> = f.f32_mut(schema::plan::MODES.name).unwrap()[T * 2..T * 4].to_vec();
    f.f32_mut(schema::plan::TRAJECTORY.name)
        .unwrap()
        .copy_from_slice(&chosen);
    f.i64_mut(schema::plan::PLAN_INFO.name)
        .unwrap()
        .copy_from_slice(&[
            seed,
            1,
            weights_version as i64,
            scene.header().sequence as i64,
        ]);
    f
}

pub fn map() -> OwnedFrame {
    let mut f = frame(
        &topics::MAP,
        &[
            TensorSpec::f32(schema::map::LANES.name, &[2, 10, 3]),
            TensorSpec::f32(schema::map::EDGES.name, &[2, 10, 3]),
        ],
    );
    for name in ["lanes", "edges"] {
        for (l, lane) in f.f32_mut(name).unwrap().chunks_exact_mut(30).enumerate() {
            for (p, pt) in lane.chunks_exact_mut(3).enumerate() {
                pt.copy_from_slice(&[10.0 * p as f32, 7.0 * l as f32, 1.0]);
            }
        }
    }
    f
}

pub fn json_frame(spec: &TopicSpec, json: &str) -> OwnedFrame {
    let mut f = frame(
        spec,
        &[TensorSpec::u8(schema::json::JSON.name, &[json.len()])],
    );
    f.u8_mut(schema::json::JSON.name)
        .unwrap()
        .copy_from_slice(json.as_bytes());
    f
}

pub fn weights(version: u64, bytes: &[u8]) -> OwnedFrame {
    let mut f = frame(
        &topics::WEIGHTS,
        &[TensorSpec::u8(
            schema::weights::SAFETENSORS.name,
            &[bytes.len()],
        )],
    );
    f.header_mut().weights_version = version;
    f.u8_mut(schema::weights::SAFETENSORS.name)
        .unwrap()
        .copy_from_slice(bytes);
    f
}

pub fn rewards(world: u64) -> OwnedFrame {
    let json = r#"{"group_mean": 0.5}"#;
    let mut f = frame(
        &topics::REWARDS,
        &[
            TensorSpec::f32(schema::rewards::REWARDS.name, &[M, 6]),
            TensorSpec::u8(schema::json::JSON.name, &[json.len()]),
        ],
    );
    f.header_mut().frame_id = world;
    for (i, r) in f
        .f32_mut(schema::rewards::REWARDS.name)
        .unwrap()
        .iter_mut()
        .enumerate()
    {
        *r = i as f32 * 0.1;
    }
    f.u8_mut(schema::json::JSON.name)
        .unwrap()
        .copy_from_slice(json.as_bytes());
    f
}

/// Fake safetensors bytes of weights `version`.
pub fn weights_bytes(version: u64) -> Vec<u8> {
    (0..4096u64)
        .map(|i| ((i * 31 + version * 17) % 256) as u8)
        .collect()
}

/// Plan seed of a scene (the test planner's "recorded seed").
pub fn seed_of(scene: &OwnedFrame) -> i64 {
    (scene.header().sequence * 1000 + scene.header().frame_id) as i64
}

/// Base log time of the synthetic sessions (UNIX ns).
pub const T0: u64 = 1_700_000_000_000_000_000;

/// Writes a synthetic session: config + map at t0, then `steps` steps of 2 worlds at `dt_ms`
/// (scene, plan, rewards), weights v1 at step 0 and v2 half way, metrics and an episode.
/// Returns the number of scene frames.
pub fn write_session(path: &Path, steps: u64, dt_ms: u64, opts: WriterOptions) -> u64 {
    let mut w = SessionWriter::create(path, opts).unwrap();
    let config =
        r#"{"seeds": {"perception": 1, "planner": 2}, "model": {"modes": 4}, "launch": "[nodes]"}"#;
    let mut t = T0;
    w.write_frame(
        &topics::CONFIG,
        &json_frame(&topics::CONFIG, config).view(false).unwrap(),
        t,
    )
    .unwrap();
    w.write_frame(&topics::MAP, &map().view(false).unwrap(), t)
        .unwrap();
    let mut version = 0;
    let mut seq = 0;
    for step in 0..steps {
        if step == 0 || step == steps / 2 {
            version += 1;
            let wf = weights(version, &weights_bytes(version));
            w.write_frame(&topics::WEIGHTS, &wf.view(false).unwrap(), t)
                .unwrap();
        }
        for world in 0..2 {
            let s = scene(world, seq, step);
            seq += 1;
            w.write_frame(&topics::SCENE, &s.view(false).unwrap(), t)
                .unwrap();
            let p = plan_for(&s, version, seed_of(&s));
            w.write_frame(&topics::PLAN, &p.view(false).unwrap(), t + 1_000_000)
                .unwrap();
            w.write_frame(
                &topics::REWARDS,
                &rewards(world).view(false).unwrap(),
                t + 2_000_000,
            )
            .unwrap();
        }
        let metrics = format!(r#"{{"loss": {}, "kl": 0.01}}"#, 1.0 / (step + 1) as f64);
        w.write_frame(
            &topics::METRICS,
            &json_frame(&topics::METRICS, &metrics).view(false).unwrap(),
            t + 3_000_000,
        )
        .unwrap();
        t += dt_ms * 1_000_000;
    }
    w.write_frame(
        &topics::EPISODE,
        &json_frame(&topics::EPISODE, r#"{"score": 0.9}"#)
            .view(false)
            .unwrap(),
        t,
    )
    .unwrap();
    w.finish().unwrap();
    seq
}

/// A scratch folder for one test, removed when it drops; set `DIVER_KEEP_TEST_DIRS=1` to keep it
/// for a post-mortem. (Each pipeline run writes ~150 MB; 100 leaked folders filled a CI disk.)
pub fn tmp_dir(name: &str) -> tempfile::TempDir {
    let mut d = tempfile::Builder::new()
        .prefix(&format!("diver-recorder-{name}-"))
        .tempdir()
        .unwrap();
    d.disable_cleanup(std::env::var_os("DIVER_KEEP_TEST_DIRS").is_some());
    d
}

/// Python with the reference MCAP packages, or `None` (test skipped) when they are missing and
/// `CI` is unset. With `CI` set, missing packages fail the test.
pub fn python() -> Option<&'static str> {
    let ok = Command::new("python3")
        .args([
            "-c",
            "import mcap, mcap_protobuf, foxglove_schemas_protobuf, numpy",
        ])
        .output()
        .map(|o| o.status.success())
        .unwrap_or(false);
    if ok {
        return Some("python3");
    }
    let why = "python3 with mcap, mcap-protobuf-support, foxglove-schemas-protobuf, numpy not found \
               (pip install mcap mcap-protobuf-support foxglove-schemas-protobuf numpy)";
    if std::env::var_os("CI").is_some() {
        panic!("CI is set but {why}");
    }
    eprintln!("SKIPPED: {why}");
    None
}

/// Runs a checker script and parses its JSON line.
pub fn run_py(py: &str, script: &str, args: &[&Path]) -> serde_json::Value {
    let script = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/py")
        .join(script);
    let out = Command::new(py).arg(&script).args(args).output().unwrap();
    assert!(
        out.status.success(),
        "{} failed:\n{}\n{}",
        script.display(),
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap()
}
