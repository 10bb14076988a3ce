//! The world's agent forecast (`agent_future`, what the rewards score against): on a recorded
//! scene it is the log, on a reactive scene it is what the world itself then does while the
//! ego keeps its plan, and the scene frame carries it in the ego frame, nearest first.

#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is how a test reports

use std::path::PathBuf;
use std::sync::Arc;

use diver_bus::schema::scene;
use diver_geom::P2;
use diver_perception::scenarios::build::build;
use diver_perception::scenarios::{Catalog, Family};
use diver_perception::scene::{SceneSource, SourceConfig};
use diver_perception::world::forecast::agent_forecast;
use diver_perception::world::{Behaviour, WorldConfig};

fn data() -> PathBuf {
    std::env::var_os("DIVER_DATA").map_or_else(
        || PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../../shared/data")),
        Into::into,
    )
}

fn catalog() -> Catalog {
    Catalog::open(&data()).unwrap_or_else(|e| panic!("{e}"))
}

#[test]
fn a_recorded_scene_is_forecast_by_its_log() {
    let catalog = catalog();
    let cfg = WorldConfig::default();
    let world = build(&catalog, Family::Recorded, 3, &cfg).unwrap_or_else(|e| panic!("{e}"));
    let every = cfg.substeps() as i64;
    let forecast = agent_forecast(&world, cfg.horizon, usize::MAX);
    let mut checked = 0;
    for f in &forecast {
        assert_eq!(f.poses.len(), cfg.horizon + 1);
        let Behaviour::Replay { track } = &world.agents[f.index].behaviour else {
            panic!("a recorded scene replays every agent");
        };
        for (k, pose) in f.poses.iter().enumerate() {
            let logged = track.state_at(world.step + k as i64 * every);
            assert_eq!(pose.is_some(), logged.is_some(), "agent {} at {k}", f.index);
            if let (Some(p), Some(s)) = (pose, logged) {
                assert!((p.position() - s.position).norm() < 1e-9);
                checked += 1;
            }
        }
    }
    assert!(checked > 20, "only {checked} forecast samples checked");
    // Nearest over the horizon first.
    let ego = world.ego.pose.position();
    let near: Vec<f64> = forecast
        .iter()
        .map(|f| {
            f.poses
                .iter()
                .flatten()
                .map(|p| (p.position() - ego).norm())
                .fold(f64::INFINITY, f64::min)
        })
        .collect();
    assert!(near.windows(2).all(|w| w[0] <= w[1]), "{near:?}");
}

/// With the ego keeping the plan it last adopted, the world runs on exactly as forecast:
/// IDM followers, lane changes and give-way stops included.
#[test]
fn a_reactive_scene_is_forecast_by_running_the_world() {
    let catalog = catalog();
    let cfg = WorldConfig::default();
    let mut checked = 0;
    for (family, seed) in [(Family::CarFollowing, 1), (Family::GiveWay, 2)] {
        let mut world = build(&catalog, family, seed, &cfg).unwrap_or_else(|e| panic!("{e}"));
        // A plan to hold: straight on at the current speed.
        let v = world.ego.speed.max(2.0);
        let plan: Vec<P2> = (1..=cfg.horizon)
            .map(|k| P2::new(v * cfg.plan_dt * k as f64, 0.0))
            .collect();
        world.set_plan(&plan);
        let forecast = agent_forecast(&world, cfg.horizon, usize::MAX);
        let mut ahead = world.clone();
        for k in 1..=cfg.horizon {
            if ahead.advance().is_some() {
                break;
            }
            for f in &forecast {
                let a = &ahead.agents[f.index];
                assert_eq!(
                    f.poses[k],
                    a.active.then_some(a.pose),
                    "{family:?} agent {}",
                    f.index
                );
                checked += 1;
            }
        }
    }
    assert!(checked > 10, "only {checked} samples checked");
}

#[test]
fn the_scene_frame_carries_the_forecast_in_the_ego_frame() {
    let cfg = SourceConfig {
        worlds: 1,
        seed: 4,
        threads: 1,
        families: vec![Family::Recorded],
        ..SourceConfig::default()
    };
    let (na, horizon) = (cfg.scene.na, cfg.world.horizon);
    let mut src = SceneSource::new(cfg, Arc::new(catalog())).unwrap_or_else(|e| panic!("{e}"));
    let frame = src.frames().remove(0);
    let world = src.worlds().next().unwrap();
    let t = frame.tensor(scene::AGENT_FUTURE.name).unwrap();
    assert_eq!(t.shape, vec![na, horizon + 1, scene::future::LEN]);
    let data = frame.f32(scene::AGENT_FUTURE.name).unwrap();
    let forecast = agent_forecast(world, horizon, na);
    assert!(!forecast.is_empty());
    let row = |i: usize, k: usize| {
        let at = (i * (horizon + 1) + k) * scene::future::LEN;
        &data[at..at + scene::future::LEN]
    };
    for (i, f) in forecast.iter().enumerate() {
        for (k, p) in f.poses.iter().enumerate() {
            let r = row(i, k);
            match p {
                Some(p) => {
                    let local = world.ego.pose.to_local(p.position());
                    assert_eq!(r[scene::future::VALID], 1.0);
                    assert!((f64::from(r[scene::future::X]) - local.x).abs() < 1e-3);
                    assert!((f64::from(r[scene::future::Y]) - local.y).abs() < 1e-3);
                    assert_eq!(r[scene::future::LENGTH], f.length as f32);
                }
                None => assert_eq!(r[scene::future::VALID], 0.0),
            }
        }
    }
    // Padding rows are never valid.
    for i in forecast.len()..na {
        assert!((0..=horizon).all(|k| row(i, k)[scene::future::VALID] == 0.0));
    }
}

/// `--no-agent-future` (what `diver train cache` passes) leaves the tensor out and changes no
/// other tensor: the forecast runs on a copy, the world itself is not advanced by it.
#[test]
fn without_the_forecast_the_frame_is_the_same_less_the_tensor() {
    let frames = |no_future: bool| {
        let mut words = vec![
            "--worlds",
            "1",
            "--threads",
            "1",
            "--seed",
            "7",
            "--driver",
            "expert",
        ];
        if no_future {
            words.push("--no-agent-future");
        }
        let data = data();
        let data = data.to_str().unwrap().to_string();
        let mut argv: Vec<String> = words.into_iter().map(str::to_string).collect();
        argv.extend(["--data".to_string(), data]);
        let args = diver_perception::process::args_from(argv).unwrap();
        let mut src = diver_perception::process::source(&args).unwrap_or_else(|e| panic!("{e}"));
        let mut out = Vec::new();
        for _ in 0..5 {
            out.extend(src.frames());
            src.apply(&[None]).unwrap();
        }
        out
    };
    let (with, without) = (frames(false), frames(true));
    assert_eq!(with.len(), without.len());
    for (a, b) in with.iter().zip(&without) {
        assert!(a.tensor(scene::AGENT_FUTURE.name).is_some());
        assert!(b.tensor(scene::AGENT_FUTURE.name).is_none());
        let rest: Vec<_> = a
            .tensors
            .iter()
            .filter(|t| t.name != scene::AGENT_FUTURE.name)
            .collect();
        assert_eq!(rest, b.tensors.iter().collect::<Vec<_>>());
    }
}
