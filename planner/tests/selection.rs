//! Selection never picks a colliding mode while a collision-free one exists.

#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is how a test reports

use diver_padg::PadgConfig;
use diver_padg::synthetic::{SyntheticSizes, synthetic_scene};
use diver_planner::selection::{self, SelectionLimits, SelectionScene, SelectionWeights, select};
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

/// Each of `flags` makes `planner_from_args` fail with an error that names `names`.
fn assert_refused(flags: &[&str], names: &str) {
    #[derive(clap::Parser)]
    struct Cli {
        #[command(flatten)]
        args: diver_planner::PlannerArgs,
    }
    for bad in flags {
        let cli = <Cli as clap::Parser>::try_parse_from(["planner", bad]).unwrap();
        let err = diver_planner::planner_from_args(&cli.args)
            .err()
            .unwrap_or_else(|| panic!("{bad} accepted"));
        assert!(err.to_string().contains(names), "{bad}: {err}");
    }
}

/// Selection weights come from the command line: a negative or non-finite one is refused.
#[test]
fn bad_selection_weights_are_refused() {
    assert_refused(
        &[
            "--select-compliance=-1",
            "--select-model=NaN",
            "--select-collision=inf",
        ],
        "--select-",
    );
}

/// A braked copy follows its mode's path, never gets ahead of it, and stops.
#[test]
fn braked_copy_keeps_the_path_and_stops() {
    let traj: Vec<[f64; 2]> = (1..=6).map(|k| [5.0 * k as f64, 0.2 * k as f64]).collect();
    let b = selection::braked(&traj, 10.0, 8.0, 0.5);
    assert_eq!(b.len(), traj.len());
    let along = |p: &[f64; 2]| p[0].hypot(p[1]);
    let stop = 10.0 * 10.0 / (2.0 * 8.0);
    for (k, (q, p)) in b.iter().zip(&traj).enumerate() {
        // on the path: the mode's points lie on the line y = x / 25
        assert!((q[1] - q[0] / 25.0).abs() < 1e-9, "{k}: {q:?}");
        assert!(along(q) <= along(p) + 1e-9, "{k}: ahead of the mode");
        assert!(along(q) <= stop + 1e-9, "{k}: past the stopping distance");
    }
    assert!((along(&b[5]) - stop).abs() < 1e-9, "{b:?}");
    assert_eq!(b[4], b[5], "stopped by 1.25 s and stays");
    // A mode slower than the brake is left as it is.
    let creep: Vec<[f64; 2]> = (1..=6).map(|k| [0.1 * k as f64, 0.0]).collect();
    let c = selection::braked(&creep, 10.0, 8.0, 0.5);
    for (q, p) in c.iter().zip(&creep) {
        assert!((q[0] - p[0]).abs() < 1e-9 && q[1].abs() < 1e-9);
    }
}

/// Every mode runs into a car stopped ahead: the braking fallback executes a braked copy that
/// is free, keeps the chosen mode's index, and is not used while the chosen mode is free.
#[test]
fn braking_fallback_replaces_a_colliding_choice() {
    let cfg = PadgConfig::default();
    let mut scene = synthetic_scene(&cfg, &SyntheticSizes::default(), 1);
    scene.agents.data.fill(0.0);
    scene.map_edges.data.fill(0.0);
    scene.ego[3] = 10.0;
    // a stopped car 14 m ahead (box from 11.75 m): 10 m/s at 8 m/s² stops in 6.25 m
    scene.agents.data[..10].copy_from_slice(&[14.0, 0.0, 0.0, 0.0, 0.0, 4.5, 1.9, 1.0, 1.0, 7.0]);
    let geometry = SelectionScene::new(&scene, 0.5);
    let modes: Vec<f32> = [straight(10.0, 0.0), straight(11.0, 0.3)].concat();
    let scores = [1.0, 0.0];
    let limits = SelectionLimits {
        brake_decels: [8.0, 0.0],
        ..SelectionLimits::default()
    };
    let w = SelectionWeights::default();
    let (chosen, rows, fallback) =
        selection::select_with_fallback(&geometry, &modes, &scores, &w, &limits);
    assert!(rows.iter().all(|r| r.collision == 1.0), "{rows:?}");
    let f = fallback.expect("no fallback while every mode collides");
    assert_eq!(f.score.collision, 0.0, "{f:?}");
    assert!(f.score.total > rows[chosen].total);
    assert_eq!(f.trajectory.len(), modes.len() / 2);
    let traj: Vec<[f64; 2]> = f
        .trajectory
        .chunks_exact(2)
        .map(|p| [f64::from(p[0]), f64::from(p[1])])
        .collect();
    assert_eq!(geometry.collision(&traj, &limits), 0.0);
    // Off: the colliding choice stands.
    let off = SelectionLimits {
        brake_decels: [0.0, 0.0],
        ..limits
    };
    let (_, _, none) = selection::select_with_fallback(&geometry, &modes, &scores, &w, &off);
    assert!(none.is_none());
    // A free chosen mode is kept as it is.
    scene.agents.data.fill(0.0);
    let free = SelectionScene::new(&scene, 0.5);
    let (_, rows, none) = selection::select_with_fallback(&free, &modes, &scores, &w, &limits);
    assert!(rows.iter().all(|r| r.collision == 0.0) && none.is_none());
}

/// `--brake-fallback` takes `off` or one or two positive decelerations.
#[test]
fn bad_brake_fallback_is_refused() {
    assert_refused(
        &[
            "--brake-fallback=-3",
            "--brake-fallback=0",
            "--brake-fallback=3,6,9",
            "--brake-fallback=fast",
            "--brake-fallback=NaN",
        ],
        "--brake-fallback",
    );
}

/// A lead whose history shows it braking at 8 m/s² stops 21 m ahead: a mode at 8 m/s runs
/// into it. At constant velocity the lead drives away and the check sees nothing.
#[test]
fn braking_prediction_sees_a_lead_that_brakes() {
    let cfg = PadgConfig::default();
    let mut scene = synthetic_scene(&cfg, &SyntheticSizes::default(), 1);
    scene.agents.data.fill(0.0);
    scene.agent_hist.data.fill(0.0);
    scene.ego[3] = 8.0;
    scene.agents.data[..10].copy_from_slice(&[15.0, 0.0, 0.0, 10.0, 0.0, 4.5, 1.9, 1.0, 1.0, 7.0]);
    let h = scene.agent_hist.shape[1];
    assert!(h >= 3, "history of {h}");
    // x(t) = 15 + 10 t − 4 t² at t = −0.1·(h − j), oldest first
    for j in 0..h {
        let t = -0.1 * (h - j) as f32;
        let x = 15.0 + 10.0 * t - 4.0 * t * t;
        scene.agent_hist.data[3 * j..3 * j + 3].copy_from_slice(&[x, 0.0, 0.0]);
    }
    let geometry = SelectionScene::new(&scene, 0.5);
    let mode: Vec<[f64; 2]> = (1..=6).map(|k| [4.0 * k as f64, 0.0]).collect();
    let braking = SelectionLimits::default();
    assert!(braking.predict_braking, "braking prediction is the default");
    let cv = SelectionLimits {
        predict_braking: false,
        ..braking
    };
    assert_eq!(geometry.collision(&mode, &cv), 0.0);
    assert_eq!(geometry.collision(&mode, &braking), 1.0);
    // Creeping at 1 m/s stays clear of the stopped lead either way.
    let creep: Vec<[f64; 2]> = (1..=6).map(|k| [0.5 * k as f64, 0.0]).collect();
    assert_eq!(geometry.collision(&creep, &braking), 0.0);
}

/// A fast mode whose waypoints fall either side of a stopped car (10 m apart at 20 m/s, more
/// than the two boxes' lengths) is a collision: the check runs between the waypoints too.
/// The geometry of a scene with one stopped 4.5 × 1.9 m car centred `x` m ahead in the ego
/// lane and a 4.6 × 1.9 m ego at `speed`.
fn stopped_car_ahead(seed: u64, speed: f32, x: f32) -> SelectionScene {
    let cfg = PadgConfig::default();
    let mut scene = synthetic_scene(&cfg, &SyntheticSizes::default(), seed);
    scene.agents.data.fill(0.0);
    scene.agent_hist.data.fill(0.0);
    scene.ego[3] = speed;
    scene.ego[6] = 4.6;
    scene.ego[7] = 1.9;
    scene.agents.data[..10].copy_from_slice(&[x, 0.0, 0.0, 0.0, 0.0, 4.5, 1.9, 1.0, 1.0, 7.0]);
    SelectionScene::new(&scene, 0.5)
}

#[test]
fn a_mode_cannot_jump_over_a_stopped_car_between_waypoints() {
    // centred 15.5 m ahead: the ego boxes at the waypoints (centres 10.5 m and 20.5 m with
    // the 0.5 m offset) are 5 m from it, further than 2.3 m + 2.25 m
    let geometry = stopped_car_ahead(3, 20.0, 15.5);
    let mode: Vec<[f64; 2]> = (1..=6).map(|k| [10.0 * k as f64, 0.0]).collect();
    let waypoints_only = SelectionLimits {
        collision_check_dt: 0.0,
        ..SelectionLimits::default()
    };
    assert_eq!(geometry.collision(&mode, &waypoints_only), 0.0);
    assert_eq!(geometry.collision(&mode, &SelectionLimits::default()), 1.0);
    // beside the car, a lane over, it stays free at any step
    let beside: Vec<[f64; 2]> = mode.iter().map(|p| [p[0], 3.5]).collect();
    assert_eq!(
        geometry.collision(&beside, &SelectionLimits::default()),
        0.0
    );
}

/// A mode that passes a stopped car 0.3 m from its side is free without clearance and a
/// collision with `collision_margin` 0.5 m; one a lane over is free either way.
#[test]
fn the_collision_margin_keeps_clear_of_a_car_alongside() {
    let geometry = stopped_car_ahead(4, 4.0, 10.0);
    // beside it: widths 1.9 + 1.9 → centres 1.9 m apart touch; 2.2 m leaves 0.3 m
    let passing: Vec<[f64; 2]> = (1..=6).map(|k| [4.0 * k as f64, 2.2]).collect();
    let none = SelectionLimits::default();
    assert_eq!(none.collision_margin, 0.0, "no clearance by default");
    assert_eq!(geometry.collision(&passing, &none), 0.0);
    let margin = SelectionLimits {
        collision_margin: 0.5,
        ..none
    };
    assert_eq!(geometry.collision(&passing, &margin), 1.0);
    let lane_over: Vec<[f64; 2]> = passing.iter().map(|p| [p[0], 3.5]).collect();
    assert_eq!(geometry.collision(&lane_over, &margin), 0.0);
}

/// With `collision_margin_below` the margin holds only below that ego speed; the limits a
/// frame uses carry the margin it applied, so a plan records what its selection checked.
#[test]
fn the_collision_margin_can_apply_at_low_speed_only() {
    let geometry = stopped_car_ahead(4, 4.0, 10.0);
    let passing: Vec<[f64; 2]> = (1..=6).map(|k| [4.0 * k as f64, 2.2]).collect();
    let limits = SelectionLimits {
        collision_margin: 0.5,
        collision_margin_below: 2.0,
        ..SelectionLimits::default()
    };
    let slow = limits.at_speed(1.5);
    assert_eq!(slow.collision_margin, 0.5);
    assert_eq!(geometry.collision(&passing, &slow), 1.0);
    let fast = limits.at_speed(2.0);
    assert_eq!(fast.collision_margin, 0.0, "no margin at or above 2 m/s");
    assert_eq!(geometry.collision(&passing, &fast), 0.0);
    for l in [slow, fast] {
        assert!(l.collision_margin_below.is_infinite());
        assert_eq!(l.recorded_check().collision_margin, l.collision_margin);
    }
    let always = SelectionLimits {
        collision_margin: 0.5,
        ..SelectionLimits::default()
    };
    assert_eq!(
        always.at_speed(30.0).collision_margin,
        0.5,
        "∞ by default: every speed"
    );
}

/// A junction: the ego's lane runs along +x; a connector lane crosses it along +y at x = 10,
/// and that connector's bounds (x = 8.25 and 11.75, no same-direction neighbour) are road
/// edges by the map's rule, as are the ego lane's own bounds at y = ±1.75.
fn junction() -> SelectionScene {
    let cfg = PadgConfig::default();
    let mut scene = synthetic_scene(&cfg, &SyntheticSizes::default(), 3);
    scene.agents.data.fill(0.0);
    scene.map_edges.data.fill(0.0);
    scene.map_lanes.data.fill(0.0);
    scene.ego[7] = 1.8;
    let points = scene.map_lanes.shape[1];
    let line = |data: &mut [f32], i: usize, from: [f32; 2], to: [f32; 2]| {
        for p in 0..points {
            let u = p as f32 / (points - 1).max(1) as f32;
            let k = 3 * (i * points + p);
            let q = [
                from[0] + u * (to[0] - from[0]),
                from[1] + u * (to[1] - from[1]),
            ];
            data[k..k + 3].copy_from_slice(&[q[0], q[1], 1.0]);
        }
    };
    line(&mut scene.map_lanes.data, 0, [-5.0, 0.0], [55.0, 0.0]);
    line(&mut scene.map_lanes.data, 1, [10.0, -30.0], [10.0, 30.0]);
    line(&mut scene.map_edges.data, 0, [8.25, -30.0], [8.25, 30.0]);
    line(&mut scene.map_edges.data, 1, [11.75, -30.0], [11.75, 30.0]);
    line(&mut scene.map_edges.data, 2, [-5.0, 1.75], [55.0, 1.75]);
    line(&mut scene.map_edges.data, 3, [-5.0, -1.75], [55.0, -1.75]);
    SelectionScene::new(&scene, 0.5)
}

/// Inside a junction the connector bounds cross the drivable area: with `edges_off_centre_only`
/// a plan along the lane centre through them is compliant, while a plan whose body overhangs
/// the lane's own edge still is not.
#[test]
fn connector_bounds_do_not_make_a_centred_plan_leave_the_road() {
    let geometry = junction();
    let always = SelectionLimits::default();
    assert!(!always.edges_off_centre_only, "the default");
    let off_centre = SelectionLimits {
        edges_off_centre_only: true,
        ..always
    };
    let traj = |m: Vec<f32>| -> Vec<[f64; 2]> {
        m.chunks_exact(2)
            .map(|p| [f64::from(p[0]), f64::from(p[1])])
            .collect()
    };
    // waypoints x = 4, 8, 12, 16, 20, 24: two of them within 0.9 m of a connector bound
    let centred = traj(straight(8.0, 0.0));
    assert!((geometry.compliance(&centred, &always) - 4.0 / 6.0).abs() < 1e-6);
    assert_eq!(geometry.compliance(&centred, &off_centre), 1.0);
    // 1.5 m left of the centre: within the 2 m of the centreline, body over the edge at 1.75
    let hugging: Vec<[f64; 2]> = centred.iter().map(|p| [p[0], 1.5]).collect();
    assert_eq!(geometry.compliance(&hugging, &always), 0.0);
    assert_eq!(geometry.compliance(&hugging, &off_centre), 0.0);
}

/// `--edge-check` reaches the planner's limits; the default is `always`, as the limits'.
#[test]
fn the_edge_check_flag_sets_the_limits() {
    #[derive(clap::Parser)]
    struct Cli {
        #[command(flatten)]
        args: diver_planner::PlannerArgs,
    }
    for (flags, want) in [
        (vec!["planner"], false),
        (vec!["planner", "--edge-check", "always"], false),
        (vec!["planner", "--edge-check", "off-centre"], true),
    ] {
        let cli = <Cli as clap::Parser>::try_parse_from(&flags).unwrap();
        let planner = diver_planner::planner_from_args(&cli.args).unwrap();
        assert_eq!(
            planner.config().limits.edges_off_centre_only,
            want,
            "{flags:?}"
        );
    }
    assert!(<Cli as clap::Parser>::try_parse_from(["planner", "--edge-check", "never"]).is_err());
}
