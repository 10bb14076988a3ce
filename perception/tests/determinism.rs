//! The same seed gives a bit-identical frame sequence, whatever the thread count.

#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is how a test reports

use std::path::PathBuf;
use std::sync::Arc;

use diver_perception::scenarios::{Catalog, Family};
use diver_perception::scene::{SceneFrame, SceneSource, SourceConfig};

fn data() -> PathBuf {
    std::env::var_os("DIVER_DATA").map_or_else(
        || PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../../shared/data")),
        Into::into,
    )
}

fn run(catalog: &Arc<Catalog>, seed: u64, threads: usize) -> Vec<SceneFrame> {
    let cfg = SourceConfig {
        worlds: 2,
        seed,
        threads,
        families: vec![Family::Overtaking, Family::Recorded],
        ..SourceConfig::default()
    };
    let mut src = SceneSource::new(cfg, catalog.clone()).unwrap_or_else(|e| panic!("{e}"));
    let mut out = Vec::new();
    for _ in 0..3 {
        let frames = src.frames();
        src.apply(&vec![None; frames.len()])
            .unwrap_or_else(|e| panic!("{e}"));
        out.extend(frames);
    }
    out
}

#[test]
fn same_seed_same_frames() {
    let catalog = Arc::new(Catalog::open(&data()).unwrap_or_else(|e| panic!("{e}")));
    let a = run(&catalog, 11, 2);
    let b = run(&catalog, 11, 1);
    assert_eq!(a.len(), 6);
    assert!(a == b, "frame sequences differ for the same seed");
    let c = run(&catalog, 12, 2);
    assert!(a != c, "a different seed gave the same frames");
}
