//! Shards of a scene cache: MCAP files written by the recorder's [`SessionWriter`] (exact
//! `scene` channel only, zstd chunks), so `diver info`, `diver replay` and the Python `mcap`
//! reader open them like any session file. A shard is written as `shard-NNNNN.mcap.part` and
//! renamed once its footer is on disk: a `.mcap` shard is always complete, and a killed
//! generator leaves at most one `.part`, which a resume deletes.
//!
//! Reading for training ([`CacheShards`]) is strict where session reading is tolerant: a shard
//! that ends early, has damaged chunks or holds fewer frames than the manifest says is an error
//! that names it — a cache is regenerated, never silently trained on less.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Duration;

use anyhow::{Context, bail};
use diver_bus::{OwnedFrame, topics};
use diver_recorder::reader::Ending;
use diver_recorder::{Frames, Recorded, SessionWriter, WriterOptions};

use super::manifest::{Manifest, file_sha256};

pub fn shard_name(index: u64) -> String {
    format!("shard-{index:05}.mcap")
}

/// Log time of a shard's k-th frame: a fixed 50 ms apart, so a shard's bytes depend only on
/// its frames (reproducible sha256s), not on when it was generated.
fn log_time(k: u64) -> u64 {
    k * 50_000_000
}

/// An open shard being written.
pub struct ShardWriter {
    writer: SessionWriter,
    part: PathBuf,
    done: PathBuf,
    frames: u64,
}

impl ShardWriter {
    /// Starts `DIR/shard-NNNNN.mcap.part` (an older `.part` of a killed run is replaced).
    pub fn create(dir: &Path, index: u64, meta: BTreeMap<String, String>) -> anyhow::Result<Self> {
        let done = dir.join(shard_name(index));
        let part = dir.join(format!("{}.part", shard_name(index)));
        match std::fs::remove_file(&part) {
            Ok(()) => tracing::info!(part = %part.display(), "removed an unfinished shard"),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
            Err(e) => return Err(e).with_context(|| format!("removing {}", part.display())),
        }
        let opts = WriterOptions {
            // Nothing of a `.part` is kept after a crash, so no periodic chunk closes.
            flush_interval: Duration::from_secs(3600),
            foxglove: false,
            ..WriterOptions::default()
        };
        let mut writer = SessionWriter::create(&part, opts)?;
        writer.write_metadata("diver.cache", meta)?;
        Ok(ShardWriter {
            writer,
            part,
            done,
            frames: 0,
        })
    }

    pub fn write(&mut self, frame: &OwnedFrame) -> anyhow::Result<()> {
        let view = frame.view(false)?;
        self.writer
            .write_frame(&topics::SCENE, &view, log_time(self.frames))?;
        self.frames += 1;
        Ok(())
    }

    pub fn frames(&self) -> u64 {
        self.frames
    }

    /// Writes the footer, syncs and renames the shard to its final name; returns its
    /// `(path, bytes, sha256)`.
    pub fn finish(self) -> anyhow::Result<(PathBuf, u64, String)> {
        let stats = self.writer.finish()?;
        std::fs::rename(&self.part, &self.done).with_context(|| {
            format!(
                "renaming {} to {}",
                self.part.display(),
                self.done.display()
            )
        })?;
        let sha = file_sha256(&self.done)?;
        Ok((self.done, stats.file_bytes, sha))
    }
}

/// Checks that every shard the manifest lists is there with its size (and, with `hash`, its
/// sha256); returns their paths in order.
pub fn verify(dir: &Path, m: &Manifest, hash: bool) -> anyhow::Result<Vec<PathBuf>> {
    let mut out = Vec::with_capacity(m.shards.len());
    for s in &m.shards {
        let path = dir.join(&s.file);
        let len = std::fs::metadata(&path)
            .with_context(|| format!("shard {} listed in the manifest", path.display()))?
            .len();
        if len != s.bytes {
            bail!(
                "shard {} has {len} bytes, the manifest says {} (truncated or replaced): \
                 delete the cache and generate it again",
                path.display(),
                s.bytes
            );
        }
        if hash {
            let sha = file_sha256(&path)?;
            if sha != s.sha256 {
                bail!(
                    "shard {} has sha256 {sha}, the manifest says {}: delete the cache and \
                     generate it again",
                    path.display(),
                    s.sha256
                );
            }
        }
        out.push(path);
    }
    Ok(out)
}

/// [`diver_rewarder::stream::ShardReader`] over the recorder's reader, strict about endings.
pub struct CacheShards {
    /// Frames each shard must hold (from the manifest), by path.
    pub expected: BTreeMap<PathBuf, u64>,
}

/// One shard's scene frames; yields a final error when the shard turns out damaged or short.
struct ShardFrames {
    path: PathBuf,
    frames: Frames,
    seen: u64,
    expected: Option<u64>,
    done: bool,
}

impl ShardFrames {
    fn problem(&self) -> Option<anyhow::Error> {
        let name = self.path.display();
        for r in self.frames.read() {
            if let Some(Ending::Truncated { at, why }) = &r.ending {
                return Some(anyhow::anyhow!(
                    "cache shard {name} is truncated at byte {at} ({why}): delete the cache \
                     and generate it again"
                ));
            }
            if let Some(d) = r.damage.first() {
                return Some(anyhow::anyhow!(
                    "cache shard {name} is damaged: {}",
                    d.describe()
                ));
            }
            if let Some(e) = &r.error {
                return Some(anyhow::anyhow!("cache shard {name} is not readable: {e}"));
            }
        }
        match self.expected {
            Some(n) if n != self.seen => Some(anyhow::anyhow!(
                "cache shard {name} holds {} frames, the manifest says {n}",
                self.seen
            )),
            _ => None,
        }
    }
}

impl Iterator for ShardFrames {
    type Item = anyhow::Result<OwnedFrame>;

    fn next(&mut self) -> Option<Self::Item> {
        if self.done {
            return None;
        }
        loop {
            match self.frames.next() {
                Some(Ok(Recorded::Frame(f))) if f.spec.name == topics::SCENE.name => {
                    self.seen += 1;
                    return Some(Ok(f.frame));
                }
                Some(Ok(_)) => {}
                Some(Err(e)) => {
                    self.done = true;
                    return Some(Err(anyhow::Error::new(e)
                        .context(format!("reading cache shard {}", self.path.display()))));
                }
                None => {
                    self.done = true;
                    return self.problem().map(Err);
                }
            }
        }
    }
}

impl diver_rewarder::stream::ShardReader for CacheShards {
    fn frames<'a>(
        &'a self,
        shard: &Path,
    ) -> anyhow::Result<Box<dyn Iterator<Item = anyhow::Result<OwnedFrame>> + 'a>> {
        let frames = Frames::open(shard)
            .with_context(|| format!("opening cache shard {}", shard.display()))?;
        Ok(Box::new(ShardFrames {
            path: shard.to_path_buf(),
            frames,
            seen: 0,
            expected: self.expected.get(shard).copied(),
            done: false,
        }))
    }
}

/// Opens a finished cache for training: the manifest (refused unless complete), every shard
/// present with its manifest size, and a strict reader. Returns the manifest's sha256 too.
pub fn open(dir: &Path) -> anyhow::Result<(Manifest, String, Vec<PathBuf>, CacheShards)> {
    let (m, sha) = Manifest::load(dir)?.with_context(|| {
        format!(
            "{} holds no {} (not a scene cache; make one with `diver train cache`)",
            dir.display(),
            super::manifest::MANIFEST
        )
    })?;
    if !m.complete {
        bail!(
            "the scene cache {} is unfinished ({} of {} frames; was its generator killed?): run \
             the same `diver train cache` command again to resume it",
            dir.display(),
            m.frames(),
            m.params.frames
        );
    }
    let shards = verify(dir, &m, false)?;
    let expected = shards
        .iter()
        .cloned()
        .zip(m.shards.iter().map(|s| s.frames))
        .collect();
    Ok((m, sha, shards, CacheShards { expected }))
}
