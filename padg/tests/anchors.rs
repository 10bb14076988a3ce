//! Anchors: k-means recovers separated clusters; files round-trip.

#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is how a test reports

use diver_padg::{Anchors, train_anchors};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

#[test]
fn kmeans_recovers_three_manoeuvres() {
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    let centres = [0.0f32, 3.5, -3.5];
    let mut trajs = Vec::new();
    let mut cmds = Vec::new();
    for i in 0..300 {
        let lat = centres[i % 3];
        let t: Vec<f32> = (1..=6)
            .flat_map(|k| {
                [
                    5.0 * k as f32 * 0.5 + rng.random_range(-0.2..0.2),
                    lat * k as f32 / 6.0,
                ]
            })
            .collect();
        trajs.push(t);
        cmds.push([1, 0, 2][i % 3]);
    }
    let a = train_anchors(&trajs, None, 3, 6, 9).unwrap();
    let mut finals: Vec<f32> = (0..3).map(|m| a.for_command(1)[m * 12 + 11]).collect();
    finals.sort_by(f32::total_cmp);
    for (got, want) in finals.iter().zip([-3.5, 0.0, 3.5]) {
        assert!((got - want).abs() < 0.05, "{finals:?}");
    }
    let per = train_anchors(&trajs, Some(&cmds), 3, 6, 9).unwrap();
    assert!(per.per_command());
    let path = std::env::temp_dir().join(format!("anchors-{}.json", std::process::id()));
    per.save(&path).unwrap();
    assert_eq!(Anchors::load(&path).unwrap(), per);
    let _ = std::fs::remove_file(&path);
    assert!(train_anchors(&trajs[..2], None, 3, 6, 0).is_err());
}
