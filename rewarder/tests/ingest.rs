//! The ingest side of the learner process without shared memory: pairing, validation (a NaN
//! frame is rejected and the next one still accepted) and the bounded FIFO.

#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is how a test reports

mod common;

use diver_rewarder::frames::{PlanParts, plan_frame, scene_frame};
use diver_rewarder::ingest::Ingest;

fn plan_for(
    exp: &diver_rewarder::experience::Experience,
    seq: u64,
    scene_seq: u64,
    world: u64,
    poison: bool,
) -> diver_bus::OwnedFrame {
    let (m, t, _) = exp.dims();
    let mut modes: Vec<f32> = exp
        .modes
        .iter()
        .flatten()
        .flat_map(|p| [p[0], p[1]])
        .collect();
    if poison {
        modes[3] = f32::NAN;
    }
    let parts = PlanParts {
        modes: &modes,
        chain: &exp.chain,
        log_probs: &exp.log_probs,
        timesteps: &exp.timesteps,
        m,
        t,
        weights_version: 0,
        sampler: exp.sampler,
    };
    plan_frame(&parts, seq, scene_seq, world).unwrap()
}

#[test]
fn nan_frames_are_rejected_and_ingest_continues() {
    let mut l = common::learner(4);
    let scenes = common::scenes(3, 40);
    let rollouts = l.sample_rollouts(&scenes, 1).unwrap();
    let mut ingest = Ingest::new(2, 8, 0.5);

    // A scene with a NaN in it is refused outright.
    let mut bad_scene = scenes[0].0.clone();
    bad_scene.agents.data[0] = f32::NAN;
    ingest.push_scene(scene_frame(&bad_scene, 6, 0, 0).unwrap());
    assert_eq!(ingest.stats.rejected, 1);

    // A good scene answered by a NaN plan: rejected, and the scene is consumed.
    ingest.push_scene(scene_frame(&scenes[0].0, 6, 1, 0).unwrap());
    assert!(
        ingest
            .push_plan(plan_for(&rollouts[0], 0, 1, 0, true))
            .is_err()
    );
    assert_eq!(ingest.stats.rejected, 2);
    assert!(ingest.is_empty());

    // The learner keeps going: the next pairs are accepted with their rewards intact.
    for (i, r) in rollouts.iter().enumerate() {
        let seq = 10 + i as u64;
        ingest.push_scene(scene_frame(&scenes[i].0, 6, seq, 1).unwrap());
        let exp = ingest.push_plan(plan_for(r, seq, seq, 1, false)).unwrap();
        assert_eq!(exp.modes, r.modes);
        assert_eq!(exp.log_probs, r.log_probs);
        assert_eq!(exp.chain, r.chain);
    }
    // A plan whose scene never came is counted as unpaired.
    assert!(
        ingest
            .push_plan(plan_for(&rollouts[0], 99, 12345, 1, false))
            .is_err()
    );
    assert_eq!(ingest.stats.unpaired, 1);
    // Capacity 2: three accepted, the oldest dropped and counted as skipped.
    assert_eq!(
        (ingest.stats.accepted, ingest.stats.skipped, ingest.len()),
        (3, 1, 2)
    );
    let batch = ingest.take(2);
    assert_eq!(batch[1].modes, rollouts[2].modes);
    // The rollouts read back from frames train like the originals.
    let report = l.grpo_update(&batch).unwrap();
    assert!(report.loss_total.is_finite());
}

/// Perception re-sends a scene whose plan is late and the planner answers every copy: each
/// rollout is still trained on once, and the copies are counted.
#[test]
fn resent_scenes_and_their_plans_are_trained_on_once() {
    let mut l = common::learner(6);
    let scenes = common::scenes(2, 60);
    let rollouts = l.sample_rollouts(&scenes, 1).unwrap();
    let mut ingest = Ingest::new(8, 8, 0.5);
    let scene = |i: usize, seq: u64, wall: i64| {
        let mut f = scene_frame(&scenes[i].0, 6, seq, 0).unwrap();
        f.header_mut().wall_time_ns = wall;
        f
    };
    // The scene, a copy before the plan, the plan, a copy after, and the copies' plans.
    ingest.push_scene(scene(0, 7, 1000));
    ingest.push_scene(scene(0, 7, 1000));
    ingest
        .push_plan(plan_for(&rollouts[0], 0, 7, 0, false))
        .unwrap();
    ingest.push_scene(scene(0, 7, 1000));
    for plan_seq in 1..3 {
        let e = ingest
            .push_plan(plan_for(&rollouts[0], plan_seq, 7, 0, false))
            .expect_err("a second plan for a paired scene");
        assert!(e.to_string().contains("duplicate"), "{e}");
    }
    assert_eq!(ingest.len(), 1);
    assert_eq!(ingest.stats.duplicate_scenes, 2);
    assert_eq!(ingest.stats.duplicate_plans, 2);
    assert_eq!(ingest.stats.unpaired, 0);
    // A restarted perception reuses sequence 7 with another wall time: a new scene.
    ingest.push_scene(scene(1, 7, 2000));
    ingest
        .push_plan(plan_for(&rollouts[1], 3, 7, 0, false))
        .unwrap();
    assert_eq!(ingest.len(), 2);
    assert_eq!(ingest.stats.accepted, 2);
}

/// r_CL on: the rollouts of an episode's last `horizon_s` wait outside the FIFO until the
/// episode's outcome (an `episode` frame's JSON) credits them; older ones go on uncredited; the
/// credit is the driving score against the family's running baseline, and a GRPO update reports
/// how many rollouts of its batch carried one.
#[test]
fn episode_outcomes_credit_the_executed_mode_of_the_last_plans() {
    use diver_bus::{TensorsMut, schema};
    use diver_rewarder::outcome::OutcomeConfig;

    let mut l = common::learner(8);
    let scenes = common::scenes(4, 80);
    let rollouts = l.sample_rollouts(&scenes, 1).unwrap();
    let mut ingest = Ingest::new(16, 8, 0.5).with_outcome_credit(OutcomeConfig {
        horizon_s: 1.0,
        baseline_rate: 0.5,
    });
    let world = 2;
    for (k, r) in rollouts.iter().enumerate() {
        let seq = k as u64;
        let mut scene = scene_frame(&scenes[k].0, 6, seq, world).unwrap();
        scene.header_mut().sim_time_ns = k as i64 * 500_000_000;
        scene.i32_mut(schema::scene::INFO.name).unwrap()[schema::scene::info::EPISODE] = 5;
        ingest.push_scene(scene);
        let mut plan = plan_for(r, seq, seq, world, false);
        plan.i32_mut(schema::plan::CHOSEN.name).unwrap()[0] = 1;
        let held = ingest.push_plan(plan).unwrap();
        assert_eq!(held.origin.unwrap().chosen, Some(1));
        assert_eq!(held.origin.unwrap().episode, 5);
    }
    // Scenes at 0, 0.5, 1.0, 1.5 s: the one more than 1 s before the newest is already out.
    assert_eq!(ingest.len(), 1);
    assert_eq!(ingest.awaiting_outcome(), 3);
    // Another episode of the family sets its baseline (its rollouts are gone: unmatched) …
    let first = br#"{"episode_id":1,"family":"merging","driving_score":0.8,"impossible":null}"#;
    assert_eq!(ingest.push_outcome(world, first).unwrap(), 0);
    // … a malformed frame is refused …
    assert!(ingest.push_outcome(world, b"{\"episode_id\":5}").is_err());
    // … and episode 5, at 0.3, credits its three waiting rollouts with 0.3 − 0.8.
    let fifth = br#"{"episode_id":5,"family":"merging","driving_score":0.3,"impossible":null}"#;
    assert_eq!(ingest.push_outcome(world, fifth).unwrap(), 3);
    assert_eq!(ingest.awaiting_outcome(), 0);
    let stats = ingest.stats.outcome;
    assert_eq!(
        (stats.outcomes, stats.credited, stats.uncredited),
        (2, 3, 1)
    );
    let batch = ingest.take(4);
    assert_eq!(batch[0].outcome_credit, None);
    for e in &batch[1..] {
        assert!((e.outcome_credit.unwrap() + 0.5).abs() < 1e-6);
    }
    let report = l.grpo_update(&batch).unwrap();
    assert_eq!(report.rewards.credited, 3);
    assert!((report.rewards.cl + 0.5).abs() < 1e-6);
}
