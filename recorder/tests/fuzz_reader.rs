//! The tolerant reader against arbitrary damage: byte flips, truncations, inserted and
//! overwritten garbage in a small real recording never panic, always end (Ok or an error), and
//! a recovery that succeeds writes a finished file holding exactly what it reported.
//!
//! proptest keeps failing inputs in `tests/fuzz_reader.proptest-regressions` (committed), and
//! replays them first on every run.

#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is how a test reports

mod common;

use std::sync::OnceLock;

use common::*;
use diver_recorder::{Frames, WriterOptions, info, recover};
use proptest::prelude::*;

/// A small real recording (a few chunks, attachments, metadata, Foxglove channels).
fn original() -> &'static [u8] {
    static BYTES: OnceLock<Vec<u8>> = OnceLock::new();
    BYTES.get_or_init(|| {
        let scratch = tmp_dir("fuzz-original");
        let path = scratch.path().join("session.mcap");
        write_session(
            &path,
            4,
            100,
            WriterOptions {
                chunk_size: 8 << 10,
                ..WriterOptions::default()
            },
        );
        std::fs::read(&path).expect("reading the fuzz original")
    })
}

#[derive(Debug, Clone)]
enum Mutation {
    /// XOR the byte at this fraction of the file.
    Flip { at: f64, xor: u8 },
    /// Cut the file at this fraction.
    Truncate { at: f64 },
    /// Insert bytes at this fraction.
    Insert { at: f64, bytes: Vec<u8> },
    /// Overwrite bytes from this fraction (e.g. a length field).
    Overwrite { at: f64, bytes: Vec<u8> },
}

fn mutation() -> impl Strategy<Value = Mutation> {
    prop_oneof![
        4 => (0.0..1.0f64, 1..=255u8).prop_map(|(at, xor)| Mutation::Flip { at, xor }),
        1 => (0.0..1.0f64).prop_map(|at| Mutation::Truncate { at }),
        2 => (0.0..1.0f64, prop::collection::vec(any::<u8>(), 1..64))
            .prop_map(|(at, bytes)| Mutation::Insert { at, bytes }),
        2 => (0.0..1.0f64, prop::collection::vec(any::<u8>(), 1..16))
            .prop_map(|(at, bytes)| Mutation::Overwrite { at, bytes }),
    ]
}

fn apply(bytes: &mut Vec<u8>, m: &Mutation) {
    let pos = |at: f64, len: usize| ((at * len as f64) as usize).min(len.saturating_sub(1));
    match m {
        Mutation::Flip { at, xor } => {
            if !bytes.is_empty() {
                let i = pos(*at, bytes.len());
                bytes[i] ^= xor;
            }
        }
        Mutation::Truncate { at } => {
            let i = pos(*at, bytes.len());
            bytes.truncate(i);
        }
        Mutation::Insert { at, bytes: b } => {
            let i = pos(*at, bytes.len());
            bytes.splice(i..i, b.iter().copied());
        }
        Mutation::Overwrite { at, bytes: b } => {
            let i = pos(*at, bytes.len());
            for (k, v) in b.iter().enumerate() {
                if let Some(x) = bytes.get_mut(i + k) {
                    *x = *v;
                }
            }
        }
    }
}

proptest! {
    // Each case reads a small file four times and writes two: 128 cases take about 2 s.
    // `PROPTEST_CASES=5000` for a longer hunt.
    #![proptest_config(ProptestConfig {
        cases: std::env::var("PROPTEST_CASES").ok().and_then(|v| v.parse().ok()).unwrap_or(128),
        ..ProptestConfig::default()
    })]

    #[test]
    fn damaged_files_never_panic_and_recover_to_a_finished_file(
        mutations in prop::collection::vec(mutation(), 1..5)
    ) {
        let mut bytes = original().to_vec();
        for m in &mutations {
            apply(&mut bytes, m);
        }
        let scratch = tmp_dir("fuzz");
        let bad = scratch.path().join("bad.mcap");
        std::fs::write(&bad, &bytes).expect("writing the damaged file");
        let _ = info(&bad);
        if let Ok(frames) = Frames::open(&bad) {
            for r in frames {
                // A frame that does not parse is an error item; the stream still ends.
                let _ = r;
            }
        }
        let out = scratch.path().join("recovered.mcap");
        if let Ok(report) = recover(&bad, &out) {
            let again = info(&out).expect("a recovered file reads");
            prop_assert!(again.complete, "recovered file is finished: {:?}", again.warning);
            prop_assert!(again.damage.is_empty(), "{:?}", again.damage);
            prop_assert_eq!(again.messages, report.messages);
        } else {
            prop_assert!(!out.exists(), "a failed recovery leaves no half file");
        }
    }
}
