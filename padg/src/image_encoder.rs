//! Small CNN image encoder over the perception cameras: three stride-2 conv stages; the stage-2
//! (stride 4) and stage-3 (stride 8) maps, projected to `d_model`, are the multi-scale features
//! `F_img` that the TrajPooler samples. Runs once per frame.

use candle_core::{Result, Tensor};
use candle_nn::{Conv2d, Conv2dConfig, VarBuilder, conv2d};

use crate::config::PadgConfig;

/// One feature level, flattened so bilinear taps are row gathers: row
/// `((image · h) + y) · w + x` of `flat` is the `d_model` feature at (x, y) of that image.
#[derive(Debug, Clone)]
pub struct FeatureLevel {
    /// `[B·NC·h·w, d]`
    pub flat: Tensor,
    pub h: usize,
    pub w: usize,
    /// Input pixels per feature cell; feature (j, i) is centred on pixel (stride·j, stride·i).
    pub stride: usize,
}

#[derive(Debug, Clone)]
pub struct ImageEncoder {
    stages: [Conv2d; 3],
    proj: [Conv2d; 2],
}

impl ImageEncoder {
    pub fn new(cfg: &PadgConfig, vb: VarBuilder) -> Result<Self> {
        let [c1, c2, c3] = cfg.image_channels;
        let down = Conv2dConfig {
            padding: 1,
            stride: 2,
            ..Default::default()
        };
        let pointwise = Conv2dConfig::default();
        Ok(Self {
            stages: [
                conv2d(3, c1, 3, down, vb.pp("stage1"))?,
                conv2d(c1, c2, 3, down, vb.pp("stage2"))?,
                conv2d(c2, c3, 3, down, vb.pp("stage3"))?,
            ],
            proj: [
                conv2d(c2, cfg.d_model, 1, pointwise, vb.pp("proj4"))?,
                conv2d(c3, cfg.d_model, 1, pointwise, vb.pp("proj8"))?,
            ],
        })
    }

    /// `images`: `[N, 3, H, W]` → one [`FeatureLevel`] per stride in
    /// [`PadgConfig::FEATURE_STRIDES`].
    ///
    /// Activations stay channels-last `[N·H·W, C]` between the stages: each conv is one gather
    /// (im2col) and one matmul whose output is already the next stage's input, and the 1×1
    /// projections are plain matmuls giving [`FeatureLevel::flat`] without a permute. The
    /// channels-first version spent most of its time in layout copies, which grew with the
    /// batch (issue 14).
    pub fn forward(&self, images: &Tensor) -> Result<Vec<FeatureLevel>> {
        let (n, c, h, w) = images.dims4()?;
        let x = images.permute((0, 2, 3, 1))?.reshape((n * h * w, c))?;
        let (s1, h1, w1) = conv3x3_s2_nhwc(&x, n, h, w, &self.stages[0])?;
        let s1 = s1.silu()?;
        let (s2, h2, w2) = conv3x3_s2_nhwc(&s1, n, h1, w1, &self.stages[1])?;
        let s2 = s2.silu()?;
        let (s3, h3, w3) = conv3x3_s2_nhwc(&s2, n, h2, w2, &self.stages[2])?;
        let s3 = s3.silu()?;
        [(&s2, h2, w2, &self.proj[0]), (&s3, h3, w3, &self.proj[1])]
            .into_iter()
            .zip(PadgConfig::FEATURE_STRIDES)
            .map(|((map, h, w, proj), stride)| {
                Ok(FeatureLevel {
                    flat: pointwise_nhwc(map, proj)?,
                    h,
                    w,
                    stride,
                })
            })
            .collect()
    }
}

/// A 1×1 convolution of channels-last rows `[P, C]` → `[P, C_out]` (one matmul).
pub fn pointwise_nhwc(x: &Tensor, conv: &Conv2d) -> Result<Tensor> {
    let weight = conv.weight();
    let (c_out, c) = (weight.dim(0)?, weight.dim(1)?);
    let y = x.matmul(&weight.reshape((c_out, c))?.t()?)?;
    match conv.bias() {
        Some(bias) => y.broadcast_add(bias),
        None => Ok(y),
    }
}

/// A 3×3, stride-2, pad-1 convolution of channels-last rows: `x` is `[N·H·W, C]` (row
/// `(n·H + y)·W + x`), the result `[N·Ho·Wo, C_out]` with `Ho = ⌈H/2⌉`, `Wo = ⌈W/2⌉`, same
/// weights and output as `Conv2d::forward` up to float summation order, gradients included.
/// im2col is one `index_select` of the rows (padding taps read an appended zero row), then one
/// matmul against the weight laid out `(dy, dx, c)`.
pub fn conv3x3_s2_nhwc(
    x: &Tensor,
    n: usize,
    h: usize,
    w: usize,
    conv: &Conv2d,
) -> Result<(Tensor, usize, usize)> {
    let c = x.dim(1)?;
    let (ho, wo) = (h.div_ceil(2), w.div_ceil(2));
    let zero = (n * h * w) as u32;
    let mut index = Vec::with_capacity(n * ho * wo * 9);
    for img in 0..n {
        for i in 0..ho {
            for j in 0..wo {
                for dy in 0..3 {
                    // padded row 2i + dy is input row 2i + dy - 1
                    let y = (2 * i + dy).checked_sub(1).filter(|&y| y < h);
                    for dx in 0..3 {
                        let xx = (2 * j + dx).checked_sub(1).filter(|&xx| xx < w);
                        index.push(match (y, xx) {
                            (Some(y), Some(xx)) => ((img * h + y) * w + xx) as u32,
                            _ => zero,
                        });
                    }
                }
            }
        }
    }
    let rows = index.len();
    let index = Tensor::from_vec(index, rows, x.device())?;
    let padded = Tensor::cat(&[x, &Tensor::zeros((1, c), x.dtype(), x.device())?], 0)?;
    let cols = padded
        .index_select(&index, 0)?
        .reshape((n * ho * wo, 9 * c))?;
    let weight = conv.weight();
    let c_out = weight.dim(0)?;
    // [C_out, C, 3, 3] → [C_out, 3, 3, C] → [C_out, 9C], matching the (dy, dx, c) columns
    let weight = weight.permute((0, 2, 3, 1))?.reshape((c_out, 9 * c))?;
    let mut y = cols.matmul(&weight.t()?)?;
    if let Some(bias) = conv.bias() {
        y = y.broadcast_add(bias)?;
    }
    Ok((y, ho, wo))
}

/// A 3×3, stride-2, pad-1 convolution of channels-first `[N, C, H, W]` as im2col + one matmul
/// (the layout of [`conv3x3_s2_nhwc`] before issue 14; kept as its reference in the tests): candle 0.11's CPU `conv2d` is a
/// direct loop (~1 GFLOP/s here), while its matmul runs at tens of GFLOP/s. Same weights and the
/// same output as `Conv2d::forward` (up to float summation order), gradients included.
/// `[N, C, H, W]` → `[N, C_out, ⌈H/2⌉, ⌈W/2⌉]`.
pub fn conv3x3_s2(x: &Tensor, conv: &Conv2d) -> Result<Tensor> {
    let (n, c, h, w) = x.dims4()?;
    let (ho, wo) = (h.div_ceil(2), w.div_ceil(2));
    // pad to an even size 2·(out+1) so rows/cols split into (pair index, parity)
    let x = x
        .pad_with_zeros(2, 1, 2 * (ho + 1) - h - 1)?
        .pad_with_zeros(3, 1, 2 * (wo + 1) - w - 1)?
        .reshape((n, c, ho + 1, 2, wo + 1, 2))?;
    let mut taps = Vec::with_capacity(9);
    for dy in 0..3 {
        for dx in 0..3 {
            // padded row 2·i + dy = pair (i + dy/2), parity dy%2
            let t = x
                .narrow(3, dy % 2, 1)?
                .narrow(5, dx % 2, 1)?
                .narrow(2, dy / 2, ho)?
                .narrow(4, dx / 2, wo)?
                .reshape((n, c, ho, wo))?;
            taps.push(t);
        }
    }
    // [N, C, 9, Ho, Wo] → [N·Ho·Wo, C·9], matching the weight layout [C_out, C, 3, 3]
    let cols = Tensor::stack(&taps, 2)?
        .permute((0, 3, 4, 1, 2))?
        .reshape((n * ho * wo, c * 9))?;
    let weight = conv.weight();
    let c_out = weight.dim(0)?;
    let mut y = cols.matmul(&weight.reshape((c_out, c * 9))?.t()?)?;
    if let Some(bias) = conv.bias() {
        y = y.broadcast_add(bias)?;
    }
    y.reshape((n, ho, wo, c_out))?
        .permute((0, 3, 1, 2))?
        .contiguous()
}
