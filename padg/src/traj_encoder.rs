//! Trajectory encoding `F_τ = Enc(PE(τ̃))` (PADG, "Conditional Diffusion Decoder"): a sine
//! positional encoding of every waypoint followed by a lightweight transformer encoder over the
//! T waypoints. Shared by the noisy trajectories and the anchors.

use candle_core::{D, Device, Module, Result, Tensor};
use candle_nn::{Linear, VarBuilder, linear};

use crate::config::PadgConfig;
use crate::nn::{LayerNorm, Mlp, MultiHeadAttention};

/// `φ(τ)`: sin/cos of each normalised coordinate at `pe_freqs` octave-spaced frequencies.
/// `[N, T, 2]` → `[N, T, 4·pe_freqs]`.
#[derive(Debug, Clone)]
pub struct SinePositionalEncoding {
    /// `[pe_freqs]`
    freqs: Tensor,
}

impl SinePositionalEncoding {
    pub fn new(cfg: &PadgConfig, device: &Device) -> Result<Self> {
        // Periods from 2^(F/2+1) down to 2^(1-F/2) normalised units, i.e. from the whole
        // planning range down to a few centimetres.
        let half = cfg.pe_freqs as f32 / 2.0;
        let freqs: Vec<f32> = (0..cfg.pe_freqs)
            .map(|k| std::f32::consts::PI * 2f32.powf(k as f32 - half))
            .collect();
        Ok(Self {
            freqs: Tensor::from_vec(freqs, cfg.pe_freqs, device)?,
        })
    }

    pub fn forward(&self, traj: &Tensor) -> Result<Tensor> {
        let (n, t, _) = traj.dims3()?;
        let phase = traj.unsqueeze(D::Minus1)?.broadcast_mul(&self.freqs)?; // [N, T, 2, F]
        Tensor::cat(&[phase.sin()?, phase.cos()?], D::Minus1)?.reshape((n, t, ()))
    }
}

/// One pre-norm transformer encoder layer (self-attention + FFN).
#[derive(Debug, Clone)]
struct EncoderLayer {
    norm1: LayerNorm,
    attn: MultiHeadAttention,
    norm2: LayerNorm,
    ffn: Mlp,
}

impl EncoderLayer {
    fn new(cfg: &PadgConfig, vb: VarBuilder) -> Result<Self> {
        let d = cfg.d_model;
        Ok(Self {
            norm1: LayerNorm::new(d, vb.pp("norm1"))?,
            attn: MultiHeadAttention::new(d, cfg.n_heads, vb.pp("attn"))?,
            norm2: LayerNorm::new(d, vb.pp("norm2"))?,
            ffn: Mlp::new(d, cfg.ffn_mult * d, d, vb.pp("ffn"))?,
        })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let h = self.norm1.forward(x)?;
        let x = (x + self.attn.forward(&h, &h, None)?)?;
        &x + self.ffn.forward(&self.norm2.forward(&x)?)?
    }
}

/// Output of [`TrajectoryEncoder::forward`].
#[derive(Debug, Clone)]
pub struct EncodedTrajectory {
    /// Per-waypoint tokens `[N, T, d]` (the anchor memory of the anchor cross-attention).
    pub tokens: Tensor,
    /// Mean over waypoints `[N, d]` (the trajectory token `F_traj`).
    pub pooled: Tensor,
}

#[derive(Debug, Clone)]
pub struct TrajectoryEncoder {
    pe: SinePositionalEncoding,
    embed: Linear,
    /// Learned embedding of the waypoint index `[T, d]`.
    step_embed: Tensor,
    layers: Vec<EncoderLayer>,
}

impl TrajectoryEncoder {
    pub fn new(cfg: &PadgConfig, vb: VarBuilder) -> Result<Self> {
        let layers = (0..cfg.n_traj_encoder_layers)
            .map(|i| EncoderLayer::new(cfg, vb.pp(format!("layer{i}"))))
            .collect::<Result<_>>()?;
        Ok(Self {
            pe: SinePositionalEncoding::new(cfg, vb.device())?,
            embed: linear(cfg.pe_dim(), cfg.d_model, vb.pp("embed"))?,
            step_embed: vb.get((cfg.horizon, cfg.d_model), "step_embed")?,
            layers,
        })
    }

    /// `traj`: normalised waypoints `[N, T, 2]`.
    pub fn forward(&self, traj: &Tensor) -> Result<EncodedTrajectory> {
        let mut x = self
            .embed
            .forward(&self.pe.forward(traj)?)?
            .broadcast_add(&self.step_embed)?;
        for layer in &self.layers {
            x = layer.forward(&x)?;
        }
        let pooled = x.mean(1)?;
        Ok(EncodedTrajectory { tokens: x, pooled })
    }
}

/// Reference-trajectory encoder `F_ref = PE(φ(τ_ref))`: the sine encoding of all waypoints,
/// flattened, through a position-encoder MLP. `[N, T, 2]` → `[N, d]`.
#[derive(Debug, Clone)]
pub struct ReferenceEncoder {
    pe: SinePositionalEncoding,
    mlp: Mlp,
}

impl ReferenceEncoder {
    pub fn new(cfg: &PadgConfig, vb: VarBuilder) -> Result<Self> {
        let input = cfg.horizon * cfg.pe_dim();
        Ok(Self {
            pe: SinePositionalEncoding::new(cfg, vb.device())?,
            mlp: Mlp::new(input, cfg.d_model, cfg.d_model, vb.pp("mlp"))?,
        })
    }

    pub fn forward(&self, traj: &Tensor) -> Result<Tensor> {
        let n = traj.dim(0)?;
        self.mlp.forward(&self.pe.forward(traj)?.reshape((n, ()))?)
    }
}
