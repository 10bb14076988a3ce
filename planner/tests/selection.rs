//! Selection never picks a colliding mode while a collision-free one exists.

#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is how a test reports

use diver_padg::PadgConfig;
use diver_padg::synthetic::{SyntheticSizes, synthetic_scene};
use diver_planner::selection::{SelectionLimits, SelectionScene, SelectionWeights, select};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// `select` with the default weights and limits.
fn select_default(
    geometry: &SelectionScene,
    modes: &[f32],
    scores: &[f32],
) -> (usize, Vec<diver_planner::ModeScore>) {
    select(
        geometry,
        modes,
        scores,
        &SelectionWeights::default(),
        &SelectionLimits::default(),
    )
}

fn straight(speed: f32, lateral: f32) -> Vec<f32> {
    (1..=6)
        .flat_map(|k| [speed * 0.5 * k as f32, lateral * k as f32 / 6.0])
        .collect()
}

#[test]
fn blocked_favourite_loses_to_a_free_mode() {
    let cfg = PadgConfig::default();
    let mut scene = synthetic_scene(&cfg, &SyntheticSizes::default(), 1);
    scene.agents.data.fill(0.0);
    // a stopped car 10 m ahead in the ego lane
    scene.agents.data[..10].copy_from_slice(&[10.0, 0.0, 0.0, 0.0, 0.0, 4.5, 1.9, 1.0, 1.0, 7.0]);
    let geometry = SelectionScene::new(&scene, 0.5);
    // straight through it; already in the left lane; creeping well short of it
    let left_lane: Vec<f32> = (1..=6).flat_map(|k| [4.0 * k as f32, 3.5]).collect();
    let modes: Vec<f32> = [straight(8.0, 0.0), left_lane, straight(1.0, 0.0)].concat();
    // the model loves the blocked straight mode
    let scores = [10.0, -5.0, -6.0];
    let (chosen, rows) = select_default(&geometry, &modes, &scores);
    assert_eq!(rows[0].collision, 1.0, "{rows:?}");
    assert_eq!(rows[1].collision, 0.0, "{rows:?}");
    assert_ne!(chosen, 0, "picked the colliding mode: {rows:?}");
    assert_eq!(rows[chosen].collision, 0.0);
}

#[test]
fn never_colliding_when_a_free_mode_exists_random_scenes() {
    let cfg = PadgConfig::default();
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let mut checked = 0;
    for seed in 0..200 {
        let mut scene = synthetic_scene(&cfg, &SyntheticSizes::default(), seed);
        // dense traffic on the ego's path
        for a in 0..8 {
            let row = [
                rng.random_range(2.0..30.0f32),
                rng.random_range(-4.0..4.0f32),
                0.0,
                rng.random_range(-3.0..3.0f32),
                0.0,
                4.5,
                1.9,
                1.0,
                1.0,
                a as f32,
            ];
            scene.agents.data[a * 10..(a + 1) * 10].copy_from_slice(&row);
        }
        let geometry = SelectionScene::new(&scene, 0.5);
        let m = 6;
        let modes: Vec<f32> = (0..m)
            .flat_map(|_| straight(rng.random_range(0.0..12.0), rng.random_range(-6.0..6.0)))
            .collect();
        let scores: Vec<f32> = (0..m).map(|_| rng.random_range(-10.0..10.0)).collect();
        let (chosen, rows) = select_default(&geometry, &modes, &scores);
        if rows.iter().any(|r| r.collision == 0.0) && rows.iter().any(|r| r.collision == 1.0) {
            checked += 1;
            assert_eq!(rows[chosen].collision, 0.0, "seed {seed}: {rows:?}");
        }
        for r in &rows {
            assert!((0.0..=1.0).contains(&r.compliance) && (0.0..=1.0).contains(&r.comfort));
        }
    }
    assert!(checked > 20, "only {checked} mixed scenes");
}

/// The IL planner's favourite mode used to drive straight on where the road curved (issue #12):
/// a confident mode that leaves the lane must lose to a less likely one that keeps it.
#[test]
fn confident_mode_leaving_the_lane_loses_to_one_in_lane() {
    let cfg = PadgConfig::default();
    let mut scene = synthetic_scene(&cfg, &SyntheticSizes::default(), 2);
    scene.agents.data.fill(0.0);
    scene.map_edges.data.fill(0.0);
    scene.map_lanes.data.fill(0.0);
    // one straight centreline along +x (valid points), nothing else
    let points = scene.map_lanes.shape[1];
    for p in 0..points {
        let x = 60.0 * p as f32 / (points - 1).max(1) as f32 - 5.0;
        scene.map_lanes.data[3 * p..3 * p + 3].copy_from_slice(&[x, 0.0, 1.0]);
    }
    let geometry = SelectionScene::new(&scene, 0.5);
    // 1 m further left at every waypoint: off the lane (> 2 m) from the third on
    let drifting = straight(8.0, 6.0);
    let modes: Vec<f32> = [drifting, straight(8.0, 0.0)].concat();
    let scores = [10.0, -5.0];
    let (chosen, rows) = select_default(&geometry, &modes, &scores);
    assert!(rows[0].compliance < 0.5, "{rows:?}");
    assert_eq!(rows[1].compliance, 1.0, "{rows:?}");
    assert!(rows[0].model > 0.99, "{rows:?}");
    assert_eq!(chosen, 1, "picked the mode leaving the lane: {rows:?}");
}

/// Selection weights come from the command line: a negative or non-finite one is refused.
#[test]
fn bad_selection_weights_are_refused() {
    #[derive(clap::Parser)]
    struct Cli {
        #[command(flatten)]
        args: diver_planner::PlannerArgs,
    }
    for bad in [
        "--select-compliance=-1",
        "--select-model=NaN",
        "--select-collision=inf",
    ] {
        let cli = <Cli as clap::Parser>::try_parse_from(["planner", bad]).unwrap();
        let err = diver_planner::planner_from_args(&cli.args)
            .err()
            .unwrap_or_else(|| panic!("{bad} accepted"));
        assert!(err.to_string().contains("--select-"), "{bad}: {err}");
    }
}
