//! The `diver` binary on a session folder: `info` reports each file and the totals, `replay`
//! publishes the files' frames in order as one session, and `recover` keeps every intact chunk
//! of a damaged file and says what it lost.

#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is how a test reports

mod common;

use std::path::Path;

use common::*;
use diver_bus::{FrameLayout, OwnedFrame, TensorSpec, TensorsMut, schema, topics};
use diver_recorder::{SessionWriter, WriterOptions};

/// A finished file of scene frames with sequences `seqs`, one chunk per frame.
fn write_file(path: &Path, seqs: std::ops::Range<u64>) {
    let layout = FrameLayout::new(&[TensorSpec::f32(schema::scene::EGO.name, &[8])]).unwrap();
    let opts = WriterOptions {
        foxglove: false,
        ..WriterOptions::default()
    };
    let mut w = SessionWriter::create(path, opts).unwrap();
    for s in seqs {
        let mut f = OwnedFrame::with_layout(&layout);
        f.header_mut().schema_id = topics::SCENE.schema_id;
        f.header_mut().sequence = s;
        f.f32_mut(schema::scene::EGO.name).unwrap()[0] = s as f32;
        let t = 1_700_000_000_000_000_000 + s * 100_000_000;
        w.write_frame(&topics::SCENE, &f.view(false).unwrap(), t)
            .unwrap();
        w.flush().unwrap();
    }
    w.finish().unwrap();
}

#[test]
fn info_replay_and_recover_take_a_session_folder() {
    let scratch = tmpdir("folder");
    let dir = scratch.path().join("session");
    std::fs::create_dir_all(&dir).unwrap();
    write_file(&dir.join("session.mcap"), 0..6);
    write_file(&dir.join("session-001.mcap"), 6..10);

    let out = stdout_of_success(diver("folder").arg("info").arg(&dir).arg("--json"));
    let j: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(j["files"].as_array().map(Vec::len), Some(2), "{j}");
    assert_eq!(j["topics"]["scene"]["messages"].as_u64(), Some(10), "{j}");

    let out = stdout_of_success(diver("folder").arg("replay").arg(&dir).args([
        "--as-fast-as-possible",
        "--topics",
        "scene",
    ]));
    let r: serde_json::Value = serde_json::from_str(out.lines().last().unwrap_or("")).unwrap();
    assert_eq!(r["published"]["scene"].as_u64(), Some(10), "{r}");

    // Four bytes flipped inside the data of the third chunk: that one frame is lost.
    let first = dir.join("session.mcap");
    let chunks: Vec<(u64, u64)> = diver_recorder::reader::McapFileReader::open(&first)
        .unwrap()
        .filter_map(|i| match i.unwrap() {
            diver_recorder::reader::Item::Chunk {
                offset, compressed, ..
            } => Some((offset, compressed)),
            _ => None,
        })
        .collect();
    let (offset, compressed) = chunks[2];
    // op + length + the chunk header with "zstd", then the compressed data.
    let at = (offset + 9 + 44 + compressed / 2) as usize;
    let mut bytes = std::fs::read(&first).unwrap();
    for b in &mut bytes[at..at + 4] {
        *b ^= 0xff;
    }
    let bad = scratch.path().join("bad.mcap");
    std::fs::write(&bad, &bytes).unwrap();
    let fixed = scratch.path().join("fixed.mcap");
    let out = stdout_of_success(diver("folder").arg("recover").arg(&bad).arg(&fixed));
    assert!(out.contains("skipped 1 damaged stretches"), "{out}");
    let out = stdout_of_success(diver("folder").arg("info").arg(&fixed).arg("--json"));
    let j: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(j["complete"].as_bool(), Some(true), "{j}");
    assert_eq!(j["messages"].as_u64(), Some(5), "{j}");
}

/// Real safetensors bytes (one tensor) whose metadata names `version`.
fn safetensors_of(version: u64) -> Vec<u8> {
    let values: Vec<u8> = (0..64u32)
        .flat_map(|i| (i as f32 * version as f32).to_le_bytes())
        .collect();
    let view =
        safetensors::tensor::TensorView::new(safetensors::Dtype::F32, vec![64], &values).unwrap();
    let meta =
        std::collections::HashMap::from([("diver.version".to_string(), version.to_string())]);
    safetensors::serialize([("w", view)], Some(meta)).unwrap()
}

/// A weights frame of the bus carrying `bytes`.
fn weights_frame(version: u64, bytes: &[u8]) -> OwnedFrame {
    let layout = FrameLayout::new(&schema::weights::layout(bytes.len())).unwrap();
    let mut f = OwnedFrame::with_layout(&layout);
    f.header_mut().schema_id = topics::WEIGHTS.schema_id;
    f.header_mut().weights_version = version;
    f.u8_mut(schema::weights::SAFETENSORS.name)
        .unwrap()
        .copy_from_slice(bytes);
    f
}

#[test]
fn weights_are_stored_once_and_any_version_extracts() {
    let scratch = tmpdir("weights");
    let dir = scratch.path().join("session");
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("session.mcap");
    let mut w = SessionWriter::create(&path, WriterOptions::default()).unwrap();
    let t0 = 1_700_000_000_000_000_000u64;
    for v in 1..=3u64 {
        let f = weights_frame(v, &safetensors_of(v));
        w.write_frame(&topics::WEIGHTS, &f.view(false).unwrap(), t0 + v)
            .unwrap();
    }
    // A split continuation carries the newest version so it opens alone (as an attachment).
    let carry = w.carry();
    w.finish().unwrap();
    let mut next =
        SessionWriter::create(&dir.join("session-001.mcap"), WriterOptions::default()).unwrap();
    next.resume(carry, t0 + 10).unwrap();
    next.finish().unwrap();
    let first = diver_recorder::info(&path).unwrap();
    assert!(first.attachments.is_empty(), "{:?}", first.attachments);
    assert_eq!(first.channel("weights").unwrap().messages, 3);

    let list = stdout_of_success(
        diver("weights")
            .args(["weights", "--list", "--json"])
            .arg(&dir),
    );
    let rows: serde_json::Value = serde_json::from_str(&list).unwrap();
    let versions: Vec<u64> = rows
        .as_array()
        .unwrap()
        .iter()
        .map(|r| r["version"].as_u64().unwrap())
        .collect();
    assert_eq!(versions, [1, 2, 3], "{list}");
    assert_eq!(rows[1]["metadata"]["diver.version"], "2", "{list}");

    let out = scratch.path().join("v2.safetensors");
    stdout_of_success(
        diver("weights")
            .args(["weights", "--version", "2", "-o"])
            .arg(&out)
            .arg(&dir),
    );
    assert_eq!(std::fs::read(&out).unwrap(), safetensors_of(2));
    // An existing file is never replaced without --force; a missing version names the others.
    let again = diver("weights")
        .args(["weights", "--version", "1", "-o"])
        .arg(&out)
        .arg(&dir)
        .output()
        .unwrap();
    assert!(!again.status.success());
    assert!(String::from_utf8_lossy(&again.stderr).contains("--force"));
    let missing = diver("weights")
        .args(["weights", "--version", "9", "-o"])
        .arg(scratch.path().join("v9.safetensors"))
        .arg(&dir)
        .output()
        .unwrap();
    assert!(!missing.status.success());
    assert!(String::from_utf8_lossy(&missing.stderr).contains("[1, 2, 3]"));
    // The newest by default, from the continuation file alone (its attachment).
    let newest = scratch.path().join("newest.safetensors");
    stdout_of_success(
        diver("weights")
            .args(["weights", "-o"])
            .arg(&newest)
            .arg(dir.join("session-001.mcap")),
    );
    assert_eq!(std::fs::read(&newest).unwrap(), safetensors_of(3));
}
