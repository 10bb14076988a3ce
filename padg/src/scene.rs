//! Scene inputs of the model: a bus-free host form ([`SceneInputs`], plain `Vec`s + shapes laid
//! out like the `scene` topic) and its batched tensor form ([`SceneBatch`]).

use candle_core::{Device, Tensor};
use diver_bus::schema;

use crate::anchors::Anchors;
use crate::config::PadgConfig;
use crate::error::{PadgError, Result};
use crate::traj_pooler::Camera;

/// A row-major host array with its shape.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct HostTensor<T> {
    pub data: Vec<T>,
    pub shape: Vec<usize>,
}

impl<T> HostTensor<T> {
    pub fn new(data: Vec<T>, shape: &[usize]) -> Self {
        Self {
            data,
            shape: shape.to_vec(),
        }
    }

    /// Checks `data.len()` against the shape and the rank / fixed dims (`None` = any size).
    fn check(&self, name: &str, dims: &[Option<usize>]) -> Result<()> {
        let bad = |reason: String| PadgError::Input {
            name: name.to_string(),
            reason,
        };
        if self.shape.len() != dims.len() {
            return Err(bad(format!("rank {} != {}", self.shape.len(), dims.len())));
        }
        for (i, (got, want)) in self.shape.iter().zip(dims).enumerate() {
            if let Some(want) = want
                && got != want
            {
                return Err(bad(format!("dim {i} is {got}, expected {want}")));
            }
        }
        if self.shape.iter().product::<usize>() != self.data.len() {
            return Err(bad(format!(
                "{} values for shape {:?}",
                self.data.len(),
                self.shape
            )));
        }
        Ok(())
    }
}

/// One scene, tensor names and layouts as in the `scene` topic (ego frame, metres).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct SceneInputs {
    /// world x, y, yaw, speed, accel, steer, length, width
    pub ego: [f32; 8],
    /// 0 left, 1 straight, 2 right
    pub command: i32,
    pub target: [f32; 2],
    /// `[NA, 10]`: x, y, yaw, vx, vy, length, width, class, valid, track_id
    pub agents: HostTensor<f32>,
    /// `[NA, H, 3]`: past x, y, yaw, oldest first
    pub agent_hist: HostTensor<f32>,
    /// `[NL, P, 3]`: x, y, valid
    pub map_lanes: HostTensor<f32>,
    /// `[NE, P, 3]`: x, y, valid
    pub map_edges: HostTensor<f32>,
    /// `[P, 3]`: x, y, valid of the route centreline near the ego (all invalid in a scene
    /// recorded before the route existed; see [`SceneInputs::no_route`])
    pub route: HostTensor<f32>,
    /// `[NC, H, W, 3]` RGB
    pub cameras: HostTensor<u8>,
    /// `[NC, 3, 3]`
    pub cam_k: HostTensor<f32>,
    /// `[NC, 4, 4]` camera-from-ego
    pub cam_t: HostTensor<f32>,
    /// `[T, 2]`
    pub gt: HostTensor<f32>,
    /// `[K, T, 2]`
    pub ref_gts: HostTensor<f32>,
    /// `[T, 2]` previously executed plan (valid when `prev_plan_valid`)
    pub prev_plan: HostTensor<f32>,
    pub prev_plan_valid: bool,
}

impl SceneInputs {
    /// A route of `points` invalid points: what a scene without one (recorded before the
    /// tensor existed) reads as.
    pub fn no_route(points: usize) -> HostTensor<f32> {
        HostTensor::new(vec![0.0; points * 3], &[points, 3])
    }

    /// A frame's route, or for a frame without one [`Self::no_route`] as long as its lanes'
    /// polylines (what both frame readers, bus and in-process, do).
    pub fn route_or_absent(
        route: Option<HostTensor<f32>>,
        map_lanes: &HostTensor<f32>,
    ) -> HostTensor<f32> {
        route.unwrap_or_else(|| Self::no_route(map_lanes.shape.get(1).copied().unwrap_or(0)))
    }

    /// Validates every shape against the config (T, H, P fixed; counts free).
    pub fn validate(&self, cfg: &PadgConfig) -> Result<()> {
        let t = Some(cfg.horizon);
        self.agents
            .check(schema::scene::AGENTS.name, &[None, Some(10)])?;
        let na = Some(self.agents.shape[0]);
        self.agent_hist.check(
            schema::scene::AGENT_HIST.name,
            &[na, Some(cfg.agent_hist), Some(3)],
        )?;
        let p = Some(cfg.map_points);
        self.map_lanes
            .check(schema::scene::MAP_LANES.name, &[None, p, Some(3)])?;
        self.map_edges
            .check(schema::scene::MAP_EDGES.name, &[None, p, Some(3)])?;
        self.route.check(schema::scene::ROUTE.name, &[p, Some(3)])?;
        self.cameras
            .check(schema::scene::CAMERAS.name, &[None, None, None, Some(3)])?;
        let nc = Some(self.cameras.shape[0]);
        if self.cameras.shape[0] == 0 {
            return Err(PadgError::Input {
                name: "cameras".into(),
                reason: "no camera".into(),
            });
        }
        self.cam_k
            .check(schema::scene::CAM_K.name, &[nc, Some(3), Some(3)])?;
        self.cam_t
            .check(schema::scene::CAM_T.name, &[nc, Some(4), Some(4)])?;
        self.gt.check(schema::scene::GT.name, &[t, Some(2)])?;
        self.ref_gts
            .check(schema::scene::REF_GTS.name, &[None, t, Some(2)])?;
        self.prev_plan
            .check(schema::scene::PREV_PLAN.name, &[t, Some(2)])?;
        Ok(())
    }

    pub fn n_cameras(&self) -> usize {
        self.cameras.shape[0]
    }

    pub fn camera(&self, c: usize) -> Camera {
        let mut k = [0.0; 9];
        let mut t = [0.0; 16];
        k.copy_from_slice(&self.cam_k.data[c * 9..(c + 1) * 9]);
        t.copy_from_slice(&self.cam_t.data[c * 16..(c + 1) * 16]);
        Camera { k, t }
    }
}

/// B scenes as model tensors. Built once per frame; every denoising step reuses it.
#[derive(Debug, Clone)]
pub struct SceneBatch {
    pub batch: usize,
    /// `[B, 10]`: speed, accel, steer, length, width, one-hot command (3), target x, y
    pub ego: Tensor,
    /// `[B, NA, agent_input_dim]` and validity `[B, NA]`
    pub agents: Tensor,
    pub agent_valid: Tensor,
    /// `[B, NL+NE(+1), map_input_dim]` and validity `[B, NL+NE(+1)]` (the route last, when
    /// the config has a route token)
    pub map: Tensor,
    pub map_valid: Tensor,
    /// `[B·NC, 3, H, W]` in [0, 1]
    pub images: Tensor,
    /// `B·NC` cameras, scene-major
    pub cameras: Vec<Camera>,
    pub n_cameras: usize,
    /// (H, W) of the camera images
    pub image_hw: (usize, usize),
    /// The anchors of each scene's command, normalised `[B, M, T, 2]`
    pub anchors: Tensor,
}

impl SceneBatch {
    /// Batches scenes that share every count (NA, NL, NE, NC, H, W).
    pub fn from_inputs(
        cfg: &PadgConfig,
        scenes: &[SceneInputs],
        anchors: &Anchors,
        device: &Device,
    ) -> Result<Self> {
        let first = check_batch(cfg, scenes)?;
        let b = scenes.len();
        let na = first.agents.shape[0];
        let ad = cfg.agent_input_dim();
        let np = first.map_lanes.shape[0] + first.map_edges.shape[0] + usize::from(cfg.route_token);
        let md = cfg.map_input_dim();
        let (nc, ih, iw) = (
            first.cameras.shape[0],
            first.cameras.shape[1],
            first.cameras.shape[2],
        );
        let ego = ego_features(cfg, scenes);
        let (agents, agent_valid) = agent_features(cfg, scenes, na);
        let (map, map_valid) = map_features(cfg, scenes, first);
        let images = image_features(scenes, nc, ih * iw);
        let cameras = scenes
            .iter()
            .flat_map(|s| (0..nc).map(move |c| s.camera(c)))
            .collect();
        let anchor_data = anchor_features(cfg, scenes, anchors)?;
        let (m, t) = (anchors.modes(), anchors.horizon());

        Ok(Self {
            batch: b,
            ego: Tensor::from_vec(ego, (b, 10), device)?,
            agents: Tensor::from_vec(agents, (b, na, ad), device)?,
            agent_valid: Tensor::from_vec(agent_valid, (b, na), device)?,
            map: Tensor::from_vec(map, (b, np, md), device)?,
            map_valid: Tensor::from_vec(map_valid, (b, np), device)?,
            images: Tensor::from_vec(images, (b * nc, 3, ih, iw), device)?,
            cameras,
            n_cameras: nc,
            image_hw: (ih, iw),
            anchors: Tensor::from_vec(anchor_data, (b, m, t, 2), device)?,
        })
    }

    pub fn modes(&self) -> Result<usize> {
        Ok(self.anchors.dim(1)?)
    }
}

/// Validates every scene and that the batch agrees on the counts (NA, NL, NE, cameras); the
/// first scene.
fn check_batch<'a>(cfg: &PadgConfig, scenes: &'a [SceneInputs]) -> Result<&'a SceneInputs> {
    let first = scenes.first().ok_or_else(|| PadgError::Input {
        name: "scenes".into(),
        reason: "empty batch".into(),
    })?;
    for s in scenes {
        s.validate(cfg)?;
        for (name, a, b) in [
            (
                schema::scene::AGENTS.name,
                &s.agents.shape,
                &first.agents.shape,
            ),
            (
                schema::scene::MAP_LANES.name,
                &s.map_lanes.shape,
                &first.map_lanes.shape,
            ),
            (
                schema::scene::MAP_EDGES.name,
                &s.map_edges.shape,
                &first.map_edges.shape,
            ),
            (
                schema::scene::CAMERAS.name,
                &s.cameras.shape,
                &first.cameras.shape,
            ),
        ] {
            if a != b {
                return Err(PadgError::Input {
                    name: name.into(),
                    reason: format!("shape {a:?} differs from {b:?} within the batch"),
                });
            }
        }
    }
    Ok(first)
}

/// `[B, 10]`: speed, accel, steer, length, width, the command one-hot, the target.
fn ego_features(cfg: &PadgConfig, scenes: &[SceneInputs]) -> Vec<f32> {
    use schema::scene::ego;
    let pos = 1.0 / cfg.norm.x_scale;
    let mut out = Vec::with_capacity(scenes.len() * 10);
    for s in scenes {
        let cmd = s.command.clamp(0, 2) as usize;
        let mut onehot = [0.0; 3];
        onehot[cmd] = 1.0;
        out.extend_from_slice(&[
            s.ego[ego::SPEED] / PadgConfig::SPEED_SCALE,
            s.ego[ego::ACCEL] / PadgConfig::ACCEL_SCALE,
            s.ego[ego::STEER],
            s.ego[ego::LENGTH] / PadgConfig::SIZE_SCALE,
            s.ego[ego::WIDTH] / PadgConfig::SIZE_SCALE,
        ]);
        out.extend_from_slice(&onehot);
        out.extend_from_slice(&[s.target[0] * pos, s.target[1] * pos]);
    }
    out
}

/// `[B, NA, agent_input_dim]` features of the valid, finite agents (with their history) and
/// `[B, NA]` validity.
fn agent_features(cfg: &PadgConfig, scenes: &[SceneInputs], na: usize) -> (Vec<f32>, Vec<f32>) {
    use schema::scene::agent;
    let pos = 1.0 / cfg.norm.x_scale;
    let h = cfg.agent_hist;
    let ad = cfg.agent_input_dim();
    let mut agents = vec![0.0f32; scenes.len() * na * ad];
    let mut agent_valid = vec![0.0f32; scenes.len() * na];
    for (si, s) in scenes.iter().enumerate() {
        for a in 0..na {
            let row = &s.agents.data[a * agent::LEN..(a + 1) * agent::LEN];
            if row[agent::VALID] < 0.5 || row.iter().any(|v| !v.is_finite()) {
                continue;
            }
            agent_valid[si * na + a] = 1.0;
            let out = &mut agents[(si * na + a) * ad..(si * na + a + 1) * ad];
            out[..9].copy_from_slice(&[
                row[agent::X] * pos,
                row[agent::Y] * pos,
                row[agent::YAW].cos(),
                row[agent::YAW].sin(),
                row[agent::VX] / PadgConfig::SPEED_SCALE,
                row[agent::VY] / PadgConfig::SPEED_SCALE,
                row[agent::LENGTH] / PadgConfig::SIZE_SCALE,
                row[agent::WIDTH] / PadgConfig::SIZE_SCALE,
                row[agent::CLASS] / PadgConfig::CLASS_SCALE,
            ]);
            for k in 0..h {
                let p = &s.agent_hist.data[(a * h + k) * 3..(a * h + k + 1) * 3];
                out[9 + k * 4..9 + (k + 1) * 4].copy_from_slice(&[
                    p[0] * pos,
                    p[1] * pos,
                    p[2].cos(),
                    p[2].sin(),
                ]);
            }
        }
    }
    (agents, agent_valid)
}

/// `[B, NL + NE (+ 1), map_input_dim]` polyline features (valid points, then a one-hot of the
/// kind: lane, edge, route) and their validity; the route is the last token, when the config
/// has one.
fn map_features(
    cfg: &PadgConfig,
    scenes: &[SceneInputs],
    first: &SceneInputs,
) -> (Vec<f32>, Vec<f32>) {
    let pos = 1.0 / cfg.norm.x_scale;
    let (nl, ne) = (first.map_lanes.shape[0], first.map_edges.shape[0]);
    let nr = usize::from(cfg.route_token);
    let np = nl + ne + nr;
    let md = cfg.map_input_dim();
    let pts = cfg.map_points;
    let mut map = vec![0.0f32; scenes.len() * np * md];
    let mut map_valid = vec![0.0f32; scenes.len() * np];
    for (si, s) in scenes.iter().enumerate() {
        // (kind, polylines, count, first token)
        for (kind, src, count, first) in [
            (0, &s.map_lanes, nl, 0),
            (1, &s.map_edges, ne, nl),
            (2, &s.route, nr, nl + ne),
        ] {
            for l in 0..count {
                let idx = si * np + first + l;
                let out = &mut map[idx * md..(idx + 1) * md];
                let mut any = false;
                for p in 0..pts {
                    let q = &src.data[(l * pts + p) * 3..(l * pts + p + 1) * 3];
                    if q[2] > 0.5 && q[0].is_finite() && q[1].is_finite() {
                        out[p * 3..p * 3 + 3].copy_from_slice(&[q[0] * pos, q[1] * pos, 1.0]);
                        any = true;
                    }
                }
                if any {
                    out[pts * 3 + kind] = 1.0;
                    map_valid[idx] = 1.0;
                }
            }
        }
    }
    (map, map_valid)
}

/// The cameras, NHWC u8 → NCHW f32 in [0, 1], `[B · NC, 3, H, W]` flattened.
fn image_features(scenes: &[SceneInputs], nc: usize, plane: usize) -> Vec<f32> {
    let mut images = vec![0.0f32; scenes.len() * nc * 3 * plane];
    for (si, s) in scenes.iter().enumerate() {
        for c in 0..nc {
            let src = &s.cameras.data[c * plane * 3..(c + 1) * plane * 3];
            let dst = &mut images[(si * nc + c) * 3 * plane..(si * nc + c + 1) * 3 * plane];
            for (px, rgb) in src.chunks_exact(3).enumerate() {
                for ch in 0..3 {
                    dst[ch * plane + px] = f32::from(rgb[ch]) / 255.0;
                }
            }
        }
    }
    images
}

/// `[B, M, T, 2]` normalised anchors of each scene's command.
fn anchor_features(
    cfg: &PadgConfig,
    scenes: &[SceneInputs],
    anchors: &Anchors,
) -> Result<Vec<f32>> {
    let (m, t) = (anchors.modes(), anchors.horizon());
    if t != cfg.horizon {
        return Err(PadgError::Anchors(format!(
            "anchors have {t} waypoints, model plans {}",
            cfg.horizon
        )));
    }
    let mut out = Vec::with_capacity(scenes.len() * m * t * 2);
    for s in scenes {
        out.extend(crate::anchors::normalise(
            anchors.for_command(s.command),
            &cfg.norm,
        ));
    }
    Ok(out)
}
