//! Damage inside a real recording: a chunk with flipped bytes, a cut-off tail and a chunk
//! whose length field is damaged. Recover (and info) keep every message of every intact chunk,
//! report what was lost, and the recovered file opens in the Python `mcap` reader.

#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is how a test reports

mod common;

use std::path::Path;
use std::process::Command;

use common::*;
use diver_recorder::reader::{Item, McapFileReader};
use diver_recorder::{WriterOptions, info, recover};

/// Steps of the session: enough for a dozen chunks of 64 KiB.
const STEPS: u64 = 40;

/// Offset, record length and message count of each chunk of a file, in file order.
struct ChunkMap {
    chunks: Vec<(u64, u64, u64)>,
    total: u64,
}

fn chunk_map(path: &Path) -> ChunkMap {
    let mut chunks: Vec<(u64, u64, u64)> = Vec::new();
    let mut total = 0;
    for item in McapFileReader::open(path).unwrap() {
        match item.unwrap() {
            Item::Chunk {
                offset,
                compression,
                compressed,
                ..
            } => {
                // op + length, then start/end time, size, crc, compression string, data length.
                let len = 9 + 8 + 8 + 8 + 4 + 4 + compression.len() as u64 + 8 + compressed;
                chunks.push((offset, len, 0));
            }
            Item::Message { .. } => {
                total += 1;
                if let Some(c) = chunks.last_mut() {
                    c.2 += 1;
                }
            }
            _ => {}
        }
    }
    ChunkMap { chunks, total }
}

/// A real session of many small chunks, in its own scratch folder.
fn recording(name: &str) -> (tempfile::TempDir, std::path::PathBuf, ChunkMap) {
    let scratch = tmp_dir(name);
    let path = scratch.path().join("session.mcap");
    write_session(
        &path,
        STEPS,
        100,
        WriterOptions {
            chunk_size: 64 << 10,
            ..WriterOptions::default()
        },
    );
    let map = chunk_map(&path);
    assert!(map.chunks.len() >= 8, "{} chunks", map.chunks.len());
    assert_eq!(map.total, info(&path).unwrap().messages);
    (scratch, path, map)
}

/// Messages and the statistics' message count as the Python reference reader sees them.
fn python_counts(path: &Path) -> Option<(u64, u64)> {
    let py = python()?;
    let script = "import sys, json\n\
                  from mcap.reader import make_reader\n\
                  with open(sys.argv[1], 'rb') as f:\n\
                  \x20   r = make_reader(f)\n\
                  \x20   s = r.get_summary()\n\
                  \x20   n = sum(1 for _ in r.iter_messages())\n\
                  print(json.dumps([n, s.statistics.message_count]))\n";
    let out = Command::new(py)
        .args(["-c", script])
        .arg(path)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "python mcap reader failed on {}: {}",
        path.display(),
        String::from_utf8_lossy(&out.stderr)
    );
    let v: (u64, u64) = serde_json::from_slice(&out.stdout).unwrap();
    Some(v)
}

#[test]
fn a_flipped_chunk_is_skipped_and_every_other_chunk_is_recovered() {
    let (scratch, path, map) = recording("flip");
    let k = map.chunks.len() / 2;
    let (offset, len, lost) = map.chunks[k];
    let mut bytes = std::fs::read(&path).unwrap();
    // Four bytes in the middle of the chunk's compressed data.
    let at = (offset + len - (len - 53) / 2) as usize;
    for b in &mut bytes[at..at + 4] {
        *b ^= 0xff;
    }
    let bad = scratch.path().join("bad.mcap");
    std::fs::write(&bad, &bytes).unwrap();

    let i = info(&bad).unwrap();
    assert!(i.complete, "the footer is intact");
    assert_eq!(i.messages, map.total - lost);
    assert_eq!(i.damage.len(), 1, "{:?}", i.damage);

    let out = scratch.path().join("recovered.mcap");
    let r = recover(&bad, &out).unwrap();
    println!(
        "flipped 4 bytes at {at} in chunk {k}: recovered {} of {} messages; {}",
        r.messages,
        map.total,
        r.damage[0].describe()
    );
    assert_eq!(r.messages, map.total - lost);
    assert_eq!(r.damage.len(), 1);
    let d = &r.damage[0];
    assert_eq!(d.chunk, Some(k as u64));
    assert_eq!((d.start, d.end), (offset, offset + len));
    assert_eq!(d.messages, Some(lost), "counted from the message indexes");
    let (t0, t1) = d.log_time.expect("time range from the chunk header");
    assert!(t0 >= T0 && t1 >= t0, "{t0}..{t1}");
    assert!(d.describe().contains(&format!("chunk {k}")));
    assert_eq!(r.lost_messages(), lost);
    let ri = info(&out).unwrap();
    assert!(ri.complete && ri.damage.is_empty());
    assert_eq!(ri.messages, map.total - lost);
    if let Some((n, stats)) = python_counts(&out) {
        assert_eq!((n, stats), (map.total - lost, map.total - lost));
    }
}

#[test]
fn a_cut_off_tail_keeps_everything_before_the_last_complete_chunk() {
    let (scratch, path, map) = recording("tail");
    let k = map.chunks.len() - 3;
    let (offset, len, _) = map.chunks[k];
    let bytes = std::fs::read(&path).unwrap();
    let cut = scratch.path().join("cut.mcap");
    std::fs::write(&cut, &bytes[..(offset + len / 2) as usize]).unwrap();
    let before: u64 = map.chunks[..k].iter().map(|c| c.2).sum();

    let i = info(&cut).unwrap();
    assert!(!i.complete && i.warning.is_some());
    assert!(
        i.damage.is_empty(),
        "a cut-off tail is not damage: {:?}",
        i.damage
    );
    assert_eq!(i.messages, before);
    let out = scratch.path().join("recovered.mcap");
    let r = recover(&cut, &out).unwrap();
    assert_eq!(r.messages, before);
    assert!(r.input_warning.is_some() && r.damage.is_empty());
    if let Some((n, _)) = python_counts(&out) {
        assert_eq!(n, before);
    }
}

#[test]
fn a_damaged_length_field_is_resynchronised_on_the_next_record() {
    let (scratch, path, map) = recording("length");
    let k = map.chunks.len() / 2;
    let (offset, len, lost) = map.chunks[k];
    let good = std::fs::read(&path).unwrap();
    // Too long for the file, and shorter than the chunk: both hide where the next record is.
    for (name, claimed) in [("long", u64::MAX / 3), ("short", (len - 9) / 2)] {
        let mut bytes = good.clone();
        bytes[offset as usize + 1..offset as usize + 9].copy_from_slice(&claimed.to_le_bytes());
        let bad = scratch.path().join(format!("{name}.mcap"));
        std::fs::write(&bad, &bytes).unwrap();
        let out = scratch.path().join(format!("{name}-recovered.mcap"));
        let r = recover(&bad, &out).unwrap();
        assert_eq!(r.messages, map.total - lost, "{name}");
        assert_eq!(r.damage.len(), 1, "{name}: {:?}", r.damage);
        let d = &r.damage[0];
        assert_eq!(d.chunk, Some(k as u64), "{name}");
        assert_eq!(
            (d.start, d.end),
            (offset, offset + len),
            "{name}: resync lands on the record after the chunk"
        );
        assert_eq!(d.messages, Some(lost), "{name}");
        assert!(
            r.input_complete,
            "{name}: the rest of the file, footer included, is read"
        );
        if let Some((n, _)) = python_counts(&out) {
            assert_eq!(n, map.total - lost, "{name}");
        }
    }
}

#[test]
fn garbage_between_records_loses_nothing() {
    let (scratch, path, map) = recording("garbage");
    let k = map.chunks.len() / 2;
    let (offset, _, _) = map.chunks[k];
    let good = std::fs::read(&path).unwrap();
    let mut bytes = good[..offset as usize].to_vec();
    bytes.extend((0..300u32).map(|i| (i.wrapping_mul(2_654_435_761) >> 13) as u8 | 0x10));
    bytes.extend_from_slice(&good[offset as usize..]);
    let bad = scratch.path().join("garbage.mcap");
    std::fs::write(&bad, &bytes).unwrap();
    let i = info(&bad).unwrap();
    assert_eq!(i.messages, map.total);
    assert_eq!(i.damage.len(), 1, "{:?}", i.damage);
    assert_eq!((i.damage[0].start, i.damage[0].end), (offset, offset + 300));
    assert_eq!(i.damage[0].chunk, None);
}
