//! Token encoders of the decoder's memories: one token per agent (state + history), one per map
//! polyline (lane centreline or road edge), and the ego/navigation token that forms the planning
//! query `Q`. Each memory gets a learned "null" token so a scene without agents or map still has
//! something to attend to (a fully masked softmax row would be uniform over padding).

use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;

use crate::config::PadgConfig;
use crate::nn::{LayerNorm, Mlp};

/// Tokens of a memory and their validity (1 valid, 0 padding), null token first.
#[derive(Debug, Clone)]
pub struct MemoryTokens {
    /// `[B, 1+N, d]`
    pub tokens: Tensor,
    /// `[B, 1+N]`
    pub valid: Tensor,
}

/// `[B, N, in]` features → `[B, 1+N, d]` tokens with a null token.
#[derive(Debug, Clone)]
pub struct TokenEncoder {
    mlp: Mlp,
    norm: LayerNorm,
    null: Tensor,
}

impl TokenEncoder {
    pub fn new(input: usize, cfg: &PadgConfig, vb: VarBuilder) -> Result<Self> {
        let d = cfg.d_model;
        Ok(Self {
            mlp: Mlp::new(input, d, d, vb.pp("mlp"))?,
            norm: LayerNorm::new(d, vb.pp("norm"))?,
            null: vb.get((1, 1, d), "null_token")?,
        })
    }

    pub fn forward(&self, features: &Tensor, valid: &Tensor) -> Result<MemoryTokens> {
        let b = features.dim(0)?;
        let tokens = self.norm.forward(&self.mlp.forward(features)?)?;
        let null = self.null.broadcast_as((b, 1, self.null.dim(2)?))?;
        let tokens = Tensor::cat(&[&null, &tokens], 1)?;
        let ones = Tensor::ones((b, 1), valid.dtype(), valid.device())?;
        let valid = Tensor::cat(&[&ones, valid], 1)?;
        Ok(MemoryTokens { tokens, valid })
    }
}

/// Agent memory `F_agent` from `SceneBatch::agents`.
#[derive(Debug, Clone)]
pub struct AgentEncoder(TokenEncoder);

impl AgentEncoder {
    pub fn new(cfg: &PadgConfig, vb: VarBuilder) -> Result<Self> {
        Ok(Self(TokenEncoder::new(cfg.agent_input_dim(), cfg, vb)?))
    }

    pub fn forward(&self, agents: &Tensor, valid: &Tensor) -> Result<MemoryTokens> {
        self.0.forward(agents, valid)
    }
}

/// Map memory `F_map` from `SceneBatch::map` (lanes then edges).
#[derive(Debug, Clone)]
pub struct MapEncoder(TokenEncoder);

impl MapEncoder {
    pub fn new(cfg: &PadgConfig, vb: VarBuilder) -> Result<Self> {
        Ok(Self(TokenEncoder::new(cfg.map_input_dim(), cfg, vb)?))
    }

    pub fn forward(&self, map: &Tensor, valid: &Tensor) -> Result<MemoryTokens> {
        self.0.forward(map, valid)
    }
}

/// Ego state + command + target point → the planning query base `[B, 1, d]`.
#[derive(Debug, Clone)]
pub struct EgoEncoder {
    mlp: Mlp,
    norm: LayerNorm,
}

impl EgoEncoder {
    /// Width of `SceneBatch::ego`.
    pub const INPUT: usize = 10;

    pub fn new(cfg: &PadgConfig, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            mlp: Mlp::new(Self::INPUT, cfg.d_model, cfg.d_model, vb.pp("mlp"))?,
            norm: LayerNorm::new(cfg.d_model, vb.pp("norm"))?,
        })
    }

    pub fn forward(&self, ego: &Tensor) -> Result<Tensor> {
        self.norm.forward(&self.mlp.forward(ego)?)?.unsqueeze(1)
    }
}
