//! `diver bench learner`: GRPO updates/s and scenes/s at the default sizes (PADG defaults,
//! synthetic scenes of the scene topic's default counts, batch 4, one sampling).

use std::time::Instant;

use diver_padg::synthetic::{SyntheticSizes, synthetic_scene};
use serde::Serialize;

use crate::learner::ImitationScene;
use crate::setup::ModelArgs;

#[derive(clap::Args, Debug, Clone)]
pub struct BenchArgs {
    /// Print the report as JSON.
    #[arg(long)]
    pub json: bool,
    /// Timed updates (after 2 warm-up updates).
    #[arg(long, default_value_t = 10)]
    pub updates: usize,
    /// Rollouts per update.
    #[arg(long, default_value_t = 4)]
    pub batch: usize,
    #[command(flatten)]
    pub model: ModelArgs,
}

#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct BenchReport {
    pub updates_per_s: f64,
    pub scenes_per_s: f64,
    pub update_ms: f64,
    /// Time to sample one batch of rollouts with the learner's copy of the model.
    pub rollout_ms: f64,
    pub batch: usize,
    pub modes: usize,
    pub waypoints: usize,
    pub denoising_steps: usize,
    pub parameters: usize,
    pub threads: usize,
}

pub fn bench(args: &BenchArgs) -> anyhow::Result<BenchReport> {
    let setup = args.model.load()?;
    let mut learner = setup.new_learner()?;
    let sizes = SyntheticSizes::default();
    let scenes: Vec<ImitationScene> = (0..args.batch)
        .map(|i| {
            (
                synthetic_scene(&setup.padg, &sizes, 1000 + i as u64),
                sizes.ref_gts,
            )
        })
        .collect();
    let t0 = Instant::now();
    let rollouts = learner.sample_rollouts(&scenes, 1)?;
    let rollout_ms = t0.elapsed().as_secs_f64() * 1e3;
    for _ in 0..2 {
        learner.grpo_update(&rollouts)?;
    }
    let t1 = Instant::now();
    for _ in 0..args.updates.max(1) {
        learner.grpo_update(&rollouts)?;
    }
    let secs = t1.elapsed().as_secs_f64();
    let n = args.updates.max(1) as f64;
    let (m, t, s) = rollouts[0].dims();
    let parameters = crate::optim::sorted_vars(learner.varmap())?
        .iter()
        .map(|(_, v)| v.elem_count())
        .sum();
    Ok(BenchReport {
        updates_per_s: n / secs,
        scenes_per_s: n * args.batch as f64 / secs,
        update_ms: secs / n * 1e3,
        rollout_ms,
        batch: args.batch,
        modes: m,
        waypoints: t,
        denoising_steps: s,
        parameters,
        threads: std::thread::available_parallelism().map_or(1, |n| n.get()),
    })
}

/// Prints a report as JSON or as one human line.
pub fn print_report(r: &BenchReport, json: bool) -> anyhow::Result<()> {
    if json {
        println!("{}", serde_json::to_string(r)?);
    } else {
        println!(
            "learner: {:.2} updates/s, {:.2} scenes/s ({:.1} ms/update, batch {}, M {}, S {}, {} params)",
            r.updates_per_s,
            r.scenes_per_s,
            r.update_ms,
            r.batch,
            r.modes,
            r.denoising_steps,
            r.parameters
        );
    }
    Ok(())
}
