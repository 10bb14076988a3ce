//! `diver bench planner`: latency of one plan (batch 1) and throughput at batch 8, deterministic
//! and stochastic, on seeded synthetic scenes of the perception layout, plus achieved GFLOP/s
//! from an analytic count of the network's multiply-adds.

use std::time::Instant;

use diver_padg::synthetic::{SyntheticSizes, synthetic_scene};
use diver_padg::{Anchors, PadgConfig, SamplerConfig};
use serde::Serialize;

use crate::planner::{Planner, PlannerConfig};
use crate::selection::{SelectionLimits, SelectionScene, SelectionWeights, select_with_fallback};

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
    /// Leave out the PyTorch peer (`planner/peer/padg_torch.py`, needs `pip install torch`).
    #[arg(long)]
    pub no_torch: bool,
}

impl Default for BenchArgs {
    fn default() -> Self {
        Self {
            modes: 20,
            steps: 2,
            iters: 200,
            batch_iters: 20,
            json: false,
            no_torch: false,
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
    /// `--stochastic --execute deterministic`: the stochastic group and the driven
    /// deterministic plan from one scene encoding (GRPO's training worlds, issue #12)
    pub execute_deterministic_plan_ms_p50: f64,
    /// that over `stochastic_plan_ms_p50`, same run: what driving the evaluated planner costs
    pub execute_deterministic_ratio: f64,
    pub mflop_per_plan: f64,
    pub modes: usize,
    pub steps: usize,
    pub threads: usize,
    /// batch-8 plans/s over batch-1 plans/s (deterministic; issue 14 target ≥ 4)
    pub batch8_speedup: f64,
    /// achieved GFLOP/s at batch 8 (deterministic)
    pub batch8_gflops: f64,
    /// candle sgemm on the model's largest matmul at batch 8, same run
    pub sgemm_gflops: f64,
    /// `[m, k, n]` of that matmul (the im2col of image stage 2)
    pub sgemm_shape: [usize; 3],
    /// The PyTorch peer on the same scenes, weights and threads, same run (`None` with
    /// `--no-torch`).
    pub torch_plan_ms_p50: Option<f64>,
    pub torch_batch8_plans_per_s: Option<f64>,
    pub torch_version: Option<String>,
    /// diver p50 / torch p50 at batch 1 (target ≤ 0.67)
    pub plan_ms_ratio_to_torch: Option<f64>,
    /// diver / torch batch-8 plans/s (target ≥ 1)
    pub batch8_ratio_to_torch: Option<f64>,
    /// Selection of one plan (scene geometry, every mode's collision / compliance / comfort
    /// terms and the braking fallback) on the same scenes and modes, p50 ms: with the default
    /// limits (collision check every 0.1 s between waypoints) and at the waypoints only.
    pub selection_ms_p50: f64,
    pub selection_waypoints_only_ms_p50: f64,
    /// `selection_ms_p50` over `plan_ms_p50` (selection runs inside every timed plan).
    pub selection_share_of_plan: f64,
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
    planner_driving(modes, steps, eta, crate::planner::Drive::Sampled)
}

fn planner_driving(
    modes: usize,
    steps: usize,
    eta: f64,
    drive: crate::planner::Drive,
) -> anyhow::Result<Planner> {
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
        forward_only: true,
        drive,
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

/// p50 ms of selection ([`select_with_fallback`] with the scene geometry built) under `limits`
/// on the deterministic plans of the bench's scenes: selection's share of a plan, apart from
/// the network's.
fn selection_ms(
    planner: &Planner,
    sizes: &SyntheticSizes,
    limits: &SelectionLimits,
    iters: usize,
) -> anyhow::Result<f64> {
    let cfg = &planner.config().model;
    let cases = (0..8)
        .map(|i| {
            let scene = synthetic_scene(cfg, sizes, 1000 + i);
            let plan = planner.plan(&scene, i)?;
            Ok((scene, plan.modes, plan.scores))
        })
        .collect::<anyhow::Result<Vec<_>>>()?;
    let weights = planner.config().weights;
    let mut ms = Vec::with_capacity(iters);
    for i in 0..iters.max(1) {
        let (scene, modes, scores) = &cases[i % cases.len()];
        let start = Instant::now();
        let geometry = SelectionScene::new(scene, cfg.dt);
        std::hint::black_box(select_with_fallback(
            &geometry, modes, scores, &weights, limits,
        ));
        ms.push(start.elapsed().as_secs_f64() * 1e3);
    }
    ms.sort_by(f64::total_cmp);
    Ok(percentile(&ms, 0.5))
}

/// The largest matmul of a batch-8 plan: image stage 2 as im2col,
/// `[8·NC·h2·w2, 9·c1] × [9·c1, c2]`.
fn largest_matmul(cfg: &PadgConfig, sizes: &SyntheticSizes) -> [usize; 3] {
    let conv_out = |n: usize| (n - 1) / 2 + 1;
    let (h2, w2) = (
        conv_out(conv_out(sizes.height)),
        conv_out(conv_out(sizes.width)),
    );
    let [c1, c2, _] = cfg.image_channels;
    [8 * sizes.cameras * h2 * w2, 9 * c1, c2]
}

/// GFLOP/s of candle's CPU matmul on `[m, k] × [k, n]` (seeded operands, ≥ 0.3 s timed).
fn sgemm_gflops([m, k, n]: [usize; 3]) -> anyhow::Result<f64> {
    use candle_core::{Device, Tensor};
    let a: Vec<f32> = (0..m * k)
        .map(|i| ((i * 37 % 101) as f32) / 101.0)
        .collect();
    let b: Vec<f32> = (0..k * n).map(|i| ((i * 53 % 97) as f32) / 97.0).collect();
    let a = Tensor::from_vec(a, (m, k), &Device::Cpu)?;
    let b = Tensor::from_vec(b, (k, n), &Device::Cpu)?;
    for _ in 0..5 {
        std::hint::black_box(a.matmul(&b)?);
    }
    let start = Instant::now();
    let mut calls = 0usize;
    while start.elapsed().as_secs_f64() < 0.3 || calls < 10 {
        std::hint::black_box(a.matmul(&b)?);
        calls += 1;
    }
    let per_call = start.elapsed().as_secs_f64() / calls as f64;
    Ok(2.0 * (m * k * n) as f64 / per_call / 1e9)
}

/// The PyTorch peer's figures on the bench's own scenes and weights, with diver's threads.
fn torch_figures(
    planner: &Planner,
    sizes: &SyntheticSizes,
    args: &BenchArgs,
    threads: usize,
) -> anyhow::Result<crate::torch_peer::TorchBench> {
    use anyhow::Context;
    let cfg = &planner.config().model;
    let scenes: Vec<_> = (0..8)
        .map(|i| synthetic_scene(cfg, sizes, 1000 + i))
        .collect();
    let seeds: Vec<u64> = (0..8).collect();
    let dir = tempfile::TempDir::new().context("scratch folder for the torch peer")?;
    let weights = dir.path().join("weights.safetensors");
    let (case1, case8) = (
        dir.path().join("case1.safetensors"),
        dir.path().join("case8.safetensors"),
    );
    planner.write_weights(&weights)?;
    planner
        .peer_case(&scenes[..1], &seeds[..1])?
        .write(&case1)?;
    planner.peer_case(&scenes, &seeds)?.write(&case8)?;
    Ok(crate::torch_peer::bench_torch(
        &weights,
        &case1,
        &case8,
        threads,
        args.iters,
        args.batch_iters,
    )?)
}

/// Runs the benchmark and prints it (JSON with `--json`).
pub fn bench(args: BenchArgs) -> anyhow::Result<BenchReport> {
    let sizes = SyntheticSizes::default();
    let det = planner_for(args.modes, args.steps, 0.0)?;
    let (p50, p99, b8) = measure(&det, &sizes, &args)?;
    let sto = planner_for(args.modes, args.steps, 1.0)?;
    let (sp50, sp99, sb8) = measure(&sto, &sizes, &args)?;
    let both = planner_driving(
        args.modes,
        args.steps,
        1.0,
        crate::planner::Drive::Deterministic { forward_only: true },
    )?;
    let (dp50, _, _) = measure(&both, &sizes, &args)?;
    let flops = plan_flops(&det.config().model, &sizes, args.modes, args.steps);
    let threads = candle_core::utils::get_num_threads();
    let shape = largest_matmul(&det.config().model, &sizes);
    let sgemm = sgemm_gflops(shape)?;
    let limits = det.config().limits;
    let selection = selection_ms(&det, &sizes, &limits, args.iters)?;
    let waypoints_only = SelectionLimits {
        collision_check_dt: 0.0,
        ..limits
    };
    let selection_waypoints = selection_ms(&det, &sizes, &waypoints_only, args.iters)?;
    let torch = if args.no_torch {
        None
    } else {
        Some(torch_figures(&det, &sizes, &args, threads)?)
    };
    let report = BenchReport {
        plan_ms_p50: p50,
        plan_ms_p99: p99,
        batch8_plans_per_s: b8,
        gflops: flops / (p50 * 1e-3) / 1e9,
        stochastic_plan_ms_p50: sp50,
        stochastic_plan_ms_p99: sp99,
        stochastic_batch8_plans_per_s: sb8,
        execute_deterministic_plan_ms_p50: dp50,
        execute_deterministic_ratio: dp50 / sp50,
        mflop_per_plan: flops / 1e6,
        modes: args.modes,
        steps: args.steps,
        threads,
        batch8_speedup: b8 * p50 * 1e-3,
        batch8_gflops: flops * b8 / 1e9,
        sgemm_gflops: sgemm,
        sgemm_shape: shape,
        torch_plan_ms_p50: torch.as_ref().map(|t| t.torch_plan_ms_p50),
        torch_batch8_plans_per_s: torch.as_ref().map(|t| t.torch_batch8_plans_per_s),
        torch_version: torch.as_ref().map(|t| t.torch_version.clone()),
        plan_ms_ratio_to_torch: torch.as_ref().map(|t| p50 / t.torch_plan_ms_p50),
        batch8_ratio_to_torch: torch.as_ref().map(|t| b8 / t.torch_batch8_plans_per_s),
        selection_ms_p50: selection,
        selection_waypoints_only_ms_p50: selection_waypoints,
        selection_share_of_plan: selection / p50,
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
        println!(
            "batch 8 / batch 1: {:.2}x; batch 8 {:.2} GFLOP/s vs candle sgemm {:.1} GFLOP/s on {:?}",
            report.batch8_speedup, report.batch8_gflops, report.sgemm_gflops, report.sgemm_shape
        );
        println!(
            "selection: p50 {:.3} ms ({:.1} % of a plan), at the waypoints only {:.3} ms",
            report.selection_ms_p50,
            100.0 * report.selection_share_of_plan,
            report.selection_waypoints_only_ms_p50
        );
        println!(
            "stochastic, driving the deterministic plan (--execute deterministic): p50 {:.2} ms \
             ({:.2}x the stochastic plan)",
            report.execute_deterministic_plan_ms_p50, report.execute_deterministic_ratio
        );
        if let (Some(p), Some(b)) = (report.torch_plan_ms_p50, report.torch_batch8_plans_per_s) {
            println!(
                "torch {}: p50 {p:.2} ms, batch 8: {b:.1} plans/s (diver/torch: {:.2}x latency, \
                 {:.2}x throughput)",
                report.torch_version.as_deref().unwrap_or("?"),
                report.plan_ms_p50 / p,
                report.batch8_plans_per_s / b
            );
        }
    }
    Ok(report)
}
