//! The session file on its own: exact bytes, Foxglove channels, metadata and attachments,
//! an independent Python reader, unfinished and corrupt files, recover, verify.

#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is how a test reports

mod common;

use std::collections::BTreeMap;
use std::path::Path;

use diver_bus::schema;

use common::*;
use diver_bus::topics;
use diver_recorder::reader::{Item, McapFileReader};
use diver_recorder::{Frames, Recorded, RecorderError, SessionWriter, WriterOptions};
use prost::Message as _;

const STEPS: u64 = 20;

/// A recorded session in its own scratch folder, which lives as long as the returned guard.
fn session(name: &str) -> (tempfile::TempDir, std::path::PathBuf, u64) {
    let scratch = tmp_dir(name);
    let path = scratch.path().join("session.mcap");
    let scenes = write_session(&path, STEPS, 100, WriterOptions::default());
    (scratch, path, scenes)
}

#[test]
fn exact_channels_return_the_bytes_as_recorded() {
    let (_scratch, path, scenes) = session("exact");
    let mut seen = 0;
    let mut step_of_world = [0u64; 2];
    for r in Frames::open(&path).unwrap() {
        let Recorded::Frame(f) = r.unwrap() else {
            continue;
        };
        if f.spec.name != topics::SCENE.name {
            continue;
        }
        let world = f.frame.header().frame_id;
        let want = scene(
            world,
            f.frame.header().sequence,
            step_of_world[world as usize],
        );
        step_of_world[world as usize] += 1;
        assert_eq!(f.frame.header().as_bytes(), want.header().as_bytes());
        assert_eq!(f.frame.payload(), want.payload());
        seen += 1;
    }
    assert_eq!(seen, scenes);
}

#[test]
fn info_lists_channels_metadata_and_weights_once() {
    let (_scratch, path, scenes) = session("info");
    let info = diver_recorder::info(&path).unwrap();
    assert!(info.complete && info.warning.is_none());
    assert_eq!(info.channel("scene").unwrap().messages, scenes);
    assert_eq!(info.channel("plan").unwrap().messages, scenes);
    assert_eq!(info.channel("/viz/w0/scene").unwrap().messages, scenes / 2);
    assert_eq!(info.channel("/viz/w1/cam2").unwrap().messages, scenes / 2);
    assert!(
        info.channel("/viz/map").unwrap().messages >= 2,
        "map is re-published"
    );
    assert!(info.channel("/plot/rewards").is_some() && info.channel("/plot/metrics").is_some());
    // Weights are stored once: on the exact channel, not again as attachments.
    assert!(info.attachments.is_empty(), "{:?}", info.attachments);
    assert_eq!(info.channel("weights").unwrap().messages, 2);
    let weights = diver_recorder::verify::weights_by_version(&path).unwrap();
    assert_eq!(weights.keys().copied().collect::<Vec<_>>(), [1, 2]);
    assert_eq!(weights[&2], weights_bytes(2));
    let config = info
        .metadata
        .iter()
        .find(|(n, _)| n == "diver.config")
        .unwrap();
    assert!(config.1["seeds"].contains("planner"));
    assert!(
        (info.duration_s() - 2.0).abs() < 0.01,
        "{}",
        info.duration_s()
    );
    let text = diver_recorder::info::render(&info);
    assert!(text.contains("weights") && text.contains("foxglove.SceneUpdate"));
    println!("{text}");
}

#[test]
fn foxglove_channels_decode_with_prost() {
    let (_scratch, path, _) = session("prost");
    let mut schemas: BTreeMap<u16, String> = BTreeMap::new();
    let mut channel_schema: BTreeMap<u16, (String, String)> = BTreeMap::new();
    let mut decoded = 0;
    for item in McapFileReader::open(&path).unwrap() {
        match item.unwrap() {
            Item::Schema { id, name, .. } => {
                schemas.insert(id, name);
            }
            Item::Channel {
                id,
                schema_id,
                topic,
                ..
            } => {
                channel_schema.insert(id, (topic, schemas[&schema_id].clone()));
            }
            Item::Message {
                channel_id, data, ..
            } => {
                let (topic, schema) = &channel_schema[&channel_id];
                match schema.as_str() {
                    "foxglove.SceneUpdate" => {
                        let u = foxglove::messages::SceneUpdate::decode(data.as_slice()).unwrap();
                        if topic.ends_with("/scene") {
                            let agents = u
                                .entities
                                .iter()
                                .find(|e| e.id == schema::scene::AGENTS.name)
                                .unwrap();
                            assert_eq!(agents.cubes.len(), 3, "only valid agents");
                            let refs = u
                                .entities
                                .iter()
                                .find(|e| e.id == schema::scene::REF_GTS.name)
                                .unwrap();
                            assert_eq!(refs.lines.len(), 6);
                        }
                        if topic.ends_with("/plan") {
                            let modes = &u.entities[0];
                            assert_eq!(modes.lines.len(), M);
                            let chosen = modes.lines.last().unwrap();
                            assert!(chosen.thickness > modes.lines[0].thickness);
                        }
                        decoded += 1;
                    }
                    "foxglove.FrameTransform" => {
                        let tf =
                            foxglove::messages::FrameTransform::decode(data.as_slice()).unwrap();
                        if tf.child_frame_id.contains("cam") {
                            // The camera sits 1.5 m above the ego origin.
                            assert!(tf.parent_frame_id.starts_with("ego"));
                            let t = tf.translation.unwrap();
                            assert!(t.x.abs() < 1e-5 && t.y.abs() < 1e-5, "{t:?}");
                            assert!((t.z - 1.5).abs() < 1e-5, "{t:?}");
                        } else {
                            assert_eq!(tf.parent_frame_id, "world");
                        }
                        decoded += 1;
                    }
                    "foxglove.RawImage" => {
                        let img = foxglove::messages::RawImage::decode(data.as_slice()).unwrap();
                        assert_eq!(
                            (img.width, img.height, img.data.len()),
                            (W as u32, H as u32, W * H * 3)
                        );
                        decoded += 1;
                    }
                    _ => {}
                }
            }
            _ => {}
        }
    }
    assert!(decoded > 0);
}

#[test]
fn python_reference_reader_decodes_every_foxglove_channel_and_the_exact_scene() {
    let Some(py) = python() else { return };
    let (_scratch, path, scenes) = session("python");
    let out = run_py(py, "check_mcap.py", &[&path]);
    let info = diver_recorder::info(&path).unwrap();
    for c in &info.channels {
        assert_eq!(
            out["channels"][&c.topic].as_u64(),
            Some(c.messages),
            "{}",
            c.topic
        );
    }
    assert_eq!(out["exact"]["frames"].as_u64(), Some(scenes));
    assert_eq!(
        out["exact"]["tensors"]["cameras"],
        serde_json::json!([NC, H, W, 3])
    );
    assert!(out["foxglove"]["foxglove.SceneUpdate"].as_u64().unwrap() > 0);
    assert!(out["foxglove"]["foxglove.RawImage"].as_u64().unwrap() > 0);
    assert!(out["foxglove"]["json"].as_u64().unwrap() > 0);
    println!("python checker: {out}");
}

/// Writes `flushed` steps and flushes, then more frames that never reach a flush, and drops
/// the writer without finishing (what `kill -9` leaves on disk). Returns scenes flushed.
fn unfinished(path: &Path, flushed: u64) -> u64 {
    let mut w = SessionWriter::create(path, WriterOptions::default()).unwrap();
    for step in 0..flushed + 30 {
        if step == flushed {
            w.flush().unwrap();
        }
        let s = scene(0, step, step);
        w.write_frame(&topics::SCENE, &s.view(false).unwrap(), T0 + step * 1000)
            .unwrap();
    }
    std::mem::forget(w);
    flushed
}

#[test]
fn unfinished_file_is_read_up_to_the_last_flush_and_recovered() {
    let scratch = tmp_dir("unfinished");
    let dir = scratch.path();
    let killed = dir.join("killed.mcap");
    let flushed = unfinished(&killed, 25);
    let info = diver_recorder::info(&killed).unwrap();
    assert!(!info.complete);
    assert!(
        info.warning.as_deref().unwrap().contains("unfinished"),
        "{:?}",
        info.warning
    );
    let scenes = info.channel("scene").unwrap().messages;
    assert!(scenes >= flushed, "{scenes} < {flushed}");
    let out = dir.join("recovered.mcap");
    let report = diver_recorder::recover(&killed, &out).unwrap();
    assert!(!report.input_complete);
    let rec = diver_recorder::info(&out).unwrap();
    assert!(rec.complete);
    assert_eq!(rec.channel("scene").unwrap().messages, scenes);
    if let Some(py) = python() {
        let k = run_py(py, "check_killed.py", &[&killed]);
        assert!(k["channels"]["scene"].as_u64().unwrap() >= flushed, "{k}");
        let r = run_py(py, "check_mcap.py", &[&out]);
        assert_eq!(r["exact"]["frames"].as_u64(), Some(scenes));
    }
}

#[test]
fn corrupt_bytes_are_skipped_and_the_damage_names_the_offset() {
    let (_scratch, path, _) = session("corrupt");
    let good = std::fs::read(&path).unwrap();
    let whole = diver_recorder::info(&path).unwrap();
    // The middle of the largest chunk: a flip in the message indexes after it would be ignored
    // by a streaming reader (and rightly so), so aim where the messages are.
    let mid = largest_chunk_middle(&good);
    let mut bad = good.clone();
    for b in &mut bad[mid..mid + 64] {
        *b ^= 0x5a;
    }
    let bad_path = path.with_file_name("bad.mcap");
    std::fs::write(&bad_path, &bad).unwrap();
    let info = diver_recorder::info(&bad_path).unwrap();
    let d = info.damage.first().expect("the damage is reported");
    assert!(
        d.start as usize <= mid && d.end as usize >= mid + 64,
        "damage {d:?} does not cover bytes {mid}..{}",
        mid + 64
    );
    let msg = d.describe();
    assert!(msg.contains(&d.start.to_string()), "{msg}");
    assert!(
        info.messages < whole.messages && info.messages > 0,
        "{}",
        info.messages
    );
    assert!(diver_recorder::info::render(&info).contains("WARNING skipped damaged"));
    println!("{msg}");
    // Damage anywhere: an error or a tolerant read, never a panic.
    for k in 1..40 {
        let at = good.len() * k / 40;
        let mut bad = good.clone();
        for b in &mut bad[at..(at + 16).min(good.len())] {
            *b = b.wrapping_add(0x33);
        }
        std::fs::write(&bad_path, &bad).unwrap();
        let _ = diver_recorder::info(&bad_path);
        let _ = Frames::open(&bad_path).map(|f| f.count());
    }
    std::fs::write(&bad_path, b"not an mcap file").unwrap();
    assert!(matches!(
        diver_recorder::info(&bad_path),
        Err(RecorderError::NotMcap { .. })
    ));
}

#[test]
fn verify_reproduces_recorded_plans_and_catches_a_different_planner() {
    let (_scratch, path, scenes) = session("verify");
    let weights = diver_recorder::verify::weights_by_version(&path).unwrap();
    assert_eq!(weights.keys().copied().collect::<Vec<_>>(), [1, 2]);
    let mut same =
        |s: &diver_recorder::RecordedScene<'_>| -> anyhow::Result<diver_bus::OwnedFrame> {
            anyhow::ensure!(
                s.weights == Some(weights_bytes(s.weights_version).as_slice()),
                "weights"
            );
            anyhow::ensure!(s.metadata["diver.config"].contains_key("seeds"), "config");
            Ok(plan_for(
                s.scene,
                s.weights_version,
                s.plan_info[diver_bus::schema::plan::info::SEED],
            ))
        };
    let report = diver_recorder::verify(&path, &mut same).unwrap();
    assert_eq!(report.frames_compared, scenes);
    assert_eq!(report.mismatches, 0, "{:?}", report.details);
    assert_eq!(report.weights_versions, [1, 2]);
    let mut other =
        |s: &diver_recorder::RecordedScene<'_>| -> anyhow::Result<diver_bus::OwnedFrame> {
            Ok(plan_for(
                s.scene,
                s.weights_version,
                s.plan_info[diver_bus::schema::plan::info::SEED] + 1,
            ))
        };
    let report = diver_recorder::verify(&path, &mut other).unwrap();
    assert_eq!(report.mismatches, scenes);
    assert!(report.details[0].contains("modes"), "{:?}", report.details);
}

/// Byte offset of the middle of the file's largest chunk record (MCAP op 0x06), walking the
/// records from the magic.
fn largest_chunk_middle(file: &[u8]) -> usize {
    let (mut at, mut best) = (8usize, (0u64, 0usize));
    while at + 9 <= file.len() {
        let op = file[at];
        let len = u64::from_le_bytes(file[at + 1..at + 9].try_into().unwrap());
        if op == 0x06 && len > best.0 {
            best = (len, at + 9 + len as usize / 2);
        }
        if op == 0x0f {
            break;
        }
        at += 9 + len as usize;
    }
    assert!(best.0 > 128, "no chunk in the file");
    best.1
}
