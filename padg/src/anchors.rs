//! Trajectory anchors of truncated diffusion (DiffusionDrive, docs/ARCHITECTURE.md §5): k-means centres of
//! expert trajectories, one set per driving command or one global set. Denoising starts from the
//! anchors noised to `trunc_step`, and each mode attends to its own anchor.

use std::path::Path;

use rand::Rng;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::config::TrajNorm;
use crate::error::{PadgError, Result};

/// Anchor sets in ego-frame metres; each set is `[M, T, 2]` row-major.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Anchors {
    modes: usize,
    horizon: usize,
    /// One set (global) or three (left, straight, right).
    sets: Vec<Vec<f32>>,
}

impl Anchors {
    pub fn new(modes: usize, horizon: usize, sets: Vec<Vec<f32>>) -> Result<Self> {
        let a = Self {
            modes,
            horizon,
            sets,
        };
        a.validate()?;
        Ok(a)
    }

    fn validate(&self) -> Result<()> {
        let n = self.modes * self.horizon * 2;
        if self.modes == 0 || self.horizon == 0 {
            return Err(PadgError::Anchors("zero modes or waypoints".into()));
        }
        if self.sets.len() != 1 && self.sets.len() != 3 {
            return Err(PadgError::Anchors(format!(
                "{} sets; need 1 (global) or 3 (per command)",
                self.sets.len()
            )));
        }
        for (i, s) in self.sets.iter().enumerate() {
            if s.len() != n || s.iter().any(|v| !v.is_finite()) {
                return Err(PadgError::Anchors(format!(
                    "set {i} has {} values (need {n} finite)",
                    s.len()
                )));
            }
        }
        Ok(())
    }

    /// Constant-speed, constant-yaw-rate fan: the anchors used when no k-means file exists.
    /// Modes span yaw rates in ±0.35 rad/s (columns) and speeds 3–10 m/s (rows).
    pub fn default_fan(modes: usize, horizon: usize, dt: f32) -> Self {
        let cols = (modes as f32).sqrt().ceil().max(1.0) as usize;
        let rows = modes.div_ceil(cols);
        let lerp = |lo: f32, hi: f32, i: usize, n: usize| {
            if n <= 1 {
                0.5 * (lo + hi)
            } else {
                lo + (hi - lo) * i as f32 / (n - 1) as f32
            }
        };
        let mut set = Vec::with_capacity(modes * horizon * 2);
        for m in 0..modes {
            let yaw_rate = lerp(-0.35, 0.35, m % cols, cols);
            let speed = lerp(3.0, 10.0, m / cols, rows);
            let (mut x, mut y, mut yaw) = (0.0f32, 0.0f32, 0.0f32);
            for _ in 0..horizon {
                // midpoint integration of the unicycle
                let mid = yaw + 0.5 * yaw_rate * dt;
                x += speed * dt * mid.cos();
                y += speed * dt * mid.sin();
                yaw += yaw_rate * dt;
                set.extend_from_slice(&[x, y]);
            }
        }
        Self {
            modes,
            horizon,
            sets: vec![set],
        }
    }

    pub fn modes(&self) -> usize {
        self.modes
    }

    pub fn horizon(&self) -> usize {
        self.horizon
    }

    pub fn per_command(&self) -> bool {
        self.sets.len() == 3
    }

    /// `[M, T, 2]` metres for a driving command (0 left, 1 straight, 2 right).
    pub fn for_command(&self, command: i32) -> &[f32] {
        if self.per_command() {
            &self.sets[command.clamp(0, 2) as usize]
        } else {
            &self.sets[0]
        }
    }

    pub fn save(&self, path: &Path) -> Result<()> {
        let json = serde_json::to_vec_pretty(self)?;
        std::fs::write(path, json).map_err(|source| PadgError::Io {
            path: crate::error::describe_path("writing anchors", path),
            source,
        })
    }

    /// The anchors as the `__metadata__` value stored under [`ANCHORS_METADATA_KEY`] in a
    /// weights file: a checkpoint plans with the anchors it was trained with, without a
    /// separate file to keep next to it (issue #12).
    pub fn to_metadata(&self) -> Result<String> {
        Ok(serde_json::to_string(self)?)
    }

    /// The anchors stored in a safetensors file's metadata; `None` when it has none (a file
    /// from before they were stored), an error when they are there but invalid.
    pub fn from_safetensors(bytes: &[u8]) -> Result<Option<Self>> {
        let (_, meta) = safetensors::SafeTensors::read_metadata(bytes)
            .map_err(|e| PadgError::Weights(format!("not safetensors: {e}")))?;
        let Some(json) = meta
            .metadata()
            .as_ref()
            .and_then(|m| m.get(ANCHORS_METADATA_KEY))
        else {
            return Ok(None);
        };
        let a: Self = serde_json::from_str(json)?;
        a.validate()?;
        Ok(Some(a))
    }

    pub fn load(path: &Path) -> Result<Self> {
        let bytes = std::fs::read(path).map_err(|source| PadgError::Io {
            path: crate::error::describe_path("reading anchors", path),
            source,
        })?;
        let a: Self = serde_json::from_slice(&bytes)?;
        a.validate()?;
        Ok(a)
    }
}

/// `__metadata__` key of a weights file's anchors (JSON of [`Anchors`]).
pub const ANCHORS_METADATA_KEY: &str = "diver.anchors";

/// `diver train anchors`: k-means (k = `modes`) over expert trajectories, each `T·2` values in
/// metres. With `commands` given, one set is clustered per command (0, 1, 2); a command with
/// fewer than `modes` trajectories falls back to the global centres.
pub fn train_anchors(
    trajectories: &[Vec<f32>],
    commands: Option<&[i32]>,
    modes: usize,
    horizon: usize,
    seed: u64,
) -> Result<Anchors> {
    let dim = horizon * 2;
    if let Some(bad) = trajectories.iter().position(|t| t.len() != dim) {
        return Err(PadgError::Anchors(format!(
            "trajectory {bad} has {} values, need {dim}",
            trajectories[bad].len()
        )));
    }
    let global = kmeans(trajectories, modes, 50, seed)?;
    let sets = match commands {
        None => vec![global],
        Some(cmds) => {
            if cmds.len() != trajectories.len() {
                return Err(PadgError::Anchors(format!(
                    "{} commands for {} trajectories",
                    cmds.len(),
                    trajectories.len()
                )));
            }
            (0..3)
                .map(|c| {
                    let subset: Vec<Vec<f32>> = trajectories
                        .iter()
                        .zip(cmds)
                        .filter(|(_, k)| **k == c)
                        .map(|(t, _)| t.clone())
                        .collect();
                    if subset.len() >= modes {
                        kmeans(&subset, modes, 50, seed.wrapping_add(c as u64 + 1))
                    } else {
                        Ok(global.clone())
                    }
                })
                .collect::<Result<_>>()?
        }
    };
    Anchors::new(modes, horizon, sets)
}

fn sq_dist(a: &[f32], b: &[f32]) -> f32 {
    a.iter().zip(b).map(|(x, y)| (x - y) * (x - y)).sum()
}

/// Lloyd's k-means with k-means++ seeding from a seeded ChaCha8Rng; returns `k` centres
/// flattened. Hand-written: a few dozen lines, where linfa would pull ndarray into the model crate.
pub fn kmeans(points: &[Vec<f32>], k: usize, iters: usize, seed: u64) -> Result<Vec<f32>> {
    if points.len() < k || k == 0 {
        return Err(PadgError::Anchors(format!(
            "k-means needs at least k = {k} > 0 points, got {}",
            points.len()
        )));
    }
    let dim = points[0].len();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut centres: Vec<Vec<f32>> = vec![points[rng.random_range(0..points.len())].clone()];
    let mut d2: Vec<f32> = points.iter().map(|p| sq_dist(p, &centres[0])).collect();
    while centres.len() < k {
        let total: f64 = d2.iter().map(|&d| f64::from(d)).sum();
        let next = if total <= 0.0 {
            rng.random_range(0..points.len())
        } else {
            let mut r = rng.random::<f64>() * total;
            d2.iter()
                .position(|&d| {
                    r -= f64::from(d);
                    r <= 0.0
                })
                .unwrap_or(points.len() - 1)
        };
        centres.push(points[next].clone());
        for (d, p) in d2.iter_mut().zip(points) {
            *d = d.min(sq_dist(p, &centres[centres.len() - 1]));
        }
    }
    let mut assign = vec![usize::MAX; points.len()];
    for _ in 0..iters {
        let mut changed = false;
        for (a, p) in assign.iter_mut().zip(points) {
            let best = (0..k)
                .min_by(|&i, &j| sq_dist(p, &centres[i]).total_cmp(&sq_dist(p, &centres[j])))
                .unwrap_or(0);
            changed |= *a != best;
            *a = best;
        }
        if !changed {
            break;
        }
        let mut sums = vec![vec![0.0f64; dim]; k];
        let mut counts = vec![0usize; k];
        for (&a, p) in assign.iter().zip(points) {
            counts[a] += 1;
            for (s, v) in sums[a].iter_mut().zip(p) {
                *s += f64::from(*v);
            }
        }
        for c in 0..k {
            if counts[c] > 0 {
                centres[c] = sums[c]
                    .iter()
                    .map(|s| (s / counts[c] as f64) as f32)
                    .collect();
            }
        }
    }
    Ok(centres.concat())
}

/// Metres → diffusion space `[-1, 1]` for interleaved (x, y) values.
pub fn normalise(metres: &[f32], norm: &TrajNorm) -> Vec<f32> {
    metres
        .chunks_exact(2)
        .flat_map(|p| {
            [
                (p[0] - norm.x_center) / norm.x_scale,
                (p[1] - norm.y_center) / norm.y_scale,
            ]
        })
        .collect()
}

/// Diffusion space → metres for interleaved (x, y) values.
pub fn denormalise(normalised: &[f32], norm: &TrajNorm) -> Vec<f32> {
    normalised
        .chunks_exact(2)
        .flat_map(|p| {
            [
                p[0] * norm.x_scale + norm.x_center,
                p[1] * norm.y_scale + norm.y_center,
            ]
        })
        .collect()
}
