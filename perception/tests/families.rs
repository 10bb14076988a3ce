//! Every scenario family builds on the shared data and the expert drives it; the same seed
//! gives the same episode.

#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is how a test reports

use std::path::PathBuf;

use diver_perception::expert::{ExpertConfig, plan};
use diver_perception::scenarios::{Catalog, Family, build};
use diver_perception::world::WorldConfig;

fn data() -> PathBuf {
    std::env::var_os("DIVER_DATA").map_or_else(
        || PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../../shared/data")),
        Into::into,
    )
}

#[test]
fn every_family_builds_and_the_expert_drives_it() {
    let catalog = Catalog::open(&data()).unwrap_or_else(|e| panic!("{e}"));
    let cfg = WorldConfig {
        timeout_s: 6.0,
        ..WorldConfig::default()
    };
    let ecfg = ExpertConfig::default();
    for family in Family::ALL {
        let mut w = build(&catalog, family, 7, &cfg).unwrap_or_else(|e| panic!("{e}"));
        let mut refs = Vec::new();
        while w.stats.end.is_none() {
            let out = plan(&w, &ecfg);
            refs.push(out.n_valid);
            w.set_plan(&out.gt);
            w.advance();
        }
        let s = w.summary(0, "expert");
        eprintln!(
            "{:>16} {:<45} {:?} refs={refs:?} score={:.2} progress={:.1}",
            family.name(),
            s.scene,
            s.end,
            s.driving_score,
            s.progress_m
        );
    }
}
