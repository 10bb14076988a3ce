//! Weights: seeded initialisation, safetensors bytes for the `weights` topic and checkpoints,
//! and validation of incoming weights before they replace the live ones.
//!
//! candle's default initialisers draw from an unseedable RNG (docs/ARCHITECTURE.md §4), so [`Padg::init_seeded`]
//! overwrites every variable, in sorted name order, from a ChaCha8Rng.

use std::collections::HashMap;
use std::path::Path;

use candle_core::{DType, Device, Tensor};
use candle_nn::VarMap;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

use crate::config::PadgConfig;
use crate::error::{PadgError, Result};
use crate::model::Padg;

/// `(name, Var)` of a VarMap sorted by name (VarMap iterates in hash order).
fn sorted_vars(varmap: &VarMap) -> Vec<(String, candle_core::Var)> {
    let data = varmap.data().lock();
    let mut vars: Vec<_> = match data {
        Ok(map) => map.iter().map(|(k, v)| (k.clone(), v.clone())).collect(),
        Err(poisoned) => poisoned
            .into_inner()
            .iter()
            .map(|(k, v)| (k.clone(), v.clone()))
            .collect(),
    };
    vars.sort_by(|a, b| a.0.cmp(&b.0));
    vars
}

/// Initial values of one variable, by its role (read from its name and shape):
/// LayerNorm gain 1 / shift 0, biases 0, tokens and embeddings N(0, 0.02²), weights
/// PyTorch-style U(±1/√fan_in); the last layer of the regression head ×0.1 so the seeded-init
/// model starts close to "keep the anchor".
fn init_values(name: &str, shape: &[usize], rng: &mut ChaCha8Rng) -> Vec<f32> {
    let n: usize = shape.iter().product();
    if name.ends_with(".gamma") {
        return vec![1.0; n];
    }
    if name.ends_with(".beta") || name.ends_with(".bias") {
        return vec![0.0; n];
    }
    if name.ends_with("null_token") || name.ends_with("step_embed") {
        return (0..n)
            .map(|_| 0.02 * rng.sample::<f32, _>(StandardNormal))
            .collect();
    }
    let fan_in: usize = shape.iter().skip(1).product::<usize>().max(1);
    let mut bound = 1.0 / (fan_in as f32).sqrt();
    if name.contains("regression_head.fc2") {
        bound *= 0.1;
    }
    (0..n).map(|_| rng.random_range(-bound..bound)).collect()
}

impl Padg {
    /// Re-initialises every variable of `varmap` from `ChaCha8Rng::seed_from_u64(seed)`.
    pub fn init_seeded(varmap: &VarMap, seed: u64) -> Result<()> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        for (name, var) in sorted_vars(varmap) {
            let shape = var.dims().to_vec();
            let values = init_values(&name, &shape, &mut rng);
            var.set(&Tensor::from_vec(values, shape.as_slice(), var.device())?)?;
        }
        Ok(())
    }
}

/// All variables as safetensors bytes (the `weights` payload and the checkpoint format).
pub fn weights_to_safetensors(varmap: &VarMap) -> Result<Vec<u8>> {
    weights_to_safetensors_with(varmap, None)
}

/// As [`weights_to_safetensors`], with `__metadata__` entries (a file's provenance; readers
/// that only load tensors ignore them).
pub fn weights_to_safetensors_with(
    varmap: &VarMap,
    metadata: Option<HashMap<String, String>>,
) -> Result<Vec<u8>> {
    let tensors: Vec<(String, Tensor)> = sorted_vars(varmap)
        .into_iter()
        .map(|(k, v)| (k, v.as_tensor().clone()))
        .collect();
    safetensors::serialize(tensors, metadata).map_err(|e| PadgError::Weights(e.to_string()))
}

/// Parses safetensors bytes and checks them against the live variables: exactly the same names,
/// the same shapes, f32, all values finite. Nothing is applied; see [`apply_weights`].
pub fn load_weights_from_safetensors(
    bytes: &[u8],
    expected: &VarMap,
) -> Result<HashMap<String, Tensor>> {
    let loaded = candle_core::safetensors::load_buffer(bytes, &Device::Cpu)
        .map_err(|e| PadgError::Weights(format!("not safetensors: {e}")))?;
    let vars = sorted_vars(expected);
    if let Some(extra) = loaded.keys().find(|k| !vars.iter().any(|(n, _)| n == *k)) {
        return Err(PadgError::Weights(format!("unknown tensor `{extra}`")));
    }
    for (name, var) in &vars {
        let t = loaded
            .get(name)
            .ok_or_else(|| PadgError::Weights(format!("missing tensor `{name}`")))?;
        if t.dims() != var.dims() {
            return Err(PadgError::Weights(format!(
                "`{name}` has shape {:?}, expected {:?}",
                t.dims(),
                var.dims()
            )));
        }
        if t.dtype() != DType::F32 {
            return Err(PadgError::Weights(format!(
                "`{name}` is {:?}, expected f32",
                t.dtype()
            )));
        }
        let values = t.flatten_all()?.to_vec1::<f32>()?;
        if let Some(i) = values.iter().position(|v| !v.is_finite()) {
            return Err(PadgError::Weights(format!(
                "`{name}` has a non-finite value at {i}"
            )));
        }
    }
    Ok(loaded)
}

/// The map encoder's first layer: its input width says how many kinds of map token the
/// weights were trained with (see [`PadgConfig::route_token`]).
const MAP_INPUT_WEIGHT: &str = "map_encoder.mlp.fc1.weight";

/// `cfg` with the architecture switches that checkpoints do not record set the way `bytes`
/// were trained: weights from before the scene's `route` existed have a map encoder two kinds
/// wide and load as `route_token = false`, so every shipped and recorded checkpoint keeps
/// working. Bytes that are not safetensors, or whose width matches neither, leave `cfg` as it
/// is (loading them then fails with the shape that differs).
/// The road-edge set a checkpoint was trained on (its `diver.map_edges` metadata, written by
/// `diver train il --cache` and the learners); `None` when the file does not say (every file
/// from before the option, all trained on `lane-bounds`).
pub fn trained_map_edges(bytes: &[u8]) -> Option<String> {
    let (_, meta) = safetensors::SafeTensors::read_metadata(bytes).ok()?;
    meta.metadata().as_ref()?.get("diver.map_edges").cloned()
}

pub fn config_for_weights(cfg: &PadgConfig, bytes: &[u8]) -> PadgConfig {
    let mut out = cfg.clone();
    let width = safetensors::SafeTensors::deserialize(bytes)
        .ok()
        .and_then(|st| st.tensor(MAP_INPUT_WEIGHT).ok().map(|t| t.shape().to_vec()))
        .and_then(|shape| shape.get(1).copied());
    for route_token in [false, true] {
        let c = PadgConfig {
            route_token,
            ..cfg.clone()
        };
        if width == Some(c.map_input_dim()) {
            out.route_token = route_token;
        }
    }
    out
}

/// Overwrites the live variables with validated weights (from [`load_weights_from_safetensors`]).
pub fn apply_weights(varmap: &VarMap, weights: &HashMap<String, Tensor>) -> Result<()> {
    for (name, var) in sorted_vars(varmap) {
        let t = weights
            .get(&name)
            .ok_or_else(|| PadgError::Weights(format!("missing tensor `{name}`")))?;
        var.set(&t.to_device(var.device())?)?;
    }
    Ok(())
}

pub fn save_checkpoint(varmap: &VarMap, path: &Path) -> Result<()> {
    let bytes = weights_to_safetensors(varmap)?;
    std::fs::write(path, bytes).map_err(|source| PadgError::Io {
        path: crate::error::describe_path("writing", path),
        source,
    })
}

/// The bytes of a checkpoint file (an error that names it).
pub fn read_checkpoint(path: &Path) -> Result<Vec<u8>> {
    std::fs::read(path).map_err(|source| PadgError::Io {
        path: crate::error::describe_path("reading checkpoint", path),
        source,
    })
}

/// Validates and applies a checkpoint file.
pub fn load_checkpoint(varmap: &VarMap, path: &Path) -> Result<()> {
    let bytes = read_checkpoint(path)?;
    let weights = load_weights_from_safetensors(&bytes, varmap)?;
    apply_weights(varmap, &weights)
}
