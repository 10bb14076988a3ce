//! diver's PADG against its PyTorch peer on real scenes: perception frames of real CommonRoad
//! maps (one world of recorded NGSIM traffic, one overtaking world) planned with the shipped IL
//! checkpoint; modes, scores, chain and log-probs must agree within 1e-4. Needs
//! `pip install torch` (skipped with a SKIP line without it, unless `DIVER_REQUIRE_TORCH=1`) and
//! `DIVER_DATA`.

#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is how a test reports

use std::path::{Path, PathBuf};
use std::sync::Arc;

use diver_bus::schema::scene;
use diver_padg::{Anchors, HostTensor, PadgConfig, SamplerConfig, SceneInputs};
use diver_perception::scenarios::{Catalog, Family};
use diver_perception::scene::{SceneFrame, SceneSource, SourceConfig, TensorData};
use diver_planner::torch_peer::run_torch_if_installed;
use diver_planner::{Planner, PlannerConfig, SelectionLimits, SelectionWeights};

fn data() -> PathBuf {
    std::env::var_os("DIVER_DATA").map_or_else(
        || PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../shared/data")),
        Into::into,
    )
}

fn f32s(frame: &SceneFrame, name: &str) -> HostTensor<f32> {
    let t = frame.tensor(name).unwrap_or_else(|| panic!("no {name}"));
    match &t.data {
        TensorData::F32(v) => HostTensor::new(v.clone(), &t.shape),
        _ => panic!("{name} is not f32"),
    }
}

/// The model inputs of a frame, as the planner reads them off the bus.
fn inputs(frame: &SceneFrame) -> SceneInputs {
    let mut ego = [0f32; 8];
    ego.copy_from_slice(frame.f32(scene::EGO.name).unwrap());
    let target = frame.f32(scene::TARGET.name).unwrap();
    let info = frame.i32(scene::INFO.name).unwrap();
    let cams = frame.tensor(scene::CAMERAS.name).unwrap();
    let TensorData::U8(rgb) = &cams.data else {
        panic!("cameras are not u8")
    };
    SceneInputs {
        ego,
        command: frame.i32(scene::COMMAND.name).unwrap()[0],
        target: [target[0], target[1]],
        agents: f32s(frame, scene::AGENTS.name),
        agent_hist: f32s(frame, scene::AGENT_HIST.name),
        map_lanes: f32s(frame, scene::MAP_LANES.name),
        route: f32s(frame, scene::ROUTE.name),
        map_edges: f32s(frame, scene::MAP_EDGES.name),
        cameras: HostTensor::new(rgb.clone(), &cams.shape),
        cam_k: f32s(frame, scene::CAM_K.name),
        cam_t: f32s(frame, scene::CAM_T.name),
        gt: f32s(frame, scene::GT.name),
        ref_gts: f32s(frame, scene::REF_GTS.name),
        prev_plan: f32s(frame, scene::PREV_PLAN.name),
        prev_plan_valid: info
            .get(scene::info::PREV_PLAN_VALID)
            .is_some_and(|v| *v != 0),
    }
}

#[test]
fn real_scenes_match_torch() {
    let catalog = Arc::new(Catalog::open(&data()).unwrap_or_else(|e| panic!("{e}")));
    let cfg = SourceConfig {
        worlds: 2,
        seed: 5,
        threads: 1,
        families: vec![Family::Recorded, Family::Overtaking],
        ..SourceConfig::default()
    };
    let mut src = SceneSource::new(cfg, catalog).unwrap_or_else(|e| panic!("{e}"));
    let mut frames = Vec::new();
    for _ in 0..2 {
        let f = src.frames();
        src.apply(&vec![None; f.len()])
            .unwrap_or_else(|e| panic!("{e}"));
        frames.extend(f);
    }
    assert_eq!(frames.len(), 4);

    let ckpt = Path::new(env!("CARGO_MANIFEST_DIR")).join("models/padg-il.safetensors");
    let dir = tempfile::TempDir::new().unwrap();
    for eta in [0.0, 1.0] {
        let model = PadgConfig::default();
        let anchors = Anchors::default_fan(model.modes, model.horizon, model.dt);
        let planner = Planner::new(
            PlannerConfig {
                model,
                sampler: SamplerConfig {
                    eta,
                    ..SamplerConfig::default()
                },
                weights: SelectionWeights::default(),
                limits: SelectionLimits::default(),
                seed: 3,
                forward_only: false,
                drive: diver_planner::Drive::Sampled,
            },
            anchors,
            Some(&ckpt),
        )
        .unwrap();
        let weights = dir.path().join("weights.safetensors");
        planner.write_weights(&weights).unwrap();
        for (i, frame) in frames.iter().enumerate() {
            let scene = inputs(frame);
            let case = planner.peer_case(&[scene], &[77 + i as u64]).unwrap();
            let (case_path, out) = (
                dir.path().join(format!("case{i}.safetensors")),
                dir.path().join(format!("out{i}.safetensors")),
            );
            case.write(&case_path).unwrap();
            let Some(theirs) = run_torch_if_installed(&weights, &case_path, &out, 1)
                .unwrap_or_else(|e| panic!("{e}"))
            else {
                eprintln!("SKIP: torch is missing: pip install torch");
                return;
            };
            let diffs = case.max_abs_diff(&theirs).unwrap();
            eprintln!("frame {i} (world {}), eta {eta}: {diffs:?}", frame.world);
            assert_eq!(diffs.len(), 4);
            for (name, d) in diffs {
                assert!(d <= 1e-4, "frame {i}, eta {eta}: `{name}` differs by {d}");
            }
        }
    }
}
