//! Throughput of the scene source: frames/s for N worlds driven by the expert (no bus).

use std::time::Instant;

use crate::scene::{Driver, SceneSource};

#[derive(Debug, Clone, Copy, serde::Serialize)]
pub struct BenchResult {
    pub worlds: usize,
    pub frames: u64,
    pub seconds: f64,
    pub frames_per_s: f64,
    /// Episodes finished during the run, their success rate and mean driving score.
    pub episodes: u64,
    pub success_rate: f64,
    pub mean_driving_score: f64,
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
    let (mut episodes, mut successes, mut score) = (0u64, 0u64, 0.0);
    while done < frames {
        let f = src.frames();
        done += f.len() as u64;
        for out in src.apply(&vec![None; n])? {
            if let Some(e) = out.ended {
                episodes += 1;
                successes += u64::from(e.success);
                score += e.driving_score;
            }
        }
    }
    let seconds = start.elapsed().as_secs_f64();
    Ok(BenchResult {
        worlds: n,
        frames: done,
        seconds,
        frames_per_s: done as f64 / seconds.max(1e-9),
        episodes,
        success_rate: successes as f64 / episodes.max(1) as f64,
        mean_driving_score: score / episodes.max(1) as f64,
    })
}
