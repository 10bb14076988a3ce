//! Missed detections are coasted by the episode's tracker (`sensors/tracker.rs`): an agent the
//! detector misses stays in the agent tokens near where it is, for `max_coast` frames and no
//! longer, and coasting draws no random numbers, so the detection noise of every later frame
//! is the same with or without it.

use std::collections::BTreeSet;
use std::path::PathBuf;

use diver_geom::P2;
use diver_perception::expert::{ExpertConfig, plan};
use diver_perception::scenarios::{Catalog, Family, build};
use diver_perception::sensors::{DetectionModel, Detections, Tracker};
use diver_perception::world::{World, WorldConfig};
use rand::{RngCore, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn data() -> PathBuf {
    std::env::var_os("DIVER_DATA").map_or_else(
        || PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../../shared/data")),
        Into::into,
    )
}

const NA: usize = 32;

fn ids(d: &Detections) -> BTreeSet<i64> {
    (0..d.n_detected)
        .map(|k| d.agents[k * 10 + 9] as i64)
        .collect()
}

/// Each reported agent's distance (m) from where it really is.
fn errors(world: &World, d: &Detections) -> Vec<f64> {
    let pose = world.ego.pose;
    (0..d.n_detected)
        .map(|k| {
            let row = &d.agents[k * 10..k * 10 + 10];
            let id = row[9] as i64;
            let agent = world
                .agents
                .iter()
                .find(|a| a.id == id)
                .unwrap_or_else(|| panic!("row {k}: no agent {id}"));
            let at = pose.to_world(P2::new(f64::from(row[0]), f64::from(row[1])));
            (at - agent.pose.position()).norm()
        })
        .collect()
}

fn step(world: &mut World) {
    let out = plan(world, &ExpertConfig::default());
    world.set_plan(&out.gt);
    world.advance();
}

/// A car-following world (it has a lead car) on the shared data.
fn car_following() -> World {
    let catalog = Catalog::open(&data()).unwrap_or_else(|e| panic!("{e}"));
    build(&catalog, Family::CarFollowing, 7, &WorldConfig::default())
        .unwrap_or_else(|e| panic!("{e}"))
}

/// A detector that misses nothing.
fn sees_all() -> DetectionModel {
    DetectionModel {
        p_miss: 0.0,
        p_miss_occluded: 0.0,
        ..DetectionModel::default()
    }
}

/// A detector that misses everything, its tracker coasting for `max_coast` frames.
fn blind(max_coast: usize) -> DetectionModel {
    DetectionModel {
        p_miss: 1.0,
        p_miss_occluded: 1.0,
        max_coast,
        ..DetectionModel::default()
    }
}

#[test]
fn a_missed_agent_is_coasted_for_max_coast_frames_and_the_noise_stream_is_unchanged() {
    let mut world = car_following();
    let sees_all = sees_all();
    let (mut rng_coast, mut rng_none) =
        (ChaCha8Rng::seed_from_u64(1), ChaCha8Rng::seed_from_u64(1));
    let (mut coasting, mut not_coasting) = (Tracker::default(), Tracker::default());
    let seen = sees_all.detect(&world, &mut rng_coast, &mut coasting, NA, 5, 1);
    let seen_too = sees_all.detect(&world, &mut rng_none, &mut not_coasting, NA, 5, 1);
    assert_eq!(seen, seen_too);
    assert!(seen.n_detected >= 1, "car following has a lead car");
    let first = ids(&seen);

    for frame in 1..=4 {
        step(&mut world);
        let c = blind(3).detect(&world, &mut rng_coast, &mut coasting, NA, 5, 1);
        let n = blind(0).detect(&world, &mut rng_none, &mut not_coasting, NA, 5, 1);
        assert_eq!(
            n.n_detected, 0,
            "frame {frame}: a blind detector without tracks sees nothing"
        );
        if frame <= 3 {
            assert!(c.n_detected >= 1, "frame {frame}: the tracks are coasted");
            assert!(
                ids(&c).is_subset(&first),
                "frame {frame}: only tracked agents"
            );
            let err = errors(&world, &c);
            // Constant velocity from the last detection: within a metre after 0.5 s (noise
            // and the lead's acceleration), growing with the frames coasted.
            if frame == 1 {
                assert!(err.iter().all(|e| *e < 1.0), "frame 1 errors {err:.2?}");
            }
            eprintln!("frame {frame}: {} coasted, errors {err:.2?}", c.n_detected);
        } else {
            assert_eq!(c.n_detected, 0, "frame {frame}: past max_coast 3");
            assert!(coasting.is_empty());
        }
        // Coasting draws nothing: both streams are where they would be without tracking.
        let mut a = rng_coast.clone();
        let mut b = rng_none.clone();
        assert_eq!(a.next_u64(), b.next_u64(), "frame {frame}");
    }
}

#[test]
fn a_detection_restarts_the_coast() {
    let mut world = car_following();
    let (sees_all, blind) = (sees_all(), blind(1));
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    let mut tracker = Tracker::default();
    let first = ids(&sees_all.detect(&world, &mut rng, &mut tracker, NA, 5, 1));
    for (frame, detector, coasted) in [
        (1, blind, true),
        (2, sees_all, false),
        (3, blind, true),
        (4, blind, false),
    ] {
        step(&mut world);
        let d = detector.detect(&world, &mut rng, &mut tracker, NA, 5, 1);
        if detector == blind {
            assert_eq!(d.n_detected >= 1, coasted, "frame {frame}");
            if coasted {
                assert!(ids(&d).is_subset(&first));
            }
        }
    }
}
