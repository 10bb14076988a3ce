//! Small building blocks shared by the PADG blocks.
//!
//! candle's fused `ops::layer_norm` and `softmax_last_dim` have no backward pass (docs/ARCHITECTURE.md §4), so
//! everything here is written with plain differentiable tensor ops: our own [`LayerNorm`] and
//! `candle_nn::ops::softmax(x, D::Minus1)` inside [`MultiHeadAttention`].

use candle_core::{D, Module, Result, Tensor};
use candle_nn::{Linear, VarBuilder, linear};

/// LayerNorm over the last dimension built from mean/variance ops, so gradients reach
/// `gamma`/`beta` and the input.
#[derive(Debug, Clone)]
pub struct LayerNorm {
    gamma: Tensor,
    beta: Tensor,
    eps: f64,
}

impl LayerNorm {
    pub fn new(dim: usize, vb: VarBuilder) -> Result<Self> {
        let gamma = vb.get_with_hints(dim, "gamma", candle_nn::Init::Const(1.0))?;
        let beta = vb.get_with_hints(dim, "beta", candle_nn::Init::Const(0.0))?;
        Ok(Self {
            gamma,
            beta,
            eps: 1e-5,
        })
    }
}

impl Module for LayerNorm {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let mean = x.mean_keepdim(D::Minus1)?;
        let centred = x.broadcast_sub(&mean)?;
        let var = centred.sqr()?.mean_keepdim(D::Minus1)?;
        let normed = centred.broadcast_div(&(var + self.eps)?.sqrt()?)?;
        normed.broadcast_mul(&self.gamma)?.broadcast_add(&self.beta)
    }
}

/// Two-layer perceptron `fc2(silu(fc1(x)))` (SiLU: tanh-GELU is slow on this CPU, docs/ARCHITECTURE.md §4).
#[derive(Debug, Clone)]
pub struct Mlp {
    fc1: Linear,
    fc2: Linear,
}

impl Mlp {
    pub fn new(input: usize, hidden: usize, output: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            fc1: linear(input, hidden, vb.pp("fc1"))?,
            fc2: linear(hidden, output, vb.pp("fc2"))?,
        })
    }
}

impl Module for Mlp {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.fc2.forward(&self.fc1.forward(x)?.silu()?)
    }
}

/// Keys and values of a memory, projected once and reused by every query that attends to it
/// (agent and map memories are projected once per frame, not once per denoising step).
#[derive(Debug, Clone)]
pub struct ProjectedMemory {
    /// `[N, heads, L, head_dim]`
    k: Tensor,
    /// `[N, heads, L, head_dim]`
    v: Tensor,
    /// additive mask `[N, 1, 1, L]` (0 for valid tokens, large negative for padding)
    bias: Option<Tensor>,
}

/// Multi-head cross-attention `softmax(Q Kᵀ/√d + bias) V` followed by an output projection.
/// candle-nn has no MHA module, so it is built from matmuls (docs/ARCHITECTURE.md §4).
#[derive(Debug, Clone)]
pub struct MultiHeadAttention {
    q: Linear,
    k: Linear,
    v: Linear,
    out: Linear,
    heads: usize,
    head_dim: usize,
}

impl MultiHeadAttention {
    pub fn new(dim: usize, heads: usize, vb: VarBuilder) -> Result<Self> {
        if heads == 0 || !dim.is_multiple_of(heads) {
            candle_core::bail!("d_model {dim} is not divisible by {heads} heads");
        }
        Ok(Self {
            q: linear(dim, dim, vb.pp("q"))?,
            k: linear(dim, dim, vb.pp("k"))?,
            v: linear(dim, dim, vb.pp("v"))?,
            out: linear(dim, dim, vb.pp("out"))?,
            heads,
            head_dim: dim / heads,
        })
    }

    /// `[N, L, dim]` → `[N, heads, L, head_dim]`
    fn split_heads(&self, x: &Tensor) -> Result<Tensor> {
        let (n, l, _) = x.dims3()?;
        x.reshape((n, l, self.heads, self.head_dim))?
            .transpose(1, 2)?
            .contiguous()
    }

    /// Projects a memory `[N, L, dim]` with its validity mask `[N, L]` (1 valid, 0 padding).
    pub fn project_memory(
        &self,
        memory: &Tensor,
        valid: Option<&Tensor>,
    ) -> Result<ProjectedMemory> {
        let k = self.split_heads(&self.k.forward(memory)?)?;
        let v = self.split_heads(&self.v.forward(memory)?)?;
        let bias = match valid {
            Some(valid) => {
                let (n, l) = valid.dims2()?;
                // valid 1 → 0, valid 0 → -1e4 (finite, so a row of padding stays NaN-free)
                Some(valid.affine(1e4, -1e4)?.reshape((n, 1, 1, l))?)
            }
            None => None,
        };
        Ok(ProjectedMemory { k, v, bias })
    }

    /// Attends queries `[N, Lq, dim]` to a projected memory with the same `N`.
    pub fn attend(&self, query: &Tensor, memory: &ProjectedMemory) -> Result<Tensor> {
        let (n, lq, dim) = query.dims3()?;
        let q = self.split_heads(&self.q.forward(query)?)?;
        let scores = (q.matmul(&memory.k.transpose(2, 3)?)? / (self.head_dim as f64).sqrt())?;
        let scores = match &memory.bias {
            Some(bias) => scores.broadcast_add(bias)?,
            None => scores,
        };
        let weights = candle_nn::ops::softmax(&scores, D::Minus1)?;
        // [N, heads, Lq, head_dim] → [N, Lq, dim]
        let ctx = weights
            .matmul(&memory.v)?
            .transpose(1, 2)?
            .reshape((n, lq, dim))?;
        self.out.forward(&ctx)
    }

    /// Cross-attention of `query` to an unprojected `memory`.
    pub fn forward(
        &self,
        query: &Tensor,
        memory: &Tensor,
        valid: Option<&Tensor>,
    ) -> Result<Tensor> {
        let projected = self.project_memory(memory, valid)?;
        self.attend(query, &projected)
    }
}
