//! Small CNN image encoder over the perception cameras: three stride-2 conv stages; the stage-2
//! (stride 4) and stage-3 (stride 8) maps, projected to `d_model`, are the multi-scale features
//! `F_img` that the TrajPooler samples. Runs once per frame.

use candle_core::{Module, Result, Tensor};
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
    pub fn forward(&self, images: &Tensor) -> Result<Vec<FeatureLevel>> {
        let s1 = conv3x3_s2(images, &self.stages[0])?.silu()?;
        let s2 = conv3x3_s2(&s1, &self.stages[1])?.silu()?;
        let s3 = conv3x3_s2(&s2, &self.stages[2])?.silu()?;
        [(&s2, &self.proj[0]), (&s3, &self.proj[1])]
            .into_iter()
            .zip(PadgConfig::FEATURE_STRIDES)
            .map(|((map, proj), stride)| {
                let f = proj.forward(map)?; // [N, d, h, w]
                let (n, d, h, w) = f.dims4()?;
                let flat = f.permute((0, 2, 3, 1))?.reshape((n * h * w, d))?;
                Ok(FeatureLevel { flat, h, w, stride })
            })
            .collect()
    }
}

/// A 3×3, stride-2, pad-1 convolution as im2col + one matmul: candle 0.11's CPU `conv2d` is a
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
