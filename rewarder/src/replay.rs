//! The IL's data replayed into online updates (`diver rewarder --replay-cache`): the paper's
//! L_total = λ_match·L_match + λ_RL·L_RL takes L_match over the training set, while an online
//! batch holds the last seconds of a couple of worlds. Each update draws its imitation scenes
//! from a shuffle buffer over all the caches' shards ([`Streamed`], the same stream as
//! `diver train il --cache`), so the matching loss sees what the IL saw, i.i.d.
//!
//! The stream's position is not checkpointed: a restarted learner reseeds it from its step
//! (so it does not replay the same first scenes again) and refills its buffer from the shards.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::learner::ImitationScene;
use crate::stream::{Batches, SceneCache, Streamed};

/// Scenes for the matching loss, drawn from the caches.
pub struct Replay<'a> {
    stream: Streamed<'a>,
    rng: ChaCha8Rng,
    batch: usize,
}

impl<'a> Replay<'a> {
    /// `batch` scenes per update from a shuffle buffer of `buffer` scenes; the RNG is the
    /// learner's seed mixed with its step (a resumed learner draws on from elsewhere).
    pub fn new(
        cache: &'a SceneCache<'a>,
        buffer: usize,
        batch: usize,
        seed: u64,
        step: u64,
    ) -> Replay<'a> {
        // Every frame of every shard is replayed: the IL's validation scenes are not `val`
        // (they are `train` scenes it only measured its curve on).
        let stream = Streamed::new(cache, buffer.max(batch), 0, 0, None);
        let mix = seed ^ 0x7265_706c_6179 ^ step.wrapping_mul(0x9e37_79b9_7f4a_7c15);
        Replay {
            stream,
            rng: ChaCha8Rng::seed_from_u64(mix),
            batch: batch.max(1),
        }
    }

    /// The next update's scenes. A damaged or truncated shard is an error that names it:
    /// the cache is regenerated, never silently replayed in part.
    pub fn next_batch(&mut self) -> anyhow::Result<Vec<ImitationScene>> {
        self.stream.next_batch(&mut self.rng, self.batch)
    }

    /// Frames skipped as invalid or of another shape than the first scene's.
    pub fn rejected(&self) -> usize {
        self.stream.rejected()
    }

    /// Scenes read from the shards so far.
    pub fn scenes_read(&self) -> usize {
        self.stream.scenes_read
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is how a test reports

    use std::path::PathBuf;

    use diver_padg::PadgConfig;
    use diver_padg::synthetic::{SyntheticSizes, synthetic_scene};

    use super::*;
    use crate::stream::CacheShard;
    use crate::stream::tests::Frames;

    /// One in-memory shard of scenes told apart by their ego x (= index).
    fn reader(n: usize) -> Frames {
        let (cfg, sizes) = (PadgConfig::default(), SyntheticSizes::default());
        Frames(
            (0..n)
                .map(|i| {
                    let mut s = synthetic_scene(&cfg, &sizes, i as u64);
                    s.ego[0] = i as f32;
                    diver_padg::scene_frame(&s, 1, i as u64, i as u64).unwrap()
                })
                .collect(),
        )
    }

    fn draws(cache: &SceneCache, seed: u64, step: u64, updates: usize) -> Vec<Vec<f32>> {
        let mut r = Replay::new(cache, 8, 3, seed, step);
        (0..updates)
            .map(|_| {
                let batch = r.next_batch().unwrap();
                assert_eq!(batch.len(), 3);
                batch.iter().map(|(s, _)| s.ego[0]).collect()
            })
            .collect()
    }

    /// Seeded and reproducible; a resumed learner (another step) draws another sequence; over
    /// many updates every scene of the cache is replayed (all shards, validation frames too).
    #[test]
    fn replay_is_seeded_by_seed_and_step_and_covers_the_cache() {
        let frames = reader(20);
        let cache = SceneCache {
            shards: vec![CacheShard {
                path: PathBuf::from("only"),
                frames: 20,
            }],
            manifest_sha256: String::new(),
            reader: &frames,
        };
        let a = draws(&cache, 1, 0, 30);
        assert_eq!(a, draws(&cache, 1, 0, 30));
        assert_ne!(a, draws(&cache, 1, 500, 30));
        assert_ne!(a, draws(&cache, 2, 0, 30));
        let mut seen: Vec<u32> = a.iter().flatten().map(|x| *x as u32).collect();
        seen.sort_unstable();
        seen.dedup();
        assert_eq!(seen, (0..20).collect::<Vec<u32>>());
    }
}
