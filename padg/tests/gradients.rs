//! Every parameter must receive a non-zero gradient from the training losses (guards against
//! candle's fused ops that silently drop gradients, docs/ARCHITECTURE.md §4).

#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is how a test reports

mod common;

use candle_core::{D, Tensor};
use diver_padg::SamplerConfig;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

#[test]
fn every_parameter_gets_a_nonzero_gradient() {
    let fx = common::fixture(6, 2, 3);
    let ctx = fx.context();
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let refs: Vec<f32> = (0..2)
        .flat_map(|_| {
            diver_padg::Anchors::default_fan(6, 6, 0.5)
                .for_command(1)
                .to_vec()
        })
        .map(|v| v * 1.1 + 0.3)
        .collect();
    let refs = Tensor::from_vec(refs, (2, 6, 6, 2), &candle_core::Device::Cpu).unwrap();
    let out = fx
        .model
        .matching_outputs(&ctx, &refs, 0.0, &mut rng)
        .unwrap();
    // matching loss (index-matched here) + score cross-entropy towards mode 0
    let matching = (&out.x0 - &refs)
        .unwrap()
        .sqr()
        .unwrap()
        .mean_all()
        .unwrap();
    let log_softmax = candle_nn::ops::log_softmax(&out.scores, D::Minus1).unwrap();
    let score_loss = log_softmax
        .narrow(1, 0, 1)
        .unwrap()
        .mean_all()
        .unwrap()
        .neg()
        .unwrap();
    // GRPO path: log-prob of a stochastic chain recomputed under the weights
    let sampler = SamplerConfig {
        eta: 1.0,
        ..SamplerConfig::default()
    };
    let rollout = fx.model.sample(&ctx, &sampler, &mut rng).unwrap();
    let lp = fx
        .model
        .chain_log_prob(&ctx, &rollout.chain.detach(), &rollout.timesteps, &sampler)
        .unwrap()
        .mean_all()
        .unwrap();
    let loss = ((matching + score_loss).unwrap() - (lp * 1e-3).unwrap()).unwrap();
    let grads = loss.backward().unwrap();

    let data = fx.varmap.data().lock().unwrap();
    let mut names: Vec<_> = data.keys().cloned().collect();
    names.sort();
    assert!(names.len() > 50, "only {} variables", names.len());
    let mut missing = Vec::new();
    for name in &names {
        // The score logits enter only through a softmax over the modes, which a shift common
        // to every mode leaves unchanged: the output bias's gradient is zero analytically
        // (Σ_m (onehot_m − softmax_m) = 0), and only rounding made it non-zero.
        if name == "heads.score_head.fc2.bias" {
            continue;
        }
        let var = &data[name];
        match grads.get(var.as_tensor()) {
            Some(g) => {
                let mag = g
                    .abs()
                    .unwrap()
                    .sum_all()
                    .unwrap()
                    .to_scalar::<f32>()
                    .unwrap();
                if mag.is_nan() || mag <= 0.0 {
                    missing.push(format!("{name} (zero)"));
                }
            }
            None => missing.push(format!("{name} (none)")),
        }
    }
    assert!(missing.is_empty(), "no gradient for: {missing:?}");
}
