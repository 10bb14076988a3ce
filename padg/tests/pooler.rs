//! TrajPooler geometry: a known ego-frame point projects to the expected pixel and feature
//! location, and bilinear sampling reads the feature there.

#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is how a test reports

use candle_core::{Device, Tensor};
use diver_padg::image_encoder::FeatureLevel;
use diver_padg::synthetic::forward_camera;
use diver_padg::traj_pooler::{bilinear_taps, feature_coord};

#[test]
fn known_point_hits_expected_feature_location() {
    // 96×48 image, f = 48, centre (47.5, 23.5), camera 1.6 m high at x = 0 looking forward
    let cam = forward_camera(0.0, 0.0, 1.6, 96, 48);
    // a ground point 10 m ahead, 2 m to the left
    let [u, v] = cam.project([10.0, 2.0, 0.0]).expect("in front");
    assert!((u - (47.5 - 48.0 * 0.2)).abs() < 1e-4, "u = {u}");
    assert!((v - (23.5 + 48.0 * 0.16)).abs() < 1e-4, "v = {v}");
    assert!(cam.project([-5.0, 0.0, 0.0]).is_none(), "behind the camera");

    // a stride-4 level whose feature at (x, y) of image 1 is (x, y, 1)
    let (h, w) = (12, 24);
    let mut flat = vec![0.0f32; 2 * h * w * 3];
    for y in 0..h {
        for x in 0..w {
            let row = (h + y) * w + x;
            flat[row * 3..row * 3 + 3].copy_from_slice(&[x as f32, y as f32, 1.0]);
        }
    }
    let level = FeatureLevel {
        flat: Tensor::from_vec(flat.clone(), (2 * h * w, 3), &Device::Cpu).unwrap(),
        h,
        w,
        stride: 4,
    };
    let (fx, fy) = (feature_coord(u, 4), feature_coord(v, 4));
    assert!((fx - u / 4.0).abs() < 1e-6 && (fy - v / 4.0).abs() < 1e-6);
    let taps = bilinear_taps(&level, 1, fx, fy).expect("inside");
    let mut sampled = [0.0f32; 3];
    for (row, wt) in taps {
        for c in 0..3 {
            sampled[c] += wt * flat[row as usize * 3 + c];
        }
    }
    assert!(
        (sampled[0] - fx).abs() < 1e-4,
        "x feature {sampled:?} vs {fx}"
    );
    assert!(
        (sampled[1] - fy).abs() < 1e-4,
        "y feature {sampled:?} vs {fy}"
    );
    assert!((sampled[2] - 1.0).abs() < 1e-5);
    assert!(
        bilinear_taps(&level, 0, -3.0, 2.0).is_none(),
        "outside the map"
    );
}

#[test]
fn im2col_conv_matches_candle_conv2d() {
    use candle_core::Module;
    use candle_nn::{Conv2dConfig, VarBuilder, VarMap, conv2d};
    use diver_padg::image_encoder::conv3x3_s2;
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, candle_core::DType::F32, &Device::Cpu);
    let cfg = Conv2dConfig {
        padding: 1,
        stride: 2,
        ..Default::default()
    };
    let conv = conv2d(3, 5, 3, cfg, vb.pp("c")).unwrap();
    for (h, w) in [(8, 12), (7, 9), (48, 96)] {
        let n = 2 * 3 * h * w;
        let x: Vec<f32> = (0..n)
            .map(|i| ((i * 37 % 101) as f32 / 50.0) - 1.0)
            .collect();
        let x = Tensor::from_vec(x, (2, 3, h, w), &Device::Cpu).unwrap();
        let want = conv.forward(&x).unwrap();
        let got = conv3x3_s2(&x, &conv).unwrap();
        assert_eq!(got.dims(), want.dims(), "{h}x{w}");
        let diff = (got - want)
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!(diff < 1e-4, "{h}x{w}: max diff {diff}");
    }
}

#[test]
fn channels_last_conv_matches_candle_conv2d() {
    use candle_core::Module;
    use candle_nn::{Conv2dConfig, VarBuilder, VarMap, conv2d};
    use diver_padg::image_encoder::{conv3x3_s2_nhwc, pointwise_nhwc};
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, candle_core::DType::F32, &Device::Cpu);
    let down = Conv2dConfig {
        padding: 1,
        stride: 2,
        ..Default::default()
    };
    let conv = conv2d(3, 5, 3, down, vb.pp("c")).unwrap();
    let point = conv2d(5, 4, 1, Conv2dConfig::default(), vb.pp("p")).unwrap();
    for (h, w) in [(8, 12), (7, 9), (48, 96)] {
        let n = 2 * 3 * h * w;
        let x: Vec<f32> = (0..n)
            .map(|i| ((i * 37 % 101) as f32 / 50.0) - 1.0)
            .collect();
        let x = Tensor::from_vec(x, (2, 3, h, w), &Device::Cpu).unwrap();
        let want = point.forward(&conv.forward(&x).unwrap()).unwrap(); // [2, 4, Ho, Wo]
        let rows = x
            .permute((0, 2, 3, 1))
            .unwrap()
            .reshape((2 * h * w, 3))
            .unwrap();
        let (y, ho, wo) = conv3x3_s2_nhwc(&rows, 2, h, w, &conv).unwrap();
        let got = pointwise_nhwc(&y, &point).unwrap();
        assert_eq!((ho, wo), (h.div_ceil(2), w.div_ceil(2)));
        let want = want
            .permute((0, 2, 3, 1))
            .unwrap()
            .reshape((2 * ho * wo, 4))
            .unwrap();
        let diff = (got - want)
            .unwrap()
            .abs()
            .unwrap()
            .flatten_all()
            .unwrap()
            .max(0)
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!(diff < 1e-5, "{h}x{w}: max diff {diff}");
    }
}
