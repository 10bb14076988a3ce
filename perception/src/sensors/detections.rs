//! Detections as agent tokens: range limit, misses, occlusion by nearer vehicles, Gaussian
//! noise on box, heading and velocity, a short (noise-free) history, and the tracker's coasted
//! tracks in the place of missed agents (`tracker.rs`).

use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

use diver_geom::V2;

use super::tracker::{Tracker, to_ego};
use crate::world::World;
use crate::world::agents::class_id;

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DetectionModel {
    pub range: f64,
    /// Miss probability of a visible agent.
    pub p_miss: f64,
    /// Miss probability of an agent whose centre is hidden behind a nearer one.
    pub p_miss_occluded: f64,
    /// Position noise σ at 0 m; grows linearly, doubling at 50 m.
    pub pos_sigma: f64,
    pub yaw_sigma: f64,
    pub vel_sigma: f64,
    /// Planning frames a missed agent's track is coasted for (0: a miss drops the agent from
    /// that frame). Default 0: at 3 (how long CenterPoint's nuScenes tracker keeps a lost
    /// track) the IL's `val` collisions fell by 42 % but DIVER's score by 0.006, and a default
    /// of the benchmark changes only where both checkpoints' scores rise (README, "A tracker
    /// in perception").
    pub max_coast: usize,
}

impl Default for DetectionModel {
    fn default() -> Self {
        Self {
            range: 60.0,
            p_miss: 0.03,
            p_miss_occluded: 0.7,
            pos_sigma: 0.1,
            yaw_sigma: 0.03,
            vel_sigma: 0.3,
            max_coast: 0,
        }
    }
}

/// `agents` [NA, 10] (x, y, yaw, vx, vy, length, width, class, valid, track_id) and
/// `agent_hist` [NA, H, 3] (x, y, yaw, oldest first), ego frame.
#[derive(Debug, Clone, PartialEq)]
pub struct Detections {
    pub agents: Vec<f32>,
    pub hist: Vec<f32>,
    pub n_detected: usize,
}

/// Whether the sight line from the ego to `target` passes through another agent's box.
fn occluded(world: &World, target: usize) -> bool {
    let from = world.ego.pose.position();
    let to = world.agents[target].pose.position();
    let dist = (to - from).norm();
    world.agents.iter().enumerate().any(|(i, a)| {
        i != target && a.active && (a.pose.position() - from).norm() < dist && {
            let b = a.bbox();
            (1..10).any(|k| b.contains(from + (to - from) * (k as f64 / 10.0)))
        }
    })
}

impl DetectionModel {
    /// `hist_every`: world steps between history samples. `tracker` holds the episode's
    /// tracks: detections update them, a missed agent is reported at its coasted track.
    pub fn detect(
        &self,
        world: &World,
        rng: &mut ChaCha8Rng,
        tracker: &mut Tracker,
        na: usize,
        h: usize,
        hist_every: usize,
    ) -> Detections {
        let pose = world.ego.pose;
        let mut order: Vec<(f64, usize)> = world
            .agents
            .iter()
            .enumerate()
            .filter(|(_, a)| a.active)
            .map(|(i, a)| ((a.pose.position() - pose.position()).norm(), i))
            .filter(|(d, _)| *d <= self.range)
            .collect();
        order.sort_by(|a, b| a.0.total_cmp(&b.0));
        let std = |s: f64| Normal::new(0.0, s.max(1e-9)).ok();
        let mut agents = vec![0f32; na * 10];
        let mut hist = vec![0f32; na * h * 3];
        let mut n = 0;
        tracker.begin_frame();
        for (dist, i) in order {
            if n >= na {
                break;
            }
            // Draw every random number for every candidate so the stream does not depend on
            // which agents are missed.
            let p_miss = if occluded(world, i) {
                self.p_miss_occluded
            } else {
                self.p_miss
            };
            let miss = rng.random_bool(p_miss.clamp(0.0, 1.0));
            let sp = self.pos_sigma * (1.0 + dist / 50.0);
            let mut draw = |s: f64| std(s).map_or(0.0, |d| d.sample(rng));
            let (nx, ny, nyaw, nvx, nvy) = (
                draw(sp),
                draw(sp),
                draw(self.yaw_sigma),
                draw(self.vel_sigma),
                draw(self.vel_sigma),
            );
            let a = &world.agents[i];
            let (c, yaw, v) = if miss {
                match tracker.coast(a.id, world.t, self.max_coast) {
                    Some(track) => to_ego(&pose, &track),
                    None => continue,
                }
            } else {
                let c = pose.to_local(a.pose.position()) + V2::new(nx, ny);
                let yaw = pose.yaw_to_local(a.pose.yaw) + nyaw;
                let v = pose.vec_to_local(a.velocity()) + V2::new(nvx, nvy);
                tracker.update(
                    a.id,
                    pose.to_world(c),
                    pose.yaw + yaw,
                    pose.vec_to_world(v),
                    world.t,
                );
                (c, yaw, v)
            };
            let row = [
                c.x as f32,
                c.y as f32,
                yaw as f32,
                v.x as f32,
                v.y as f32,
                a.length as f32,
                a.width as f32,
                class_id(&a.kind),
                1.0,
                a.id as f32,
            ];
            agents[n * 10..n * 10 + 10].copy_from_slice(&row);
            // History: every `hist_every` steps back, oldest first; before the agent's first
            // pose, its oldest known pose is repeated.
            let len = a.history.len();
            for j in 0..h {
                let back = (h - j) * hist_every;
                let pz = if len == 0 {
                    a.pose
                } else {
                    a.history[len.saturating_sub(back).min(len - 1)]
                };
                let l = pose.to_local(pz.position());
                let k = (n * h + j) * 3;
                hist[k..k + 3].copy_from_slice(&[
                    l.x as f32,
                    l.y as f32,
                    pose.yaw_to_local(pz.yaw) as f32,
                ]);
            }
            n += 1;
        }
        tracker.end_frame(self.max_coast);
        Detections {
            agents,
            hist,
            n_detected: n,
        }
    }
}
