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
        let s1 = self.stages[0].forward(images)?.silu()?;
        let s2 = self.stages[1].forward(&s1)?.silu()?;
        let s3 = self.stages[2].forward(&s2)?.silu()?;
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
