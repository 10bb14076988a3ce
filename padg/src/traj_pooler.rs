//! TrajPooler (PADG Algorithm 1): image features gathered around a trajectory.
//!
//! Cumulative sum of the per-step displacements → absolute waypoints (done by the decoder, which
//! regresses displacements) → 3D points at `pooler_heights` above every waypoint → projection with
//! K and T into every camera → bilinear sampling of each multi-scale feature level → attention
//! weights α from the trajectory feature → `F_traj ← MLP(Σ α·F_2D) + F_traj`.
//!
//! Sampling locations come from the current trajectory estimate and carry no gradient (as in
//! SparseDrive / DiffusionDrive, which detach them); gradients reach the image features, α and
//! the MLP. A point seen by several cameras averages their features; one seen by none adds zero.

use candle_core::{D, Device, Module, Result, Tensor};
use candle_nn::{Linear, VarBuilder, linear};

use crate::config::PadgConfig;
use crate::image_encoder::FeatureLevel;
use crate::nn::Mlp;

/// Pinhole camera of the `scene` topic: `pixel = K · (T · [x y z 1])[0..3] / z`,
/// camera axes x right, y down, z forward; `T` is camera-from-ego, both row-major.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Camera {
    pub k: [f32; 9],
    pub t: [f32; 16],
}

impl Camera {
    /// Nearest depth (metres) a point must have to count as in front of the camera.
    pub const MIN_DEPTH: f32 = 0.1;

    /// Pixel (u, v) of an ego-frame point (OpenCV convention: integer = pixel centre), or `None`
    /// behind the camera.
    pub fn project(&self, p: [f32; 3]) -> Option<[f32; 2]> {
        let t = &self.t;
        let c: [f32; 3] = std::array::from_fn(|r| {
            t[r * 4] * p[0] + t[r * 4 + 1] * p[1] + t[r * 4 + 2] * p[2] + t[r * 4 + 3]
        });
        if c[2].is_nan() || c[2] <= Self::MIN_DEPTH {
            return None;
        }
        let k = &self.k;
        let h: [f32; 3] =
            std::array::from_fn(|r| k[r * 3] * c[0] + k[r * 3 + 1] * c[1] + k[r * 3 + 2] * c[2]);
        Some([h[0] / h[2], h[1] / h[2]])
    }
}

/// Continuous feature-grid coordinate of a pixel at a level of the given stride (the conv stack
/// centres feature cell j on pixel `stride·j`).
pub fn feature_coord(pixel: f32, stride: usize) -> f32 {
    pixel / stride as f32
}

/// The four bilinear taps (row in `FeatureLevel::flat`, weight) of a continuous feature location
/// on image `image`; taps outside the map get weight 0 (zero padding). `None` if all are outside.
pub fn bilinear_taps(
    level: &FeatureLevel,
    image: usize,
    fx: f32,
    fy: f32,
) -> Option<[(u32, f32); 4]> {
    let (x0, y0) = (fx.floor(), fy.floor());
    let (wx, wy) = (fx - x0, fy - y0);
    let mut taps = [(0u32, 0.0f32); 4];
    let mut any = false;
    for (i, (dx, dy, w)) in [
        (0.0, 0.0, (1.0 - wx) * (1.0 - wy)),
        (1.0, 0.0, wx * (1.0 - wy)),
        (0.0, 1.0, (1.0 - wx) * wy),
        (1.0, 1.0, wx * wy),
    ]
    .into_iter()
    .enumerate()
    {
        let (x, y) = (x0 + dx, y0 + dy);
        if x >= 0.0 && y >= 0.0 && (x as usize) < level.w && (y as usize) < level.h {
            let row = (image * level.h + y as usize) * level.w + x as usize;
            taps[i] = (row as u32, w);
            any |= w > 0.0;
        }
    }
    any.then_some(taps)
}

#[derive(Debug, Clone)]
pub struct TrajPooler {
    /// `F_traj → α` logits, one per (waypoint, height, level) sample.
    attn: Linear,
    mlp: Mlp,
    heights: Vec<f32>,
    horizon: usize,
}

impl TrajPooler {
    pub fn new(cfg: &PadgConfig, vb: VarBuilder) -> Result<Self> {
        let samples = cfg.horizon * cfg.pooler_heights.len() * PadgConfig::FEATURE_STRIDES.len();
        Ok(Self {
            attn: linear(cfg.d_model, samples, vb.pp("attn"))?,
            mlp: Mlp::new(cfg.d_model, cfg.d_model, cfg.d_model, vb.pp("mlp"))?,
            heights: cfg.pooler_heights.clone(),
            horizon: cfg.horizon,
        })
    }

    /// Gathered bilinear taps `[B·M, levels·points·taps, d]` and their weights
    /// `[B·M, levels·points, taps]` (0 for taps off the map or points no camera sees), both
    /// level-major; `taps` = 4 corners × cameras, camera shares averaged.
    fn sample_features(
        &self,
        traj: &[f32],
        modes: usize,
        levels: &[FeatureLevel],
        cameras: &[Camera],
        n_cams: usize,
        device: &Device,
    ) -> Result<(Tensor, Tensor)> {
        let points_per_mode = self.horizon * self.heights.len();
        let n_modes = traj.len() / (self.horizon * 2);
        let taps_per_point = n_cams * 4;
        let per_level = points_per_mode * taps_per_point;
        let mut gathered = Vec::with_capacity(levels.len());
        let mut weight = vec![0.0f32; n_modes * levels.len() * per_level];
        for (li, level) in levels.iter().enumerate() {
            let mut index = vec![0u32; n_modes * per_level];
            for bm in 0..n_modes {
                let b = bm / modes;
                for t in 0..self.horizon {
                    let w = (bm * self.horizon + t) * 2;
                    let (x, y) = (traj[w], traj[w + 1]);
                    for (hi, &z) in self.heights.iter().enumerate() {
                        let point = t * self.heights.len() + hi;
                        let mut seen: Vec<(usize, [(u32, f32); 4])> = Vec::with_capacity(n_cams);
                        for c in 0..n_cams {
                            let image = b * n_cams + c;
                            let Some([u, v]) = cameras[image].project([x, y, z]) else {
                                continue;
                            };
                            let (fx, fy) = (
                                feature_coord(u, level.stride),
                                feature_coord(v, level.stride),
                            );
                            if let Some(taps) = bilinear_taps(level, image, fx, fy) {
                                seen.push((c, taps));
                            }
                        }
                        let share = 1.0 / seen.len().max(1) as f32;
                        for (c, taps) in seen {
                            for (k, (row, wt)) in taps.into_iter().enumerate() {
                                let slot = (point * n_cams + c) * 4 + k;
                                index[bm * per_level + slot] = row;
                                weight[(bm * levels.len() + li) * per_level + slot] = wt * share;
                            }
                        }
                    }
                }
            }
            let n = index.len();
            let index = Tensor::from_vec(index, n, device)?;
            let d = level.flat.dim(1)?;
            gathered.push(
                level
                    .flat
                    .index_select(&index, 0)?
                    .reshape((n_modes, per_level, d))?,
            );
        }
        let gathered = Tensor::cat(&gathered, 1)?;
        let weight = Tensor::from_vec(
            weight,
            (n_modes, levels.len() * points_per_mode, taps_per_point),
            device,
        )?;
        Ok((gathered, weight))
    }

    /// `f_traj`: `[B·M, d]`; `traj`: absolute ego-frame waypoints in metres `[B·M·T·2]` (host);
    /// `cameras`: `B·NC`, scene-major. Returns the fused `[B·M, d]`.
    pub fn forward(
        &self,
        f_traj: &Tensor,
        traj: &[f32],
        modes: usize,
        levels: &[FeatureLevel],
        cameras: &[Camera],
        n_cams: usize,
    ) -> Result<Tensor> {
        let (gathered, taps) =
            self.sample_features(traj, modes, levels, cameras, n_cams, f_traj.device())?;
        let n = f_traj.dim(0)?;
        // α over the samples, reordered level-major to match the taps
        let alpha =
            candle_nn::ops::softmax(&self.attn.forward(f_traj)?, D::Minus1)?.unsqueeze(1)?;
        let alpha = self.reorder_level_major(&alpha, levels.len())?.squeeze(1)?;
        // Σ_samples α · Σ_taps w · F: one coefficient per gathered row, then one matmul
        let coef = taps
            .broadcast_mul(&alpha.unsqueeze(2)?)?
            .reshape((n, 1, ()))?;
        let pooled = coef.matmul(&gathered)?.squeeze(1)?; // [B·M, d]
        f_traj + self.mlp.forward(&pooled)?
    }

    /// The α logits are laid out `[points, levels]`; the features `[levels, points]`.
    fn reorder_level_major(&self, alpha: &Tensor, n_levels: usize) -> Result<Tensor> {
        let (n, one, _) = alpha.dims3()?;
        let points = self.horizon * self.heights.len();
        alpha
            .reshape((n, one, points, n_levels))?
            .transpose(2, 3)?
            .reshape((n, one, points * n_levels))
    }
}
