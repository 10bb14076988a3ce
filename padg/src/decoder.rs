//! Conditional trajectory decoder layer (PADG Algorithm 2): TrajPooler, then agent-level,
//! map-level and anchor-level multi-head cross-attention, a LayerNorm + FFN, and the
//! diffusion-time modulation `F ← F·(1+scale(t)) + shift(t)` (DiffusionDrive).
//!
//! Residual pre-norm form of the paper's updates, e.g.
//! `F_traj ← F_traj + MHCA(LN(Q + F_traj), F_agent, F_agent)`, so stacks of layers train stably.

use candle_core::{Module, Result, Tensor};
use candle_nn::{Linear, VarBuilder, linear};

use crate::config::PadgConfig;
use crate::image_encoder::FeatureLevel;
use crate::nn::{LayerNorm, Mlp, MultiHeadAttention, ProjectedMemory};
use crate::scene_encoders::MemoryTokens;
use crate::traj_pooler::{Camera, TrajPooler};

/// Per-layer projections of the frame's agent and map memories (computed once per frame).
#[derive(Debug, Clone)]
pub struct LayerMemories {
    pub agents: ProjectedMemory,
    pub map: ProjectedMemory,
}

/// What a decoder layer reads besides the trajectory token.
pub struct DecoderInputs<'a> {
    /// Planning query `Q^(m)` `[B, M, d]`
    pub query: &'a Tensor,
    /// Current trajectory estimate, absolute metres `[B·M·T·2]` (host, for the pooler)
    pub traj: &'a [f32],
    pub modes: usize,
    pub levels: &'a [FeatureLevel],
    /// The levels stacked per scene, `[B, rows, d]` ([`crate::traj_pooler::scene_features`])
    pub features: &'a Tensor,
    pub cameras: &'a [Camera],
    pub n_cams: usize,
    pub memories: &'a LayerMemories,
    /// This layer's projection of the anchor tokens, `[B·M, T, d]` keys
    pub anchors: &'a ProjectedMemory,
    /// Time embedding `[B, d]` (after SiLU)
    pub time: &'a Tensor,
}

#[derive(Debug, Clone)]
pub struct DecoderLayer {
    pooler: TrajPooler,
    norm_agent: LayerNorm,
    agent_attn: MultiHeadAttention,
    norm_map: LayerNorm,
    map_attn: MultiHeadAttention,
    norm_anchor: LayerNorm,
    anchor_attn: MultiHeadAttention,
    norm_ffn: LayerNorm,
    ffn: Mlp,
    /// time embedding → (scale, shift)
    modulation: Linear,
}

impl DecoderLayer {
    pub fn new(cfg: &PadgConfig, vb: VarBuilder) -> Result<Self> {
        let (d, h) = (cfg.d_model, cfg.n_heads);
        Ok(Self {
            pooler: TrajPooler::new(cfg, vb.pp("traj_pooler"))?,
            norm_agent: LayerNorm::new(d, vb.pp("norm_agent"))?,
            agent_attn: MultiHeadAttention::new(d, h, vb.pp("agent_attn"))?,
            norm_map: LayerNorm::new(d, vb.pp("norm_map"))?,
            map_attn: MultiHeadAttention::new(d, h, vb.pp("map_attn"))?,
            norm_anchor: LayerNorm::new(d, vb.pp("norm_anchor"))?,
            anchor_attn: MultiHeadAttention::new(d, h, vb.pp("anchor_attn"))?,
            norm_ffn: LayerNorm::new(d, vb.pp("norm_ffn"))?,
            ffn: Mlp::new(d, cfg.ffn_mult * d, d, vb.pp("ffn"))?,
            modulation: linear(d, 2 * d, vb.pp("modulation"))?,
        })
    }

    /// Projects the frame's memories for this layer's agent and map attention.
    pub fn project_memories(
        &self,
        agents: &MemoryTokens,
        map: &MemoryTokens,
    ) -> Result<LayerMemories> {
        Ok(LayerMemories {
            agents: self
                .agent_attn
                .project_memory(&agents.tokens, Some(&agents.valid))?,
            map: self
                .map_attn
                .project_memory(&map.tokens, Some(&map.valid))?,
        })
    }

    /// Projects anchor tokens `[B·M, T, d]` for this layer's anchor attention.
    pub fn project_anchors(&self, anchor_tokens: &Tensor) -> Result<ProjectedMemory> {
        self.anchor_attn.project_memory(anchor_tokens, None)
    }

    /// `f`: trajectory tokens `[B·M, d]` → `[B·M, d]`.
    pub fn forward(&self, f: &Tensor, x: &DecoderInputs) -> Result<Tensor> {
        let (b, m, d) = x.query.dims3()?;
        let f = self.pooler.forward_stacked(
            f, x.traj, x.modes, x.levels, x.features, x.cameras, x.n_cams,
        )?;
        // agent- and map-level: the M modes of a scene query the scene's memory together
        let f = f.reshape((b, m, d))?;
        let q = self.norm_agent.forward(&(x.query + &f)?)?;
        let f = (&f + self.agent_attn.attend(&q, &x.memories.agents)?)?;
        let q = self.norm_map.forward(&(x.query + &f)?)?;
        let f = (&f + self.map_attn.attend(&q, &x.memories.map)?)?;
        // anchor-level: each mode queries the waypoint tokens of its own anchor
        let f = f.reshape((b * m, 1, d))?;
        let q = self.norm_anchor.forward(&f)?;
        let f = (&f + self.anchor_attn.attend(&q, x.anchors)?)?.reshape((b, m, d))?;
        let f = (&f + self.ffn.forward(&self.norm_ffn.forward(&f)?)?)?;
        // diffusion-time modulation, per scene
        let mods = self.modulation.forward(x.time)?.unsqueeze(1)?; // [B, 1, 2d]
        let scale = mods.narrow(2, 0, d)?;
        let shift = mods.narrow(2, d, d)?;
        f.broadcast_mul(&(scale + 1.0)?)?
            .broadcast_add(&shift)?
            .reshape((b * m, d))
    }
}

/// Sinusoidal embedding of the diffusion step followed by an MLP: `[B]` → `[B, d]`.
#[derive(Debug, Clone)]
pub struct TimeEmbedding {
    mlp: Mlp,
    dim: usize,
}

impl TimeEmbedding {
    pub fn new(cfg: &PadgConfig, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            mlp: Mlp::new(cfg.d_model, cfg.d_model, cfg.d_model, vb.pp("mlp"))?,
            dim: cfg.d_model,
        })
    }

    pub fn forward(&self, t: &[usize], device: &candle_core::Device) -> Result<Tensor> {
        let half = self.dim / 2;
        let mut e = Vec::with_capacity(t.len() * self.dim);
        for &step in t {
            let step = step as f32;
            let freqs = (0..half).map(|i| (-(10000f32.ln()) * i as f32 / half as f32).exp());
            let (s, c): (Vec<f32>, Vec<f32>) =
                freqs.map(|f| ((step * f).sin(), (step * f).cos())).unzip();
            e.extend(s);
            e.extend(c);
            e.resize(e.len() + self.dim - 2 * half, 0.0);
        }
        let e = Tensor::from_vec(e, (t.len(), self.dim), device)?;
        self.mlp.forward(&e)?.silu()
    }
}

/// Planning heads on the final trajectory token: a per-mode score and the per-step displacement
/// corrections whose cumulative sum refines the trajectory (x0 regression).
#[derive(Debug, Clone)]
pub struct PlanningHeads {
    score: Mlp,
    regression: Mlp,
    horizon: usize,
}

impl PlanningHeads {
    pub fn new(cfg: &PadgConfig, vb: VarBuilder) -> Result<Self> {
        let d = cfg.d_model;
        Ok(Self {
            score: Mlp::new(d, d, 1, vb.pp("score_head"))?,
            regression: Mlp::new(d, d, cfg.horizon * 2, vb.pp("regression_head"))?,
            horizon: cfg.horizon,
        })
    }

    /// `[B·M, d]` → per-mode score `[B, M]`.
    pub fn score(&self, f: &Tensor, b: usize, m: usize) -> Result<Tensor> {
        self.score.forward(f)?.reshape((b, m))
    }

    /// `[B·M, d]` → per-step displacement corrections in metres `[B, M, T, 2]`.
    pub fn displacement(&self, f: &Tensor, b: usize, m: usize) -> Result<Tensor> {
        self.regression.forward(f)?.reshape((b, m, self.horizon, 2))
    }
}
