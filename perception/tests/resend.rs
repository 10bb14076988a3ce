//! A scene whose plan does not come is re-sent — the same frame, same sequence and wall time —
//! and the first plan answering it moves the world on; duplicate plans are ignored; a world
//! that never gets a plan ends perception with an error instead of holding forever.

#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is how a test reports

use std::time::{Duration, Instant};

use diver_bus::{Bus, FrameHeader, TensorSpec, TensorsMut, schema, topics};
use diver_perception::scene::Driver;
use diver_perception::{PerceptionArgs, run};

fn args(max_frames: u64, give_up_s: f64) -> PerceptionArgs {
    PerceptionArgs {
        data: std::env::var_os("DIVER_DATA")
            .map(Into::into)
            .or_else(|| Some(concat!(env!("CARGO_MANIFEST_DIR"), "/../../shared/data").into())),
        worlds: 1,
        driver: Driver::Planner,
        scenario: "car_following".into(),
        seed: 5,
        split: None,
        splits: None,
        plan_timeout_ms: 1000,
        resend_timeout_ms: 200,
        plan_give_up_s: give_up_s,
        max_frames: Some(max_frames),
        max_episodes: None,
        duration: Some(120.0),
        rate: None,
        learner_paced: false,
        learner_quiet_s: 2.0,
        threads: 1,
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

fn next_scene(scenes: &mut diver_bus::Subscriber, what: &str) -> (FrameHeader, Vec<f32>) {
    let frame = scenes
        .recv_timeout(Duration::from_secs(60))
        .unwrap_or_else(|e| panic!("{e}"))
        .unwrap_or_else(|| panic!("no {what} within 60 s"));
    let gt = frame
        .f32(schema::scene::GT.name)
        .unwrap_or_else(|e| panic!("{e}"))
        .data
        .to_vec();
    (*frame.header(), gt)
}

fn answer(plans: &mut diver_bus::Publisher, scene: &FrameHeader, traj: &[f32]) {
    let mut loan = plans
        .loan(&[TensorSpec::f32(schema::plan::TRAJECTORY.name, &[6, 2])])
        .unwrap_or_else(|e| panic!("{e}"));
    loan.header_mut().reply_to = scene.sequence;
    loan.header_mut().frame_id = scene.frame_id;
    loan.f32_mut(schema::plan::TRAJECTORY.name)
        .unwrap_or_else(|e| panic!("{e}"))
        .copy_from_slice(traj);
    loan.send().unwrap_or_else(|e| panic!("{e}"));
}

#[test]
fn an_unanswered_scene_is_resent_and_a_world_without_plans_fails() {
    // SAFETY: set before any thread of this test binary starts.
    unsafe {
        std::env::set_var(
            diver_bus::PREFIX_ENV,
            format!("diver_resend_test_{}", std::process::id()),
        )
    };
    let bus = Bus::new("test_planner").unwrap_or_else(|e| panic!("{e}"));
    let mut scenes = bus
        .subscriber(&topics::SCENE)
        .unwrap_or_else(|e| panic!("{e}"));
    let mut plans = bus
        .publisher(&topics::PLAN)
        .unwrap_or_else(|e| panic!("{e}"));

    let node = std::thread::spawn(|| run(args(3, 0.0)).map_err(|e| format!("{e:#}")));
    // The first scene "dies with the planner": not answered.
    let (first, gt) = next_scene(&mut scenes, "scene");
    let t0 = Instant::now();
    let (copy, copy_gt) = next_scene(&mut scenes, "re-sent scene");
    let waited = t0.elapsed();
    assert_eq!(
        (copy.sequence, copy.wall_time_ns, copy.frame_id),
        (first.sequence, first.wall_time_ns, first.frame_id),
        "a resend is the same frame"
    );
    assert_eq!(copy_gt, gt);
    assert!(
        waited >= Duration::from_millis(150),
        "re-sent after {waited:?}"
    );
    // Answered twice: the second plan is a harmless duplicate.
    answer(&mut plans, &copy, &copy_gt);
    answer(&mut plans, &copy, &copy_gt);
    // The world moved on: the next scenes continue the sequence (copies of the first, if any
    // raced the answer, are skipped).
    let mut expected = first.sequence + 1;
    while expected <= first.sequence + 2 {
        let (s, gt) = next_scene(&mut scenes, "next scene");
        if s.sequence == first.sequence {
            continue;
        }
        assert_eq!(s.sequence, expected);
        answer(&mut plans, &s, &gt);
        expected += 1;
    }
    let res = node
        .join()
        .unwrap_or_else(|_| Err("perception thread panicked".into()));
    assert!(res.is_ok(), "{res:?}");
    assert_eq!(
        scenes.stats().gaps,
        0,
        "a resend consumed a sequence number"
    );

    // Nobody answers at all: a clear error after the give-up time, never a silent hold.
    let t0 = Instant::now();
    let err = run(args(10, 1.0)).expect_err("perception without a planner must fail");
    let msg = format!("{err:#}");
    assert!(msg.contains("no plan for world 0"), "{msg}");
    assert!(msg.contains("resends"), "{msg}");
    assert!(
        t0.elapsed() < Duration::from_secs(30),
        "gave up after {:?}",
        t0.elapsed()
    );
}
