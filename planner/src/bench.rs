//! `diver bench planner`: latency of one plan (batch 1) and throughput at batch 8, deterministic
//! and stochastic, on seeded synthetic scenes of the perception layout, plus achieved GFLOP/s
//! from an analytic count of the network's multiply-adds.

use std::time::Instant;

use diver_padg::synthetic::{SyntheticSizes, synthetic_scene};
use diver_padg::{Anchors, PadgConfig, SamplerConfig};
use serde::Serialize;

use crate::planner::{Planner, PlannerConfig};
use crate::selection::{SelectionLimits, SelectionWeights};

#[derive(Debug, Clone, clap::Args)]
pub struct BenchArgs {
    /// Modes per plan.
    #[arg(long, default_value_t = 20)]
    pub modes: usize,
    /// Denoising steps.
    #[arg(long, default_value_t = 2)]
    pub steps: usize,
    /// Timed single plans per mode (deterministic / stochastic).
    #[arg(long, default_value_t = 200)]
    pub iters: usize,
    /// Timed batch-8 calls per mode.
    #[arg(long, default_value_t = 20)]
    pub batch_iters: usize,
    /// Print the report as JSON.
    #[arg(long)]
    pub json: bool,
}

impl Default for BenchArgs {
    fn default() -> Self {
        Self {
            modes: 20,
            steps: 2,
            iters: 200,
            batch_iters: 20,
            json: false,
        }
    }
}

#[derive(Debug, Clone, Serialize)]
pub struct BenchReport {
    pub plan_ms_p50: f64,
    pub plan_ms_p99: f64,
    pub batch8_plans_per_s: f64,
    pub gflops: f64,
    pub stochastic_plan_ms_p50: f64,
    pub stochastic_plan_ms_p99: f64,
    pub stochastic_batch8_plans_per_s: f64,
    pub mflop_per_plan: f64,
    pub modes: usize,
    pub steps: usize,
    pub threads: usize,
}

/// Multiply-adds ×2 of one plan (encode + `steps` denoiser calls) for one scene.
pub fn plan_flops(cfg: &PadgConfig, sizes: &SyntheticSizes, modes: usize, steps: usize) -> f64 {
    let d = cfg.d_model as f64;
    let (m, t) = (modes as f64, cfg.horizon as f64);
    let [c1, c2, c3] = cfg.image_channels.map(|c| c as f64);
    let conv_out = |n: usize| (n - 1) / 2 + 1;
    let (h1, w1) = (conv_out(sizes.height), conv_out(sizes.width));
    let (h2, w2) = (conv_out(h1), conv_out(w1));
    let (h3, w3) = (conv_out(h2), conv_out(w2));
    let px = |h: usize, w: usize| (h * w) as f64;
    let cnn = 2.0
        * (c1 * 27.0 * px(h1, w1)
            + c2 * c1 * 9.0 * px(h2, w2)
            + c3 * c2 * 9.0 * px(h3, w3)
            + d * c2 * px(h2, w2)
            + d * c3 * px(h3, w3))
        * sizes.cameras as f64;
    let mem = (sizes.agents + 1) as f64 + (sizes.lanes + sizes.edges + 1) as f64;
    let tokens = 2.0
        * (sizes.agents as f64 * (cfg.agent_input_dim() as f64 * d + d * d)
            + (sizes.lanes + sizes.edges) as f64 * (cfg.map_input_dim() as f64 * d + d * d));
    let layers = cfg.n_decoder_layers as f64;
    let memory_kv = layers * 2.0 * 2.0 * d * d * mem;
    let ffn = cfg.ffn_mult as f64;
    let traj_encoder =
        m * t * 2.0 * (cfg.pe_dim() as f64 * d + 4.0 * d * d + 2.0 * t * d + 2.0 * ffn * d * d);
    let guidance = traj_encoder
        + layers * m * t * 2.0 * 2.0 * d * d
        + m * 2.0 * (t * cfg.pe_dim() as f64 * d + d * d);
    let samples = t * cfg.pooler_heights.len() as f64 * 2.0;
    let per_layer_mode = 2.0 * d * samples
        + 2.0 * samples * (sizes.cameras as f64 * 4.0) * d
        + 2.0 * samples * d
        + 4.0 * d * d
        + 3.0 * 4.0 * d * d
        + 2.0 * 2.0 * mem * d
        + 2.0 * 2.0 * t * d
        + 4.0 * ffn * d * d
        + 2.0 * (d * d + d * t * 2.0);
    let per_step = traj_encoder + layers * m * per_layer_mode + 2.0 * (d * d + d);
    cnn + tokens + memory_kv + guidance + steps as f64 * per_step
}

fn percentile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let i = ((sorted.len() - 1) as f64 * q).round() as usize;
    sorted[i.min(sorted.len() - 1)]
}

fn planner_for(modes: usize, steps: usize, eta: f64) -> anyhow::Result<Planner> {
    let model = PadgConfig {
        modes,
        ..PadgConfig::default()
    };
    let anchors = Anchors::default_fan(modes, model.horizon, model.dt);
    let cfg = PlannerConfig {
        sampler: SamplerConfig {
            steps,
            eta,
            ..SamplerConfig::default()
        },
        model,
        weights: SelectionWeights::default(),
        limits: SelectionLimits::default(),
        seed: 0,
    };
    Ok(Planner::new(cfg, anchors, None)?)
}

/// (p50 ms, p99 ms, batch-8 plans/s) of one sampler mode.
fn measure(
    planner: &Planner,
    sizes: &SyntheticSizes,
    args: &BenchArgs,
) -> anyhow::Result<(f64, f64, f64)> {
    let cfg = &planner.config().model;
    let scenes: Vec<_> = (0..8)
        .map(|i| synthetic_scene(cfg, sizes, 1000 + i))
        .collect();
    for i in 0..10u64 {
        planner.plan(&scenes[(i % 8) as usize], i)?;
    }
    let mut ms = Vec::with_capacity(args.iters);
    for i in 0..args.iters {
        let scene = &scenes[i % 8];
        let start = Instant::now();
        let plan = planner.plan(scene, i as u64)?;
        ms.push(start.elapsed().as_secs_f64() * 1e3);
        std::hint::black_box(plan);
    }
    ms.sort_by(f64::total_cmp);
    let seeds: Vec<u64> = (0..8).collect();
    planner.plan_batch(&scenes, &seeds)?;
    let start = Instant::now();
    for _ in 0..args.batch_iters {
        std::hint::black_box(planner.plan_batch(&scenes, &seeds)?);
    }
    let per_s = (8 * args.batch_iters) as f64 / start.elapsed().as_secs_f64();
    Ok((percentile(&ms, 0.5), percentile(&ms, 0.99), per_s))
}

/// Runs the benchmark and prints it (JSON with `--json`).
pub fn bench(args: BenchArgs) -> anyhow::Result<BenchReport> {
    let sizes = SyntheticSizes::default();
    let det = planner_for(args.modes, args.steps, 0.0)?;
    let (p50, p99, b8) = measure(&det, &sizes, &args)?;
    let sto = planner_for(args.modes, args.steps, 1.0)?;
    let (sp50, sp99, sb8) = measure(&sto, &sizes, &args)?;
    let flops = plan_flops(&det.config().model, &sizes, args.modes, args.steps);
    let report = BenchReport {
        plan_ms_p50: p50,
        plan_ms_p99: p99,
        batch8_plans_per_s: b8,
        gflops: flops / (p50 * 1e-3) / 1e9,
        stochastic_plan_ms_p50: sp50,
        stochastic_plan_ms_p99: sp99,
        stochastic_batch8_plans_per_s: sb8,
        mflop_per_plan: flops / 1e6,
        modes: args.modes,
        steps: args.steps,
        threads: candle_core::utils::get_num_threads(),
    };
    if args.json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        println!(
            "plan (M = {}, {} steps, batch 1): p50 {:.2} ms, p99 {:.2} ms; batch 8: {:.1} plans/s; \
             {:.2} GFLOP/s ({:.1} MFLOP/plan)\nstochastic: p50 {:.2} ms, p99 {:.2} ms; batch 8: {:.1} plans/s",
            report.modes,
            report.steps,
            report.plan_ms_p50,
            report.plan_ms_p99,
            report.batch8_plans_per_s,
            report.gflops,
            report.mflop_per_plan,
            report.stochastic_plan_ms_p50,
            report.stochastic_plan_ms_p99,
            report.stochastic_batch8_plans_per_s
        );
    }
    Ok(report)
}
