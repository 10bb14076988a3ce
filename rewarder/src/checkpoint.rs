//! Checkpoints of the learner: policy weights, the frozen reference policy, AdamW moments, step,
//! weights version and RNG position, so that a resumed run continues bit-identically.
//!
//! Layout: `<dir>/step-<8 digits>/{weights,reference,optimizer}.safetensors + state.json`, and
//! `<dir>/latest` naming the newest. A checkpoint is written to a temporary folder and renamed,
//! so a crash never leaves a half-written one behind `latest`.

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

/// Everything in `state.json`.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct CheckpointMeta {
    pub step: u64,
    pub weights_version: u64,
    pub rng: RngState,
    /// The model configuration the weights belong to (free-form JSON).
    pub model_config: serde_json::Value,
}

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

/// Writes a checkpoint under `dir` and points `dir/latest` at it; returns its folder.
pub fn save(
    dir: &Path,
    weights: &VarMap,
    reference: &VarMap,
    optimizer: &AdamW,
    meta: &CheckpointMeta,
) -> Result<PathBuf> {
    std::fs::create_dir_all(dir).map_err(io(dir))?;
    let name = format!("step-{:08}", meta.step);
    let tmp = dir.join(format!(".{name}.tmp"));
    let out = dir.join(&name);
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp).map_err(io(&tmp))?;
    }
    std::fs::create_dir_all(&tmp).map_err(io(&tmp))?;
    candle_core::safetensors::save(&var_tensors(weights)?, tmp.join("weights.safetensors"))?;
    candle_core::safetensors::save(&var_tensors(reference)?, tmp.join("reference.safetensors"))?;
    candle_core::safetensors::save(
        &optimizer.state_tensors(),
        tmp.join("optimizer.safetensors"),
    )?;
    let json = serde_json::to_vec_pretty(meta).map_err(|e| Error::Checkpoint(e.to_string()))?;
    let state = tmp.join("state.json");
    std::fs::write(&state, json).map_err(io(&state))?;
    if out.exists() {
        std::fs::remove_dir_all(&out).map_err(io(&out))?;
    }
    std::fs::rename(&tmp, &out).map_err(io(&out))?;
    let latest = dir.join("latest");
    let latest_tmp = dir.join(".latest.tmp");
    std::fs::write(&latest_tmp, &name).map_err(io(&latest_tmp))?;
    std::fs::rename(&latest_tmp, &latest).map_err(io(&latest))?;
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

/// Reads the checkpoint at (or latest under) `path`.
pub fn load(path: &Path) -> Result<Checkpoint> {
    let dir = resolve(path)?;
    let read = |f: &str| -> Result<HashMap<String, Tensor>> {
        Ok(candle_core::safetensors::load(dir.join(f), &Device::Cpu)?)
    };
    let state = dir.join("state.json");
    let bytes = std::fs::read(&state).map_err(io(&state))?;
    let meta: CheckpointMeta = serde_json::from_slice(&bytes)
        .map_err(|e| Error::Checkpoint(format!("{}: {e}", state.display())))?;
    Ok(Checkpoint {
        weights: read("weights.safetensors")?,
        reference: read("reference.safetensors")?,
        optimizer: read("optimizer.safetensors")?,
        meta,
        path: dir,
    })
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
