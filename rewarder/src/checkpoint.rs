//! Checkpoints of the learner: policy weights, the frozen reference policy, AdamW moments, step,
//! weights version and RNG position, so that a resumed run continues bit-identically.
//!
//! Layout: `<dir>/step-<8 digits>/{weights,reference,optimizer}.safetensors + state.json`, and
//! `<dir>/latest` naming the newest. A checkpoint is written to a temporary folder, synced and
//! renamed, so a crash never leaves a half-written one behind `latest`; `state.json` records the
//! length and CRC-32 of each tensor file, so a file damaged later (disk, copy) is detected on load
//! and [`load_newest`] falls back to the previous checkpoint instead of resuming from garbage.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};
use candle_nn::VarMap;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::optim::{AdamW, sorted_vars};
use crate::{Error, Result};

/// Position of a `ChaCha8Rng` stream (seed, stream id, word position).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq, Eq)]
pub struct RngState {
    pub seed: Vec<u8>,
    pub stream: u64,
    /// u128 as a decimal string (JSON numbers are f64).
    pub word_pos: String,
}

impl RngState {
    pub fn capture(rng: &ChaCha8Rng) -> Self {
        Self {
            seed: rng.get_seed().to_vec(),
            stream: rng.get_stream(),
            word_pos: rng.get_word_pos().to_string(),
        }
    }

    pub fn restore(&self) -> Result<ChaCha8Rng> {
        use rand::SeedableRng;
        let seed: [u8; 32] = self
            .seed
            .as_slice()
            .try_into()
            .map_err(|_| Error::Checkpoint("rng seed is not 32 bytes".into()))?;
        let pos: u128 = self
            .word_pos
            .parse()
            .map_err(|_| Error::Checkpoint("rng word position".into()))?;
        let mut rng = ChaCha8Rng::from_seed(seed);
        rng.set_stream(self.stream);
        rng.set_word_pos(pos);
        Ok(rng)
    }
}

/// Length and CRC-32 of one file of a checkpoint.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq, Eq)]
pub struct FileDigest {
    pub name: String,
    pub bytes: u64,
    pub crc32: u32,
}

/// Everything in `state.json`.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct CheckpointMeta {
    pub step: u64,
    pub weights_version: u64,
    pub rng: RngState,
    /// The model configuration the weights belong to (free-form JSON).
    pub model_config: serde_json::Value,
    /// Digests of the tensor files (absent in checkpoints written before they were recorded,
    /// which are then only checked by parsing).
    #[serde(default)]
    pub files: Vec<FileDigest>,
    /// The adaptive KL coefficient β at this step (absent before β adapted: the config's).
    #[serde(default)]
    pub beta: Option<f32>,
}

/// The three tensor files of a checkpoint.
const TENSOR_FILES: [&str; 3] = [
    "weights.safetensors",
    "reference.safetensors",
    "optimizer.safetensors",
];

/// A checkpoint read back from disk.
#[derive(Debug)]
pub struct Checkpoint {
    pub weights: HashMap<String, Tensor>,
    pub reference: HashMap<String, Tensor>,
    pub optimizer: HashMap<String, Tensor>,
    pub meta: CheckpointMeta,
    pub path: PathBuf,
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> Error + '_ {
    move |e| Error::Io {
        path: path.to_path_buf(),
        source: e,
    }
}

/// The variables of a map as a name → tensor map.
pub fn var_tensors(varmap: &VarMap) -> Result<HashMap<String, Tensor>> {
    Ok(sorted_vars(varmap)?
        .into_iter()
        .map(|(k, v)| (k, v.as_tensor().clone()))
        .collect())
}

/// Writes `bytes` to `path` and flushes them to the disk, so that the rename that publishes
/// the checkpoint never points at data still only in the page cache.
fn write_synced(path: &Path, bytes: &[u8]) -> Result<()> {
    use std::io::Write;
    let mut f = std::fs::File::create(path).map_err(io(path))?;
    f.write_all(bytes).map_err(io(path))?;
    f.sync_all().map_err(io(path))
}

/// fsync of a directory (makes a rename inside it durable); best effort where unsupported.
fn sync_dir(dir: &Path) {
    if let Ok(d) = std::fs::File::open(dir) {
        let _ = d.sync_all();
    }
}

fn serialize(
    tensors: HashMap<String, Tensor>,
    metadata: Option<&HashMap<String, String>>,
) -> Result<Vec<u8>> {
    let mut sorted: Vec<(String, Tensor)> = tensors.into_iter().collect();
    sorted.sort_by(|a, b| a.0.cmp(&b.0));
    safetensors::serialize(sorted, metadata.cloned()).map_err(|e| Error::Checkpoint(e.to_string()))
}

/// Writes a checkpoint under `dir` and points `dir/latest` at it; returns its folder.
/// `metadata` (the provenance) goes into each of its safetensors files, so the checkpoint's
/// `weights.safetensors` can be handed to `diver eval` as it is.
pub fn save(
    dir: &Path,
    weights: &VarMap,
    reference: &VarMap,
    optimizer: &AdamW,
    meta: &CheckpointMeta,
    metadata: Option<&HashMap<String, String>>,
) -> Result<PathBuf> {
    std::fs::create_dir_all(dir).map_err(io(dir))?;
    let name = format!("step-{:08}", meta.step);
    let tmp = dir.join(format!(".{name}.tmp"));
    let out = dir.join(&name);
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp).map_err(io(&tmp))?;
    }
    std::fs::create_dir_all(&tmp).map_err(io(&tmp))?;
    let contents = [
        var_tensors(weights)?,
        var_tensors(reference)?,
        optimizer.state_tensors(),
    ];
    let mut meta = meta.clone();
    meta.files.clear();
    for (file, tensors) in TENSOR_FILES.iter().zip(contents) {
        let bytes = serialize(tensors, metadata)?;
        write_synced(&tmp.join(file), &bytes)?;
        meta.files.push(FileDigest {
            name: (*file).to_string(),
            bytes: bytes.len() as u64,
            crc32: crc32fast::hash(&bytes),
        });
    }
    let json = serde_json::to_vec_pretty(&meta).map_err(|e| Error::Checkpoint(e.to_string()))?;
    write_synced(&tmp.join("state.json"), &json)?;
    sync_dir(&tmp);
    if out.exists() {
        std::fs::remove_dir_all(&out).map_err(io(&out))?;
    }
    std::fs::rename(&tmp, &out).map_err(io(&out))?;
    let latest = dir.join("latest");
    let latest_tmp = dir.join(".latest.tmp");
    write_synced(&latest_tmp, name.as_bytes())?;
    std::fs::rename(&latest_tmp, &latest).map_err(io(&latest))?;
    sync_dir(dir);
    Ok(out)
}

/// Deletes all but the newest `keep` checkpoints under `dir` (never the one `latest` names);
/// `keep = 0` keeps everything. Returns how many were deleted. An online run checkpoints every
/// few seconds (4.6 MB each at the default size), so without this a session grows by ~1.6 GB/h.
pub fn prune(dir: &Path, keep: usize) -> Result<usize> {
    if keep == 0 {
        return Ok(0);
    }
    let latest = std::fs::read_to_string(dir.join("latest")).unwrap_or_default();
    let mut steps: Vec<(u64, PathBuf)> = std::fs::read_dir(dir)
        .map_err(io(dir))?
        .filter_map(|e| e.ok())
        .filter_map(|e| {
            let name = e.file_name().into_string().ok()?;
            let step = name.strip_prefix("step-")?.parse::<u64>().ok()?;
            (name != latest.trim()).then(|| (step, e.path()))
        })
        .collect();
    steps.sort();
    let keep_older = keep.saturating_sub(usize::from(!latest.trim().is_empty()));
    let n_delete = steps.len().saturating_sub(keep_older);
    for (_, path) in &steps[..n_delete] {
        std::fs::remove_dir_all(path).map_err(io(path))?;
    }
    Ok(n_delete)
}

/// Resolves `path` to a checkpoint folder: itself if it holds `state.json`, else the one its
/// `latest` file names.
pub fn resolve(path: &Path) -> Result<PathBuf> {
    if path.join("state.json").is_file() {
        return Ok(path.to_path_buf());
    }
    let latest = path.join("latest");
    let name = std::fs::read_to_string(&latest).map_err(io(&latest))?;
    let dir = path.join(name.trim());
    if dir.join("state.json").is_file() {
        Ok(dir)
    } else {
        Err(Error::Checkpoint(format!(
            "{} names no checkpoint",
            latest.display()
        )))
    }
}

/// Reads the checkpoint at (or latest under) `path`, checking each file against the digest
/// `state.json` recorded for it.
pub fn load(path: &Path) -> Result<Checkpoint> {
    let dir = resolve(path)?;
    let state = dir.join("state.json");
    let bytes = std::fs::read(&state).map_err(io(&state))?;
    let meta: CheckpointMeta = serde_json::from_slice(&bytes)
        .map_err(|e| Error::Checkpoint(format!("{}: {e}", state.display())))?;
    let read = |f: &str| -> Result<HashMap<String, Tensor>> {
        let path = dir.join(f);
        let bytes = std::fs::read(&path).map_err(io(&path))?;
        if let Some(d) = meta.files.iter().find(|d| d.name == f) {
            let crc = crc32fast::hash(&bytes);
            if d.bytes != bytes.len() as u64 || d.crc32 != crc {
                return Err(Error::Checkpoint(format!(
                    "{}: {} bytes with CRC-32 {crc:08x}, state.json recorded {} bytes with {:08x}",
                    path.display(),
                    bytes.len(),
                    d.bytes,
                    d.crc32
                )));
            }
        }
        candle_core::safetensors::load_buffer(&bytes, &Device::Cpu)
            .map_err(|e| Error::Checkpoint(format!("{}: {e}", path.display())))
    };
    Ok(Checkpoint {
        weights: read(TENSOR_FILES[0])?,
        reference: read(TENSOR_FILES[1])?,
        optimizer: read(TENSOR_FILES[2])?,
        meta,
        path: dir,
    })
}

/// Whether `dir` (a checkpoints folder) holds any checkpoint: a `step-*` folder or `latest`.
pub fn has_checkpoints(dir: &Path) -> bool {
    dir.join("latest").is_file() || !candidates(dir).is_empty()
}

/// The checkpoints under `dir`, newest first: the one `latest` names, then every other
/// `step-*` folder by step, highest first. Temporary folders of an unfinished save are ignored.
pub fn candidates(dir: &Path) -> Vec<PathBuf> {
    let latest = std::fs::read_to_string(dir.join("latest")).unwrap_or_default();
    let latest = latest.trim();
    let mut steps: Vec<(u64, PathBuf)> = std::fs::read_dir(dir)
        .into_iter()
        .flatten()
        .filter_map(|e| e.ok())
        .filter_map(|e| {
            let name = e.file_name().into_string().ok()?;
            let step = name.strip_prefix("step-")?.parse::<u64>().ok()?;
            (name != latest && e.path().is_dir()).then(|| (step, e.path()))
        })
        .collect();
    steps.sort_by_key(|s| std::cmp::Reverse(s.0));
    let mut out = Vec::with_capacity(steps.len() + 1);
    if !latest.is_empty() && dir.join(latest).is_dir() {
        out.push(dir.join(latest));
    }
    out.extend(steps.into_iter().map(|(_, p)| p));
    out
}

/// Tries `accept(load(c))` for each checkpoint under `dir`, newest first, until one succeeds;
/// each one that cannot be read (or that `accept` refuses, e.g. another model's shapes) is
/// skipped with a warning naming it. Returns the accepted value, its folder and the skipped
/// folders; an error listing every failure when none is usable.
pub fn load_newest<T>(
    dir: &Path,
    mut accept: impl FnMut(Checkpoint) -> Result<T>,
) -> Result<(T, PathBuf, Vec<PathBuf>)> {
    let mut skipped = Vec::new();
    let mut reasons = Vec::new();
    for c in candidates(dir) {
        match load(&c).and_then(&mut accept) {
            Ok(v) => return Ok((v, c, skipped)),
            Err(e) => {
                tracing::warn!(checkpoint = %c.display(), error = %e, "skipping unreadable checkpoint");
                reasons.push(format!("{}: {e}", c.display()));
                skipped.push(c);
            }
        }
    }
    Err(Error::Checkpoint(if reasons.is_empty() {
        format!("no checkpoint in {}", dir.display())
    } else {
        format!(
            "no readable checkpoint in {} ({})",
            dir.display(),
            reasons.join("; ")
        )
    }))
}

/// Sets every variable of `varmap` from `tensors` (same names and shapes required).
pub fn apply(varmap: &VarMap, tensors: &HashMap<String, Tensor>) -> Result<()> {
    for (name, var) in sorted_vars(varmap)? {
        let t = tensors
            .get(&name)
            .ok_or_else(|| Error::Checkpoint(format!("weights lack {name}")))?;
        if t.dims() != var.dims() {
            return Err(Error::Checkpoint(format!(
                "{name}: shape {:?}, model has {:?}",
                t.dims(),
                var.dims()
            )));
        }
        var.set(&t.to_dtype(var.dtype())?)?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn prune_keeps_the_newest_and_latest() {
        let scratch = tempfile::tempdir().unwrap();
        let dir = scratch.path();
        for step in [10u64, 20, 30, 40, 50, 60] {
            std::fs::create_dir_all(dir.join(format!("step-{step:08}"))).unwrap();
        }
        std::fs::create_dir_all(dir.join(".step-00000070.tmp")).unwrap();
        std::fs::write(dir.join("latest"), "step-00000060").unwrap();
        assert_eq!(prune(dir, 0).unwrap(), 0);
        assert_eq!(prune(dir, 3).unwrap(), 3);
        let mut left: Vec<String> = std::fs::read_dir(dir)
            .unwrap()
            .map(|e| e.unwrap().file_name().into_string().unwrap())
            .collect();
        left.sort();
        assert_eq!(
            left,
            [
                ".step-00000070.tmp",
                "latest",
                "step-00000040",
                "step-00000050",
                "step-00000060"
            ]
        );
        // `latest` survives even when it is not the highest step (a resumed, older run).
        std::fs::write(dir.join("latest"), "step-00000040").unwrap();
        assert_eq!(prune(dir, 1).unwrap(), 2);
        assert!(dir.join("step-00000040").is_dir());
    }
}
