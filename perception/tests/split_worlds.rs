//! `diver perception --split NAME`: the worlds use only the split's CommonRoad files and draw
//! their episode seeds from its seed range (so online RL and imitation data on `train` never
//! touch a `test` scene or seed).

#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is how a test reports

use clap::Parser;
use diver_perception::PerceptionArgs;
use diver_perception::splits::SplitSet;

#[derive(Parser)]
struct Cli {
    #[command(flatten)]
    args: PerceptionArgs,
}

fn args(extra: &[&str]) -> PerceptionArgs {
    let data = std::env::var("DIVER_DATA")
        .unwrap_or_else(|_| concat!(env!("CARGO_MANIFEST_DIR"), "/../../shared/data").into());
    let argv = [
        "perception",
        "--worlds",
        "3",
        "--driver",
        "expert",
        "--data",
        &data,
    ];
    Cli::try_parse_from(argv.iter().chain(extra))
        .unwrap_or_else(|e| panic!("{e}"))
        .args
}

#[test]
fn split_worlds_use_only_the_splits_files_and_seeds() {
    let set = SplitSet::builtin().unwrap_or_else(|e| panic!("{e}"));
    for name in ["train", "test"] {
        let split = set.get(name).unwrap_or_else(|e| panic!("{e}"));
        let src = diver_perception::process::source(&args(&["--split", name, "--seed", "5"]))
            .unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(src.catalog.files.len(), split.files.len(), "{name}");
        for f in &src.catalog.files {
            let rel = f
                .strip_prefix(&src.catalog.root)
                .unwrap_or_else(|e| panic!("{e}"))
                .to_string_lossy()
                .into_owned();
            assert!(split.contains_file(&rel), "{name}: {rel}");
        }
        // Each world's first episode (episode ids 0..3; later ones continue the count).
        let mut seeds = Vec::new();
        for w in src.worlds() {
            seeds.push((w.episode_id, w.seed));
            let rel = src.catalog.files[w.scene_index]
                .strip_prefix(&src.catalog.root)
                .unwrap_or_else(|e| panic!("{e}"))
                .to_string_lossy()
                .into_owned();
            assert!(split.contains_file(&rel), "{name}: world on {rel}");
        }
        assert_eq!(seeds.len(), 3);
        for (episode, seed) in seeds {
            assert_eq!(
                seed,
                split.seeds.0 + 5 + episode,
                "{name} episode {episode}"
            );
            assert!(split.contains_seed(seed), "{name}: seed {seed}");
        }
    }
    // An unknown split is a clear error.
    let e = diver_perception::process::source(&args(&["--split", "holdout"]))
        .err()
        .map(|e| format!("{e:#}"))
        .unwrap_or_default();
    assert!(e.contains("no split \"holdout\""), "{e}");
}
