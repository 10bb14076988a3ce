//! Reference dropout (`Padg::matching_outputs`): a dropped scene's reference branch is the
//! anchors, the planner's inference path, so its x̂₀ cannot depend on the reference GTs; a kept
//! scene's does.

#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is how a test reports

mod common;

use candle_core::{Device, Tensor};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

fn refs(scale: f32, shift: f32) -> Tensor {
    let v: Vec<f32> = (0..2)
        .flat_map(|_| {
            diver_padg::Anchors::default_fan(6, 6, 0.5)
                .for_command(1)
                .to_vec()
        })
        .map(|v| v * scale + shift)
        .collect();
    Tensor::from_vec(v, (2, 6, 6, 2), &Device::Cpu).unwrap()
}

fn x0(fx: &common::Fixture, refs: &Tensor, dropout: f64) -> Vec<f32> {
    let ctx = fx.context();
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let out = fx
        .model
        .matching_outputs(&ctx, refs, dropout, &mut rng)
        .unwrap();
    out.x0.flatten_all().unwrap().to_vec1::<f32>().unwrap()
}

fn max_diff(a: &[f32], b: &[f32]) -> f32 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

#[test]
fn dropped_references_do_not_reach_the_modes() {
    let fx = common::fixture(6, 2, 3);
    let (a, b) = (refs(1.1, 0.3), refs(0.7, -2.0));
    let kept = max_diff(&x0(&fx, &a, 0.0), &x0(&fx, &b, 0.0));
    // a freshly initialised model is only weakly steered, but it is steered
    assert!(
        kept > 1e-5,
        "the reference branch should steer x0 (max diff {kept})"
    );
    // dropped: the branch sees exactly the anchors, whichever references were given
    let dropped = max_diff(&x0(&fx, &a, 1.0), &x0(&fx, &b, 1.0));
    assert_eq!(dropped, 0.0, "dropped references still steer x0");
}
