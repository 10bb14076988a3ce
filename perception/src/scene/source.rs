//! N worlds stepped in lockstep (one frame per world per planning step), in parallel over
//! threads; each world's randomness comes from its own seeded stream, so results do not
//! depend on the thread count.

use std::sync::Arc;

use diver_geom::P2;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use super::frame::{SceneConfig, SceneFrame};
use crate::expert::{ExpertConfig, ExpertOutput, plan};
use crate::scenarios::{Catalog, Family, Perturbation, ScenarioError, build, perturb_start};
use crate::sensors::{CameraRig, DetectionModel, GroundCache, RigConfig, Tracker};
use crate::world::{EpisodeSummary, World, WorldConfig};

/// Who drives the ego.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Driver {
    /// The planner's chosen trajectory (from the `plan` topic).
    Planner,
    /// The expert's ground truth (imitation data; no plans awaited).
    Expert,
}

impl Driver {
    pub fn name(self) -> &'static str {
        match self {
            Driver::Planner => "planner",
            Driver::Expert => "expert",
        }
    }
}

#[derive(Debug, Clone)]
pub struct SourceConfig {
    pub worlds: usize,
    /// Families cycled through by episode.
    pub families: Vec<Family>,
    pub seed: u64,
    /// A split's seed range `[start, end)`: episode seeds are drawn from it (see
    /// [`episode_seed`]) instead of mixed from `seed` over all of u64.
    pub seed_range: Option<(u64, u64)>,
    pub driver: Driver,
    pub threads: usize,
    pub world: WorldConfig,
    pub scene: SceneConfig,
    pub expert: ExpertConfig,
    pub rig: RigConfig,
    pub detector: DetectionModel,
    /// Start-state perturbation of every episode's ego (off by default; imitation data only).
    pub perturb: Perturbation,
}

impl Default for SourceConfig {
    fn default() -> Self {
        Self {
            worlds: 1,
            families: Family::ALL.to_vec(),
            seed: 0,
            seed_range: None,
            driver: Driver::Expert,
            threads: 2,
            world: WorldConfig::default(),
            scene: SceneConfig::default(),
            expert: ExpertConfig::default(),
            rig: RigConfig::default(),
            detector: DetectionModel::default(),
            perturb: Perturbation::scaled(0.0),
        }
    }
}

struct Slot {
    world: World,
    ground: GroundCache,
    rng: ChaCha8Rng,
    /// The episode's tracks (coasting missed detections).
    tracker: Tracker,
    expert: Option<ExpertOutput>,
    /// Episodes started in this slot.
    episodes: u64,
    /// The world reached a terminal state; its next frame says so, then it resets.
    done: bool,
}

/// What happened to one world in `apply`.
#[derive(Debug, Clone, Default)]
pub struct StepOutcome {
    /// The episode that just ended.
    pub ended: Option<EpisodeSummary>,
    /// A new episode started on another map (publish it).
    pub new_map: bool,
}

pub struct SceneSource {
    pub cfg: SourceConfig,
    pub catalog: Arc<Catalog>,
    pub rig: CameraRig,
    slots: Vec<Slot>,
}

/// SplitMix64: decorrelated per-world, per-episode seeds from one base seed.
fn mix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// The seed of episode `k` of world `world_idx`: inside a split's seed range, the
/// `(seed + episode_id)`-th seed of it (wrapping), which is how `diver eval` numbers its seeds
/// too; otherwise mixed from the base seed (the behaviour before splits, kept bit for bit).
fn episode_seed(cfg: &SourceConfig, world_idx: usize, k: u64, episode_id: u64) -> u64 {
    match cfg.seed_range {
        Some((start, end)) => {
            let len = end.saturating_sub(start).max(1);
            start + cfg.seed.wrapping_add(episode_id) % len
        }
        None => mix(cfg.seed ^ mix(world_idx as u64) ^ mix(k.wrapping_add(1) << 20)),
    }
}

fn episode(
    catalog: &Catalog,
    cfg: &SourceConfig,
    world_idx: usize,
    k: u64,
) -> Result<Slot, ScenarioError> {
    let n = cfg.worlds.max(1) as u64;
    let fam =
        cfg.families[((world_idx as u64 + k * n) % cfg.families.len().max(1) as u64) as usize];
    let episode_id = world_idx as u64 + k * n;
    let seed = episode_seed(cfg, world_idx, k, episode_id);
    let mut world = build(catalog, fam, seed, &cfg.world)?;
    world.episode_id = episode_id;
    perturb_start(&mut world, &cfg.perturb, seed);
    Ok(Slot {
        world,
        ground: GroundCache::default(),
        rng: ChaCha8Rng::seed_from_u64(mix(seed)),
        tracker: Tracker::default(),
        expert: None,
        episodes: k + 1,
        done: false,
    })
}

/// Runs `f` over the slots on up to `threads` threads, keeping order.
fn par<T: Send>(
    slots: &mut [Slot],
    threads: usize,
    f: impl Fn(usize, &mut Slot) -> T + Sync,
) -> Vec<T> {
    let chunk = slots.len().div_ceil(threads.max(1)).max(1);
    std::thread::scope(|s| {
        let handles: Vec<_> = slots
            .chunks_mut(chunk)
            .enumerate()
            .map(|(ci, part)| {
                let f = &f;
                s.spawn(move || {
                    part.iter_mut()
                        .enumerate()
                        .map(|(i, slot)| f(ci * chunk + i, slot))
                        .collect::<Vec<T>>()
                })
            })
            .collect();
        handles
            .into_iter()
            .flat_map(|h| h.join().unwrap_or_else(|p| std::panic::resume_unwind(p)))
            .collect()
    })
}

impl SceneSource {
    pub fn new(cfg: SourceConfig, catalog: Arc<Catalog>) -> Result<SceneSource, ScenarioError> {
        let slots = (0..cfg.worlds)
            .map(|i| episode(&catalog, &cfg, i, 0))
            .collect::<Result<Vec<_>, _>>()?;
        let rig = CameraRig::new(&cfg.rig);
        Ok(SceneSource {
            cfg,
            catalog,
            rig,
            slots,
        })
    }

    pub fn worlds(&self) -> impl Iterator<Item = &World> {
        self.slots.iter().map(|s| &s.world)
    }

    /// One frame per world for the current state (expert, sensors, tensors).
    pub fn frames(&mut self) -> Vec<SceneFrame> {
        let (scene, expert_cfg, detector) =
            (self.cfg.scene, self.cfg.expert.clone(), self.cfg.detector);
        let rig = &self.rig;
        par(&mut self.slots, self.cfg.threads, |i, slot| {
            let out = plan(&slot.world, &expert_cfg);
            let frame = SceneFrame::build(
                &slot.world,
                i,
                &out,
                &scene,
                rig,
                &mut slot.ground,
                &detector,
                &mut slot.rng,
                &mut slot.tracker,
                slot.done,
            );
            slot.expert = Some(out);
            frame
        })
    }

    /// Applies each world's plan (ego-frame waypoints; ignored with the expert driver, which
    /// follows the GT) and advances one planning step; ended episodes restart on the next call.
    pub fn apply(&mut self, plans: &[Option<Vec<P2>>]) -> Result<Vec<StepOutcome>, ScenarioError> {
        let driver = self.cfg.driver;
        let cfg = &self.cfg;
        let catalog = &self.catalog;
        let results = par(
            &mut self.slots,
            self.cfg.threads,
            |i, slot| -> Result<StepOutcome, ScenarioError> {
                if slot.done {
                    let old_map = slot.world.scene_index;
                    *slot = episode(catalog, cfg, i, slot.episodes)?;
                    return Ok(StepOutcome {
                        ended: None,
                        new_map: slot.world.scene_index != old_map,
                    });
                }
                let chosen = match driver {
                    Driver::Expert => slot.expert.as_ref().map(|e| e.gt.clone()),
                    Driver::Planner => plans.get(i).cloned().flatten(),
                };
                if let Some(p) = chosen {
                    slot.world.set_plan(&p);
                }
                let ended = slot
                    .world
                    .advance()
                    .map(|_| slot.world.summary(i, driver.name()));
                slot.done = ended.is_some();
                Ok(StepOutcome {
                    ended,
                    new_map: false,
                })
            },
        );
        results.into_iter().collect()
    }
}
