//! The teacher must drive: the expert's success rate on a fixed, seeded set of `val` episodes
//! (the first seeds of the split, every synthetic family) stays at what issue 12 brought it
//! to, so a change to the lattice, the agents or the scenario builders that makes it crash,
//! leave the road or stall fails here. Episodes labelled impossible (rear-ended, held up by
//! traffic at the time-out) are left out of the second rate, as `diver eval` reports it.

use std::path::PathBuf;

use diver_perception::expert::{ExpertConfig, plan};
use diver_perception::scenarios::{Family, build};
use diver_perception::splits::SplitSet;
use diver_perception::world::{EndReason, WorldConfig};

/// Seeds per family, from the start of the `val` seed range.
const SEEDS: u64 = 12;
/// What the expert reached on this set: 63 of 72, 63 of the 69 possible, one collision (a
/// crossing car at sinD's T-junction). History: 1 of 12 merges and 3 of 12 give-ways before
/// issue 12; 58 of 72 with 4 collisions after its first pass; 62 with none once reactive
/// agents gave way to an ego that reaches their path first (`world/give_way.rs`), merges no
/// longer started abreast and no synthetic episode started within 1.5 m of another car; 63
/// since the lattice reads lane headings over a chord and has tracking candidates that go
/// wide round corners tighter than the car. Below it is a regression. These first seeds are
/// harder than the split's average (0.94 over 50 seeds per family).
const MIN_SUCCESS: f64 = 0.85;
const MIN_SUCCESS_POSSIBLE: f64 = 0.89;
const MAX_COLLISION: f64 = 0.02;

fn data() -> PathBuf {
    std::env::var_os("DIVER_DATA").map_or_else(
        || PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../../shared/data")),
        Into::into,
    )
}

#[test]
fn expert_succeeds_on_seeded_val_episodes() {
    let splits = SplitSet::load(None).unwrap_or_else(|e| panic!("{e}"));
    let val = splits.get("val").unwrap_or_else(|e| panic!("{e}"));
    let catalog = val.catalog(&data()).unwrap_or_else(|e| panic!("{e}"));
    let cfg = WorldConfig::default();
    let ecfg = ExpertConfig::default();
    let (mut n, mut ok, mut possible, mut collisions) = (0usize, 0usize, 0usize, 0usize);
    let mut failures = Vec::new();
    for family in Family::ALL.into_iter().filter(|f| *f != Family::Recorded) {
        for seed in val.seeds.0..val.seeds.0 + SEEDS {
            let mut w = build(&catalog, family, seed, &cfg).unwrap_or_else(|e| panic!("{e}"));
            while w.stats.end.is_none() {
                let out = plan(&w, &ecfg);
                w.set_plan(&out.gt);
                w.advance();
            }
            let s = w.summary(0, "expert");
            n += 1;
            ok += usize::from(s.success);
            possible += usize::from(s.impossible.is_none());
            collisions += usize::from(s.end == EndReason::Collision);
            if !s.success {
                failures.push(format!(
                    "{} seed {seed} {}: {:?} {:?}",
                    family.name(),
                    s.scene,
                    s.end,
                    s.impossible
                ));
            }
        }
    }
    let rate = ok as f64 / n as f64;
    let rate_possible = ok as f64 / possible.max(1) as f64;
    let collision = collisions as f64 / n as f64;
    eprintln!(
        "expert: success {rate:.3} ({ok}/{n}), of possible {rate_possible:.3} ({ok}/{possible}), collisions {collision:.3}\n{}",
        failures.join("\n")
    );
    assert!(rate >= MIN_SUCCESS, "success {rate:.3} < {MIN_SUCCESS}");
    assert!(
        rate_possible >= MIN_SUCCESS_POSSIBLE,
        "success where possible {rate_possible:.3} < {MIN_SUCCESS_POSSIBLE}"
    );
    assert!(
        collision <= MAX_COLLISION,
        "collision rate {collision:.3} > {MAX_COLLISION}"
    );
}
