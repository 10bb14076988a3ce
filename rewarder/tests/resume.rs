//! Resuming the learner from a session's checkpoints: the newest readable one wins, a damaged
//! one is skipped for the one before, and none readable is an error naming each.

#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is how a test reports

mod common;

use diver_rewarder::checkpoint;
use diver_rewarder::learner::Learner;

fn resume_newest(dir: &std::path::Path) -> diver_rewarder::Result<(Learner, std::path::PathBuf)> {
    let l = common::learner(0);
    let cfg = l.model_config().clone();
    let anchors = diver_padg::Anchors::default_fan(cfg.modes, cfg.horizon, cfg.dt);
    Learner::resume_newest(cfg, anchors, l.config().clone(), dir)
}

/// A learner with checkpoints at steps 2 and 4 (versions 1 and 2) under `dir`.
fn two_checkpoints(dir: &std::path::Path) {
    let scenes = common::scenes(2, 50);
    let mut l = common::learner(5);
    let rollouts = l.sample_rollouts(&scenes, 1).unwrap();
    for _ in 0..2 {
        for _ in 0..2 {
            l.grpo_update(&rollouts).unwrap();
        }
        l.bump_weights_version();
        l.save_checkpoint(dir).unwrap();
    }
    assert_eq!(
        checkpoint::candidates(dir),
        [dir.join("step-00000004"), dir.join("step-00000002")]
    );
}

#[test]
fn the_newest_checkpoint_is_resumed() {
    let scratch = common::temp_dir("newest");
    let dir = scratch.path();
    two_checkpoints(dir);
    let (l, from) = resume_newest(dir).unwrap();
    assert_eq!(from, dir.join("step-00000004"));
    assert_eq!((l.step(), l.weights_version()), (4, 2));
}

#[test]
fn a_damaged_newest_checkpoint_falls_back_to_the_previous_one() {
    let scratch = common::temp_dir("damaged");
    let dir = scratch.path();
    two_checkpoints(dir);
    // One flipped byte deep inside the tensor data: still parses as safetensors, so only the
    // CRC recorded in state.json can tell.
    let weights = dir.join("step-00000004/weights.safetensors");
    let mut bytes = std::fs::read(&weights).unwrap();
    let at = bytes.len() - 100;
    bytes[at] ^= 0x40;
    std::fs::write(&weights, &bytes).unwrap();
    let (l, from) = resume_newest(dir).unwrap();
    assert_eq!(from, dir.join("step-00000002"));
    assert_eq!((l.step(), l.weights_version()), (2, 1));

    // Truncated (a half-copied file) and unparsable state: skipped as well.
    let older = dir.join("step-00000002/optimizer.safetensors");
    let bytes = std::fs::read(&older).unwrap();
    std::fs::write(&older, &bytes[..bytes.len() / 2]).unwrap();
    let err = resume_newest(dir)
        .err()
        .expect("nothing readable must fail");
    let msg = err.to_string();
    assert!(msg.contains("no readable checkpoint"), "{msg}");
    assert!(
        msg.contains("step-00000004") && msg.contains("step-00000002"),
        "{msg}"
    );
    assert!(msg.contains("CRC-32"), "{msg}");
}

#[test]
fn a_checkpoint_of_another_model_is_skipped() {
    let scratch = common::temp_dir("othermodel");
    let dir = scratch.path();
    two_checkpoints(dir);
    std::fs::write(dir.join("step-00000004/state.json"), b"{ not json").unwrap();
    let (_, from) = resume_newest(dir).unwrap();
    assert_eq!(from, dir.join("step-00000002"));
    // A bigger model cannot take these weights: every checkpoint is refused, by name.
    let mut cfg = common::tiny_config();
    cfg.d_model = 32;
    let anchors = diver_padg::Anchors::default_fan(cfg.modes, cfg.horizon, cfg.dt);
    let l = common::learner(0);
    let err = Learner::resume_newest(cfg, anchors, l.config().clone(), dir)
        .err()
        .expect("another model must be refused");
    assert!(err.to_string().contains("step-00000002"), "{err}");
}

#[test]
fn an_empty_folder_has_no_checkpoints() {
    let scratch = common::temp_dir("empty");
    let dir = scratch.path();
    assert!(!checkpoint::has_checkpoints(dir));
    assert!(!checkpoint::has_checkpoints(&dir.join("missing")));
    // An unfinished save (the temp folder of a crash mid-write) is not a checkpoint.
    std::fs::create_dir_all(dir.join(".step-00000009.tmp")).unwrap();
    assert!(!checkpoint::has_checkpoints(dir));
    assert!(resume_newest(dir).is_err());
}
