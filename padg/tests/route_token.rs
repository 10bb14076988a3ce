//! The route token: the scene's `route` is the last map token, of its own kind; weights trained
//! before it existed (a map encoder two kinds wide) are recognised and still load.

#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is how a test reports

mod common;

use candle_core::Device;
use diver_padg::synthetic::synthetic_scene;
use diver_padg::{
    Anchors, PadgConfig, SceneBatch, SceneInputs, build_seeded, config_for_weights,
    load_weights_from_safetensors, weights_to_safetensors,
};

fn batch(cfg: &PadgConfig, scene: &SceneInputs) -> SceneBatch {
    let anchors = Anchors::default_fan(cfg.modes, cfg.horizon, cfg.dt);
    SceneBatch::from_inputs(cfg, std::slice::from_ref(scene), &anchors, &Device::Cpu).unwrap()
}

#[test]
fn the_route_is_the_last_map_token_of_the_third_kind() {
    let cfg = common::small_config(6);
    assert!(cfg.route_token, "new models have the route token");
    let sizes = common::small_sizes();
    let scene = synthetic_scene(&cfg, &sizes, 4);
    let b = batch(&cfg, &scene);
    let np = sizes.lanes + sizes.edges + 1;
    let p = cfg.map_points;
    assert_eq!(b.map.dims(), &[1, np, p * 3 + 3]);
    let map = b.map.squeeze(0).unwrap().to_vec2::<f32>().unwrap();
    let valid = b.map_valid.squeeze(0).unwrap().to_vec1::<f32>().unwrap();
    let route = &map[np - 1];
    assert_eq!(valid[np - 1], 1.0);
    assert_eq!(&route[p * 3..], &[0.0, 0.0, 1.0], "kind one-hot: route");
    // Its first point, normalised like every map point: (-5 m, 0) / x_scale.
    let pos = 1.0 / cfg.norm.x_scale;
    assert!((route[0] + 5.0 * pos).abs() < 1e-6 && route[2] == 1.0);
    // Lanes and edges keep their kinds.
    assert_eq!(&map[0][p * 3..], &[1.0, 0.0, 0.0]);
    assert_eq!(&map[sizes.lanes][p * 3..], &[0.0, 1.0, 0.0]);

    // A scene recorded before the route existed: the token is there, masked out.
    let old = SceneInputs {
        route: SceneInputs::no_route(p),
        ..scene.clone()
    };
    let b = batch(&cfg, &old);
    let valid = b.map_valid.squeeze(0).unwrap().to_vec1::<f32>().unwrap();
    assert_eq!(valid[np - 1], 0.0);

    // Without the route token the map memory is the lanes and edges, two kinds wide.
    let two = PadgConfig {
        route_token: false,
        ..cfg.clone()
    };
    assert_eq!(batch(&two, &scene).map.dims(), &[1, np - 1, p * 3 + 2]);

    // A route of the wrong size is refused by name.
    let bad = SceneInputs {
        route: SceneInputs::no_route(p - 1),
        ..scene
    };
    let err = SceneBatch::from_inputs(
        &cfg,
        &[bad],
        &Anchors::default_fan(cfg.modes, cfg.horizon, cfg.dt),
        &Device::Cpu,
    )
    .unwrap_err();
    assert!(err.to_string().contains("route"), "{err}");
}

#[test]
fn weights_say_whether_they_have_the_route_token() {
    let new = common::small_config(6);
    let old = PadgConfig {
        route_token: false,
        ..new.clone()
    };
    for (trained, want) in [(&old, false), (&new, true)] {
        let (vm, _) = build_seeded(trained, 1, &Device::Cpu).unwrap();
        let bytes = weights_to_safetensors(&vm).unwrap();
        for start in [&old, &new] {
            let cfg = config_for_weights(start, &bytes);
            assert_eq!(cfg.route_token, want);
            // ... and the model built from it takes the weights.
            let (vm2, _) = build_seeded(&cfg, 2, &Device::Cpu).unwrap();
            load_weights_from_safetensors(&bytes, &vm2).unwrap();
        }
    }
    // Not safetensors: the config is left as it is.
    assert_eq!(config_for_weights(&new, b"garbage"), new);
    // A checkpoint's config without the field (every config written before it) reads as no
    // route token, the default config as one.
    let mut json = serde_json::to_value(&new).unwrap();
    json.as_object_mut().unwrap().remove("route_token");
    let parsed: PadgConfig = serde_json::from_value(json).unwrap();
    assert!(!parsed.route_token);
}

#[test]
fn the_shipped_checkpoints_load_with_the_config_their_weights_say() {
    let models = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../models");
    for name in ["padg-il.safetensors", "padg-diver.safetensors"] {
        let bytes = std::fs::read(models.join(name)).unwrap();
        let cfg = config_for_weights(&PadgConfig::default(), &bytes);
        let (vm, _) = build_seeded(&cfg, 0, &Device::Cpu).unwrap();
        load_weights_from_safetensors(&bytes, &vm).unwrap_or_else(|e| panic!("{name}: {e}"));
    }
}
