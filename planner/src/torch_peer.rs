//! Glue to the PyTorch peer of PADG (`planner/peer/padg_torch.py`, issue 14): writes a "case"
//! (the model-ready scene tensors, cameras, the sampler's noise and settings) that both peers
//! run, reads the peer's outputs back, and runs the peer's benchmark.
//!
//! The case carries the noise itself rather than a seed, so the Python side needs no copy of
//! ChaCha8 and any divergence is the network's or the sampler's, not the RNG's.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::Command;

use candle_core::{Device, Tensor};
use diver_padg::sampler::gaussian_noise;
use diver_padg::{SceneBatch, SceneInputs, weights_to_safetensors};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use thiserror::Error;

use crate::planner::Planner;

#[derive(Debug, Error)]
pub enum PeerError {
    #[error(transparent)]
    Padg(#[from] diver_padg::PadgError),
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
    #[error("{what}: {source}")]
    Io {
        what: String,
        source: std::io::Error,
    },
    #[error("safetensors: {0}")]
    Safetensors(String),
    #[error("the PyTorch peer needs PyTorch in `{python}`: pip install torch ({detail})")]
    TorchMissing { python: String, detail: String },
    #[error("the PyTorch peer failed ({status}): {stderr}")]
    PeerFailed { status: String, stderr: String },
    #[error("{0}")]
    Output(String),
}

/// Where the peer script is: `DIVER_TORCH_PEER`, else next to this crate's sources.
pub fn peer_script() -> PathBuf {
    std::env::var_os("DIVER_TORCH_PEER").map_or_else(
        || Path::new(env!("CARGO_MANIFEST_DIR")).join("peer/padg_torch.py"),
        PathBuf::from,
    )
}

/// The interpreter: `DIVER_PYTHON`, else `python3`.
pub fn python() -> String {
    std::env::var("DIVER_PYTHON").unwrap_or_else(|_| "python3".to_string())
}

/// One case: the tensors both peers read, and diver's own outputs on it.
pub struct PeerCase {
    /// Case tensors by name (inputs + noise); see `padg_torch.py`.
    pub inputs: HashMap<String, Tensor>,
    pub metadata: HashMap<String, String>,
    /// diver's `modes [B,M,T,2]`, `scores [B,M]`, `chain [S+1,B,M,T,2]`, `log_probs [S,B,M]`
    pub outputs: HashMap<String, Tensor>,
}

impl Planner {
    /// Builds the case of `scenes` planned with `seeds` (the noise `plan_batch` draws) and runs
    /// diver's sampler on it.
    pub fn peer_case(&self, scenes: &[SceneInputs], seeds: &[u64]) -> Result<PeerCase, PeerError> {
        let cfg = self.config();
        let device = Device::Cpu;
        let batch = SceneBatch::from_inputs(&cfg.model, scenes, self.anchors(), &device)?;
        let mut inputs = HashMap::new();
        for (name, t) in [
            ("x_ego", &batch.ego),
            ("x_agents", &batch.agents),
            ("x_agent_valid", &batch.agent_valid),
            ("x_map", &batch.map),
            ("x_map_valid", &batch.map_valid),
            ("x_images", &batch.images),
            ("x_anchors", &batch.anchors),
        ] {
            inputs.insert(name.to_string(), t.contiguous()?);
        }
        let n_img = batch.cameras.len();
        let k: Vec<f32> = batch.cameras.iter().flat_map(|c| c.k).collect();
        let t: Vec<f32> = batch.cameras.iter().flat_map(|c| c.t).collect();
        inputs.insert("x_cam_k".into(), Tensor::from_vec(k, (n_img, 9), &device)?);
        inputs.insert("x_cam_t".into(), Tensor::from_vec(t, (n_img, 16), &device)?);
        // the draws of `sample_per_scene`: ε of x_T, then ξ of each stochastic step
        let mut rngs: Vec<ChaCha8Rng> = seeds
            .iter()
            .map(|&s| ChaCha8Rng::seed_from_u64(s))
            .collect();
        let per_scene = batch.anchors.dims()[1..].to_vec();
        let draws = if cfg.sampler.stochastic() {
            1 + cfg.sampler.steps
        } else {
            1
        };
        for i in 0..draws {
            let parts = rngs
                .iter_mut()
                .map(|rng| gaussian_noise(rng, &per_scene, &device))
                .collect::<candle_core::Result<Vec<_>>>()?;
            inputs.insert(format!("noise{i}"), Tensor::stack(&parts, 0)?);
        }
        let m = &cfg.model;
        let s = &cfg.sampler;
        let n = &m.norm;
        let metadata: HashMap<String, String> = [
            ("d_model", m.d_model.to_string()),
            ("n_heads", m.n_heads.to_string()),
            ("horizon", m.horizon.to_string()),
            ("pe_freqs", m.pe_freqs.to_string()),
            ("n_decoder_layers", m.n_decoder_layers.to_string()),
            ("n_traj_encoder_layers", m.n_traj_encoder_layers.to_string()),
            (
                "pooler_heights",
                serde_json::to_string(&m.pooler_heights).unwrap_or_default(),
            ),
            (
                "norm",
                format!(
                    "[{}, {}, {}, {}]",
                    n.x_center, n.x_scale, n.y_center, n.y_scale
                ),
            ),
            ("train_steps", m.diffusion.train_steps.to_string()),
            ("beta_start", m.diffusion.beta_start.to_string()),
            ("beta_end", m.diffusion.beta_end.to_string()),
            ("trunc_step", s.trunc_step.to_string()),
            ("steps", s.steps.to_string()),
            ("eta", s.eta.to_string()),
            ("std_floor", s.std_floor.to_string()),
            ("final_mean", s.final_mean.to_string()),
            ("anchor_noise", s.anchor_noise.to_string()),
        ]
        .into_iter()
        .map(|(k, v)| (k.to_string(), v))
        .collect();

        let ctx = self.model().encode_scene(&batch)?;
        let mut rngs: Vec<ChaCha8Rng> = seeds
            .iter()
            .map(|&s| ChaCha8Rng::seed_from_u64(s))
            .collect();
        let rollout = self.model().sample_per_scene(&ctx, s, &mut rngs)?;
        let outputs = [
            ("y_modes", rollout.modes),
            ("y_scores", rollout.scores),
            ("y_chain", rollout.chain),
            ("y_log_probs", rollout.log_probs),
        ]
        .into_iter()
        .map(|(k, v)| (k.to_string(), v))
        .collect();
        Ok(PeerCase {
            inputs,
            metadata,
            outputs,
        })
    }

    /// Writes the live weights as safetensors (what the peer loads).
    pub fn write_weights(&self, path: &Path) -> Result<(), PeerError> {
        let bytes = weights_to_safetensors(self.varmap())?;
        std::fs::write(path, bytes).map_err(|source| PeerError::Io {
            what: format!("writing {}", path.display()),
            source,
        })
    }
}

impl PeerCase {
    pub fn write(&self, path: &Path) -> Result<(), PeerError> {
        let mut tensors: Vec<(&String, &Tensor)> = self.inputs.iter().collect();
        tensors.sort_by(|a, b| a.0.cmp(b.0));
        let bytes = safetensors::serialize(tensors, Some(self.metadata.clone()))
            .map_err(|e| PeerError::Safetensors(e.to_string()))?;
        std::fs::write(path, bytes).map_err(|source| PeerError::Io {
            what: format!("writing {}", path.display()),
            source,
        })
    }

    /// Largest |diver − torch| per output tensor (shapes must agree).
    pub fn max_abs_diff(
        &self,
        peer: &HashMap<String, Tensor>,
    ) -> Result<Vec<(String, f32)>, PeerError> {
        let mut keys: Vec<&String> = self.outputs.keys().collect();
        keys.sort();
        keys.into_iter()
            .map(|k| {
                let ours = &self.outputs[k];
                let theirs = peer
                    .get(k)
                    .ok_or_else(|| PeerError::Output(format!("peer output lacks `{k}`")))?;
                if ours.dims() != theirs.dims() {
                    return Err(PeerError::Output(format!(
                        "`{k}`: diver {:?}, torch {:?}",
                        ours.dims(),
                        theirs.dims()
                    )));
                }
                let d = (ours - theirs)?
                    .abs()?
                    .flatten_all()?
                    .max(0)?
                    .to_scalar::<f32>()?;
                Ok((k.clone(), d))
            })
            .collect()
    }
}

/// Runs the peer command `args` and returns its stdout; a missing torch (exit 3, or an import
/// error) is [`PeerError::TorchMissing`].
fn run_peer(args: &[&std::ffi::OsStr]) -> Result<String, PeerError> {
    let py = python();
    let out = Command::new(&py)
        .arg(peer_script())
        .args(args)
        .output()
        .map_err(|source| PeerError::Io {
            what: format!("starting `{py}`"),
            source,
        })?;
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    if out.status.code() == Some(3) || stderr.contains("No module named 'torch'") {
        return Err(PeerError::TorchMissing {
            python: py,
            detail: stderr.trim().to_string(),
        });
    }
    if !out.status.success() {
        return Err(PeerError::PeerFailed {
            status: out.status.to_string(),
            stderr,
        });
    }
    Ok(String::from_utf8_lossy(&out.stdout).into_owned())
}

/// Runs the peer's sampler on `case` with `weights`; returns its outputs.
/// [`run_torch`] for tests: `Ok(None)` when torch is missing, so the test can skip (PyPI's only
/// Linux torch is the ≈ 4 GB CUDA build, which CI does not install), unless
/// `DIVER_REQUIRE_TORCH` is set, which makes a missing torch the error it is.
pub fn run_torch_if_installed(
    weights: &Path,
    case: &Path,
    out: &Path,
    threads: usize,
) -> Result<Option<HashMap<String, Tensor>>, PeerError> {
    match run_torch(weights, case, out, threads) {
        Ok(t) => Ok(Some(t)),
        Err(PeerError::TorchMissing { python, detail })
            if std::env::var_os("DIVER_REQUIRE_TORCH").is_none() =>
        {
            tracing::warn!(%python, %detail, "torch is missing");
            Ok(None)
        }
        Err(e) => Err(e),
    }
}

pub fn run_torch(
    weights: &Path,
    case: &Path,
    out: &Path,
    threads: usize,
) -> Result<HashMap<String, Tensor>, PeerError> {
    let threads = threads.to_string();
    run_peer(&[
        "run".as_ref(),
        weights.as_os_str(),
        case.as_os_str(),
        out.as_os_str(),
        "--threads".as_ref(),
        threads.as_ref(),
    ])?;
    candle_core::safetensors::load(out, &Device::Cpu).map_err(PeerError::from)
}

/// The peer's timing: p50 of batch-1 plans and batch-8 plans/s.
#[derive(Debug, Clone, serde::Deserialize)]
pub struct TorchBench {
    pub torch_plan_ms_p50: f64,
    pub torch_batch8_plans_per_s: f64,
    pub torch_version: String,
}

/// Runs the peer's benchmark on a batch-1 and a batch-8 case with `threads` threads.
pub fn bench_torch(
    weights: &Path,
    case1: &Path,
    case8: &Path,
    threads: usize,
    iters: usize,
    batch_iters: usize,
) -> Result<TorchBench, PeerError> {
    let (threads, iters, batch_iters) = (
        threads.to_string(),
        iters.to_string(),
        batch_iters.to_string(),
    );
    let stdout = run_peer(&[
        "bench".as_ref(),
        weights.as_os_str(),
        case1.as_os_str(),
        case8.as_os_str(),
        "--threads".as_ref(),
        threads.as_ref(),
        "--iters".as_ref(),
        iters.as_ref(),
        "--batch-iters".as_ref(),
        batch_iters.as_ref(),
    ])?;
    serde_json::from_str(stdout.trim()).map_err(|e| PeerError::Output(format!("{e}: {stdout}")))
}
