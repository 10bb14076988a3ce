//! The planner process over the bus: plans scene frames, rejects a bad weights message with the
//! old weights still driving, then applies good newer weights.

#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is how a test reports

use std::time::Duration;

use diver_bus::{Bus, BusOptions, Publisher, Subscriber, TensorSpec, TensorsMut, schema, topics};
use diver_padg::synthetic::{SyntheticSizes, synthetic_scene};
use diver_padg::{PadgConfig, SceneInputs, build_seeded, weights_to_safetensors};
use diver_planner::{PlannerArgs, SelectionWeights, planner_from_args, process};

fn options(prefix: &str) -> BusOptions {
    BusOptions {
        prefix: Some(prefix.to_string()),
        ..BusOptions::default()
    }
}

fn publish_scene(publisher: &mut Publisher, s: &SceneInputs, world: u64) {
    let sizes = diver_padg::bus_frames::scene_sizes(s);
    let mut loan = publisher
        .loan(&schema::scene::layout(&sizes).unwrap())
        .unwrap();
    loan.header_mut().frame_id = world;
    diver_padg::bus_frames::fill_scene(&mut loan, s, 6, world).unwrap();
    loan.send().unwrap();
}

fn publish_weights(publisher: &mut Publisher, bytes: &[u8], version: u64) {
    let mut loan = publisher
        .loan(&[TensorSpec::u8(
            schema::weights::SAFETENSORS.name,
            &[bytes.len()],
        )])
        .unwrap();
    loan.header_mut().weights_version = version;
    loan.u8_mut(schema::weights::SAFETENSORS.name)
        .unwrap()
        .copy_from_slice(bytes);
    loan.send().unwrap();
}

/// (weights_version header, plan_info, chosen trajectory) of the next plan.
fn next_plan(sub: &mut Subscriber) -> (u64, Vec<i64>, Vec<f32>) {
    let frame = sub
        .recv_timeout(Duration::from_secs(20))
        .unwrap()
        .expect("a plan within 20 s");
    let info = frame
        .i64(schema::plan::PLAN_INFO.name)
        .unwrap()
        .data
        .to_vec();
    let traj = frame
        .f32(schema::plan::TRAJECTORY.name)
        .unwrap()
        .data
        .to_vec();
    assert_eq!(
        frame.f32(schema::plan::MODES.name).unwrap().shape(),
        &[6, 6, 2]
    );
    assert_eq!(
        frame.f32(schema::plan::SELECTION.name).unwrap().shape(),
        &[6, 5]
    );
    assert_eq!(
        frame.f32(schema::plan::CHAIN.name).unwrap().shape(),
        &[3, 6, 6, 2]
    );
    (frame.header().weights_version, info, traj)
}

#[test]
fn bad_weights_are_rejected_while_planning_continues() {
    let prefix = format!("plnr{}_", std::process::id());
    let bus = Bus::with_options("planner-test", options(&prefix)).unwrap();
    let ready = bus.ready_listener("planner").unwrap();
    let mut scenes = bus.publisher(&topics::SCENE).unwrap();
    let mut weights = bus.publisher(&topics::WEIGHTS).unwrap();
    let mut plans = bus.subscriber(&topics::PLAN).unwrap();

    let thread_prefix = prefix.clone();
    let planner = std::thread::spawn(move || {
        let args = PlannerArgs {
            checkpoint: None,
            anchors: None,
            config: None,
            seed: 0,
            stochastic: false,
            eta: 1.0,
            std_floor: 0.04,
            modes: None,
            steps: 2,
            final_noise: false,
            trunc_step: 8,
            select_model: SelectionWeights::default().model,
            select_collision: SelectionWeights::default().collision,
            select_compliance: SelectionWeights::default().compliance,
            select_comfort: SelectionWeights::default().comfort,
            brake_fallback: "8".into(),
            agent_prediction: diver_planner::AgentPrediction::Braking,
            collision_check_dt: diver_planner::SelectionLimits::default().collision_check_dt,
            collision_margin: diver_planner::SelectionLimits::default().collision_margin,
            collision_margin_below: diver_planner::SelectionLimits::default()
                .collision_margin_below,
            edge_check: diver_planner::EdgeCheck::Always,
            reversing: diver_planner::Reversing::Auto,
            anchor_noise: diver_planner::AnchorNoise::Auto,
            execute: diver_planner::Execute::Sampled,
            max_frames: Some(3),
        };
        let mut p = planner_from_args(&args).unwrap();
        let bus = Bus::with_options("planner", options(&thread_prefix)).unwrap();
        process::serve(&bus, &mut p, args.max_frames).unwrap()
    });
    assert!(
        ready.wait(Duration::from_secs(30)).unwrap(),
        "planner never became ready"
    );

    let cfg = PadgConfig::default();
    let scene = synthetic_scene(&cfg, &SyntheticSizes::default(), 3);
    publish_weights(&mut weights, b"definitely not safetensors", 5);
    publish_scene(&mut scenes, &scene, 0);
    let (v0, info0, traj0) = next_plan(&mut plans);
    assert_eq!(
        (v0, info0[schema::plan::info::WEIGHTS_VERSION]),
        (0, 0),
        "bad weights must not be applied"
    );

    let (other, _) = build_seeded(&cfg, 77, &candle_core::Device::Cpu).unwrap();
    publish_weights(&mut weights, &weights_to_safetensors(&other).unwrap(), 1);
    publish_scene(&mut scenes, &scene, 0);
    let (v1, info1, traj1) = next_plan(&mut plans);
    assert_eq!((v1, info1[schema::plan::info::WEIGHTS_VERSION]), (1, 1));
    assert_ne!(traj1, traj0);

    // older than live: rejected, v1 keeps driving
    let (stale, _) = build_seeded(&cfg, 78, &candle_core::Device::Cpu).unwrap();
    publish_weights(&mut weights, &weights_to_safetensors(&stale).unwrap(), 1);
    publish_scene(&mut scenes, &scene, 0);
    let (v2, info2, _) = next_plan(&mut plans);
    assert_eq!((v2, info2[schema::plan::info::WEIGHTS_VERSION]), (1, 1));
    assert_eq!(info2[schema::plan::info::STOCHASTIC], 0, "deterministic");
    assert_eq!(planner.join().unwrap(), 3);
}
