//! Weights: save → load gives identical plans; bad weights are rejected with a reason.

#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is how a test reports

mod common;

use candle_core::Tensor;
use diver_padg::{
    PadgError, SamplerConfig, apply_weights, load_checkpoint, load_weights_from_safetensors,
    save_checkpoint, weights_to_safetensors,
};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use std::collections::HashMap;

fn plan_bits(fx: &common::Fixture) -> Vec<u32> {
    let ctx = fx.context();
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let r = fx
        .model
        .sample(&ctx, &SamplerConfig::default(), &mut rng)
        .unwrap();
    r.modes
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap()
        .iter()
        .map(|v| v.to_bits())
        .collect()
}

#[test]
fn checkpoint_round_trip_gives_identical_plans() {
    let a = common::fixture(6, 1, 21);
    let mut b = common::fixture(6, 1, 22);
    b.batch = a.batch.clone();
    assert_ne!(
        plan_bits(&a),
        plan_bits(&b),
        "different seeds must plan differently"
    );
    let path = std::env::temp_dir().join(format!("padg-ckpt-{}.safetensors", std::process::id()));
    save_checkpoint(&a.varmap, &path).unwrap();
    load_checkpoint(&b.varmap, &path).unwrap();
    let _ = std::fs::remove_file(&path);
    assert_eq!(plan_bits(&a), plan_bits(&b));
}

#[test]
fn bad_weights_are_rejected_with_a_reason() {
    let fx = common::fixture(6, 1, 23);
    let good = weights_to_safetensors(&fx.varmap).unwrap();
    let parsed = load_weights_from_safetensors(&good, &fx.varmap).unwrap();

    let mutate = |f: &dyn Fn(&mut HashMap<String, Tensor>)| {
        let mut m = parsed.clone();
        f(&mut m);
        let sorted: Vec<(String, Tensor)> = m.into_iter().collect();
        let bytes = safetensors::serialize(sorted, None).unwrap();
        load_weights_from_safetensors(&bytes, &fx.varmap)
    };
    let name = {
        let mut k: Vec<_> = parsed.keys().cloned().collect();
        k.sort();
        k[0].clone()
    };
    let reason = |r: Result<_, PadgError>| match r {
        Err(PadgError::Weights(s)) => s,
        other => panic!("expected a weights rejection, got {other:?}"),
    };
    let missing = reason(mutate(&|m| {
        m.remove(&name);
    }));
    assert!(missing.contains("missing"), "{missing}");
    let shape = reason(mutate(&|m| {
        m.insert(
            name.clone(),
            Tensor::zeros(3, candle_core::DType::F32, &candle_core::Device::Cpu).unwrap(),
        );
    }));
    assert!(shape.contains("shape"), "{shape}");
    let nan = reason(mutate(&|m| {
        let t = &m[&name];
        let nan = (t.ones_like().unwrap() * f64::NAN).unwrap();
        m.insert(name.clone(), nan);
    }));
    assert!(nan.contains("non-finite"), "{nan}");
    let extra = reason(mutate(&|m| {
        m.insert(
            "bogus.weight".into(),
            Tensor::zeros(1, candle_core::DType::F32, &candle_core::Device::Cpu).unwrap(),
        );
    }));
    assert!(extra.contains("unknown"), "{extra}");
    assert!(matches!(
        load_weights_from_safetensors(b"garbage", &fx.varmap),
        Err(PadgError::Weights(_))
    ));

    // the live weights were never touched: applying the good set is a no-op on plans
    let before = plan_bits(&fx);
    apply_weights(&fx.varmap, &parsed).unwrap();
    assert_eq!(before, plan_bits(&fx));
}
