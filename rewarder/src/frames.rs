//! Writing scene and plan frames in the bus layout from host data: the inverse of
//! [`crate::scene::scene_inputs`] and [`crate::experience::Experience::from_rollout`]. Used by
//! tests, the benchmark's ingest path and offline tools that need frames without perception.
//! Both layouts are the bus schema's (`diver_bus::schema`), the ones perception and the
//! planner send.

use diver_bus::schema::plan;
use diver_bus::{BusError, FrameLayout, OwnedFrame, TensorsMut};
use diver_padg::{SamplerConfig, sampler_info};

/// A `scene` frame with sequence `seq` for world `frame_id` (padg's writer, shared with the
/// planner's tests).
pub use diver_padg::scene_frame;

/// The parts of a `plan` frame the learner reads.
#[derive(Debug, Clone, Copy)]
pub struct PlanParts<'a> {
    /// `[M, T, 2]` metres.
    pub modes: &'a [f32],
    /// `[S+1, M, T, 2]`, `[S, M]`, `[S+1]`.
    pub chain: &'a [f32],
    pub log_probs: &'a [f32],
    pub timesteps: &'a [usize],
    pub m: usize,
    pub t: usize,
    pub weights_version: u64,
    /// The sampler the chain was drawn with; `None` writes a frame without the sampler row
    /// (a planner from before the row existed), which the learner refuses.
    pub sampler: Option<SamplerConfig>,
}

/// A `plan` frame answering scene `scene_seq` of world `frame_id`: the executed mode is mode 0,
/// scores and selection criteria are zero (the learner reads neither), sampled stochastically.
pub fn plan_frame(
    p: &PlanParts<'_>,
    seq: u64,
    scene_seq: u64,
    frame_id: u64,
) -> Result<OwnedFrame, BusError> {
    let sizes = plan::PlanSizes {
        modes: p.m,
        waypoints: p.t,
        steps: p.timesteps.len().saturating_sub(1),
    };
    let mut specs = plan::layout(&sizes)?;
    // No selection ran on these plans.
    specs.retain(|s| s.name != plan::SELECTION_CHECK.name && s.name != plan::EDGE_CHECK.name);
    if p.sampler.is_none() {
        specs.retain(|s| s.name != plan::SAMPLER.name && s.name != plan::ANCHOR_NOISE.name);
    }
    let mut f = OwnedFrame::with_layout(&FrameLayout::new(&specs)?);
    let h = f.header_mut();
    h.schema_id = diver_bus::topics::PLAN.schema_id;
    h.sequence = seq;
    h.frame_id = frame_id;
    h.reply_to = scene_seq;
    h.weights_version = p.weights_version;
    let copy = |dst: &mut [f32], src: &[f32], name: &str| {
        if dst.len() != src.len() {
            return Err(BusError::BadSpec {
                name: name.to_string(),
                why: format!("{} values for a tensor of {}", src.len(), dst.len()),
            });
        }
        dst.copy_from_slice(src);
        Ok(())
    };
    copy(f.f32_mut(plan::MODES.name)?, p.modes, plan::MODES.name)?;
    let first = p.modes.get(..p.t * 2).unwrap_or(&[]);
    copy(
        f.f32_mut(plan::TRAJECTORY.name)?,
        first,
        plan::TRAJECTORY.name,
    )?;
    copy(f.f32_mut(plan::CHAIN.name)?, p.chain, plan::CHAIN.name)?;
    copy(
        f.f32_mut(plan::LOG_PROBS.name)?,
        p.log_probs,
        plan::LOG_PROBS.name,
    )?;
    for (d, t) in f.i32_mut(plan::TIMESTEPS.name)?.iter_mut().zip(p.timesteps) {
        *d = *t as i32;
    }
    f.i64_mut(plan::PLAN_INFO.name)?
        .copy_from_slice(&plan::plan_info(0, true, p.weights_version, scene_seq));
    if let Some(sampler) = &p.sampler {
        f.f32_mut(plan::SAMPLER.name)?
            .copy_from_slice(&sampler_info::encode(sampler));
        f.i32_mut(plan::ANCHOR_NOISE.name)?[0] = i32::from(sampler.anchor_noise);
    }
    Ok(f)
}
