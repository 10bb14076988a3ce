//! Planner process: runs PADG on scene frames, selects a mode, hot-swaps weights.
//!
//! Entry points for the `diver` CLI: [`PlannerArgs`] + [`run`] (`diver planner`),
//! [`bench::BenchArgs`] + [`bench::bench`] (`diver bench planner [--json]`), and
//! [`Planner::plan`] for `diver replay --verify planner`.

pub mod bench;
pub mod forward_only;
pub mod planner;
pub mod process;
pub mod selection;
pub mod torch_peer;

use std::path::PathBuf;

use anyhow::Context;
use diver_padg::{Anchors, PadgConfig, SamplerConfig};
use tracing::info;

pub use bench::{BenchArgs, BenchReport, bench};
pub use planner::{Drive, PlanOutput, Planner, PlannerConfig, PlannerError, WeightsOrigin};
pub use selection::{ModeScore, SelectionLimits, SelectionWeights};

#[derive(Debug, Clone, clap::Args)]
pub struct PlannerArgs {
    /// Start from this safetensors checkpoint (else from the seeded initialisation).
    #[arg(long)]
    pub checkpoint: Option<PathBuf>,
    /// k-means anchors file from `diver train anchors` (else the default anchor fan).
    #[arg(long)]
    pub anchors: Option<PathBuf>,
    /// PADG config (JSON); defaults to `PadgConfig::default()`.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Base seed: model initialisation and, with the scene sequence, every frame's noise.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Stochastic rollouts for RL (DDIM η > 0 with a std floor).
    #[arg(long)]
    pub stochastic: bool,
    /// DDIM η of stochastic rollouts.
    #[arg(long, default_value_t = 1.0)]
    pub eta: f64,
    /// Std floor of the stochastic step (normalised units).
    #[arg(long, default_value_t = 0.04)]
    pub std_floor: f64,
    /// Modes M (must match the anchors file when one is given).
    #[arg(long)]
    pub modes: Option<usize>,
    /// Denoising steps.
    #[arg(long, default_value_t = 2)]
    pub steps: usize,
    /// Draw noise at the last denoising step too (default: that step takes its mean, so the
    /// executed plan carries no ≈1 m floor noise; the learner must use the same setting).
    #[arg(long)]
    pub final_noise: bool,
    /// Truncation step the anchors are noised to.
    #[arg(long, default_value_t = 8)]
    pub trunc_step: usize,
    /// Selection weight of the model's softmax score (see `selection::SelectionWeights`).
    #[arg(long, default_value_t = SelectionWeights::default().model)]
    pub select_model: f32,
    /// Selection weight of a predicted collision.
    #[arg(long, default_value_t = SelectionWeights::default().collision)]
    pub select_collision: f32,
    /// Selection weight of lane / drivable-area compliance.
    #[arg(long, default_value_t = SelectionWeights::default().compliance)]
    pub select_compliance: f32,
    /// Selection weight of comfort.
    #[arg(long, default_value_t = SelectionWeights::default().comfort)]
    pub select_comfort: f32,
    /// Decelerations (m/s², up to two, comma-separated) of the braking fallback: when the
    /// chosen mode collides, the modes' paths are also tried braked to a stop at these rates
    /// (`off` disables it; see `selection::select_with_fallback`). The default, the vehicle's
    /// full braking, was chosen on `val` (issue #12).
    #[arg(long, default_value = "8")]
    pub brake_fallback: String,
    /// How selection predicts the agents over the horizon: at constant velocity, or braking as
    /// their `agent_hist` shows (see `SelectionLimits::predict_braking`). Braking is the
    /// default since the world's controller follows braking plans (issue #12): on `val` it
    /// raised the shipped IL 0.657 → 0.670 and DIVER 0.822 → 0.843 (before that fix it helped
    /// the IL, 0.601 → 0.619, but not DIVER, 0.681 → 0.676).
    #[arg(long, value_enum, default_value_t = AgentPrediction::Braking)]
    pub agent_prediction: AgentPrediction,
    /// Largest time step (s) of selection's collision check between waypoints (see
    /// `SelectionScene::collision`); 0 checks at the waypoints only, as before issue #12's
    /// finding that a mode could jump over a stopped car between two waypoints.
    #[arg(long, default_value_t = SelectionLimits::default().collision_check_dt)]
    pub collision_check_dt: f32,
    /// Clearance (m) selection's collision check keeps from every agent (see
    /// `SelectionLimits::collision_margin`).
    #[arg(long, default_value_t = SelectionLimits::default().collision_margin)]
    pub collision_margin: f32,
    /// Apply `--collision-margin` only while the ego is slower than this (m/s; `inf`, the
    /// default, at every speed; see `SelectionLimits::collision_margin_below`).
    #[arg(long, default_value_t = SelectionLimits::default().collision_margin_below)]
    pub collision_margin_below: f32,
    /// Where lane compliance asks a waypoint to keep half an ego width from every road edge:
    /// `always`, or `off-centre` (only where the ego body is not inside a lane; see
    /// `SelectionLimits::edges_off_centre_only`): the map's edges include the bounds of a
    /// junction's connector lanes, which cross the drivable area.
    #[arg(long, value_enum, default_value_t = EdgeCheck::Always)]
    pub edge_check: EdgeCheck,
    /// Whether decoded modes are projected so that they never step backwards (the worlds'
    /// bicycle cannot reverse; see `forward_only`): a waypoint behind the direction of travel
    /// becomes the last one kept; the chain and its log-probs stay as sampled. `auto` (the
    /// default) projects the deterministic planner's modes (evaluation, deployment) and leaves
    /// a `--stochastic` planner's, GRPO's rollouts, as sampled: scored after the projection a
    /// reversing sample reads as the standing plan it becomes and GRPO is rewarded for drawing
    /// them (two runs trained so stalled, `val` success 0.32–0.64 against 0.50–0.70; issue
    /// #12). On `val` the projection raised the shipped IL's mode feasibility 0.573 → 0.647.
    #[arg(long, value_enum, default_value_t = Reversing::Auto)]
    pub reversing: Reversing,
    /// Whether the anchors are noised to `--trunc-step` before denoising (see
    /// `SamplerConfig::anchor_noise`). `auto` (the default) noises a `--stochastic` planner's,
    /// GRPO's rollouts (DiffusionDrive's truncated diffusion, part of their exploration) and
    /// starts the deterministic planner (evaluation, deployment) from the anchors themselves,
    /// so that it plans the same modes for the same scene instead of a fresh ≈ 0.8 m draw
    /// every frame (issue #12).
    #[arg(long, value_enum, default_value_t = AnchorNoise::Auto)]
    pub anchor_noise: AnchorNoise,
    /// Which plan the world drives (see `planner::Drive`): `sampled` (the default), mode
    /// `chosen` of the published modes; `deterministic`, with `--stochastic`, the plan the
    /// deterministic planner (`diver eval`, deployment) makes of the same scene, while the
    /// published modes stay the stochastic group GRPO learns from: the training worlds then
    /// visit the states the evaluated planner visits (issue #12). Costs a second decoding of
    /// every scene; no effect without `--stochastic`.
    #[arg(long, value_enum, default_value_t = Execute::Sampled)]
    pub execute: Execute,
    /// Stop after this many plans (tests); default: until SIGINT/SIGTERM.
    #[arg(long)]
    pub max_frames: Option<u64>,
}

/// `--anchor-noise`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum AnchorNoise {
    /// Noise the anchors only when `--stochastic`.
    Auto,
    /// Always noise the anchors.
    On,
    /// Never: start from the anchors.
    Off,
}

impl AnchorNoise {
    /// Whether a planner with this setting noises its anchors.
    pub fn noises(self, stochastic: bool) -> bool {
        match self {
            AnchorNoise::Auto => stochastic,
            AnchorNoise::On => true,
            AnchorNoise::Off => false,
        }
    }
}

/// `--execute`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Execute {
    /// The chosen mode of the published (sampled) modes.
    Sampled,
    /// The deterministic planner's plan of the same scene.
    Deterministic,
}

/// `--reversing`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Reversing {
    /// Project unless `--stochastic`.
    Auto,
    /// Always project.
    Project,
    /// Never project: publish the modes as decoded.
    Allow,
}

impl Reversing {
    /// Whether a planner with this setting projects its modes.
    pub fn projects(self, stochastic: bool) -> bool {
        match self {
            Reversing::Auto => !stochastic,
            Reversing::Project => true,
            Reversing::Allow => false,
        }
    }
}

/// `--agent-prediction`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum AgentPrediction {
    /// Constant velocity (SparseDrive's collision check).
    ConstantVelocity,
    /// Constant velocity, but a decelerating history keeps decelerating to a stop.
    Braking,
}

/// `--edge-check`: where selection's compliance asks a waypoint to keep clear of road edges.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum EdgeCheck {
    /// At every waypoint (the check before issue #12's give-way finding).
    Always,
    /// Only where the ego body is not inside a lane (see
    /// `SelectionLimits::edges_off_centre_only`).
    OffCentre,
}

/// `--brake-fallback`: `off`, or one or two positive finite decelerations.
fn brake_decels(text: &str) -> anyhow::Result<[f32; 2]> {
    let text = text.trim();
    if text == "off" {
        return Ok([0.0; 2]);
    }
    let values: Vec<f32> = text
        .split(',')
        .map(|v| {
            v.trim()
                .parse::<f32>()
                .ok()
                .filter(|d| d.is_finite() && *d > 0.0)
                .with_context(|| {
                    format!("--brake-fallback: {v:?} is not a positive deceleration (m/s²)")
                })
        })
        .collect::<anyhow::Result<_>>()?;
    match values[..] {
        [a] => Ok([a, 0.0]),
        [a, b] => Ok([a, b]),
        _ => {
            anyhow::bail!("--brake-fallback takes `off` or one or two decelerations, got {text:?}")
        }
    }
}

/// Builds the planner that `args` describe (config, anchors, weights).
pub fn planner_from_args(args: &PlannerArgs) -> anyhow::Result<Planner> {
    let mut model: PadgConfig = match &args.config {
        Some(path) => {
            let bytes = std::fs::read(path).with_context(|| format!("read {}", path.display()))?;
            serde_json::from_slice(&bytes).with_context(|| format!("parse {}", path.display()))?
        }
        None => PadgConfig::default(),
    };
    // An anchors file wins; else the anchors stored in the checkpoint's metadata (the ones it
    // was trained with); else the default fan.
    let stored = match (&args.anchors, &args.checkpoint) {
        (None, Some(ck)) => {
            let bytes = std::fs::read(ck).with_context(|| format!("read {}", ck.display()))?;
            Anchors::from_safetensors(&bytes)
                .with_context(|| format!("anchors stored in {}", ck.display()))?
        }
        _ => None,
    };
    let anchors = match (&args.anchors, stored) {
        (Some(path), _) => {
            Anchors::load(path).with_context(|| format!("anchors {}", path.display()))?
        }
        (None, Some(a)) => {
            info!(
                "anchors from the checkpoint's metadata ({} modes)",
                a.modes()
            );
            a
        }
        (None, None) => {
            Anchors::default_fan(args.modes.unwrap_or(model.modes), model.horizon, model.dt)
        }
    };
    if let Some(m) = args.modes
        && m != anchors.modes()
    {
        anyhow::bail!(
            "--modes {m} but the anchors file has {} modes",
            anchors.modes()
        );
    }
    model.modes = anchors.modes();
    let sampler = SamplerConfig {
        trunc_step: args.trunc_step,
        steps: args.steps,
        eta: if args.stochastic {
            args.eta.max(f64::MIN_POSITIVE)
        } else {
            0.0
        },
        std_floor: args.std_floor,
        final_mean: !args.final_noise,
        anchor_noise: args.anchor_noise.noises(args.stochastic),
    };
    let weights = SelectionWeights {
        model: args.select_model,
        collision: args.select_collision,
        compliance: args.select_compliance,
        comfort: args.select_comfort,
    };
    let w = [
        weights.model,
        weights.collision,
        weights.compliance,
        weights.comfort,
    ];
    if w.iter().any(|v| !v.is_finite() || *v < 0.0) {
        anyhow::bail!(
            "--select-model/--select-collision/--select-compliance/--select-comfort must be \
             finite and ≥ 0, got {w:?}"
        );
    }
    if !args.collision_check_dt.is_finite() || args.collision_check_dt < 0.0 {
        anyhow::bail!(
            "--collision-check-dt must be finite and ≥ 0 s, got {}",
            args.collision_check_dt
        );
    }
    if !args.collision_margin.is_finite() || args.collision_margin < 0.0 {
        anyhow::bail!(
            "--collision-margin must be finite and ≥ 0 m, got {}",
            args.collision_margin
        );
    }
    if args.collision_margin_below.is_nan() || args.collision_margin_below < 0.0 {
        anyhow::bail!(
            "--collision-margin-below must be ≥ 0 m/s (or inf), got {}",
            args.collision_margin_below
        );
    }
    let limits = SelectionLimits {
        brake_decels: brake_decels(&args.brake_fallback)?,
        predict_braking: args.agent_prediction == AgentPrediction::Braking,
        collision_check_dt: args.collision_check_dt,
        collision_margin: args.collision_margin,
        collision_margin_below: args.collision_margin_below,
        edges_off_centre_only: args.edge_check == EdgeCheck::OffCentre,
        ..SelectionLimits::default()
    };
    let cfg = PlannerConfig {
        model,
        sampler,
        weights,
        limits,
        seed: args.seed,
        forward_only: args.reversing.projects(args.stochastic),
        drive: match args.execute {
            Execute::Sampled => Drive::Sampled,
            // Projected as the deterministic planner projects.
            Execute::Deterministic => Drive::Deterministic {
                forward_only: args.reversing.projects(false),
            },
        },
    };
    if args.execute == Execute::Deterministic && !args.stochastic {
        info!(
            "--execute deterministic without --stochastic: the plan is the deterministic one anyway"
        );
    }
    let planner = Planner::new(cfg, anchors, args.checkpoint.as_deref())?;
    match planner.origin() {
        WeightsOrigin::Checkpoint(path) => info!("weights from checkpoint {path}"),
        WeightsOrigin::SeededInit(seed) => {
            info!("no checkpoint: weights from seeded initialisation (seed {seed})")
        }
        WeightsOrigin::Message(v) => info!("weights v{v}"),
    }
    Ok(planner)
}

/// `diver planner`: plans every scene frame until SIGINT/SIGTERM.
pub fn run(args: PlannerArgs) -> anyhow::Result<()> {
    let mut planner = planner_from_args(&args)?;
    let bus = diver_bus::Bus::new("planner").context("open the bus")?;
    process::serve(&bus, &mut planner, args.max_frames)?;
    Ok(())
}
