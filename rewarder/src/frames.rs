//! Writing scene and plan frames in the bus layout from host data: the inverse of
//! [`crate::scene::scene_inputs`] and [`crate::experience::Experience::from_rollout`]. Used by
//! tests, the benchmark's ingest path and offline tools that need frames without perception.

use diver_bus::{BusError, FrameLayout, OwnedFrame, TensorSpec, TensorsMut};
use diver_padg::{SamplerConfig, SceneInputs, sampler_info};

/// A `scene` frame with sequence `seq` for world `frame_id`.
pub fn scene_frame(
    s: &SceneInputs,
    n_ref_valid: usize,
    seq: u64,
    frame_id: u64,
) -> Result<OwnedFrame, BusError> {
    let specs = [
        TensorSpec::f32("ego", &[8]),
        TensorSpec::i32("command", &[1]),
        TensorSpec::f32("target", &[2]),
        TensorSpec::f32("agents", &s.agents.shape),
        TensorSpec::f32("agent_hist", &s.agent_hist.shape),
        TensorSpec::f32("map_lanes", &s.map_lanes.shape),
        TensorSpec::f32("map_edges", &s.map_edges.shape),
        TensorSpec::u8("cameras", &s.cameras.shape),
        TensorSpec::f32("cam_k", &s.cam_k.shape),
        TensorSpec::f32("cam_t", &s.cam_t.shape),
        TensorSpec::f32("gt", &s.gt.shape),
        TensorSpec::f32("ref_gts", &s.ref_gts.shape),
        TensorSpec::f32("prev_plan", &s.prev_plan.shape),
        TensorSpec::i32("info", &[8]),
    ];
    let mut f = OwnedFrame::with_layout(&FrameLayout::new(&specs)?);
    f.header_mut().schema_id = diver_bus::topics::SCENE.schema_id;
    f.header_mut().sequence = seq;
    f.header_mut().frame_id = frame_id;
    f.header_mut().reply_to = u64::MAX;
    f.f32_mut("ego")?.copy_from_slice(&s.ego);
    f.i32_mut("command")?[0] = s.command;
    f.f32_mut("target")?.copy_from_slice(&s.target);
    for (name, t) in [
        ("agents", &s.agents),
        ("agent_hist", &s.agent_hist),
        ("map_lanes", &s.map_lanes),
        ("map_edges", &s.map_edges),
        ("cam_k", &s.cam_k),
        ("cam_t", &s.cam_t),
        ("gt", &s.gt),
        ("ref_gts", &s.ref_gts),
        ("prev_plan", &s.prev_plan),
    ] {
        f.f32_mut(name)?.copy_from_slice(&t.data);
    }
    f.u8_mut("cameras")?.copy_from_slice(&s.cameras.data);
    let info = f.i32_mut("info")?;
    info[4] = frame_id as i32;
    info[5] = i32::from(s.prev_plan_valid);
    info[7] = n_ref_valid as i32;
    Ok(f)
}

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

/// A `plan` frame answering scene `scene_seq` of world `frame_id`.
pub fn plan_frame(
    p: &PlanParts<'_>,
    seq: u64,
    scene_seq: u64,
    frame_id: u64,
) -> Result<OwnedFrame, BusError> {
    let s = p.timesteps.len().saturating_sub(1);
    let mut specs = vec![
        TensorSpec::f32("modes", &[p.m, p.t, 2]),
        TensorSpec::f32("scores", &[p.m]),
        TensorSpec::i32("chosen", &[1]),
        TensorSpec::f32("trajectory", &[p.t, 2]),
        TensorSpec::f32("chain", &[s + 1, p.m, p.t, 2]),
        TensorSpec::f32("log_probs", &[s, p.m]),
        TensorSpec::i32("timesteps", &[s + 1]),
        TensorSpec::i64("plan_info", &[4]),
    ];
    if p.sampler.is_some() {
        specs.push(sampler_info::spec());
    }
    let mut f = OwnedFrame::with_layout(&FrameLayout::new(&specs)?);
    let h = f.header_mut();
    h.schema_id = diver_bus::topics::PLAN.schema_id;
    h.sequence = seq;
    h.frame_id = frame_id;
    h.reply_to = scene_seq;
    h.weights_version = p.weights_version;
    f.f32_mut("modes")?.copy_from_slice(p.modes);
    f.f32_mut("trajectory")?
        .copy_from_slice(&p.modes[..p.t * 2]);
    f.f32_mut("chain")?.copy_from_slice(p.chain);
    f.f32_mut("log_probs")?.copy_from_slice(p.log_probs);
    for (d, t) in f.i32_mut("timesteps")?.iter_mut().zip(p.timesteps) {
        *d = *t as i32;
    }
    f.i64_mut("plan_info")?
        .copy_from_slice(&[0, 1, p.weights_version as i64, scene_seq as i64]);
    if let Some(sampler) = &p.sampler {
        f.f32_mut(sampler_info::PLAN_SAMPLER)?
            .copy_from_slice(&sampler_info::encode(sampler));
    }
    Ok(f)
}
