//! Start-state perturbation (`SourceConfig::perturb`, `diver perception --perturb`): the same
//! seed displaces the ego the same way, another seed differently, scale 0 not at all, and the
//! displaced start is still on the road.

#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is how a test reports

use std::path::PathBuf;
use std::sync::Arc;

use diver_perception::scenarios::{Catalog, Family, Perturbation};
use diver_perception::scene::{SceneSource, SourceConfig};
use diver_perception::world::VehicleState;

fn data() -> PathBuf {
    std::env::var_os("DIVER_DATA").map_or_else(
        || PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../../shared/data")),
        Into::into,
    )
}

fn starts(catalog: &Arc<Catalog>, seed: u64, scale: f64) -> Vec<VehicleState> {
    let cfg = SourceConfig {
        worlds: 4,
        seed,
        families: vec![Family::CarFollowing, Family::Overtaking],
        perturb: Perturbation::scaled(scale),
        ..SourceConfig::default()
    };
    let src = SceneSource::new(cfg, catalog.clone()).unwrap_or_else(|e| panic!("{e}"));
    for w in src.worlds() {
        assert!(
            !w.is_off_road(&w.ego_box()),
            "perturbed start is off the road"
        );
    }
    src.worlds().map(|w| w.ego).collect()
}

#[test]
fn perturbation_is_seeded_and_off_at_zero() {
    let catalog = Arc::new(Catalog::open(&data()).unwrap_or_else(|e| panic!("{e}")));
    let clean = starts(&catalog, 21, 0.0);
    let a = starts(&catalog, 21, 1.0);
    let b = starts(&catalog, 21, 1.0);
    assert_eq!(a, b, "the same seed perturbed the starts differently");
    let moved = clean
        .iter()
        .zip(&a)
        .filter(|(c, p)| {
            (c.pose.position() - p.pose.position()).norm() > 1e-3
                || (c.pose.yaw - p.pose.yaw).abs() > 1e-4
                || (c.speed - p.speed).abs() > 1e-4
        })
        .count();
    assert!(moved >= 3, "only {moved} of 4 starts were perturbed");
    for (c, p) in clean.iter().zip(&a) {
        let d = (c.pose.position() - p.pose.position()).norm();
        assert!(
            d <= 1.0 + 1e-9,
            "lateral offset {d} m beyond the 1 m maximum"
        );
        assert!((c.pose.yaw - p.pose.yaw).abs() <= 0.15 + 1e-9);
    }
    let other = starts(&catalog, 22, 1.0);
    let clean_other = starts(&catalog, 22, 0.0);
    let deltas = |c: &[VehicleState], p: &[VehicleState]| -> Vec<f64> {
        c.iter().zip(p).map(|(c, p)| p.speed - c.speed).collect()
    };
    assert_ne!(
        deltas(&clean, &a),
        deltas(&clean_other, &other),
        "another seed drew the same perturbation"
    );
}
