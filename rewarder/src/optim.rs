//! AdamW with saveable moments and global-norm gradient clipping.
//!
//! candle's `AdamW` keeps its moments private, so a checkpoint could not resume it; this one
//! exposes them. Parameters are kept sorted by name so that updates, norms and saved state have
//! one order regardless of `VarMap`'s hash order.

use std::collections::HashMap;

use candle_core::backprop::GradStore;
use candle_core::{Tensor, Var};
use candle_nn::VarMap;
use serde::{Deserialize, Serialize};

use crate::{Error, Result};

/// AdamW hyperparameters (decoupled weight decay, Loshchilov & Hutter).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default)]
pub struct AdamWConfig {
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    pub weight_decay: f64,
}

impl Default for AdamWConfig {
    fn default() -> Self {
        Self {
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            weight_decay: 0.01,
        }
    }
}

/// One parameter and its first and second moments.
struct Slot {
    name: String,
    var: Var,
    m: Tensor,
    v: Tensor,
}

/// AdamW over the variables of a `VarMap`.
pub struct AdamW {
    cfg: AdamWConfig,
    slots: Vec<Slot>,
    step: u64,
}

/// All variables of a map, sorted by name.
pub fn sorted_vars(varmap: &VarMap) -> Result<Vec<(String, Var)>> {
    let data = varmap
        .data()
        .lock()
        .map_err(|_| Error::Poisoned("varmap"))?;
    let mut vars: Vec<(String, Var)> = data.iter().map(|(k, v)| (k.clone(), v.clone())).collect();
    vars.sort_by(|a, b| a.0.cmp(&b.0));
    Ok(vars)
}

impl AdamW {
    pub fn new(varmap: &VarMap, cfg: AdamWConfig) -> Result<Self> {
        let slots = sorted_vars(varmap)?
            .into_iter()
            .map(|(name, var)| {
                let m = var.as_tensor().zeros_like()?;
                let v = var.as_tensor().zeros_like()?;
                Ok(Slot { name, var, m, v })
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(Self {
            cfg,
            slots,
            step: 0,
        })
    }

    /// Updates taken so far.
    pub fn step_count(&self) -> u64 {
        self.step
    }

    /// The parameters in update order.
    pub fn vars(&self) -> impl Iterator<Item = &Var> + Clone {
        self.slots.iter().map(|s| &s.var)
    }

    /// One update at learning rate `lr`; parameters without a gradient are left untouched.
    pub fn step(&mut self, grads: &GradStore, lr: f64) -> Result<()> {
        self.step += 1;
        let c = &self.cfg;
        let t = self.step as i32;
        let bias1 = 1.0 - c.beta1.powi(t);
        let bias2 = 1.0 - c.beta2.powi(t);
        for slot in &mut self.slots {
            let Some(g) = grads.get(slot.var.as_tensor()) else {
                continue;
            };
            // A variable's gradient still carries its backward op, which references the forward
            // graph; moments built from it would chain every step's graph to the next (a leak
            // of ~44 MB per update, measured). The moments hold values only.
            let g = g.detach();
            slot.m = ((&slot.m * c.beta1)? + (&g * (1.0 - c.beta1))?)?.detach();
            slot.v = ((&slot.v * c.beta2)? + (g.sqr()? * (1.0 - c.beta2))?)?.detach();
            let m_hat = (&slot.m / bias1)?;
            let v_hat = (&slot.v / bias2)?;
            let update = m_hat.div(&(v_hat.sqrt()? + c.eps)?)?;
            let theta = slot.var.as_tensor();
            let next = ((theta * (1.0 - lr * c.weight_decay))? - (update * lr)?)?;
            slot.var.set(&next)?;
        }
        Ok(())
    }

    /// Moments as named tensors (`m.<param>`, `v.<param>`) for a checkpoint.
    pub fn state_tensors(&self) -> HashMap<String, Tensor> {
        let mut out = HashMap::with_capacity(2 * self.slots.len());
        for s in &self.slots {
            out.insert(format!("m.{}", s.name), s.m.clone());
            out.insert(format!("v.{}", s.name), s.v.clone());
        }
        out
    }

    /// Restores moments and step count saved by [`Self::state_tensors`].
    pub fn load_state(&mut self, state: &HashMap<String, Tensor>, step: u64) -> Result<()> {
        for s in &mut self.slots {
            let get = |k: String| {
                state
                    .get(&k)
                    .cloned()
                    .ok_or_else(|| Error::Checkpoint(format!("optimizer state lacks {k}")))
            };
            let (m, v) = (get(format!("m.{}", s.name))?, get(format!("v.{}", s.name))?);
            if m.dims() != s.var.dims() || v.dims() != s.var.dims() {
                return Err(Error::Checkpoint(format!(
                    "optimizer state of {} has the wrong shape",
                    s.name
                )));
            }
            s.m = m;
            s.v = v;
        }
        self.step = step;
        Ok(())
    }
}

/// Rescales all gradients so that their global ℓ₂ norm is at most `max_norm`; returns the norm
/// before clipping (non-finite norms are returned unclipped so the caller can skip the update).
pub fn clip_grad_norm<'a>(
    grads: &mut GradStore,
    vars: impl Iterator<Item = &'a Var> + Clone,
    max_norm: f64,
) -> Result<f64> {
    let mut sq = 0.0f64;
    for var in vars.clone() {
        if let Some(g) = grads.get(var.as_tensor()) {
            sq += f64::from(
                g.sqr()?
                    .sum_all()?
                    .to_dtype(candle_core::DType::F32)?
                    .to_scalar::<f32>()?,
            );
        }
    }
    let norm = sq.sqrt();
    if norm.is_finite() && norm > max_norm && max_norm > 0.0 {
        let scale = max_norm / (norm + 1e-6);
        for var in vars {
            if let Some(g) = grads.get(var.as_tensor()) {
                let scaled = (g.detach() * scale)?;
                grads.insert(var.as_tensor(), scaled);
            }
        }
    }
    Ok(norm)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};
    use candle_nn::Init;

    #[test]
    fn adamw_first_step_matches_closed_form() {
        let varmap = VarMap::new();
        let x = varmap
            .get((2,), "x", Init::Const(1.0), DType::F32, &Device::Cpu)
            .unwrap();
        let mut opt = AdamW::new(&varmap, AdamWConfig::default()).unwrap();
        // Loss = Σ 3·x → grad 3; first Adam step moves by lr·(m̂/√v̂) = lr·sign(g).
        let loss = (x.affine(3.0, 0.0).unwrap()).sum_all().unwrap();
        let grads = loss.backward().unwrap();
        opt.step(&grads, 0.1).unwrap();
        let got = x.to_vec1::<f32>().unwrap();
        let want = 1.0 * (1.0 - 0.1 * 0.01) - 0.1 * 3.0 / (3.0 + 1e-8);
        assert!((got[0] - want as f32).abs() < 1e-6, "{got:?} vs {want}");
        assert_eq!(opt.step_count(), 1);
    }

    /// The moments must not hold the backward graph: if they did, each step's graph would stay
    /// alive through the next step's moments and memory would grow with every update.
    #[test]
    fn moments_hold_no_graph() {
        let varmap = VarMap::new();
        let x = varmap
            .get((3,), "x", Init::Const(0.5), DType::F32, &Device::Cpu)
            .unwrap();
        let mut opt = AdamW::new(&varmap, AdamWConfig::default()).unwrap();
        for _ in 0..3 {
            let loss = x.sqr().unwrap().exp().unwrap().sum_all().unwrap();
            let mut grads = loss.backward().unwrap();
            assert!(
                grads.get(&x).unwrap().track_op(),
                "candle's grads carry ops"
            );
            clip_grad_norm(&mut grads, opt.vars(), 1e-3).unwrap();
            opt.step(&grads, 0.01).unwrap();
            for (name, t) in opt.state_tensors() {
                assert!(!t.track_op(), "{name} still references a graph");
            }
        }
    }

    #[test]
    fn clipping_bounds_the_global_norm() {
        let varmap = VarMap::new();
        let a = varmap
            .get((1,), "a", Init::Const(0.0), DType::F32, &Device::Cpu)
            .unwrap();
        let b = varmap
            .get((1,), "b", Init::Const(0.0), DType::F32, &Device::Cpu)
            .unwrap();
        let loss = (a.affine(3.0, 0.0).unwrap() + b.affine(4.0, 0.0).unwrap())
            .unwrap()
            .sum_all()
            .unwrap();
        let mut grads = loss.backward().unwrap();
        let opt = AdamW::new(&varmap, AdamWConfig::default()).unwrap();
        let norm = clip_grad_norm(&mut grads, opt.vars(), 1.0).unwrap();
        assert!((norm - 5.0).abs() < 1e-6);
        let ga = grads.get(&a).unwrap().to_vec1::<f32>().unwrap()[0];
        let gb = grads.get(&b).unwrap().to_vec1::<f32>().unwrap()[0];
        assert!((ga - 0.6).abs() < 1e-5 && (gb - 0.8).abs() < 1e-5);
    }
}
