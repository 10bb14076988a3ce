//! Low-resolution semantic and depth cameras rendered by ray casting against the ground plane
//! (road, lane markings, off-road) and the vehicles' 3-D boxes.

use diver_geom::nalgebra::Vector3;
use diver_geom::{Camera, P2};

use super::ground::{GroundCache, GroundClass};
use crate::world::World;

/// Semantic palette (Cityscapes colours).
pub const SKY: [u8; 3] = [70, 130, 180];
pub const ROAD: [u8; 3] = [128, 64, 128];
pub const MARKING: [u8; 3] = [255, 255, 255];
pub const OFFROAD: [u8; 3] = [107, 142, 35];
pub const VEHICLE: [u8; 3] = [0, 0, 142];
/// Depth written where a ray hits nothing (m).
pub const MAX_DEPTH: f32 = 100.0;

#[derive(Debug, Clone, PartialEq)]
pub struct RigConfig {
    pub width: usize,
    pub height: usize,
    pub hfov: f64,
    /// Yaw of each camera (rad, left positive).
    pub yaws: Vec<f64>,
    /// Mount point (ego frame) shared by all cameras.
    pub mount: [f64; 3],
    pub pitch: f64,
}

impl Default for RigConfig {
    fn default() -> Self {
        let d = 60f64.to_radians();
        Self {
            width: 96,
            height: 48,
            hfov: 70f64.to_radians(),
            yaws: vec![d, 0.0, -d],
            mount: [1.2, 0.0, 1.6],
            pitch: 4f64.to_radians(),
        }
    }
}

/// The cameras and their per-pixel rays (precomputed: the rig is rigid).
#[derive(Debug, Clone)]
pub struct CameraRig {
    pub cameras: Vec<Camera>,
    /// Per camera, per pixel (row-major): unit ray direction (ego frame) and camera-z per unit length.
    rays: Vec<Vec<(Vector3<f64>, f64)>>,
}

/// Vehicle height by class id (m).
fn height_of(class: f32) -> f64 {
    match class as i32 {
        1 | 2 => 3.2,
        3..=5 => 1.7,
        _ => 1.5,
    }
}

struct Box3 {
    c: Vector3<f64>,
    cos: f64,
    sin: f64,
    hl: f64,
    hw: f64,
    h: f64,
}

impl Box3 {
    /// Slab test in the box frame; ray length at entry.
    fn hit(&self, o: &Vector3<f64>, d: &Vector3<f64>) -> Option<f64> {
        let rel = o - self.c;
        let (ox, oy) = (
            self.cos * rel.x + self.sin * rel.y,
            -self.sin * rel.x + self.cos * rel.y,
        );
        let (dx, dy) = (
            self.cos * d.x + self.sin * d.y,
            -self.sin * d.x + self.cos * d.y,
        );
        let mut t0 = 0.0f64;
        let mut t1 = f64::INFINITY;
        for (o, d, lo, hi) in [
            (ox, dx, -self.hl, self.hl),
            (oy, dy, -self.hw, self.hw),
            (rel.z, d.z, 0.0, self.h),
        ] {
            if d.abs() < 1e-12 {
                if o < lo || o > hi {
                    return None;
                }
                continue;
            }
            let (a, b) = ((lo - o) / d, (hi - o) / d);
            t0 = t0.max(a.min(b));
            t1 = t1.min(a.max(b));
            if t0 > t1 {
                return None;
            }
        }
        Some(t0)
    }
}

impl CameraRig {
    pub fn new(cfg: &RigConfig) -> Self {
        let mount = Vector3::new(cfg.mount[0], cfg.mount[1], cfg.mount[2]);
        let cameras: Vec<Camera> = cfg
            .yaws
            .iter()
            .map(|&y| Camera::pinhole(cfg.width, cfg.height, cfg.hfov, mount, y, cfg.pitch))
            .collect();
        let rays = cameras
            .iter()
            .map(|c| {
                (0..c.height)
                    .flat_map(|v| (0..c.width).map(move |u| (u, v)))
                    .map(|(u, v)| c.ray_ego(u as f64 + 0.5, v as f64 + 0.5))
                    .collect()
            })
            .collect();
        Self { cameras, rays }
    }

    pub fn len(&self) -> usize {
        self.cameras.len()
    }

    pub fn is_empty(&self) -> bool {
        self.cameras.is_empty()
    }

    /// Pixels per image.
    pub fn pixels(&self) -> usize {
        self.cameras.first().map_or(0, |c| c.width * c.height)
    }

    /// Renders all cameras into `rgb` ([NC, H, W, 3]) and `depth` ([NC, H, W], camera z).
    pub fn render(
        &self,
        world: &World,
        ground: &mut GroundCache,
        rgb: &mut [u8],
        depth: &mut [f32],
    ) {
        let pose = world.ego.pose;
        let boxes: Vec<Box3> = world
            .agents
            .iter()
            .filter(|a| a.active && (a.pose.position() - pose.position()).norm() < MAX_DEPTH as f64)
            .map(|a| {
                let c = pose.to_local(a.pose.position());
                let yaw = pose.yaw_to_local(a.pose.yaw);
                Box3 {
                    c: Vector3::new(c.x, c.y, 0.0),
                    cos: yaw.cos(),
                    sin: yaw.sin(),
                    hl: 0.5 * a.length,
                    hw: 0.5 * a.width,
                    h: height_of(crate::world::agents::class_id(&a.kind)),
                }
            })
            .collect();
        let n = self.pixels();
        for (ci, cam) in self.cameras.iter().enumerate() {
            let o = cam.origin_ego();
            for (pi, (d, z_per_len)) in self.rays[ci].iter().enumerate() {
                let mut best = f64::INFINITY;
                let mut colour = SKY;
                for b in &boxes {
                    if let Some(t) = b.hit(&o, d).filter(|t| *t < best) {
                        best = t;
                        colour = VEHICLE;
                    }
                }
                if d.z < -1e-6 {
                    let t = -o.z / d.z;
                    if t < best && t * z_per_len < MAX_DEPTH as f64 {
                        best = t;
                        let g = o + d * t;
                        colour = match ground.classify(&world.map, pose.to_world(P2::new(g.x, g.y)))
                        {
                            GroundClass::Road => ROAD,
                            GroundClass::Marking => MARKING,
                            GroundClass::OffRoad => OFFROAD,
                        };
                    }
                }
                let k = ci * n + pi;
                rgb[3 * k..3 * k + 3].copy_from_slice(&colour);
                depth[k] = if best.is_finite() {
                    ((best * z_per_len) as f32).min(MAX_DEPTH)
                } else {
                    MAX_DEPTH
                };
            }
        }
    }
}
