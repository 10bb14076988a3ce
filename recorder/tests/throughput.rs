//! Recorder throughput on realistic scene frames (3 cameras 48×96 RGB + depth, ~100 KB):
//! `cargo test -p diver-recorder --release --test throughput -- --ignored --nocapture`.

#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is how a test reports

mod common;

use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use common::*;
use diver_bus::{
    Bus, BusOptions, FrameLayout, OwnedFrame, PREFIX_ENV, TensorSpec, TensorsMut, schema, topics,
};
use diver_recorder::{SessionWriter, WriterOptions};

const FRAMES: u64 = 1500;

fn big_scene(seq: u64) -> OwnedFrame {
    let layout = FrameLayout::new(&[
        TensorSpec::f32(schema::scene::EGO.name, &[8]),
        TensorSpec::f32(schema::scene::AGENTS.name, &[32, 10]),
        TensorSpec::f32(schema::scene::AGENT_HIST.name, &[32, 5, 3]),
        TensorSpec::f32(schema::scene::MAP_LANES.name, &[16, 20, 3]),
        TensorSpec::f32(schema::scene::MAP_EDGES.name, &[16, 20, 3]),
        TensorSpec::u8(schema::scene::CAMERAS.name, &[3, 48, 96, 3]),
        TensorSpec::f32(schema::scene::DEPTH.name, &[3, 48, 96]),
        TensorSpec::f32(schema::scene::CAM_K.name, &[3, 3, 3]),
        TensorSpec::f32(schema::scene::CAM_T.name, &[3, 4, 4]),
        TensorSpec::f32(schema::scene::GT.name, &[6, 2]),
        TensorSpec::f32(schema::scene::REF_GTS.name, &[6, 6, 2]),
        TensorSpec::i32(schema::scene::INFO.name, &[8]),
    ])
    .unwrap();
    let mut f = OwnedFrame::with_layout(&layout);
    f.header_mut().schema_id = topics::SCENE.schema_id;
    f.header_mut().sequence = seq;
    f.header_mut().frame_id = seq % 4;
    // Semantic renders: flat colour regions (compress like the real ones), depth a ramp.
    for (i, px) in f
        .u8_mut(schema::scene::CAMERAS.name)
        .unwrap()
        .iter_mut()
        .enumerate()
    {
        *px = [40u8, 200, 90, 128][((i / 3 / 96 + seq as usize) / 12) % 4];
    }
    for (i, d) in f
        .f32_mut(schema::scene::DEPTH.name)
        .unwrap()
        .iter_mut()
        .enumerate()
    {
        // Sensor-like noise in the low bits, different in every frame.
        let noise = ((i as u64 * 2_654_435_761 + seq * 97) % 1000) as f32 * 1e-3;
        *d = 2.0 + (i % 96) as f32 * 0.25 + noise;
    }
    f.f32_mut(schema::scene::EGO.name)
        .unwrap()
        .copy_from_slice(&[seq as f32, 0.0, 0.0, 5.0, 0.0, 0.0, 4.5, 1.9]);
    f
}

#[test]
#[ignore = "benchmark"]
fn writer_throughput() {
    let scratch = tmp_dir("tp_writer");
    let dir = scratch.path();
    let frames: Vec<OwnedFrame> = (0..FRAMES).map(big_scene).collect();
    let mut w = SessionWriter::create(&dir.join("w.mcap"), WriterOptions::default()).unwrap();
    let t = Instant::now();
    for i in 0..FRAMES {
        let f = &frames[i as usize];
        w.write_frame(&topics::SCENE, &f.view(false).unwrap(), T0 + i * 50_000_000)
            .unwrap();
    }
    let stats = w.finish().unwrap();
    let s = t.elapsed().as_secs_f64();
    println!(
        "writer: {FRAMES} scene frames of {} B in {s:.2} s: {:.0} msgs/s, {:.1} MB/s in, file {:.1} MB ({} Foxglove msgs)",
        stats.frame_bytes / FRAMES,
        FRAMES as f64 / s,
        stats.frame_bytes as f64 / 1e6 / s,
        stats.file_bytes as f64 / 1e6,
        stats.foxglove
    );
}

#[test]
#[ignore = "benchmark"]
fn recorder_process_throughput() {
    let scratch = tmp_dir("tp_proc");
    let dir = scratch.path();
    let out = dir.join("session.mcap");
    let prefix = format!("dvr_{}_tp_", std::process::id());
    let bus = Bus::with_options(
        "publisher",
        BusOptions {
            prefix: Some(prefix.clone()),
            ..Default::default()
        },
    )
    .unwrap();
    let ready = bus.ready_listener("recorder").unwrap();
    let mut rec = Command::new(env!("CARGO_BIN_EXE_diver-recorder"))
        .args(["record", "--out"])
        .arg(&out)
        .env(PREFIX_ENV, &prefix)
        .env("RUST_LOG", "warn")
        .stdout(Stdio::piped())
        .spawn()
        .unwrap();
    assert!(ready.wait(Duration::from_secs(20)).unwrap());
    let frames: Vec<OwnedFrame> = (0..FRAMES).map(big_scene).collect();
    let mut p = bus.publisher(&topics::SCENE).unwrap();
    let t = Instant::now();
    for i in 0..FRAMES {
        let f = &frames[i as usize];
        let mut h = *f.header();
        h.sequence = i;
        p.send_raw(&h, f.payload()).unwrap();
    }
    let send_s = t.elapsed().as_secs_f64();
    std::thread::sleep(Duration::from_millis(300));
    Command::new("kill")
        .args(["-INT", &rec.id().to_string()])
        .status()
        .unwrap();
    let mut s = String::new();
    std::io::Read::read_to_string(rec.stdout.as_mut().unwrap(), &mut s).unwrap();
    let _ = rec.wait();
    let report: serde_json::Value = serde_json::from_str(s.lines().last().unwrap()).unwrap();
    let bytes = report["stats"]["frame_bytes"].as_f64().unwrap();
    println!(
        "recorder process: {} scene frames published (lossless) in {send_s:.2} s: {:.0} msgs/s, {:.1} MB/s; \
         blocked sends {}, dropped {}; file {:.1} MB; gaps {}",
        report["stats"]["exact"]["scene"],
        FRAMES as f64 / send_s,
        bytes / 1e6 / send_s,
        p.stats().blocked.load(std::sync::atomic::Ordering::Relaxed),
        p.stats().dropped.load(std::sync::atomic::Ordering::Relaxed),
        report["stats"]["file_bytes"].as_f64().unwrap() / 1e6,
        report["gaps"]["scene"],
    );
    assert_eq!(report["stats"]["exact"]["scene"].as_u64(), Some(FRAMES));
}
