//! The `diver` binary on a session folder: `info` reports each file and the totals, `replay`
//! publishes the files' frames in order as one session, and `recover` keeps every intact chunk
//! of a damaged file and says what it lost.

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
