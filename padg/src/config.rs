//! Every size and diffusion constant of PADG in one place (STYLE: candle model layout).

use serde::{Deserialize, Serialize};

/// Affine map from ego-frame metres to the diffusion space `[-1, 1]` (docs/ARCHITECTURE.md §5):
/// `x_n = (x - x_center) / x_scale`, `y_n = (y - y_center) / y_scale`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct TrajNorm {
    pub x_center: f32,
    pub x_scale: f32,
    pub y_center: f32,
    pub y_scale: f32,
}

impl Default for TrajNorm {
    /// 3 s at up to ~16 m/s forward, up to ±25 m lateral.
    fn default() -> Self {
        Self {
            x_center: 20.0,
            x_scale: 30.0,
            y_center: 0.0,
            y_scale: 25.0,
        }
    }
}

/// Training-time diffusion schedule (DDPM with scaled-linear betas, x0-prediction).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct DiffusionConfig {
    pub train_steps: usize,
    pub beta_start: f64,
    pub beta_end: f64,
    /// Training draws `t ~ U{0 .. train_t_max-1}` (truncated diffusion, DiffusionDrive).
    pub train_t_max: usize,
}

impl Default for DiffusionConfig {
    fn default() -> Self {
        Self {
            train_steps: 1000,
            beta_start: 1e-4,
            beta_end: 0.02,
            train_t_max: 50,
        }
    }
}

/// Sizes of the PADG network and of the trajectories it plans.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct PadgConfig {
    /// Token width of every block.
    pub d_model: usize,
    pub n_heads: usize,
    /// FFN hidden width = `ffn_mult * d_model`.
    pub ffn_mult: usize,
    /// Conditional decoder layers (each: TrajPooler, agent/map/anchor cross-attention, FFN).
    pub n_decoder_layers: usize,
    /// Transformer layers of the per-trajectory encoder `Enc(PE(τ))`.
    pub n_traj_encoder_layers: usize,
    /// Number of modes M (one anchor and one reference GT per mode).
    pub modes: usize,
    /// Waypoints per trajectory T.
    pub horizon: usize,
    /// Seconds between waypoints.
    pub dt: f32,
    /// Sine frequencies per coordinate of the waypoint positional encoding.
    pub pe_freqs: usize,
    /// Past poses per agent in `agent_hist`.
    pub agent_hist: usize,
    /// Points per lane / road-edge polyline.
    pub map_points: usize,
    /// The scene's `route` (the route centreline near the ego) is one more map token, of a
    /// third kind. Weights trained before it existed have no such field in their config and
    /// load with `false` (their map encoder is two kinds wide); new models have it.
    #[serde(default = "PadgConfig::no_route_token")]
    pub route_token: bool,
    /// Channels of the three stride-2 conv stages of the image encoder; stages 2 and 3
    /// (strides 4 and 8) are the multi-scale features the TrajPooler samples.
    pub image_channels: [usize; 3],
    /// Heights (metres above the ego ground plane) of the 3D points lifted from each waypoint.
    pub pooler_heights: Vec<f32>,
    pub norm: TrajNorm,
    pub diffusion: DiffusionConfig,
}

impl Default for PadgConfig {
    /// Small enough for ≤ 10 ms per plan (M = 20, 2 steps) on the 2-core CPU target.
    fn default() -> Self {
        Self {
            d_model: 64,
            n_heads: 4,
            ffn_mult: 2,
            n_decoder_layers: 2,
            n_traj_encoder_layers: 1,
            modes: 6,
            horizon: 6,
            dt: 0.5,
            pe_freqs: 8,
            agent_hist: 5,
            map_points: 20,
            route_token: true,
            image_channels: [16, 32, 48],
            pooler_heights: vec![0.0, 1.0],
            norm: TrajNorm::default(),
            diffusion: DiffusionConfig::default(),
        }
    }
}

impl PadgConfig {
    /// Strides of the image features sampled by the TrajPooler, coarse last.
    pub const FEATURE_STRIDES: [usize; 2] = [4, 8];

    /// Input normalisers of the scene encoders (constants of the trained weights, so not part
    /// of the serialised config): speeds (ego speed, agent velocities) are divided by
    /// `SPEED_SCALE` m/s, the ego acceleration by `ACCEL_SCALE` m/s², vehicle lengths and widths by
    /// `SIZE_SCALE` m and the agent class id by `CLASS_SCALE`. Positions use `norm.x_scale`.
    pub const SPEED_SCALE: f32 = 10.0;
    pub const ACCEL_SCALE: f32 = 5.0;
    pub const SIZE_SCALE: f32 = 5.0;
    pub const CLASS_SCALE: f32 = 10.0;

    /// Per-agent input width: x, y, cos yaw, sin yaw, vx, vy, length, width, class + history.
    pub fn agent_input_dim(&self) -> usize {
        9 + self.agent_hist * 4
    }

    /// Per-polyline input width: (x, y, valid) per point + one-hot kind (lane, edge, and route
    /// when [`Self::route_token`]).
    pub fn map_input_dim(&self) -> usize {
        self.map_points * 3 + self.map_kinds()
    }

    /// Kinds of map token: lane, edge (, route).
    pub fn map_kinds(&self) -> usize {
        if self.route_token { 3 } else { 2 }
    }

    fn no_route_token() -> bool {
        false
    }

    /// Width of the sinusoidal encoding of one waypoint.
    pub fn pe_dim(&self) -> usize {
        4 * self.pe_freqs
    }
}

/// How the truncated DDIM sampler runs at inference / rollout time.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct SamplerConfig {
    /// Anchors are noised to this training step before denoising (truncated diffusion).
    pub trunc_step: usize,
    /// Number of denoising steps from `trunc_step` to the clean trajectory.
    pub steps: usize,
    /// DDIM η: 0 = deterministic evaluation, > 0 = stochastic RL rollout.
    pub eta: f64,
    /// Floor of the per-step policy std (normalised units), so every step has a density.
    pub std_floor: f64,
    /// The last denoising step of a stochastic rollout takes its mean instead of a draw.
    /// That step's σ is the std floor alone (σ_DDIM is 0 at the clean step): 0.04 normalised
    /// ≈ 1 m per waypoint, noise that was driven and scored (r_LK's threshold is 0.5 m) while
    /// carrying no decision (issue #12). With it set, the executed modes are that step's mean,
    /// the step is not an action of the policy (its published log-prob is the density at the
    /// mean and the learner leaves it out of the ratio), and exploration comes from the
    /// earlier steps. Needs `steps ≥ 2` for a stochastic rollout to have an action at all.
    pub final_mean: bool,
    /// Whether the anchors are noised to `trunc_step` before denoising (DiffusionDrive's
    /// truncated diffusion). Without it the rollout starts from the scaled anchors
    /// `√ᾱ·a`, the centre of the noise ball training draws from, and a deterministic planner
    /// plans the same modes for the same scene. At `trunc_step = 8` the noise is ≈ 0.03
    /// normalised, ≈ 0.8 m per waypoint sideways and ≈ 1 m along: two denoising steps leave
    /// part of it in the plan, a fresh draw every frame, and the ego weaves within its lane
    /// (issue #12). Only the starting state changes: no step's density depends on it, so the
    /// learner's ratios are the same either way.
    pub anchor_noise: bool,
}

impl Default for SamplerConfig {
    fn default() -> Self {
        Self {
            trunc_step: 8,
            steps: 2,
            eta: 0.0,
            std_floor: 0.04,
            final_mean: true,
            anchor_noise: true,
        }
    }
}

impl SamplerConfig {
    /// A stochastic rollout draws `x_{t-1} = μθ + σ_t ξ`; a deterministic one takes `μθ`.
    pub fn stochastic(&self) -> bool {
        self.eta > 0.0
    }

    /// The deterministic planner's sampler with these truncation and step settings: η = 0 and
    /// no anchor noise (`diver planner`'s default without `--stochastic`).
    pub fn deterministic(&self) -> Self {
        Self {
            eta: 0.0,
            anchor_noise: false,
            ..*self
        }
    }

    /// Whether denoising step `i` of `steps` draws noise (is an action of the policy).
    pub fn draws_at(&self, i: usize, steps: usize) -> bool {
        self.stochastic() && !(self.final_mean && i + 1 == steps)
    }

    /// How many of `steps` denoising steps are actions (draw noise).
    pub fn actions(&self, steps: usize) -> usize {
        (0..steps).filter(|i| self.draws_at(*i, steps)).count()
    }
}
