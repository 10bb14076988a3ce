//! Perception's scene frames are laid out exactly as the bus schema says: every tensor of
//! `diver_bus::schema::scene` in its order, with its dtype and its shape for the configured
//! sizes, so a reader checking against the schema accepts what the producer sends.

#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is how a test reports

use std::path::PathBuf;
use std::sync::Arc;

use diver_bus::DType;
use diver_bus::schema::{Sizes, scene};
use diver_perception::scenarios::{Catalog, Family};
use diver_perception::scene::{SceneSource, SourceConfig, TensorData};

fn data() -> PathBuf {
    std::env::var_os("DIVER_DATA").map_or_else(
        || PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../../shared/data")),
        Into::into,
    )
}

#[test]
fn scene_frames_follow_the_bus_schema() {
    let catalog = Arc::new(Catalog::open(&data()).unwrap_or_else(|e| panic!("{e}")));
    let cfg = SourceConfig {
        worlds: 2,
        seed: 5,
        threads: 1,
        families: vec![Family::CarFollowing, Family::Recorded],
        ..SourceConfig::default()
    };
    let sc = cfg.scene;
    let horizon = cfg.world.horizon;
    let mut src = SceneSource::new(cfg, catalog).unwrap_or_else(|e| panic!("{e}"));
    let frames = src.frames();
    assert_eq!(frames.len(), 2);
    for f in &frames {
        let names: Vec<&str> = f.tensors.iter().map(|t| t.name).collect();
        let want: Vec<&str> = scene::TENSORS.iter().map(|t| t.name).collect();
        assert_eq!(names, want, "tensor order");
        let cams = f.tensor(scene::CAMERAS.name).map(|t| t.shape.clone());
        let cams = cams.unwrap_or_default();
        let refs = f.tensor(scene::REF_GTS.name).map_or(0, |t| t.shape[0]);
        let sizes = scene::SceneSizes {
            agents: sc.na,
            history: sc.h,
            lanes: sc.nl,
            edges: sc.ne,
            points: sc.p,
            cameras: cams[0],
            image_h: cams[1],
            image_w: cams[2],
            waypoints: horizon,
            refs,
        };
        assert!(sizes.size(diver_bus::schema::Size::Cameras).is_some());
        for (t, def) in f.tensors.iter().zip(scene::TENSORS) {
            let dtype = match t.data {
                TensorData::F32(_) => DType::F32,
                TensorData::I32(_) => DType::I32,
                TensorData::U8(_) => DType::U8,
            };
            assert_eq!(dtype, def.dtype, "{}", def.name);
            assert_eq!(t.shape, def.shape(&sizes).unwrap(), "{}", def.name);
        }
        let info = f.i32(scene::INFO.name).unwrap();
        assert_eq!(info[scene::info::WORLD] as usize, f.world);
        // The default road edges are the lane bounds, code 0.
        assert_eq!(f.i32(scene::MAP_EDGE_SET.name).unwrap(), [0]);
        // The route starts under the ego (5 m behind its foot point, within a lane of it) and
        // runs ahead of it, every point valid at the start of an episode.
        let route = f.f32(scene::ROUTE.name).unwrap();
        assert!(route.chunks_exact(3).all(|q| q[2] == 1.0), "{route:?}");
        assert!(route[0].hypot(route[1]) < 8.0, "{route:?}");
        let last = &route[route.len() - 3..];
        assert!(last[0] > 10.0, "the route runs ahead: {route:?}");
    }
}
