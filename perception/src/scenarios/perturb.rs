//! Start-state perturbation: the ego of a freshly built episode is displaced (lateral offset,
//! heading error, speed change) so that the expert's labels on the following frames include
//! recoveries back to the route — states a planner reaches after its own small mistakes but a
//! clean expert rollout never visits (the covariate shift imitation suffers from).
//!
//! Seeded from the episode's seed alone, so a perturbed episode is reproducible and
//! independent of the thread count; off (`scale = 0`) unless a caller asks for it.

use diver_geom::{P2, Se2};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::world::World;

/// Largest displacement at `scale = 1` (each drawn uniformly in `[-max, max]`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Perturbation {
    /// Multiplies every maximum below (0 = off).
    pub scale: f64,
    /// Lateral offset (m, along the ego's left normal).
    pub lateral_m: f64,
    /// Heading error (rad).
    pub heading_rad: f64,
    /// Relative speed change (0.3 = ±30 %).
    pub speed_frac: f64,
}

impl Perturbation {
    /// The default maxima scaled by `scale`: at 1, up to 1 m sideways, 0.15 rad (8.6°) and
    /// ±30 % speed — the size of a planner's typical one-period error, well inside a lane.
    pub fn scaled(scale: f64) -> Perturbation {
        Perturbation {
            scale,
            lateral_m: 1.0,
            heading_rad: 0.15,
            speed_frac: 0.3,
        }
    }

    pub fn is_off(&self) -> bool {
        self.scale.is_nan() || self.scale <= 0.0
    }
}

/// Stream of the perturbation, decorrelated from the builder's and the sensors' streams.
fn rng_for(seed: u64) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(seed ^ 0x7065_7274_7572_6221)
}

/// Displaces `world`'s ego as `p` says, drawn from `seed`. A draw that puts the ego off the
/// road or into another vehicle is halved (up to four times); when none fits the ego stays
/// where the builder put it. Returns the applied `(lateral, heading, speed factor)`.
pub fn perturb_start(world: &mut World, p: &Perturbation, seed: u64) -> Option<(f64, f64, f64)> {
    if p.is_off() {
        return None;
    }
    let mut rng = rng_for(seed);
    let u = |rng: &mut ChaCha8Rng| rng.random_range(-1.0..=1.0) * p.scale;
    let (lat, yaw, dv) = (
        u(&mut rng) * p.lateral_m,
        u(&mut rng) * p.heading_rad,
        u(&mut rng) * p.speed_frac,
    );
    let original = world.ego;
    let mut k = 1.0;
    for _ in 0..5 {
        let pose = original.pose;
        let shifted = pose.to_world(P2::new(0.0, lat * k));
        world.ego.pose = Se2::new(shifted.x, shifted.y, pose.yaw + yaw * k);
        world.ego.speed = (original.speed * (1.0 + dv * k)).max(0.0);
        if !world.is_off_road(&world.ego_box()) && world.colliding_agent().is_none() {
            return Some((lat * k, yaw * k, 1.0 + dv * k));
        }
        k *= 0.5;
    }
    world.ego = original;
    None
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn off_by_default_and_when_scale_is_zero() {
        assert!(Perturbation::scaled(0.0).is_off());
        assert!(!Perturbation::scaled(0.5).is_off());
    }
}
