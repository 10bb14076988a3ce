//! The learner on a tiny PADG: log-probs agree with the planner's sampler, KL starts at zero,
//! updates move the weights, a checkpoint resumes bit-identically.

#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is how a test reports

mod common;

use diver_rewarder::checkpoint::var_tensors;
use diver_rewarder::learner::ImitationKind;

fn weights(l: &diver_rewarder::learner::Learner) -> Vec<(String, Vec<f32>)> {
    let mut w: Vec<(String, Vec<f32>)> = var_tensors(l.varmap())
        .unwrap()
        .into_iter()
        .map(|(k, t)| (k, t.flatten_all().unwrap().to_vec1::<f32>().unwrap()))
        .collect();
    w.sort_by(|a, b| a.0.cmp(&b.0));
    w
}

#[test]
fn recomputed_log_probs_match_the_sampler_and_kl_starts_at_zero() {
    let mut l = common::learner(1);
    let scenes = common::scenes(2, 10);
    let rollouts = l.sample_rollouts(&scenes, 2).unwrap();
    assert_eq!(rollouts.len(), 4);
    // The learner's own step means give the published log-probs back (same weights).
    let mismatch = l.log_prob_mismatch(&rollouts).unwrap();
    assert!(mismatch < 1e-6, "mean squared log-prob mismatch {mismatch}");
    // …and agree with Padg::chain_log_prob.
    let padg = l
        .padg_chain_log_prob(&rollouts)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap();
    let published: Vec<f32> = {
        let (m, _, s) = rollouts[0].dims();
        (0..s)
            .flat_map(|si| {
                rollouts
                    .iter()
                    .map(move |e| (0..m).map(|mi| e.log_probs[si * m + mi]).sum::<f32>())
            })
            .collect()
    };
    for (a, b) in padg.iter().zip(&published) {
        assert!((a - b).abs() < 1e-3 * (1.0 + b.abs()), "{a} vs {b}");
    }
    let mut l2 = common::learner(1);
    let report = l2.grpo_update(&rollouts[..2]).unwrap();
    // π_θ = π_ref before the first update: the KL term is exactly zero, ratios are one.
    assert_eq!(report.grpo.kl, 0.0);
    assert!(
        (report.grpo.ratio_mean - 1.0).abs() < 1e-4,
        "{}",
        report.grpo.ratio_mean
    );
    assert_eq!(report.grpo.clip_fraction, 0.0);
    assert!(report.loss_total.is_finite());
    let second = l2.grpo_update(&rollouts[2..]).unwrap();
    assert!(
        second.grpo.kl > 0.0,
        "after one update π_θ moved away from π_ref"
    );
}

#[test]
fn imitation_updates_reduce_the_matching_loss() {
    let mut l = common::learner(2);
    let scenes = common::scenes(2, 20);
    let before = l.imitation_loss(&scenes, ImitationKind::Matching).unwrap();
    for _ in 0..15 {
        l.imitation_update(&scenes, ImitationKind::Matching)
            .unwrap();
    }
    let after = l.imitation_loss(&scenes, ImitationKind::Matching).unwrap();
    assert!(after < before, "matching loss {before} → {after}");
    let r = l.imitation_update(&scenes, ImitationKind::L1).unwrap();
    assert!(r.loss_imitation.is_finite() && r.grad_norm > 0.0);
}

/// `--replay-cache`: L_match of a GRPO update is taken over the replayed imitation scenes,
/// not the rollouts' own. With the GRPO term off, updates on rollouts of one scene set must
/// lower the matching loss of *other* scenes (the replay's), which they only can through the
/// replay; the report says what L_match was over.
#[test]
fn grpo_updates_take_the_matching_loss_over_replayed_scenes() {
    let cfg = common::tiny_config();
    let anchors = diver_padg::Anchors::default_fan(cfg.modes, cfg.horizon, cfg.dt);
    let mut lc = diver_rewarder::learner::LearnerConfig::default();
    lc.schedule.base_lr = 1e-2;
    lc.schedule.warmup_steps = 2;
    lc.grpo.lambda_rl = 0.0;
    // L_match alone: online it is normalised by the references' scale (≈ 10³ m² on these
    // scenes), so the score loss would otherwise outweigh it.
    lc.score_weight = 0.0;
    let mut l = diver_rewarder::learner::Learner::new(cfg, anchors, lc, 5).unwrap();
    let online = common::scenes(2, 50);
    let replay = common::scenes(3, 500);
    let rollouts = l.sample_rollouts(&online, 1).unwrap();
    let own = l.grpo_update(&rollouts).unwrap();
    assert_eq!((own.match_scenes, own.replayed), (2, false));
    let before = l.imitation_loss(&replay, ImitationKind::Matching).unwrap();
    for _ in 0..20 {
        let r = l.grpo_update_with(&rollouts, Some(&replay)).unwrap();
        assert_eq!((r.match_scenes, r.replayed, r.batch), (3, true, 2));
        assert!(r.loss_match.is_finite() && r.loss_match > 0.0);
    }
    let after = l.imitation_loss(&replay, ImitationKind::Matching).unwrap();
    eprintln!("replayed scenes' matching loss {before:.1} → {after:.1}");
    assert!(
        after < 0.7 * before,
        "replayed scenes' matching loss {before} → {after}"
    );
    // An empty replay falls back to the rollouts' scenes.
    let r = l.grpo_update_with(&rollouts, Some(&[])).unwrap();
    assert_eq!((r.match_scenes, r.replayed), (2, false));
}

#[test]
fn checkpoint_resumes_bit_identically() {
    let scratch = common::temp_dir("resume");
    let dir = scratch.path();
    let scenes = common::scenes(2, 30);
    let mut a = common::learner(3);
    let rollouts = a.sample_rollouts(&scenes, 1).unwrap();
    for _ in 0..2 {
        a.grpo_update(&rollouts).unwrap();
    }
    a.bump_weights_version();
    let ck = a.save_checkpoint(dir).unwrap();
    for _ in 0..2 {
        a.grpo_update(&rollouts).unwrap();
        a.imitation_update(&scenes, ImitationKind::Matching)
            .unwrap();
    }
    let cfg = a.model_config().clone();
    let anchors = diver_padg::Anchors::default_fan(cfg.modes, cfg.horizon, cfg.dt);
    let mut b =
        diver_rewarder::learner::Learner::resume(cfg, anchors, a.config().clone(), dir).unwrap();
    assert!(ck.ends_with("step-00000002"));
    assert_eq!((b.step(), b.weights_version()), (2, 1));
    for _ in 0..2 {
        b.grpo_update(&rollouts).unwrap();
        b.imitation_update(&scenes, ImitationKind::Matching)
            .unwrap();
    }
    assert_eq!(a.step(), b.step());
    let (wa, wb) = (weights(&a), weights(&b));
    assert_eq!(wa.len(), wb.len());
    for ((na, va), (nb, vb)) in wa.iter().zip(&wb) {
        assert_eq!(na, nb);
        let same = va.iter().zip(vb).all(|(x, y)| x.to_bits() == y.to_bits());
        assert!(same, "{na} differs after resume");
    }
}

/// The point of the learner: GRPO on the diversity reward spreads the modes that imitation
/// pulled onto the references. As in the pipeline, imitation comes first and becomes π_ref;
/// fresh rollouts of the same scenes are scored before and after on-policy GRPO updates
/// (λ_div only and no matching term, so the signal is the one the paper adds to imitation),
/// and the mean (normalised) r_div over four learner seeds must rise clearly. With the
/// default λ_match = 1 the matching term pulls the modes back onto the references and 60
/// updates move r_div by −0.05 to +0.04 (seeds 1–6, measured), so it is left out here; the
/// hybrid objective has its own test (`grpo_online.rs`).
#[test]
fn grpo_updates_raise_the_diversity_reward() {
    let cfg = common::tiny_config();
    let anchors = diver_padg::Anchors::default_fan(cfg.modes, cfg.horizon, cfg.dt);
    let scenes = common::scenes(2, 40);
    let mean_div = |l: &mut diver_rewarder::learner::Learner| {
        let rollouts = l.sample_rollouts(&scenes, 8).unwrap();
        let rows: Vec<_> = rollouts.iter().map(|e| l.rewards(e)).collect();
        diver_rewarder::learner::RewardMeans::of(&rows).div
    };
    let mut rises = Vec::new();
    for seed in 1..=4u64 {
        let mut lc = diver_rewarder::learner::LearnerConfig::default();
        lc.schedule.base_lr = 1e-3;
        lc.schedule.warmup_steps = 2;
        lc.rewards.lambda_div = 1.0;
        lc.rewards.lambda_safe = 0.0;
        lc.rewards.lambda_tc = 0.0;
        lc.rewards.lambda_lk = 0.0;
        lc.grpo.samplings = 2;
        lc.grpo.lambda_match = 0.0;
        let mut l =
            diver_rewarder::learner::Learner::new(cfg.clone(), anchors.clone(), lc, seed).unwrap();
        for _ in 0..40 {
            l.imitation_update(&scenes, ImitationKind::Matching)
                .unwrap();
        }
        l.reset_reference().unwrap();
        let before = mean_div(&mut l);
        for _ in 0..60 {
            let batch = l.sample_rollouts(&scenes, 2).unwrap();
            let r = l.grpo_update(&batch).unwrap();
            assert!(r.loss_total.is_finite() && r.grpo.kl.is_finite());
        }
        let after = mean_div(&mut l);
        eprintln!("seed {seed}: mean r_div {before:.3} → {after:.3}");
        rises.push(after - before);
    }
    // r_div is normalised (∈ [0, 1], issue #12) and starts near 0.8 with the hand-made fan,
    // so the rise is asked for in absolute terms (measured over seeds 1–4: +0.12 on average,
    // −0.02 to +0.25 per seed).
    let mean = rises.iter().sum::<f32>() / rises.len() as f32;
    assert!(
        mean > 0.05,
        "mean r_div rise {mean:.3} after 60 GRPO updates ({rises:?})"
    );
}

/// A weights file carries the anchors it was trained with (issue #12): k-means anchors given
/// to the learner come back from the file's metadata, so a planner or learner started from it
/// needs no separate anchors file.
#[test]
fn weights_file_carries_its_anchors() {
    let cfg = common::tiny_config();
    let trajs: Vec<Vec<f32>> = (0..12)
        .map(|i| {
            (1..=cfg.horizon)
                .flat_map(|k| {
                    [
                        k as f32 * (1.0 + i as f32 * 0.5),
                        (i % 3) as f32 * 0.3 * k as f32,
                    ]
                })
                .collect()
        })
        .collect();
    let centres = diver_padg::kmeans(&trajs, cfg.modes, 20, 3).unwrap();
    let anchors = diver_padg::Anchors::new(cfg.modes, cfg.horizon, vec![centres]).unwrap();
    assert_ne!(
        anchors,
        diver_padg::Anchors::default_fan(cfg.modes, cfg.horizon, cfg.dt)
    );
    let l = diver_rewarder::learner::Learner::new(
        cfg,
        anchors.clone(),
        diver_rewarder::learner::LearnerConfig::default(),
        1,
    )
    .unwrap();
    let bytes = l.weights_file().unwrap();
    let back = diver_padg::Anchors::from_safetensors(&bytes).unwrap();
    assert_eq!(back, Some(anchors));
    let bare = l.weights_safetensors().unwrap();
    assert_eq!(diver_padg::Anchors::from_safetensors(&bare).unwrap(), None);
}

/// The inference path (what `diver planner` plans: η = 0 from the anchors) is validated, not
/// only the training path's loss: it is deterministic, the executed (top-scored) mode is never
/// closer than the best mode, and imitation brings the best mode closer to the expert GT
/// (measured 4.91 → 1.94 m after 150 updates; after 40 it was still 5.43 m, worse than the
/// initialisation, while the training-path loss already fell — the mismatch issue #12 names).
#[test]
fn imitation_improves_the_inference_path() {
    let mut l = common::learner(11);
    let scenes = common::scenes(4, 90);
    let before = l.inference_metrics(&scenes).unwrap();
    assert_eq!(before, l.inference_metrics(&scenes).unwrap());
    assert!(before.min_ade <= before.top_ade && before.scenes == 4);
    for _ in 0..150 {
        l.imitation_update(&scenes, ImitationKind::Matching)
            .unwrap();
    }
    let after = l.inference_metrics(&scenes).unwrap();
    eprintln!(
        "inference min ADE {:.3} → {:.3} m",
        before.min_ade, after.min_ade
    );
    assert!(
        after.min_ade < before.min_ade * 0.8,
        "min ADE {:.3} → {:.3} m",
        before.min_ade,
        after.min_ade
    );
}

#[test]
fn reference_dropout_outside_zero_one_is_refused() {
    for bad in [-0.1f32, 1.5, f32::NAN] {
        let cfg = diver_padg::PadgConfig::default();
        let anchors = diver_padg::Anchors::default_fan(cfg.modes, cfg.horizon, cfg.dt);
        let lc = diver_rewarder::learner::LearnerConfig {
            ref_dropout: bad,
            ..Default::default()
        };
        let err = diver_rewarder::learner::Learner::new(cfg, anchors, lc, 1)
            .err()
            .unwrap_or_else(|| panic!("ref_dropout {bad} accepted"));
        assert!(err.to_string().contains("ref_dropout"), "{err}");
    }
}
