//! Throughput of the scene source: frames/s for N worlds driven by the expert (no bus).

use std::time::Instant;

use crate::scene::{Driver, SceneSource};

#[derive(Debug, Clone, Copy, serde::Serialize)]
pub struct BenchResult {
    pub worlds: usize,
    pub frames: u64,
    pub seconds: f64,
    pub frames_per_s: f64,
}

/// Steps `src` (expert driver) until `frames` frames were produced; world building before the
/// first step is not timed.
pub fn bench(
    src: &mut SceneSource,
    frames: u64,
) -> Result<BenchResult, crate::scenarios::ScenarioError> {
    src.cfg.driver = Driver::Expert;
    let n = src.cfg.worlds;
    let start = Instant::now();
    let mut done = 0u64;
    while done < frames {
        let f = src.frames();
        done += f.len() as u64;
        src.apply(&vec![None; n])?;
    }
    let seconds = start.elapsed().as_secs_f64();
    Ok(BenchResult {
        worlds: n,
        frames: done,
        seconds,
        frames_per_s: done as f64 / seconds.max(1e-9),
    })
}
