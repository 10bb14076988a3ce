//! `diver eval`: the metrics against hand-computed values, the split guard, clear errors on bad
//! checkpoints, byte-identical JSON whatever the worker count, and any CommonRoad file a user
//! brings (pedestrians, bicycles, static obstacles, late and early obstacles, no planning
//! problem, lanelets without adjacency).

#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is how a test reports

mod common;

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use diver_geom::metrics::{
    collision_rate_at, collisions_per_step, div_at, div_report, l2_at, step_at,
};
use diver_geom::{OrientedBox, P2};

fn shipped() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("models/padg-il.safetensors")
}

fn json(path: &Path) -> serde_json::Value {
    serde_json::from_slice(&std::fs::read(path).unwrap()).unwrap()
}

#[test]
fn div_l2_and_collision_match_hand_computed_values() {
    // Three modes at one waypoint: (10,0), (10,3), (10,-3). Pairwise distances 3, 3, 6 → D = 4;
    // norms 10, √109, √109 → mean (10 + 2√109)/3.
    let m = |y: f64| vec![P2::new(5.0, y / 2.0), P2::new(10.0, y)];
    let modes = [m(0.0), m(3.0), m(-3.0)];
    let scale = (10.0 + 2.0 * 109f64.sqrt()) / 3.0;
    assert!((div_at(&modes, 1) - 4.0 / (1e-6 + scale)).abs() < 1e-12);
    // Identical modes → 0; opposite modes → capped at 1 (raw ratio 2).
    assert_eq!(div_at(&[m(1.0), m(1.0), m(1.0)], 1), 0.0);
    let back = vec![P2::new(-5.0, 0.0), P2::new(-10.0, 0.0)];
    assert_eq!(div_at(&[m(0.0), back], 1), 1.0);
    // div_report: 1/2/3 s at waypoints 2, 4, 6 of a 0.5 s grid, avg = their mean.
    let lin = |y: f64| {
        (1..=6)
            .map(|k| P2::new(2.0 * k as f64, y * k as f64))
            .collect::<Vec<_>>()
    };
    let r = div_report(&[lin(0.0), lin(1.0)], 0.5);
    let expect = |k: f64| k / (1e-6 + (2.0 * k + (4.0 * k * k + k * k).sqrt()) / 2.0);
    assert!((r.at_1s - expect(2.0)).abs() < 1e-12);
    assert!((r.at_3s - expect(6.0)).abs() < 1e-12);
    assert!((r.mean - (r.at_1s + r.at_2s + r.at_3s) / 3.0).abs() < 1e-15);
    // L2 "at t" is the mean of the per-waypoint errors up to t (cumulative-mean convention).
    let gt = lin(0.0);
    let pred: Vec<P2> = gt.iter().map(|p| P2::new(p.x, p.y + 1.0)).collect();
    assert!((l2_at(&pred, &gt, step_at(2.0, 0.5, 6)) - 1.0).abs() < 1e-12);
    let drift: Vec<P2> = gt
        .iter()
        .enumerate()
        .map(|(i, p)| P2::new(p.x, i as f64))
        .collect();
    // errors 0,1,2,3,4,5 → 1 s: mean(0,1) = 0.5, 2 s: mean(0..=3) = 1.5, 3 s: 2.5
    for (s, want) in [(1.0, 0.5), (2.0, 1.5), (3.0, 2.5)] {
        assert!(
            (l2_at(&drift, &gt, step_at(s, 0.5, 6)) - want).abs() < 1e-12,
            "{s}"
        );
    }
    // Collision at t: share of waypoints up to t whose ego box hits an agent box then; one
    // hit at waypoint 3 (1.5 s) → 0 at 1 s, 1/4 at 2 s, 1/6 at 3 s.
    let mut agents = vec![Vec::new(); 6];
    agents[2] = vec![OrientedBox::new(P2::new(6.0, 0.0), 0.0, 2.0, 2.0)];
    let per = collisions_per_step(&gt, &agents);
    assert_eq!(per, vec![false, false, true, false, false, false]);
    assert_eq!(collision_rate_at(&per, step_at(1.0, 0.5, 6)), 0.0);
    assert!((collision_rate_at(&per, step_at(2.0, 0.5, 6)) - 0.25).abs() < 1e-12);
    assert!((collision_rate_at(&per, step_at(3.0, 0.5, 6)) - 1.0 / 6.0).abs() < 1e-12);
}

/// The shipped checkpoint with `metadata` added.
fn with_metadata(dir: &Path, metadata: &[(&str, &str)]) -> PathBuf {
    let bytes = std::fs::read(shipped()).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let meta: HashMap<String, String> = metadata
        .iter()
        .map(|(k, v)| (k.to_string(), v.to_string()))
        .collect();
    let out = safetensors::serialize(st.tensors(), Some(meta)).unwrap();
    let p = dir.join("ck.safetensors");
    std::fs::write(&p, out).unwrap();
    p
}

fn eval_fails(test: &str, args: &[&str], ck: &Path) -> (Option<i32>, String) {
    let out = common::diver(test)
        .env("DIVER_DATA", common::data_dir())
        .args([
            "eval",
            "--episodes",
            "1",
            "--open-loop",
            "0",
            "--checkpoint",
        ])
        .arg(ck)
        .args(args)
        .output()
        .unwrap();
    assert!(!out.status.success(), "eval {args:?} should have failed");
    (
        out.status.code(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

#[test]
fn a_checkpoint_trained_on_an_overlapping_split_is_refused() {
    let scratch = common::tmpdir("eval_overlap");
    let ck = with_metadata(scratch.path(), &[("diver.split", "test")]);
    let (_, err) = eval_fails("eval_overlap", &["--split", "test"], &ck);
    assert!(
        err.contains("trained on split \"test\"") && err.contains("refusing"),
        "{err}"
    );
    // A split from another split file cannot be checked, so it is refused too.
    let ck = with_metadata(
        scratch.path(),
        &[
            ("diver.split", "train"),
            ("diver.split_file", "splits/v0.toml"),
        ],
    );
    let (_, err) = eval_fails("eval_overlap", &["--split", "test"], &ck);
    assert!(
        err.contains("splits/v0.toml") && err.contains("overlap"),
        "{err}"
    );
    // An unknown split name is a clear error.
    let (_, err) = eval_fails("eval_overlap", &["--split", "holdout"], &shipped());
    assert!(err.contains("no split \"holdout\""), "{err}");
}

#[test]
fn missing_or_malformed_checkpoint_is_a_clear_error() {
    let scratch = common::tmpdir("eval_badck");
    let missing = scratch.path().join("nope.safetensors");
    let (code, err) = eval_fails("eval_badck", &[], &missing);
    assert_eq!(code, Some(66), "{err}");
    assert!(err.contains("nope.safetensors"), "{err}");
    let junk = scratch.path().join("junk.safetensors");
    std::fs::write(&junk, b"definitely not safetensors").unwrap();
    let (_, err) = eval_fails("eval_badck", &[], &junk);
    assert!(
        err.contains("junk.safetensors") && err.contains("not a safetensors file"),
        "{err}"
    );
    // Planner flags that the planner refuses name --planner-args.
    let (_, err) = eval_fails(
        "eval_badck",
        &["--planner-args", "--brake-fallback fast"],
        &shipped(),
    );
    assert!(err.contains("--brake-fallback"), "{err}");
    let (_, err) = eval_fails(
        "eval_badck",
        &["--planner-args", "--no-such-flag"],
        &shipped(),
    );
    assert!(err.contains("--planner-args"), "{err}");
}

/// `diver eval` of one 4-second `test` car-following episode, no open-loop samples.
fn one_short_episode(test: &str) -> std::process::Command {
    let mut c = common::diver(test);
    c.env("DIVER_DATA", common::data_dir())
        .args(["eval", "--split", "test", "--scenario", "car_following"])
        .args([
            "--episodes",
            "1",
            "--open-loop",
            "0",
            "--episode-timeout",
            "4",
        ]);
    c
}

/// `--planner-args` evaluates the same weights under other planner flags and says so in the row,
/// as does `--coast-frames` (JSON and Markdown).
#[test]
fn planner_args_are_applied_and_recorded() {
    let scratch = common::tmpdir("eval_pargs");
    let p = scratch.path().join("off.json");
    let out = one_short_episode("eval_pargs")
        .args([
            "--planner-args",
            "--brake-fallback off",
            "--coast-frames",
            "2",
        ])
        .arg("--json")
        .arg(&p)
        .arg("--md")
        .arg(scratch.path().join("off.md"))
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v = json(&p);
    assert_eq!(v["planner_args"], "--brake-fallback off", "{v}");
    // The row says which build measured it: the commit this checkout's HEAD names (the test
    // binary and `diver` are built from it), `unknown` outside a git checkout.
    let build = common::diver_build();
    assert_eq!(v["diver_build"], build.as_str(), "{v}");
    let head = std::process::Command::new("git")
        .args(["rev-parse", "--short=12", "HEAD"])
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .output();
    match head {
        Ok(h) if h.status.success() => {
            assert_eq!(String::from_utf8_lossy(&h.stdout).trim(), build)
        }
        _ => assert_eq!(build, "unknown"),
    }
    assert_eq!(v["coast_frames"], 2, "{v}");
    let md = std::fs::read_to_string(scratch.path().join("off.md")).unwrap();
    assert!(
        md.contains("for up to 2 planning frames (`--coast-frames 2`)"),
        "{md}"
    );
}

/// Without `--map-edges` the scenes carry the road edges the checkpoint trained on (its
/// `diver.map_edges`), and checkpoints trained on different sets are refused in one run.
#[test]
fn road_edges_default_to_the_checkpoints() {
    let scratch = common::tmpdir("eval_edges");
    // The shipped weights relabelled as trained on the drivable boundary (every other key kept).
    let bytes = std::fs::read(shipped()).unwrap();
    let (_, header) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
    let mut meta = header.metadata().clone().unwrap();
    meta.insert("diver.map_edges".into(), "drivable".into());
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let drivable = scratch.path().join("drivable.safetensors");
    std::fs::write(
        &drivable,
        safetensors::serialize(st.tensors(), Some(meta)).unwrap(),
    )
    .unwrap();
    let md = scratch.path().join("edges.md");
    let out = one_short_episode("eval_edges")
        .arg("--checkpoint")
        .arg(&drivable)
        .arg("--md")
        .arg(&md)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(!stdout.contains("trained on road edges"), "{stdout}");
    let md = std::fs::read_to_string(&md).unwrap();
    assert!(
        md.contains("Road edges of the scenes: `--map-edges drivable`"),
        "{md}"
    );
    let (_, err) = eval_fails(
        "eval_edges",
        &["--checkpoint", drivable.to_str().unwrap()],
        &shipped(),
    );
    assert!(
        err.contains("different road edges") && err.contains("--map-edges"),
        "{err}"
    );
}

#[test]
fn eval_json_is_byte_identical_for_one_and_two_workers() {
    let scratch = common::tmpdir("eval_det");
    let run = |workers: &str, out: &str| {
        let p = scratch.path().join(out);
        let mut cmd = common::diver("eval_det");
        cmd.env("DIVER_DATA", common::data_dir())
            .args([
                "eval",
                "--split",
                "test",
                "--scenario",
                "car_following,recorded",
            ])
            .args([
                "--episodes",
                "2",
                "--open-loop",
                "3",
                "--episode-timeout",
                "4",
            ])
            .args(["--workers", workers, "--json"])
            .arg(&p);
        let out = cmd.output().unwrap();
        let err = String::from_utf8_lossy(&out.stderr).into_owned();
        assert!(out.status.success(), "{err}");
        (p, String::from_utf8_lossy(&out.stdout).into_owned())
    };
    let (a, said) = run("1", "a.json");
    // The shipped IL checkpoint records its training split (train), which eval prints and checks.
    assert!(said.contains("split train of"), "{said}");
    let (b, _) = run("2", "b.json");
    assert_eq!(std::fs::read(&a).unwrap(), std::fs::read(&b).unwrap());
    let v = json(&a);
    assert_eq!(v["split"], "test");
    assert_eq!(v["episodes"], 4);
    assert_eq!(v["checkpoint_sha256"].as_str().unwrap().len(), 64);
    let cl = &v["closed_loop"];
    for k in [
        "driving_score",
        "success_rate",
        "collision_rate",
        "offroad_rate",
        "route_completion",
    ] {
        assert!(cl[k].is_number(), "{k}: {v}");
    }
    assert_eq!(cl["per_family"]["car_following"]["episodes"], 2);
    assert_eq!(cl["per_family"]["recorded"]["episodes"], 2);
    let ol = &v["open_loop"];
    assert_eq!(ol["samples"], 3);
    for k in ["1s", "2s", "3s", "avg"] {
        let d = ol["div"][k].as_f64().unwrap();
        assert!((0.0..=1.0).contains(&d), "{k}: {v}");
    }
    for k in ["1s", "2s", "3s"] {
        assert!(ol["l2_m"][k].as_f64().unwrap() >= 0.0);
        assert!(ol["collision_pct"][k].as_f64().unwrap() >= 0.0);
    }
    let share = |k: &str| ol[k].as_f64().unwrap_or(f64::NAN);
    let (feasible, on_road, free) = (
        share("mode_feasibility"),
        share("mode_on_road"),
        share("mode_collision_free"),
    );
    for p in [feasible, on_road, free] {
        assert!((0.0..=1.0).contains(&p), "{ol}");
    }
    // Feasible = on road and collision-free: at most either part, at least their overlap.
    assert!(feasible <= on_road.min(free) + 1e-12, "{ol}");
    assert!(feasible >= on_road + free - 1.0 - 1e-12, "{ol}");
    // Counting only the contacts the ego causes can only keep more modes.
    assert!(
        share("mode_collision_free_at_fault") >= free - 1e-12,
        "{ol}"
    );
    assert!(
        share("mode_feasibility_at_fault") >= feasible - 1e-12,
        "{ol}"
    );
    assert!(
        share("mode_feasibility_at_fault") <= on_road + 1e-12,
        "{ol}"
    );
    // Every mode that meets a vehicle has exactly one earliest contact.
    let classes = ["stopped_ego", "stopped_agent", "rear", "front", "lateral"];
    let first: f64 = classes
        .iter()
        .map(|k| ol["mode_first_contact"][k].as_f64().unwrap_or(f64::NAN))
        .sum();
    assert!((first - (1.0 - free)).abs() < 1e-9, "{ol}");
    // The same in closed loop: every collision ending has one class, at most all at fault.
    let ended: f64 = classes
        .iter()
        .map(|k| cl["collision_contacts"][k].as_f64().unwrap_or(f64::NAN))
        .sum();
    let collided = cl["collision_rate"].as_f64().unwrap_or(f64::NAN);
    assert!((ended - collided).abs() < 1e-9, "{cl}");
    assert!(cl["collision_rate_at_fault"].as_f64().unwrap_or(f64::NAN) <= collided + 1e-12);
}

/// A 2-lane straight road (lanelets without adjacency) with a car pseudo-ego, a car that
/// appears late and leaves early, a pedestrian with a circle shape, a bicycle, a parked car
/// (static obstacle) and no planning problem.
fn constructed_scene() -> String {
    let state = |tag: &str, k: i64, x: f64, y: f64, v: f64| {
        format!(
            "<{tag}><position><point><x>{x}</x><y>{y}</y></point></position>\
             <orientation><exact>0</exact></orientation><time><exact>{k}</exact></time>\
             <velocity><exact>{v}</exact></velocity></{tag}>"
        )
    };
    let track = |id: i64, kind: &str, shape: &str, from: i64, to: i64, x0: f64, y: f64, v: f64| {
        let mut s = format!(
            "<dynamicObstacle id=\"{id}\"><type>{kind}</type><shape>{shape}</shape>{}<trajectory>",
            state("initialState", from, x0, y, v)
        );
        for k in from + 1..=to {
            s += &state("state", k, x0 + v * 0.1 * (k - from) as f64, y, v);
        }
        s + "</trajectory></dynamicObstacle>"
    };
    let rect =
        |l: f64, w: f64| format!("<rectangle><length>{l}</length><width>{w}</width></rectangle>");
    let lane = |id: i64, y0: f64| {
        format!(
            "<lanelet id=\"{id}\"><leftBound><point><x>0</x><y>{}</y></point><point><x>400</x><y>{}</y></point></leftBound>\
             <rightBound><point><x>0</x><y>{y0}</y></point><point><x>400</x><y>{y0}</y></point></rightBound>\
             <laneletType>urban</laneletType></lanelet>",
            y0 + 3.5,
            y0 + 3.5
        )
    };
    let mut x = String::from(
        "<?xml version=\"1.0\"?><commonRoad timeStepSize=\"0.1\" commonRoadVersion=\"2020a\" benchmarkID=\"ZAM_Test-1_1_T-1\">",
    );
    x += &lane(1, -1.75);
    x += &lane(2, 1.75);
    x += &track(10, "car", &rect(4.5, 1.9), 0, 140, 10.0, 0.0, 8.0);
    x += &track(11, "car", &rect(4.5, 1.9), 20, 60, 60.0, 3.5, 8.0);
    x += &track(
        12,
        "pedestrian",
        "<circle><radius>0.4</radius></circle>",
        0,
        100,
        150.0,
        7.0,
        1.0,
    );
    x += &track(13, "bicycle", &rect(1.8, 0.6), 0, 120, 40.0, 4.5, 5.0);
    x += "<staticObstacle id=\"20\"><type>parkedVehicle</type><shape>";
    x += &rect(4.5, 1.9);
    x += "</shape>";
    x += &state("initialState", 0, 200.0, 3.5, 0.0);
    x += "</staticObstacle></commonRoad>";
    x
}

#[test]
fn a_scene_with_pedestrians_and_static_obstacles_evaluates() {
    let scratch = common::tmpdir("eval_scene");
    let dir = scratch.path();
    std::fs::write(dir.join("scene.xml"), constructed_scene()).unwrap();
    std::fs::write(dir.join("broken.xml"), "<commonRoad timeStepSize=\"0.1\">").unwrap();
    let out_json = dir.join("r.json");
    let stdout = common::stdout_of_success(
        common::diver("eval_scene")
            .args([
                "eval",
                "--driver",
                "planner",
                "--driver",
                "expert",
                "--workers",
                "1",
            ])
            .arg("--checkpoint")
            .arg(shipped())
            .arg("--scenarios")
            .arg(dir.join("scene.xml"))
            .arg(dir.join("broken.xml"))
            .arg("--json")
            .arg(&out_json),
    );
    assert!(
        stdout.contains("pseudo-ego: dynamicObstacle 10"),
        "{stdout}"
    );
    assert!(stdout.contains("broken.xml: not evaluated"), "{stdout}");
    assert!(
        stdout.contains("obstacle 12: <circle> shape approximated"),
        "{stdout}"
    );
    let rows = json(&out_json);
    let rows = rows.as_array().unwrap();
    assert_eq!(rows.len(), 2);
    for r in rows {
        assert_eq!(r["episodes"], 1, "{r}");
        assert_eq!(r["open_loop"]["samples"], 1, "{r}");
    }
    // The expert row is paired with the planner's on the one episode both drove.
    assert!(rows[0].get("paired").is_none(), "{}", rows[0]);
    let p = &rows[1]["paired"];
    assert_eq!(
        (&p["episodes"], &p["samples"]),
        (&1.into(), &1.into()),
        "{p}"
    );
    assert_eq!(p["against"], shipped().display().to_string(), "{p}");
    let (a, b) = (
        rows[0]["closed_loop"]["driving_score"].as_f64().unwrap(),
        rows[1]["closed_loop"]["driving_score"].as_f64().unwrap(),
    );
    assert!(
        (p["driving_score_diff"].as_f64().unwrap() - (b - a)).abs() < 1e-12,
        "{p}"
    );
    assert!(stdout.contains("Paired against the first row"), "{stdout}");
    // The expert has no DIVER targets; the planner row gets its share of the expert's score.
    assert!(rows[1].get("targets").is_none(), "{}", rows[1]);
    assert!(rows[1].get("of_expert").is_none(), "{}", rows[1]);
    assert!(b > 0.0, "the expert scored 0: {}", rows[1]);
    assert!(
        (rows[0]["of_expert"].as_f64().unwrap() - a / b).abs() < 1e-12,
        "{}",
        rows[0]
    );
    assert!(
        stdout.contains("Driving score over the expert's"),
        "{stdout}"
    );
}
