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

use candle_core::{D, Module, Result, Tensor};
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

    /// The bilinear taps of every sample as rows of the scene's stacked feature map
    /// ([`scene_features`]) and their weights, both `[B·M, points·levels·cams·4]` in the α
    /// logits' order (point-major, then level, camera, corner). Taps off the map or of points
    /// no camera sees weigh 0 (row 0); a point seen by several cameras averages them.
    fn taps(
        &self,
        traj: &[f32],
        modes: usize,
        levels: &[FeatureLevel],
        cameras: &[Camera],
        n_cams: usize,
    ) -> (Vec<u32>, Vec<f32>) {
        let n_modes = traj.len() / (self.horizon * 2);
        let slots_per_level = n_cams * 4;
        let per_point = levels.len() * slots_per_level;
        let per_mode = self.horizon * self.heights.len() * per_point;
        // first row of each level's block in one scene's stacked features
        let mut level_base = Vec::with_capacity(levels.len());
        let mut base = 0usize;
        for level in levels {
            level_base.push(base);
            base += n_cams * level.h * level.w;
        }
        let mut rows = vec![0u32; n_modes * per_mode];
        let mut weights = vec![0.0f32; n_modes * per_mode];
        let mut pixels: Vec<Option<[f32; 2]>> = vec![None; n_cams];
        let mut seen: Vec<(usize, [(u32, f32); 4])> = Vec::with_capacity(n_cams);
        for bm in 0..n_modes {
            let b = bm / modes;
            for t in 0..self.horizon {
                let w = (bm * self.horizon + t) * 2;
                let (x, y) = (traj[w], traj[w + 1]);
                for (hi, &z) in self.heights.iter().enumerate() {
                    let point = t * self.heights.len() + hi;
                    for (c, px) in pixels.iter_mut().enumerate() {
                        *px = cameras[b * n_cams + c].project([x, y, z]);
                    }
                    for (li, level) in levels.iter().enumerate() {
                        seen.clear();
                        for (c, px) in pixels.iter().enumerate() {
                            let Some([u, v]) = *px else { continue };
                            let (fx, fy) = (
                                feature_coord(u, level.stride),
                                feature_coord(v, level.stride),
                            );
                            // taps on image c of this scene (rows local to the scene)
                            if let Some(taps) = bilinear_taps(level, c, fx, fy) {
                                seen.push((c, taps));
                            }
                        }
                        let share = 1.0 / seen.len().max(1) as f32;
                        let first = bm * per_mode + point * per_point + li * slots_per_level;
                        for &(c, taps) in &seen {
                            for (k, (row, wt)) in taps.into_iter().enumerate() {
                                let slot = first + c * 4 + k;
                                rows[slot] = row + level_base[li] as u32;
                                weights[slot] = wt * share;
                            }
                        }
                    }
                }
            }
        }
        (rows, weights)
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
        let features = scene_features(levels, cameras.len() / n_cams.max(1))?;
        self.forward_stacked(f_traj, traj, modes, levels, &features, cameras, n_cams)
    }

    /// [`TrajPooler::forward`] with the frame's [`scene_features`] already stacked.
    ///
    /// Σ_samples α·Σ_taps w·F is one index-add of the α·w coefficients into a dense
    /// `[B, M, rows]` matrix and one batched matmul with the scene's features: the features are
    /// read once per scene instead of being gathered row by row for every tap of every mode
    /// (which moved ~3 MB per layer and plan and made batching pay nothing). Gradients reach α
    /// (through the index-add) and the features (through the matmul).
    #[allow(clippy::too_many_arguments)]
    pub fn forward_stacked(
        &self,
        f_traj: &Tensor,
        traj: &[f32],
        modes: usize,
        levels: &[FeatureLevel],
        features: &Tensor,
        cameras: &[Camera],
        n_cams: usize,
    ) -> Result<Tensor> {
        let (n, d) = f_traj.dims2()?;
        let (b, rows_per_scene, _) = features.dims3()?;
        let (mut rows, weights) = self.taps(traj, modes, levels, cameras, n_cams);
        let slots = rows.len() / n.max(1);
        // rows of the flattened `[B·M·rows]` coefficient matrix
        for (i, row) in rows.iter_mut().enumerate() {
            *row += ((i / slots) * rows_per_scene) as u32;
        }
        let device = f_traj.device();
        let rows = Tensor::from_vec(rows, n * slots, device)?;
        let per_sample = slots / (self.horizon * self.heights.len() * levels.len());
        let weights = Tensor::from_vec(weights, (n, slots / per_sample, per_sample), device)?;
        // α over the samples, in the logits' (point, level) order, as the taps
        let alpha = candle_nn::ops::softmax(&self.attn.forward(f_traj)?, D::Minus1)?;
        let coef = weights
            .broadcast_mul(&alpha.unsqueeze(2)?)?
            .reshape(n * slots)?;
        // index_add, not scatter_add: candle 0.11's scatter_add backward builds its mask in the
        // destination's shape and fails whenever the source's differs.
        let dense = Tensor::zeros(n * rows_per_scene, coef.dtype(), device)?
            .index_add(&rows, &coef, 0)?
            .reshape((b, n / b, rows_per_scene))?;
        let pooled = dense.matmul(features)?.reshape((n, d))?;
        f_traj + self.mlp.forward(&pooled)?
    }
}

/// The frame's feature levels stacked per scene, `[B, rows, d]`: scene b's rows are level 0's
/// `NC·h·w` cells (camera-major, as [`FeatureLevel::flat`]) followed by level 1's.
pub fn scene_features(levels: &[FeatureLevel], batch: usize) -> Result<Tensor> {
    let parts = levels
        .iter()
        .map(|l| {
            let d = l.flat.dim(1)?;
            l.flat.reshape((batch, (), d))
        })
        .collect::<Result<Vec<_>>>()?;
    Tensor::cat(&parts, 1)?.contiguous()
}
