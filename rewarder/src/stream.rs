//! Imitation from an on-disk scene cache (`diver train il --cache DIR`), streamed: 200 000
//! scenes of ~100 kB each do not fit in memory, so the trainer holds only a shuffle buffer
//! (refilled as batches are drawn from it) and a small fixed validation set (the first scenes of
//! the last shard, which training skips). The buffer is filled from **all shards at once**: each
//! next scene comes from a shard drawn with probability proportional to the frames it has left
//! in the epoch (WebDataset-style interleaving). Read shard after shard, a 1 000-step run's
//! ~10 000 reads came from one shard of the thirteen it was given — one cache, often not the new
//! DAgger round (issue #12). The shard format belongs to the binary (it alone sees the
//! recorder), so it hands the shards in through [`ShardReader`].

use std::path::{Path, PathBuf};

use diver_bus::OwnedFrame;
use rand::Rng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;

use crate::learner::ImitationScene;
use crate::session;

/// One shard's scene frames in file order; an unreadable or truncated shard is an error that
/// names it (never a panic, never silently fewer scenes).
pub trait ShardReader {
    fn frames<'a>(
        &'a self,
        shard: &Path,
    ) -> anyhow::Result<Box<dyn Iterator<Item = anyhow::Result<OwnedFrame>> + 'a>>;
}

/// One shard file of a cache and the frames its manifest lists for it.
#[derive(Clone, Debug, PartialEq)]
pub struct CacheShard {
    pub path: PathBuf,
    pub frames: u64,
}

/// A finished cache as the binary read it from its manifest.
pub struct SceneCache<'a> {
    /// Shards in manifest order (the last one holds the validation scenes); each carries its
    /// own frame count, so there is no separate list or total that could disagree with it. A
    /// shard listed more than once is read that many times per epoch (`--cache-repeats`);
    /// every entry of the validation shard skips its validation frames.
    pub shards: Vec<CacheShard>,
    /// sha256 of the manifest's bytes (written into the weights' provenance).
    pub manifest_sha256: String,
    pub reader: &'a dyn ShardReader,
}

impl SceneCache<'_> {
    /// Frames in all the shards (a repeated shard counted each time).
    pub fn frames(&self) -> u64 {
        self.shards.iter().map(|s| s.frames).sum()
    }

    /// Whether entry `i` is (a copy of) the last shard, whose leading frames are the
    /// validation set.
    pub fn holds_validation(&self, i: usize) -> bool {
        match (self.shards.get(i), self.shards.last()) {
            (Some(s), Some(last)) => s.path == last.path,
            _ => false,
        }
    }

    /// Frames an epoch trains on: every entry's, less the validation frames of each entry of
    /// the validation shard.
    pub fn training_frames(&self, val_frames: u64) -> u64 {
        (0..self.shards.len())
            .map(|i| self.entry_training_frames(i, val_frames))
            .sum()
    }

    fn entry_training_frames(&self, i: usize, val_frames: u64) -> u64 {
        let frames = self.shards.get(i).map_or(0, |s| s.frames);
        if self.holds_validation(i) {
            frames.saturating_sub(val_frames)
        } else {
            frames
        }
    }
}

/// A source of training batches (in memory or streamed).
pub trait Batches {
    fn next_batch(&mut self, rng: &mut ChaCha8Rng, n: usize)
    -> anyhow::Result<Vec<ImitationScene>>;
    /// The most scenes this source held in memory at once.
    fn peak_resident(&self) -> usize;
    /// Frames skipped as invalid or of another size.
    fn rejected(&self) -> usize;
}

/// Every scene in memory, reshuffled each epoch (the `--session` / `--expert-frames` path).
pub struct InMemory {
    pub scenes: Vec<ImitationScene>,
    order: Vec<usize>,
    cursor: usize,
}

impl InMemory {
    pub fn new(scenes: Vec<ImitationScene>) -> InMemory {
        let order: Vec<usize> = (0..scenes.len()).collect();
        let cursor = order.len();
        InMemory {
            scenes,
            order,
            cursor,
        }
    }
}

impl Batches for InMemory {
    fn next_batch(
        &mut self,
        rng: &mut ChaCha8Rng,
        n: usize,
    ) -> anyhow::Result<Vec<ImitationScene>> {
        if self.cursor + n > self.order.len() {
            self.order.shuffle(rng);
            self.cursor = 0;
        }
        let end = (self.cursor + n).min(self.order.len());
        let batch = self.order[self.cursor..end]
            .iter()
            .map(|&i| self.scenes[i].clone())
            .collect();
        self.cursor += n;
        Ok(batch)
    }
    fn peak_resident(&self) -> usize {
        self.scenes.len()
    }
    fn rejected(&self) -> usize {
        0
    }
}

/// The tensor sizes a batch must agree on (NA, NL, NE, NC, H, W, references).
pub fn shape_key(s: &ImitationScene) -> Vec<usize> {
    [
        &s.0.agents.shape,
        &s.0.map_lanes.shape,
        &s.0.map_edges.shape,
        &s.0.ref_gts.shape,
        &s.0.cameras.shape,
    ]
    .iter()
    .flat_map(|v| v.iter().copied())
    .collect()
}

fn parse(frame: OwnedFrame) -> Option<ImitationScene> {
    let (mut s, _) =
        session::imitation_scenes(&[(diver_bus::topics::SCENE.name.to_string(), frame)]);
    s.pop()
}

/// Reads the validation scenes: the first `n` valid scenes of the last shard. Returns them
/// and how many frames of that shard they used (training skips those frames).
pub fn validation(cache: &SceneCache, n: usize) -> anyhow::Result<(Vec<ImitationScene>, usize)> {
    let last = cache
        .shards
        .last()
        .ok_or_else(|| anyhow::anyhow!("the cache has no shards"))?;
    // A single shard (however often it is listed) also has to leave scenes to train on.
    let n = if (0..cache.shards.len()).all(|i| cache.holds_validation(i)) {
        n.min((last.frames as usize / 10).max(1))
    } else {
        n
    };
    let mut val = Vec::with_capacity(n);
    let mut used = 0;
    for f in cache.reader.frames(&last.path)? {
        if val.len() >= n {
            break;
        }
        used += 1;
        if let Some(s) = parse(f?) {
            val.push(s);
        }
    }
    Ok((val, used))
}

/// Expert GTs, with their navigation commands, of a seeded sample of the training scenes (for
/// k-means anchors): whole shards in a seeded order until `n` GTs are read, the validation
/// frames left out.
pub fn anchor_sample(
    cache: &SceneCache,
    n: usize,
    val_frames: usize,
    rng: &mut ChaCha8Rng,
) -> anyhow::Result<Vec<(Vec<f32>, i32)>> {
    let mut order: Vec<usize> = (0..cache.shards.len()).collect();
    order.shuffle(rng);
    let mut out = Vec::with_capacity(n);
    'shards: for i in order {
        let skip = if cache.holds_validation(i) {
            val_frames
        } else {
            0
        };
        for f in cache.reader.frames(&cache.shards[i].path)?.skip(skip) {
            if out.len() >= n {
                break 'shards;
            }
            let f = f?;
            // A frame without a GT or a command is left out of the sample.
            let sample = f.view(true).ok().and_then(|v| {
                let gt = v.f32(diver_bus::schema::scene::GT.name).ok()?.data.to_vec();
                let command = v.i32(diver_bus::schema::scene::COMMAND.name).ok()?;
                Some((gt, *command.data.first()?))
            });
            if let Some(sample) = sample {
                out.push(sample);
            }
        }
    }
    Ok(out)
}

/// One shard in the current epoch.
struct OpenShard<'a> {
    index: usize,
    frames: Option<Box<dyn Iterator<Item = anyhow::Result<OwnedFrame>> + 'a>>,
    left: u64,
}

/// Batches drawn from a shuffle buffer that is refilled from the shards.
pub struct Streamed<'a> {
    cache: &'a SceneCache<'a>,
    capacity: usize,
    val_frames: usize,
    /// The epoch's shards: each one's reader (opened at its first draw) and training frames
    /// still unread.
    open: Vec<OpenShard<'a>>,
    buffer: Vec<ImitationScene>,
    key: Option<Vec<usize>>,
    resident_extra: usize,
    peak: usize,
    rejected: usize,
    /// Scenes read in the current epoch (an epoch without any is an error, not a hang).
    epoch_scenes: usize,
    pub epochs: u64,
    /// Copies of each decision scene ([`crate::decisions`]) put into the buffer (1 = none),
    /// and the GT's waypoint spacing (s) that tells one; `None`: decisions are not looked for.
    decisions: Option<(usize, f32)>,
    /// Scenes read from the shards, and how many of them were decisions.
    pub scenes_read: usize,
    pub decisions_read: usize,
}

impl<'a> Streamed<'a> {
    /// `capacity` scenes in the buffer; `val_frames` leading frames of the last shard are
    /// skipped (they are the validation set, of `val_scenes` scenes held beside the buffer).
    pub fn new(
        cache: &'a SceneCache<'a>,
        capacity: usize,
        val_frames: usize,
        val_scenes: usize,
        key: Option<Vec<usize>>,
    ) -> Streamed<'a> {
        // A buffer larger than the cache would only hold copies of the same scenes.
        let train_frames = (cache.training_frames(val_frames as u64) as usize).max(1);
        let capacity = capacity.min(train_frames).max(1);
        Streamed {
            cache,
            capacity,
            val_frames,
            open: Vec::new(),
            buffer: Vec::with_capacity(capacity.max(1)),
            key,
            resident_extra: val_scenes,
            peak: 0,
            rejected: 0,
            epoch_scenes: 0,
            epochs: 0,
            decisions: None,
            scenes_read: 0,
            decisions_read: 0,
        }
    }

    /// Each scene where the expert pulls out or sets off ([`crate::decisions::is_decision`],
    /// GT waypoints `dt` s apart) is counted and goes into the shuffle buffer `k` times, so
    /// batches draw it `k` times as often (k = 1: only counted).
    pub fn with_oversampled_decisions(mut self, k: usize, dt: f32) -> Self {
        self.decisions = Some((k.max(1), dt));
        self
    }

    /// Training frames of shard entry `i` in an epoch (the validation frames left out).
    fn training_frames(&self, i: usize) -> u64 {
        self.cache.entry_training_frames(i, self.val_frames as u64)
    }

    /// The next valid scene of the stream: from a shard drawn in proportion to the frames it
    /// has left, starting a new epoch when every shard is read.
    fn next_scene(&mut self, rng: &mut ChaCha8Rng) -> anyhow::Result<ImitationScene> {
        loop {
            let total: u64 = self.open.iter().map(|o| o.left).sum();
            if total == 0 {
                anyhow::ensure!(
                    self.epochs == 0 || self.epoch_scenes > 0,
                    "the cache's shards hold no usable training scene"
                );
                anyhow::ensure!(!self.cache.shards.is_empty(), "the cache has no shards");
                self.open = (0..self.cache.shards.len())
                    .map(|index| OpenShard {
                        index,
                        frames: None,
                        left: self.training_frames(index),
                    })
                    .filter(|o| o.left > 0)
                    .collect();
                anyhow::ensure!(!self.open.is_empty(), "the cache's shards hold no frames");
                self.epoch_scenes = 0;
                self.epochs += 1;
                continue;
            }
            let mut u = rng.random_range(0..total);
            let k = self
                .open
                .iter()
                .position(|o| {
                    if u < o.left {
                        true
                    } else {
                        u -= o.left;
                        false
                    }
                })
                .unwrap_or(self.open.len() - 1);
            let shard = &mut self.open[k];
            if shard.frames.is_none() {
                let skip = if self.cache.holds_validation(shard.index) {
                    self.val_frames
                } else {
                    0
                };
                shard.frames = Some(Box::new(
                    self.cache
                        .reader
                        .frames(&self.cache.shards[shard.index].path)?
                        .skip(skip),
                ));
            }
            let next = shard.frames.as_mut().and_then(|it| it.next());
            shard.left = shard.left.saturating_sub(1);
            if shard.left == 0 {
                // Read to its end, so damage or a truncation after its last frame is still
                // reported (a shard longer than its manifest is not; the size check at open
                // sees that); then its reader is dropped.
                if let Some(mut it) = shard.frames.take()
                    && let Some(Err(e)) = it.next()
                {
                    return Err(e);
                }
            }
            let Some(f) = next else {
                // Fewer frames than the manifest says: the reader reports it as an error
                // at its end, so an exhausted reader only means this shard is done.
                self.open[k].left = 0;
                continue;
            };
            let Some(s) = parse(f?) else {
                self.rejected += 1;
                continue;
            };
            let key = shape_key(&s);
            match &self.key {
                Some(k) if *k != key => {
                    self.rejected += 1;
                    continue;
                }
                Some(_) => {}
                None => self.key = Some(key),
            }
            self.epoch_scenes += 1;
            return Ok(s);
        }
    }
}

impl Batches for Streamed<'_> {
    fn next_batch(
        &mut self,
        rng: &mut ChaCha8Rng,
        n: usize,
    ) -> anyhow::Result<Vec<ImitationScene>> {
        while self.buffer.len() < self.capacity.max(n) {
            let s = self.next_scene(rng)?;
            self.scenes_read += 1;
            if let Some((k, dt)) = self.decisions
                && crate::decisions::is_decision(&s.0, dt)
            {
                self.decisions_read += 1;
                for _ in 1..k {
                    self.buffer.push(s.clone());
                }
            }
            self.buffer.push(s);
            self.peak = self.peak.max(self.buffer.len() + self.resident_extra);
        }
        Ok((0..n)
            .map(|_| {
                let i = rng.random_range(0..self.buffer.len());
                self.buffer.swap_remove(i)
            })
            .collect())
    }
    fn peak_resident(&self) -> usize {
        self.peak
    }
    fn rejected(&self) -> usize {
        self.rejected
    }
}

#[cfg(test)]
pub(crate) mod tests {
    #![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is how a test reports

    use rand::SeedableRng;

    use super::*;
    use diver_padg::synthetic::{SyntheticSizes, synthetic_scene};
    use diver_padg::{HostTensor, PadgConfig};

    /// The synthetic GTs' waypoint spacing (s).
    const DT: f32 = 0.5;

    /// One "shard" of scene frames held in memory (every fourth scene's expert pulls out).
    pub(crate) struct Frames(pub(crate) Vec<OwnedFrame>);

    impl ShardReader for Frames {
        fn frames<'a>(
            &'a self,
            _shard: &Path,
        ) -> anyhow::Result<Box<dyn Iterator<Item = anyhow::Result<OwnedFrame>> + 'a>> {
            Ok(Box::new(self.0.iter().cloned().map(Ok)))
        }
    }

    fn frames(n: usize) -> Frames {
        let cfg = PadgConfig::default();
        let sizes = SyntheticSizes::default();
        Frames(
            (0..n)
                .map(|i| {
                    let mut s = synthetic_scene(&cfg, &sizes, i as u64);
                    s.ego[3] = 10.0;
                    s.command = crate::decisions::STRAIGHT;
                    let lateral = if i % 4 == 0 { 3.0 } else { 0.0 };
                    s.gt = HostTensor {
                        data: (1..=6)
                            .flat_map(|k| [5.0 * k as f32, lateral * k as f32 / 6.0])
                            .collect(),
                        shape: vec![6, 2],
                    };
                    diver_padg::scene_frame(&s, 1, i as u64, i as u64).unwrap()
                })
                .collect(),
        )
    }

    /// Share of pulling-out scenes among `draws` batch scenes.
    fn drawn_share(reader: &Frames, k: usize, draws: usize) -> (f64, usize, usize) {
        let cache = SceneCache {
            shards: ["a", "b"]
                .map(|p| CacheShard {
                    path: PathBuf::from(p),
                    frames: reader.0.len() as u64,
                })
                .to_vec(),
            manifest_sha256: String::new(),
            reader,
        };
        let mut s = Streamed::new(&cache, 16, 0, 0, None).with_oversampled_decisions(k, DT);
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        let mut pulls = 0;
        for _ in 0..draws / 4 {
            for scene in s.next_batch(&mut rng, 4).unwrap() {
                pulls += usize::from(crate::decisions::is_decision(&scene.0, DT));
            }
        }
        (pulls as f64 / draws as f64, s.decisions_read, s.scenes_read)
    }

    /// Without oversampling a quarter of the draws pull out; with k = 4, 4 / (4 + 3) of them;
    /// every decision read is counted either way.
    #[test]
    fn oversampled_decisions_are_drawn_k_times_as_often() {
        let reader = frames(40);
        let (plain, d1, n1) = drawn_share(&reader, 1, 2000);
        assert!((0.20..0.30).contains(&plain), "share {plain} at k = 1");
        assert!(
            d1 * 4 <= n1 + 4 && d1 * 4 + 4 >= n1,
            "{d1} decisions of {n1}"
        );
        let (over, d4, n4) = drawn_share(&reader, 4, 2000);
        assert!((0.50..0.65).contains(&over), "share {over} at k = 4");
        assert!(d4 > 0 && n4 < n1, "{d4} / {n4} against {n1}");
    }

    /// Shards told apart by their scenes' ego x (shard i: 1000·i + k).
    struct Tagged(Vec<Vec<OwnedFrame>>);

    impl Tagged {
        /// Shards of `lens[i]` synthetic scenes each.
        fn new(lens: &[usize]) -> Tagged {
            let cfg = PadgConfig::default();
            let sizes = SyntheticSizes::default();
            Tagged(
                lens.iter()
                    .enumerate()
                    .map(|(i, &n)| {
                        (0..n)
                            .map(|k| {
                                let mut s = synthetic_scene(&cfg, &sizes, k as u64);
                                s.ego[0] = (1000 * i + k) as f32;
                                diver_padg::scene_frame(&s, 1, k as u64, k as u64).unwrap()
                            })
                            .collect()
                    })
                    .collect(),
            )
        }
    }

    impl ShardReader for Tagged {
        fn frames<'a>(
            &'a self,
            shard: &Path,
        ) -> anyhow::Result<Box<dyn Iterator<Item = anyhow::Result<OwnedFrame>> + 'a>> {
            let i: usize = shard.to_str().unwrap().parse().unwrap();
            Ok(Box::new(self.0[i].iter().cloned().map(Ok)))
        }
    }

    /// Every batch mixes the shards from the first draw on (read one after the other, the
    /// first 16 + 96 reads all came from shard 0), and one epoch reads each training frame
    /// exactly once, the last shard's validation frames never.
    #[test]
    fn batches_mix_every_shard_and_an_epoch_reads_each_frame_once() {
        let lens = [300usize, 150, 200];
        let reader = Tagged::new(&lens);
        let val_frames = 20;
        let cache = SceneCache {
            shards: lens
                .iter()
                .enumerate()
                .map(|(i, &n)| CacheShard {
                    path: PathBuf::from(i.to_string()),
                    frames: n as u64,
                })
                .collect(),
            manifest_sha256: String::new(),
            reader: &reader,
        };
        let mut s = Streamed::new(&cache, 16, val_frames, 0, None);
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let tag = |sc: &ImitationScene| sc.0.ego[0] as usize;
        let first: Vec<usize> = (0..12)
            .flat_map(|_| s.next_batch(&mut rng, 8).unwrap())
            .map(|sc| tag(&sc) / 1000)
            .collect();
        for shard in 0..3 {
            let n = first.iter().filter(|&&x| x == shard).count();
            assert!(
                n >= 10,
                "shard {shard}: {n} of the first 96 draws ({first:?})"
            );
        }
        // Drain the rest of the epoch straight from the stream.
        let mut s = Streamed::new(&cache, 1, val_frames, 0, None);
        let epoch = lens.iter().sum::<usize>() - val_frames;
        let mut seen = std::collections::BTreeSet::new();
        for _ in 0..epoch {
            assert!(seen.insert(tag(&s.next_scene(&mut rng).unwrap())));
        }
        assert_eq!(s.epochs, 1);
        assert!(
            (0..val_frames).all(|k| !seen.contains(&(2000 + k))),
            "a validation frame was trained on"
        );
        assert!(seen.contains(&(2000 + val_frames)) && seen.contains(&149) && seen.contains(&1149));
        s.next_scene(&mut rng).unwrap();
        assert_eq!(s.epochs, 2, "the next read starts a new epoch");
    }

    /// `--cache-repeats 2,2` lists each shard twice: an epoch reads every training frame
    /// twice and a validation frame never, in every copy of the validation shard.
    #[test]
    fn a_repeated_cache_is_read_that_many_times_per_epoch() {
        let lens = [100usize, 60];
        let reader = Tagged::new(&lens);
        let entry = |i: usize| CacheShard {
            path: PathBuf::from(i.to_string()),
            frames: lens[i] as u64,
        };
        let cache = SceneCache {
            shards: vec![entry(0), entry(0), entry(1), entry(1)],
            manifest_sha256: String::new(),
            reader: &reader,
        };
        let val_frames = 10;
        assert!(cache.holds_validation(2) && cache.holds_validation(3));
        assert!(!cache.holds_validation(1));
        let epoch = 2 * 100 + 2 * (60 - val_frames);
        assert_eq!(cache.training_frames(val_frames as u64), epoch as u64);
        let mut s = Streamed::new(&cache, 1, val_frames, 0, None);
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let mut seen = std::collections::BTreeMap::<usize, usize>::new();
        for _ in 0..epoch {
            *seen
                .entry(s.next_scene(&mut rng).unwrap().0.ego[0] as usize)
                .or_default() += 1;
        }
        assert_eq!(s.epochs, 1);
        assert_eq!(seen.len(), 100 + 60 - val_frames, "{seen:?}");
        assert!(seen.values().all(|&n| n == 2), "{seen:?}");
        assert!((0..val_frames).all(|k| !seen.contains_key(&(1000 + k))));
        // One shard listed twice is still one shard: it keeps scenes to train on.
        let single = SceneCache {
            shards: vec![entry(0), entry(0)],
            manifest_sha256: String::new(),
            reader: &reader,
        };
        let (val, used) = validation(&single, 256).unwrap();
        assert_eq!((val.len(), used), (10, 10));
    }
}
