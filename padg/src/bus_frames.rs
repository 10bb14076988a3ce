//! `scene` frames of the bus → [`SceneInputs`] (one copy out of shared memory, into the model's
//! host form). The bus-free path is to fill `SceneInputs` directly.

use diver_bus::{BusError, FrameView};

use crate::scene::{HostTensor, SceneInputs};

fn f32_tensor(v: &FrameView<'_>, name: &str) -> Result<HostTensor<f32>, BusError> {
    let t = v.f32(name)?;
    Ok(HostTensor::new(t.data.to_vec(), t.shape()))
}

/// Copies a validated `scene` frame; shapes are checked later by [`SceneInputs::validate`].
pub fn scene_inputs_from_frame(v: &FrameView<'_>) -> Result<SceneInputs, BusError> {
    let ego = v.f32("ego")?;
    ego.expect_shape("ego", &[Some(8)])?;
    let target = v.f32("target")?;
    target.expect_shape("target", &[Some(2)])?;
    let command = v.i32("command")?;
    command.expect_shape("command", &[Some(1)])?;
    let info = v.i32("info")?;
    info.expect_shape("info", &[Some(8)])?;
    let cameras = v.u8("cameras")?;
    let mut e = [0.0f32; 8];
    e.copy_from_slice(ego.data);
    Ok(SceneInputs {
        ego: e,
        command: command.data[0],
        target: [target.data[0], target.data[1]],
        agents: f32_tensor(v, "agents")?,
        agent_hist: f32_tensor(v, "agent_hist")?,
        map_lanes: f32_tensor(v, "map_lanes")?,
        map_edges: f32_tensor(v, "map_edges")?,
        cameras: HostTensor::new(cameras.data.to_vec(), cameras.shape()),
        cam_k: f32_tensor(v, "cam_k")?,
        cam_t: f32_tensor(v, "cam_t")?,
        gt: f32_tensor(v, "gt")?,
        ref_gts: f32_tensor(v, "ref_gts")?,
        prev_plan: f32_tensor(v, "prev_plan")?,
        prev_plan_valid: info.data[5] != 0,
    })
}
