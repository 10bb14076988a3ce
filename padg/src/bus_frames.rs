//! `scene` frames of the bus → [`SceneInputs`] (one copy out of shared memory, into the model's
//! host form). The bus-free path is to fill `SceneInputs` directly.

use diver_bus::schema::{AnySize, TensorDef, scene};
use diver_bus::{BusError, FrameLayout, FrameView, OwnedFrame, TensorsMut, topics};

use crate::scene::{HostTensor, SceneInputs};

fn f32_tensor(v: &FrameView<'_>, def: TensorDef) -> Result<HostTensor<f32>, BusError> {
    let t = v.f32(def.name)?;
    Ok(HostTensor::new(t.data.to_vec(), t.shape()))
}

/// Copies a validated `scene` frame; the fixed-size tensors are checked here against the bus
/// schema, the others later by [`SceneInputs::validate`].
pub fn scene_inputs_from_frame(v: &FrameView<'_>) -> Result<SceneInputs, BusError> {
    let ego = scene::EGO.check::<f32>(v, &AnySize)?;
    let target = scene::TARGET.check::<f32>(v, &AnySize)?;
    let command = scene::COMMAND.check::<i32>(v, &AnySize)?;
    let info = scene::INFO.check::<i32>(v, &AnySize)?;
    let cameras = v.u8(scene::CAMERAS.name)?;
    let mut e = [0.0f32; scene::ego::LEN];
    e.copy_from_slice(ego.data);
    let map_lanes = f32_tensor(v, scene::MAP_LANES)?;
    let route = SceneInputs::route_or_absent(
        scene::route(v)?.map(|r| HostTensor::new(r.data.to_vec(), r.shape())),
        &map_lanes,
    );
    Ok(SceneInputs {
        ego: e,
        command: command.data[0],
        target: [target.data[0], target.data[1]],
        agents: f32_tensor(v, scene::AGENTS)?,
        agent_hist: f32_tensor(v, scene::AGENT_HIST)?,
        map_lanes,
        map_edges: f32_tensor(v, scene::MAP_EDGES)?,
        route,
        cameras: HostTensor::new(cameras.data.to_vec(), cameras.shape()),
        cam_k: f32_tensor(v, scene::CAM_K)?,
        cam_t: f32_tensor(v, scene::CAM_T)?,
        gt: f32_tensor(v, scene::GT)?,
        ref_gts: f32_tensor(v, scene::REF_GTS)?,
        prev_plan: f32_tensor(v, scene::PREV_PLAN)?,
        prev_plan_valid: info.data[scene::info::PREV_PLAN_VALID] != 0,
    })
}

/// The sizes of a scene laid out from host inputs.
pub fn scene_sizes(s: &SceneInputs) -> scene::SceneSizes {
    let dim = |shape: &[usize], i: usize| shape.get(i).copied().unwrap_or(0);
    scene::SceneSizes {
        agents: dim(&s.agents.shape, 0),
        history: dim(&s.agent_hist.shape, 1),
        lanes: dim(&s.map_lanes.shape, 0),
        edges: dim(&s.map_edges.shape, 0),
        points: dim(&s.map_lanes.shape, 1),
        cameras: dim(&s.cameras.shape, 0),
        image_h: dim(&s.cameras.shape, 1),
        image_w: dim(&s.cameras.shape, 2),
        waypoints: dim(&s.gt.shape, 0),
        refs: dim(&s.ref_gts.shape, 0),
    }
}

fn fill<T: diver_bus::Element>(
    out: &mut impl TensorsMut,
    def: TensorDef,
    src: &[T],
) -> Result<(), BusError> {
    let dst = out.tensor_mut::<T>(def.name)?;
    if dst.len() != src.len() {
        return Err(BusError::BadSpec {
            name: def.name.to_string(),
            why: format!("{} values for a tensor of {}", src.len(), dst.len()),
        });
    }
    dst.copy_from_slice(src);
    Ok(())
}

/// A `scene` frame in the bus layout from host inputs (the inverse of
/// [`scene_inputs_from_frame`]): what tests, the learner's benchmark and offline tools send
/// without perception. `depth` is zero (the model does not read it); `info` carries the world,
/// `prev_plan_valid` and `n_ref_valid`.
pub fn scene_frame(
    s: &SceneInputs,
    n_ref_valid: usize,
    seq: u64,
    frame_id: u64,
) -> Result<OwnedFrame, BusError> {
    let mut f = OwnedFrame::with_layout(&FrameLayout::new(&scene::layout(&scene_sizes(s))?)?);
    let h = f.header_mut();
    h.schema_id = topics::SCENE.schema_id;
    h.sequence = seq;
    h.frame_id = frame_id;
    h.reply_to = u64::MAX;
    fill_scene(&mut f, s, n_ref_valid, frame_id)?;
    Ok(f)
}

/// Fills a frame (an owned frame or a loaned sample) laid out by `scene::layout` of
/// [`scene_sizes`].
pub fn fill_scene(
    f: &mut impl TensorsMut,
    s: &SceneInputs,
    n_ref_valid: usize,
    frame_id: u64,
) -> Result<(), BusError> {
    fill(f, scene::EGO, &s.ego)?;
    fill(f, scene::COMMAND, &[s.command])?;
    fill(f, scene::TARGET, &s.target)?;
    for (def, t) in [
        (scene::AGENTS, &s.agents),
        (scene::AGENT_HIST, &s.agent_hist),
        (scene::MAP_LANES, &s.map_lanes),
        (scene::MAP_EDGES, &s.map_edges),
        (scene::ROUTE, &s.route),
        (scene::CAM_K, &s.cam_k),
        (scene::CAM_T, &s.cam_t),
        (scene::GT, &s.gt),
        (scene::REF_GTS, &s.ref_gts),
        (scene::PREV_PLAN, &s.prev_plan),
    ] {
        fill(f, def, &t.data)?;
    }
    fill(f, scene::CAMERAS, &s.cameras.data)?;
    // Host inputs do not say which road edges `map_edges` holds (the model reads the tokens,
    // not the code): written as the lane bounds (0), never left as whatever a loan held.
    f.i32_mut(scene::MAP_EDGE_SET.name)?.fill(0);
    let info = f.i32_mut(scene::INFO.name)?;
    info[scene::info::WORLD] = frame_id as i32;
    info[scene::info::PREV_PLAN_VALID] = i32::from(s.prev_plan_valid);
    info[scene::info::N_REF_VALID] = n_ref_valid as i32;
    Ok(())
}
