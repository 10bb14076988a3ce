//! What the learner's matching loss needs (PADG "Matching Loss for Diverse Trajectories"):
//! x0-predictions of the anchors noised to `t ~ U{0..train_t_max-1}`, with the noisy reference
//! GTs as the reference branch `F_ref` (forward diffusion of both at the same `t`).
//!
//! Reference dropout: at `t < train_t_max` the noised reference GTs are nearly clean, so a model
//! trained only with them learns to copy its reference into its mode, and at inference, where the
//! anchors are the reference, it returns the anchors whatever the scene (the IL planner's first
//! mode ended 40 m straight ahead at 1 m/s and on curving roads, issue #12). With probability
//! `ref_dropout` a scene's reference branch is the anchors instead, the inference path, so the
//! scene encoders must carry the plan (as classifier-free guidance drops its condition).

use candle_core::{Result, Tensor};
use rand::Rng;
use rand_chacha::ChaCha8Rng;

use crate::model::{Padg, SceneContext};
use crate::sampler::gaussian_noise;
use crate::schedule::DdimSchedule;

/// Training outputs for B scenes.
#[derive(Debug, Clone)]
pub struct MatchingOutputs {
    /// Predicted x0 in ego-frame metres `[B, M, T, 2]`
    pub x0: Tensor,
    /// Per-mode scores `[B, M]`
    pub scores: Tensor,
    /// The diffusion step drawn for each scene
    pub t: Vec<usize>,
}

impl Padg {
    /// `refs`: the M reference GTs of each scene in metres `[B, M, T, 2]`, matched one-to-one
    /// with the modes by index. Noise order: `t` per scene, then `ε` of the anchors, then `ε` of
    /// the references, then (only when `ref_dropout > 0`) one uniform per scene for the dropout,
    /// all from `rng`.
    pub fn matching_outputs(
        &self,
        ctx: &SceneContext,
        refs: &Tensor,
        ref_dropout: f64,
        rng: &mut ChaCha8Rng,
    ) -> Result<MatchingOutputs> {
        let cfg = self.config();
        let schedule = DdimSchedule::new(&cfg.diffusion)
            .map_err(|e| candle_core::Error::Msg(e.to_string()))?;
        let t_max = cfg.diffusion.train_t_max.clamp(1, schedule.train_steps());
        let t: Vec<usize> = (0..ctx.batch).map(|_| rng.random_range(0..t_max)).collect();
        let device = ctx.anchors.device();
        let shape = ctx.anchors.dims().to_vec();
        if refs.dims() != shape.as_slice() {
            candle_core::bail!("refs {:?} do not match anchors {:?}", refs.dims(), shape);
        }
        let (sqrt_a, sqrt_1ma): (Vec<f32>, Vec<f32>) = t
            .iter()
            .map(|&s| {
                let a = schedule.alpha_cumprod(Some(s));
                (a.sqrt() as f32, (1.0 - a).sqrt() as f32)
            })
            .unzip();
        let per_scene = |v: Vec<f32>| Tensor::from_vec(v, (ctx.batch, 1, 1, 1), device);
        let (sqrt_a, sqrt_1ma) = (per_scene(sqrt_a)?, per_scene(sqrt_1ma)?);
        let diffuse = |x0: &Tensor, eps: Tensor| -> Result<Tensor> {
            x0.broadcast_mul(&sqrt_a)? + eps.broadcast_mul(&sqrt_1ma)?
        };
        let x_t = diffuse(&ctx.anchors, gaussian_noise(rng, &shape, device)?)?;
        let mut noisy_ref = diffuse(&self.normalise(refs)?, gaussian_noise(rng, &shape, device)?)?;
        if ref_dropout > 0.0 {
            let keep: Vec<f32> = (0..ctx.batch)
                .map(|_| f32::from(u8::from(rng.random::<f64>() >= ref_dropout)))
                .collect();
            let keep = per_scene(keep)?;
            let drop = keep.affine(-1.0, 1.0)?;
            noisy_ref = (noisy_ref.broadcast_mul(&keep)? + ctx.anchors.broadcast_mul(&drop)?)?;
        }
        let (x0, scores) = self.denoise(ctx, &x_t, &t, &ctx.anchors, Some(&noisy_ref))?;
        Ok(MatchingOutputs {
            x0: self.denormalise(&x0)?,
            scores,
            t,
        })
    }
}
