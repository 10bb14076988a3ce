//! Seeded synthetic scenes in the `scene` topic's layout: a straight multi-lane road, a few
//! agents, three forward cameras with noise-textured images. For tests and the benchmark until
//! (and besides) real perception frames; nothing here is used on the live data path.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::config::PadgConfig;
use crate::scene::{HostTensor, SceneInputs};
use crate::traj_pooler::Camera;

/// Sizes of a synthetic scene.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SyntheticSizes {
    pub agents: usize,
    pub lanes: usize,
    pub edges: usize,
    pub cameras: usize,
    pub height: usize,
    pub width: usize,
    pub ref_gts: usize,
}

impl Default for SyntheticSizes {
    fn default() -> Self {
        Self {
            agents: 32,
            lanes: 16,
            edges: 16,
            cameras: 3,
            height: 48,
            width: 96,
            ref_gts: 6,
        }
    }
}

/// Pinhole camera at ego `(x, 0, height)` looking along ego yaw `yaw` (90° horizontal FOV).
pub fn forward_camera(yaw: f32, x: f32, height: f32, width: usize, image_h: usize) -> Camera {
    let f = width as f32 / 2.0;
    let (cx, cy) = ((width as f32 - 1.0) / 2.0, (image_h as f32 - 1.0) / 2.0);
    let (c, s) = (yaw.cos(), yaw.sin());
    // rows: camera x (right), y (down), z (forward) in ego coordinates
    let r = [[s, -c, 0.0], [0.0, 0.0, -1.0], [c, s, 0.0]];
    let pos = [x, 0.0, height];
    let mut t = [0.0f32; 16];
    for i in 0..3 {
        t[i * 4..i * 4 + 3].copy_from_slice(&r[i]);
        t[i * 4 + 3] = -(r[i][0] * pos[0] + r[i][1] * pos[1] + r[i][2] * pos[2]);
    }
    t[15] = 1.0;
    Camera {
        k: [f, 0.0, cx, 0.0, f, cy, 0.0, 0.0, 1.0],
        t,
    }
}

/// A seeded synthetic scene.
pub fn synthetic_scene(cfg: &PadgConfig, sizes: &SyntheticSizes, seed: u64) -> SceneInputs {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let (t, p, h) = (cfg.horizon, cfg.map_points, cfg.agent_hist);
    let speed: f32 = rng.random_range(2.0..12.0);

    let mut agents = vec![0.0f32; sizes.agents * 10];
    let mut hist = vec![0.0f32; sizes.agents * h * 3];
    let n_valid = sizes.agents.min(rng.random_range(2..8));
    for a in 0..n_valid {
        let (x, y) = (
            rng.random_range(-10.0..40.0f32),
            3.5 * rng.random_range(-1..=1) as f32,
        );
        let v = rng.random_range(0.0..12.0f32);
        agents[a * 10..(a + 1) * 10]
            .copy_from_slice(&[x, y, 0.0, v, 0.0, 4.5, 1.9, 1.0, 1.0, a as f32]);
        for k in 0..h {
            let back = (h - k) as f32 * 0.1 * v;
            hist[(a * h + k) * 3..(a * h + k + 1) * 3].copy_from_slice(&[x - back, y, 0.0]);
        }
    }

    let polyline = |y: f32| -> Vec<f32> {
        (0..p)
            .flat_map(|i| [-10.0 + 60.0 * i as f32 / (p - 1).max(1) as f32, y, 1.0])
            .collect()
    };
    let mut lanes = vec![0.0f32; sizes.lanes * p * 3];
    for (l, y) in [-3.5f32, 0.0, 3.5].iter().enumerate().take(sizes.lanes) {
        lanes[l * p * 3..(l + 1) * p * 3].copy_from_slice(&polyline(*y));
    }
    // The ego's own lane, 5 m behind to 45 m ahead (as perception's route).
    let route: Vec<f32> = (0..p)
        .flat_map(|i| [-5.0 + 50.0 * i as f32 / (p - 1).max(1) as f32, 0.0, 1.0])
        .collect();
    let mut edges = vec![0.0f32; sizes.edges * p * 3];
    for (l, y) in [-5.25f32, 5.25].iter().enumerate().take(sizes.edges) {
        edges[l * p * 3..(l + 1) * p * 3].copy_from_slice(&polyline(*y));
    }

    let (nc, ih, iw) = (sizes.cameras, sizes.height, sizes.width);
    let cameras: Vec<u8> = (0..nc * ih * iw * 3).map(|_| rng.random()).collect();
    let mut cam_k = Vec::with_capacity(nc * 9);
    let mut cam_t = Vec::with_capacity(nc * 16);
    for c in 0..nc {
        let yaw = if nc == 1 {
            0.0
        } else {
            -1.0 + 2.0 * c as f32 / (nc - 1) as f32
        };
        let cam = forward_camera(yaw, 1.0, 1.6, iw, ih);
        cam_k.extend_from_slice(&cam.k);
        cam_t.extend_from_slice(&cam.t);
    }

    let straight = |v: f32, lat: f32| -> Vec<f32> {
        (1..=t)
            .flat_map(|k| {
                let s = k as f32 / t as f32;
                [v * cfg.dt * k as f32, lat * s * s]
            })
            .collect()
    };
    let gt = straight(speed, 0.0);
    let ref_gts: Vec<f32> = (0..sizes.ref_gts)
        .flat_map(|k| straight(speed * (0.6 + 0.1 * k as f32), 3.5 * (k as f32 - 2.5) / 2.5))
        .collect();

    SceneInputs {
        ego: [0.0, 0.0, 0.0, speed, 0.0, 0.0, 4.084, 1.85],
        command: 1,
        target: [speed * 3.0, 0.0],
        agents: HostTensor::new(agents, &[sizes.agents, 10]),
        agent_hist: HostTensor::new(hist, &[sizes.agents, h, 3]),
        map_lanes: HostTensor::new(lanes, &[sizes.lanes, p, 3]),
        map_edges: HostTensor::new(edges, &[sizes.edges, p, 3]),
        route: HostTensor::new(route, &[p, 3]),
        cameras: HostTensor::new(cameras, &[nc, ih, iw, 3]),
        cam_k: HostTensor::new(cam_k, &[nc, 3, 3]),
        cam_t: HostTensor::new(cam_t, &[nc, 4, 4]),
        prev_plan: HostTensor::new(gt.clone(), &[t, 2]),
        gt: HostTensor::new(gt, &[t, 2]),
        ref_gts: HostTensor::new(ref_gts, &[sizes.ref_gts, t, 2]),
        prev_plan_valid: false,
    }
}
