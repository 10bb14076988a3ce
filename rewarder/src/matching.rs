//! Imitation losses. The paper's matching loss (§"Matching Loss for Diverse Trajectories"):
//! each predicted mode τ̂⁽ᵐ⁾ is assigned a distinct reference GT by the Hungarian algorithm on
//! pairwise ℓ₂ distance, then L_match = (1/M) Σₘ ‖τ̂⁽ᵐ⁾ − τ^{ref(m)}‖²₂. The single-GT baseline
//! (the ablation's first row) regresses only the best mode to the GT with an L1 loss.

use candle_core::{D, DType, Tensor};

use crate::hungarian;
use crate::rewards::diversity::trajectory_distance;
use crate::{Error, Result};

/// A loss and the per-scene choice of targets it was computed with.
#[derive(Debug)]
pub struct ImitationLoss {
    /// Scalar, differentiable w.r.t. the predictions.
    pub loss: Tensor,
    /// `targets[b][m]`: the reference index mode m was matched to (matching), or for the L1
    /// baseline a single entry, the best mode.
    pub targets: Vec<Vec<usize>>,
}

fn dims4(t: &Tensor) -> Result<(usize, usize, usize, usize)> {
    Ok(t.dims4()?)
}

fn points(flat: &[f32]) -> Vec<[f32; 2]> {
    flat.chunks_exact(2).map(|c| [c[0], c[1]]).collect()
}

/// Columns offered to the assignment: all valid references, tiled cyclically up to M when there
/// are fewer references than modes (so every mode is supervised and the references spread evenly).
fn reference_columns(n_valid: usize, modes: usize) -> Vec<usize> {
    (0..n_valid.max(modes)).map(|i| i % n_valid).collect()
}

/// Hungarian matching loss. `pred` [B, M, T, 2], `refs` [B, K, T, 2] with the first
/// `n_valid[b]` references of scene b valid (≥ 1).
pub fn matching_loss(pred: &Tensor, refs: &Tensor, n_valid: &[usize]) -> Result<ImitationLoss> {
    matching_loss_weighted(pred, refs, n_valid, 1.0)
}

/// [`matching_loss`] with each waypoint's squared lateral (y, ego frame) error counted
/// `lateral_weight` times; the assignment stays on plain ℓ₂ in metres. In metres² the
/// longitudinal error of a 3 s plan (1–2 m, speed is uncertain) outweighs a lateral one
/// (0.1–0.5 m, the lane is not) by 10–100×, so the plain loss barely asks for the lateral
/// precision a 2.2 m lane leaves room for (issue #12).
pub fn matching_loss_weighted(
    pred: &Tensor,
    refs: &Tensor,
    n_valid: &[usize],
    lateral_weight: f32,
) -> Result<ImitationLoss> {
    if !(lateral_weight.is_finite() && lateral_weight > 0.0) {
        return Err(Error::Shape(format!(
            "matching: lateral weight {lateral_weight} is not a positive number"
        )));
    }
    let (b, m, t, _) = dims4(pred)?;
    let (rb, k, rt, _) = dims4(refs)?;
    if rb != b || rt != t || n_valid.len() != b {
        return Err(Error::Shape(format!(
            "matching: pred {:?}, refs {:?}, {} valid counts",
            pred.dims(),
            refs.dims(),
            n_valid.len()
        )));
    }
    let pred_host = pred.detach().flatten_all()?.to_vec1::<f32>()?;
    let refs_host = refs.flatten_all()?.to_vec1::<f32>()?;
    let stride = t * 2;
    let mut gather = Vec::with_capacity(b * m);
    let mut targets = Vec::with_capacity(b);
    for bi in 0..b {
        let nv = n_valid[bi];
        if nv == 0 || nv > k {
            return Err(Error::Shape(format!(
                "matching: scene {bi} has {nv} valid references of {k}"
            )));
        }
        let cols = reference_columns(nv, m);
        let mut costs = Vec::with_capacity(m * cols.len());
        for mi in 0..m {
            let p = points(&pred_host[(bi * m + mi) * stride..][..stride]);
            for &ri in &cols {
                let r = points(&refs_host[(bi * k + ri) * stride..][..stride]);
                costs.push(trajectory_distance(&p, &r));
            }
        }
        let assignment = hungarian::assign(&costs, m, cols.len())?;
        let chosen: Vec<usize> = assignment.iter().map(|&c| cols[c]).collect();
        gather.extend(chosen.iter().map(|&ri| (bi * k + ri) as u32));
        targets.push(chosen);
    }
    let idx = Tensor::from_vec(gather, b * m, pred.device())?;
    let target = refs
        .reshape((b * k, stride))?
        .index_select(&idx, 0)?
        .detach();
    let diff = pred.reshape((b * m, stride))?.sub(&target)?;
    let sq = diff.sqr()?;
    let sq = if lateral_weight == 1.0 {
        sq
    } else {
        let w: Vec<f32> = (0..stride)
            .map(|i| if i % 2 == 1 { lateral_weight } else { 1.0 })
            .collect();
        sq.broadcast_mul(&Tensor::from_vec(w, stride, pred.device())?)?
    };
    let loss = sq.sum(D::Minus1)?.mean_all()?;
    Ok(ImitationLoss { loss, targets })
}

/// Order of the references that guides each mode: Hungarian assignment (ℓ₂, metres) of the M
/// anchors `[M, T, 2]` to the `n_valid` references `[K, T, 2]` (tiled when fewer than M).
/// Returns, for each mode, the index of its reference.
pub fn order_references(
    anchors: &[f32],
    refs: &[f32],
    n_valid: usize,
    m: usize,
    t: usize,
) -> Result<Vec<usize>> {
    let per = 2 * t;
    if anchors.len() != m * per || refs.len() < n_valid * per || n_valid == 0 {
        return Err(Error::Shape(format!(
            "order_references: {} anchor values for {m}×{t}, {} reference values for {n_valid}",
            anchors.len(),
            refs.len()
        )));
    }
    let cols = reference_columns(n_valid, m);
    let mut costs = Vec::with_capacity(m * cols.len());
    for mi in 0..m {
        let a = points(&anchors[mi * per..(mi + 1) * per]);
        for &ri in &cols {
            costs.push(trajectory_distance(
                &a,
                &points(&refs[ri * per..(ri + 1) * per]),
            ));
        }
    }
    let assignment = hungarian::assign(&costs, m, cols.len())?;
    Ok(assignment.iter().map(|&c| cols[c]).collect())
}

/// The IL baseline: L1 (mean absolute error per coordinate) of the mode closest to the single GT.
/// `pred` [B, M, T, 2], `gt` [B, T, 2].
pub fn best_mode_l1(pred: &Tensor, gt: &Tensor) -> Result<ImitationLoss> {
    let (b, m, t, c) = dims4(pred)?;
    let per_mode = pred
        .broadcast_sub(&gt.unsqueeze(1)?)?
        .abs()?
        .reshape((b, m, t * c))?
        .mean(D::Minus1)?; // [B, M]
    let best = per_mode.detach().argmin(D::Minus1)?.to_dtype(DType::U32)?; // [B]
    let best_host = best.to_vec1::<u32>()?;
    let loss = per_mode.gather(&best.unsqueeze(1)?, 1)?.mean_all()?;
    Ok(ImitationLoss {
        loss,
        targets: best_host.into_iter().map(|i| vec![i as usize]).collect(),
    })
}

/// Cross-entropy of the mode scores [B, M] (logits) toward one mode per scene.
pub fn score_loss(scores: &Tensor, best: &[usize]) -> Result<Tensor> {
    let idx: Vec<u32> = best.iter().map(|&i| i as u32).collect();
    let target = Tensor::from_vec(idx, best.len(), scores.device())?;
    Ok(candle_nn::loss::cross_entropy(scores, &target)?)
}

/// For each scene the mode nearest (ℓ₂) to the GT: the classification target of the scores.
pub fn nearest_mode(pred: &Tensor, gt: &Tensor) -> Result<Vec<usize>> {
    let (b, m, t, c) = dims4(pred)?;
    let d = pred
        .detach()
        .broadcast_sub(&gt.unsqueeze(1)?)?
        .sqr()?
        .reshape((b, m, t * c))?
        .sum(D::Minus1)?
        .argmin(D::Minus1)?
        .to_dtype(DType::U32)?
        .to_vec1::<u32>()?;
    Ok(d.into_iter().map(|i| i as usize).collect())
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    fn traj(y: f32, t: usize) -> Vec<f32> {
        (0..t).flat_map(|k| [k as f32 + 1.0, y]).collect()
    }

    #[test]
    fn matching_assigns_distinct_references() {
        let dev = Device::Cpu;
        // Modes at y = 0.1, 2.9, 6.2; references at y = 6, 0, 3 (permuted).
        let pred: Vec<f32> = [0.1, 2.9, 6.2].iter().flat_map(|y| traj(*y, 2)).collect();
        let refs: Vec<f32> = [6.0, 0.0, 3.0].iter().flat_map(|y| traj(*y, 2)).collect();
        let pred = Var::from_vec(pred, (1, 3, 2, 2), &dev).unwrap();
        let refs = Tensor::from_vec(refs, (1, 3, 2, 2), &dev).unwrap();
        let out = matching_loss(pred.as_tensor(), &refs, &[3]).unwrap();
        assert_eq!(out.targets, vec![vec![1, 2, 0]]);
        // Squared errors per mode: 2·0.01, 2·0.01, 2·0.04 → mean 0.04.
        let l = out.loss.to_scalar::<f32>().unwrap();
        assert!((l - 0.04).abs() < 1e-5, "{l}");
        let grads = out.loss.backward().unwrap();
        assert!(grads.get(pred.as_tensor()).is_some());
    }

    #[test]
    fn lateral_weight_scales_only_the_lateral_error() {
        let dev = Device::Cpu;
        // One mode 0.5 m to the side of its reference and 2 m short of it at both waypoints.
        let refs = Tensor::from_vec(traj(0.0, 2), (1, 1, 2, 2), &dev).unwrap();
        let pred: Vec<f32> = traj(0.5, 2)
            .chunks(2)
            .flat_map(|p| [p[0] - 2.0, p[1]])
            .collect();
        let pred = Tensor::from_vec(pred, (1, 1, 2, 2), &dev).unwrap();
        let at = |w: f32| {
            matching_loss_weighted(&pred, &refs, &[1], w)
                .unwrap()
                .loss
                .to_scalar::<f32>()
                .unwrap()
        };
        // Per waypoint 2² along + 0.5² across: 2·(4 + 0.25) = 8.5 at w = 1.
        let plain = matching_loss(&pred, &refs, &[1]).unwrap().loss;
        assert!((plain.to_scalar::<f32>().unwrap() - 8.5).abs() < 1e-5);
        assert!((at(1.0) - 8.5).abs() < 1e-5);
        assert!(
            (at(4.0) - 2.0 * (4.0 + 4.0 * 0.25)).abs() < 1e-5,
            "{}",
            at(4.0)
        );
        for bad in [0.0, -1.0, f32::NAN, f32::INFINITY] {
            assert!(
                matching_loss_weighted(&pred, &refs, &[1], bad).is_err(),
                "{bad}"
            );
        }
    }

    #[test]
    fn matching_tiles_few_references() {
        let dev = Device::Cpu;
        // Four modes, two valid references (y = 0 and y = 4) of K = 3.
        let pred: Vec<f32> = [0.0, 0.5, 3.5, 4.0]
            .iter()
            .flat_map(|y| traj(*y, 1))
            .collect();
        let refs: Vec<f32> = [0.0, 4.0, 99.0].iter().flat_map(|y| traj(*y, 1)).collect();
        let pred = Tensor::from_vec(pred, (1, 4, 1, 2), &dev).unwrap();
        let refs = Tensor::from_vec(refs, (1, 3, 1, 2), &dev).unwrap();
        let out = matching_loss(&pred, &refs, &[2]).unwrap();
        assert_eq!(out.targets, vec![vec![0, 0, 1, 1]]);
        assert!((out.loss.to_scalar::<f32>().unwrap() - 0.125).abs() < 1e-6);
        assert!(matching_loss(&pred, &refs, &[0]).is_err());
    }

    #[test]
    fn references_follow_the_anchors() {
        // Anchors at y = 0, 3, -3; references at y = -2.5, 0.2 (two valid of three).
        let anchors: Vec<f32> = [0.0, 3.0, -3.0].iter().flat_map(|y| traj(*y, 2)).collect();
        let refs: Vec<f32> = [-2.5, 0.2, 50.0].iter().flat_map(|y| traj(*y, 2)).collect();
        let order = order_references(&anchors, &refs, 2, 3, 2).unwrap();
        // Columns are [0, 1, 0] (−2.5 tiled). Per-waypoint gaps summed over the three modes:
        // (0→0.2, 3→−2.5, −3→−2.5) costs 0.2 + 5.5 + 0.5 = 6.2, (0→−2.5, 3→0.2, −3→−2.5) costs
        // 2.5 + 2.8 + 0.5 = 5.8: the optimum is the second.
        assert_eq!(order, vec![0, 1, 0]);
        assert!(order_references(&anchors, &refs, 0, 3, 2).is_err());
    }

    #[test]
    fn l1_baseline_uses_best_mode() {
        let dev = Device::Cpu;
        let pred: Vec<f32> = [3.0, 0.5, -2.0].iter().flat_map(|y| traj(*y, 2)).collect();
        let pred = Tensor::from_vec(pred, (1, 3, 2, 2), &dev).unwrap();
        let gt = Tensor::from_vec(traj(0.0, 2), (1, 2, 2), &dev).unwrap();
        let out = best_mode_l1(&pred, &gt).unwrap();
        assert_eq!(out.targets, vec![vec![1]]);
        // |0.5| on the two y coordinates, 0 on x → mean 0.25.
        assert!((out.loss.to_scalar::<f32>().unwrap() - 0.25).abs() < 1e-6);
        assert_eq!(nearest_mode(&pred, &gt).unwrap(), vec![1]);
        let scores = Tensor::from_vec(vec![0.0f32, 0.0, 0.0], (1, 3), &dev).unwrap();
        let ce = score_loss(&scores, &[1])
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!((ce - 3f32.ln()).abs() < 1e-5);
    }
}
