//! Frames/s of the scene source for N = 1 and N = 8 worlds (expert driver, all families), and
//! PNG renders of the first frame of each family.
//!
//! `cargo run --release -p diver-perception --example perception_bench -- [FRAMES] [RENDER_DIR]`

#![allow(clippy::unwrap_used, clippy::expect_used)] // a short example: a failure panics with its cause

use std::path::PathBuf;
use std::sync::Arc;

use diver_perception::scenarios::{Catalog, Family};
use diver_perception::scene::{SceneSource, SourceConfig};

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let frames: u64 = args.get(1).and_then(|s| s.parse().ok()).unwrap_or(200);
    let data = diver_perception::data_root(None);
    let catalog = Arc::new(Catalog::open(&data)?);
    if let Some(dir) = args.get(2).map(PathBuf::from) {
        std::fs::create_dir_all(&dir)?;
        for f in Family::ALL {
            let cfg = SourceConfig {
                worlds: 1,
                families: vec![f],
                seed: 1,
                ..SourceConfig::default()
            };
            let mut src = SceneSource::new(cfg, catalog.clone())?;
            // A few steps in, so that histories and the previous plan are filled.
            for _ in 0..2 {
                src.frames();
                src.apply(&[None])?;
            }
            let frame = src.frames().remove(0);
            diver_perception::render::write_all(&frame, &dir, f.name())?;
            println!(
                "rendered {} ({})",
                f.name(),
                src.worlds()
                    .next()
                    .map(|w| w.scene_name.clone())
                    .unwrap_or_default()
            );
        }
    }
    for n in [1usize, 8] {
        let cfg = SourceConfig {
            worlds: n,
            seed: 5,
            threads: 2,
            ..SourceConfig::default()
        };
        let mut src = SceneSource::new(cfg, catalog.clone())?;
        let r = diver_perception::bench::bench(&mut src, frames.max(n as u64))?;
        println!(
            "N = {n}: {} frames in {:.2} s = {:.1} frames/s; {} episodes, success {:.2}, driving score {:.2}",
            r.frames, r.seconds, r.frames_per_s, r.episodes, r.success_rate, r.mean_driving_score
        );
    }
    Ok(())
}
