//! `diver perception` publishes scene frames another node reads, and in planner mode advances
//! only on plans answering its frames (lockstep).

#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is how a test reports

use std::time::Duration;

use diver_bus::{Bus, TensorSpec, TensorsMut, schema, topics};
use diver_perception::scene::Driver;
use diver_perception::{PerceptionArgs, run};

fn args(driver: Driver, max_frames: u64) -> PerceptionArgs {
    PerceptionArgs {
        data: std::env::var_os("DIVER_DATA")
            .map(Into::into)
            .or_else(|| Some(concat!(env!("CARGO_MANIFEST_DIR"), "/../../shared/data").into())),
        worlds: 2,
        driver,
        scenario: "car_following,recorded".into(),
        seed: 3,
        split: None,
        splits: None,
        plan_timeout_ms: 5000,
        // This test answers every scene once; re-sending is tested in `resend.rs`.
        resend_timeout_ms: 0,
        plan_give_up_s: 0.0,
        max_frames: Some(max_frames),
        max_episodes: None,
        duration: Some(120.0),
        rate: None,
        learner_paced: false,
        learner_quiet_s: 2.0,
        threads: 2,
        plan_dt: 0.5,
        horizon: 6,
        episode_timeout: 30.0,
        render_dir: None,
        perturb: 0.0,
        no_agent_future: false,
        coast_frames: diver_perception::sensors::DetectionModel::default().max_coast,
        map_edges: Default::default(),
    }
}

#[test]
fn frames_reach_a_reader_and_plans_drive_the_worlds() {
    // SAFETY: set before any thread of this test binary starts.
    unsafe {
        std::env::set_var(
            diver_bus::PREFIX_ENV,
            format!("diver_perc_test_{}", std::process::id()),
        )
    };
    let bus = Bus::new("test_planner").unwrap_or_else(|e| panic!("{e}"));
    let mut scenes = bus
        .subscriber(&topics::SCENE)
        .unwrap_or_else(|e| panic!("{e}"));
    let mut plans = bus
        .publisher(&topics::PLAN)
        .unwrap_or_else(|e| panic!("{e}"));
    let node = std::thread::spawn(|| run(args(Driver::Planner, 6)).map_err(|e| format!("{e:#}")));
    let mut got = 0;
    let mut worlds = std::collections::HashSet::new();
    while got < 6 {
        let Some(frame) = scenes
            .recv_timeout(Duration::from_secs(60))
            .unwrap_or_else(|e| panic!("{e}"))
        else {
            panic!("no scene frame within 60 s (got {got})");
        };
        let gt = frame
            .f32(schema::scene::GT.name)
            .unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(gt.shape(), &[6, 2]);
        let cams = frame
            .u8(schema::scene::CAMERAS.name)
            .unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(cams.shape()[0], 3);
        assert_eq!(
            frame
                .f32(schema::scene::REF_GTS.name)
                .unwrap_or_else(|e| panic!("{e}"))
                .shape(),
            &[6, 6, 2]
        );
        assert_eq!(
            frame
                .f32(schema::scene::CAM_T.name)
                .unwrap_or_else(|e| panic!("{e}"))
                .shape(),
            &[3, 4, 4]
        );
        let info = frame
            .i32(schema::scene::INFO.name)
            .unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(
            info.data[schema::scene::info::WORLD] as u64,
            frame.header().frame_id
        );
        worlds.insert(frame.header().frame_id);
        // Answer with the GT as the chosen trajectory.
        let traj: Vec<f32> = gt.data.to_vec();
        let (seq, world) = (frame.header().sequence, frame.header().frame_id);
        drop(frame);
        let mut loan = plans
            .loan(&[TensorSpec::f32(schema::plan::TRAJECTORY.name, &[6, 2])])
            .unwrap_or_else(|e| panic!("{e}"));
        loan.header_mut().reply_to = seq;
        loan.header_mut().frame_id = world;
        loan.f32_mut(schema::plan::TRAJECTORY.name)
            .unwrap_or_else(|e| panic!("{e}"))
            .copy_from_slice(&traj);
        loan.send().unwrap_or_else(|e| panic!("{e}"));
        got += 1;
    }
    assert_eq!(worlds.len(), 2);
    let res = node
        .join()
        .unwrap_or_else(|_| Err("perception thread panicked".into()));
    assert!(res.is_ok(), "{res:?}");
}
