//! A recorded world's route completion counts against how far the logged vehicle got before
//! the episode has to end (`horizon` before the recording does), not against the whole logged
//! path: the expert, which drives the logged future there, completes its successful recorded
//! episodes. Before, their completion was ≈ 0.67 (the last 3 s of every ≥ 8 s recording were
//! out of reach), so the recorded family's driving score sat near 0.7 for every driver at a
//! 0.9+ success rate (issue #12).

use std::path::PathBuf;

use diver_perception::expert::{ExpertConfig, plan};
use diver_perception::scenarios::{Family, build};
use diver_perception::splits::SplitSet;
use diver_perception::world::{EndReason, WorldConfig};

fn data() -> PathBuf {
    std::env::var_os("DIVER_DATA").map_or_else(
        || PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../../shared/data")),
        Into::into,
    )
}

#[test]
fn the_expert_completes_its_successful_recorded_episodes() {
    let splits = SplitSet::load(None).unwrap_or_else(|e| panic!("{e}"));
    let val = splits.get("val").unwrap_or_else(|e| panic!("{e}"));
    let catalog = val.catalog(&data()).unwrap_or_else(|e| panic!("{e}"));
    let cfg = WorldConfig::default();
    let ecfg = ExpertConfig::default();
    let mut completions = Vec::new();
    for seed in val.seeds.0..val.seeds.0 + 10 {
        let mut w = build(&catalog, Family::Recorded, seed, &cfg).unwrap_or_else(|e| panic!("{e}"));
        while w.stats.end.is_none() {
            let out = plan(&w, &ecfg);
            w.set_plan(&out.gt);
            w.advance();
        }
        let s = w.summary(0, "expert");
        assert!(
            s.route_completion <= 1.0 && s.route_completion >= 0.0,
            "seed {seed}: completion {}",
            s.route_completion
        );
        if s.success && s.end == EndReason::EndOfRecording {
            completions.push(s.route_completion);
        }
    }
    assert!(
        completions.len() >= 5,
        "only {} successful episodes",
        completions.len()
    );
    let mean = completions.iter().sum::<f64>() / completions.len() as f64;
    eprintln!("expert's recorded completions {completions:.3?}, mean {mean:.3}");
    assert!(
        mean >= 0.9,
        "mean completion {mean:.3} of {completions:.3?}"
    );
}
