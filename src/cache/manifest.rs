//! `DIR/cache.json`: what a scene cache holds and how it was made. It is written when the
//! generator starts (`complete: false`, no shards), rewritten atomically (temp file + rename)
//! after each shard is finalised, and marked `complete` last — so a killed generator leaves a
//! manifest that names exactly the finished shards, a re-run with the same parameters resumes
//! after them, and a trainer refuses an unfinished cache.

use std::path::{Path, PathBuf};

use anyhow::{Context, bail};
use diver_perception::map::EdgeSet;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

/// The manifest's file name inside a cache folder.
pub const MANIFEST: &str = "cache.json";
/// Identifies the file.
pub const FORMAT: &str = "diver-scene-cache";
/// Bumped whenever the same parameters would generate different frames (world stepping,
/// per-shard seeding, DAgger choice): a cache of another version is refused, not mixed.
pub const GENERATOR_VERSION: u32 = 1;

/// DAgger settings (planner-driven worlds, expert labels).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DaggerParams {
    /// The weights file as given (informative) and its sha256 (what must match on resume).
    pub weights: PathBuf,
    pub weights_sha256: String,
    /// Fraction of episodes driven by the planner.
    pub fraction: f64,
    /// Longest expert-driven start of a planner-driven episode (s); caches written before the
    /// option existed handed over at the first step.
    #[serde(default)]
    pub handover_s: f64,
}

/// Everything that determines the frames: a resume must match these exactly.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Params {
    pub split: String,
    pub split_file: String,
    /// sha256 of the split's CommonRoad files and seed range (as `diver.data_sha256` of
    /// world-trained weights): a changed dataset is another cache.
    pub worlds_sha256: String,
    pub seed: u64,
    pub frames: u64,
    pub shard_frames: u64,
    pub worlds: usize,
    pub perturb: f64,
    pub dagger: Option<DaggerParams>,
    /// Scenario families (perception's `--scenario`); caches written before the option existed
    /// drew from all of them.
    #[serde(default = "all_families")]
    pub scenario: String,
    /// Which road edges the scenes' edge tokens carry; caches written before the option
    /// existed carry the lane bounds.
    #[serde(default)]
    pub road_edges: EdgeSet,
    pub generator_version: u32,
    pub contract_version: u32,
}

fn all_families() -> String {
    "all".into()
}

/// One finished shard.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Shard {
    pub file: String,
    pub frames: u64,
    /// Frames whose ego the planner drove (DAgger); their GTs are still the expert's.
    pub planner_frames: u64,
    pub bytes: u64,
    pub sha256: String,
    pub seconds: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    pub format: String,
    pub diver_version: String,
    pub command: String,
    pub params: Params,
    pub complete: bool,
    pub shards: Vec<Shard>,
}

impl Manifest {
    pub fn path(dir: &Path) -> PathBuf {
        dir.join(MANIFEST)
    }

    /// Reads `DIR/cache.json`; `None` when there is none.
    pub fn load(dir: &Path) -> anyhow::Result<Option<(Manifest, String)>> {
        let path = Manifest::path(dir);
        let bytes = match std::fs::read(&path) {
            Ok(b) => b,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
            Err(e) => return Err(e).with_context(|| format!("reading {}", path.display())),
        };
        let m: Manifest = serde_json::from_slice(&bytes)
            .with_context(|| format!("{} is not a scene-cache manifest", path.display()))?;
        if m.format != FORMAT {
            bail!(
                "{}: format {:?}, expected {FORMAT:?}",
                path.display(),
                m.format
            );
        }
        Ok(Some((m, sha256_hex(&bytes))))
    }

    /// Writes the manifest atomically (temp file, fsync, rename).
    pub fn save(&self, dir: &Path) -> anyhow::Result<()> {
        let path = Manifest::path(dir);
        let tmp = dir.join(format!("{MANIFEST}.tmp"));
        let json = serde_json::to_vec_pretty(self)?;
        {
            let mut f = std::fs::File::create(&tmp)
                .with_context(|| format!("creating {}", tmp.display()))?;
            std::io::Write::write_all(&mut f, &json)
                .with_context(|| format!("writing {}", tmp.display()))?;
            f.sync_all()
                .with_context(|| format!("syncing {}", tmp.display()))?;
        }
        std::fs::rename(&tmp, &path)
            .with_context(|| format!("renaming {} to {}", tmp.display(), path.display()))
    }

    pub fn frames(&self) -> u64 {
        self.shards.iter().map(|s| s.frames).sum()
    }
}

/// Lowercase hex sha256 of bytes.
pub fn sha256_hex(bytes: &[u8]) -> String {
    format!("{:x}", Sha256::digest(bytes))
}

/// Lowercase hex sha256 of a file, streamed.
pub fn file_sha256(path: &Path) -> anyhow::Result<String> {
    let mut f = std::fs::File::open(path).with_context(|| format!("opening {}", path.display()))?;
    let mut h = Sha256::new();
    std::io::copy(&mut f, &mut h).with_context(|| format!("reading {}", path.display()))?;
    Ok(format!("{:x}", h.finalize()))
}

/// The parameters that differ between two manifests, as `name: a → b` lines.
pub fn differences(a: &Params, b: &Params) -> Vec<String> {
    let (Ok(serde_json::Value::Object(x)), Ok(serde_json::Value::Object(y))) =
        (serde_json::to_value(a), serde_json::to_value(b))
    else {
        return vec!["parameters".to_string()];
    };
    x.iter()
        .filter(|(k, v)| y.get(*k) != Some(v))
        .map(|(k, v)| {
            format!(
                "{k}: {v} (on disk) vs {} (asked)",
                y.get(k).cloned().unwrap_or_default()
            )
        })
        .collect()
}
