//! The online objective of issue #12 on small scene sets: rollouts drawn with another sampler
//! are refused (logged and counted, never trained on, never fatal), and GRPO with the paper's
//! hybrid loss and normalised rewards raises r_div without losing r_safe.

#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is how a test reports

mod common;

use diver_padg::SamplerConfig;
use diver_rewarder::frames::{PlanParts, plan_frame, scene_frame};
use diver_rewarder::ingest::Ingest;
use diver_rewarder::learner::{ImitationKind, Learner, LearnerConfig, RewardMeans};

/// A rollout sent through real `scene` / `plan` frames, the plan naming `sampler`.
fn through_frames(
    e: &diver_rewarder::experience::Experience,
    sampler: Option<SamplerConfig>,
    seq: u64,
) -> diver_rewarder::experience::Experience {
    let (m, t, _) = e.dims();
    let modes: Vec<f32> = e
        .modes
        .iter()
        .flatten()
        .flat_map(|p| [p[0], p[1]])
        .collect();
    let parts = PlanParts {
        modes: &modes,
        chain: &e.chain,
        log_probs: &e.log_probs,
        timesteps: &e.timesteps,
        m,
        t,
        weights_version: 0,
        sampler,
    };
    let mut ingest = Ingest::new(4, 4, 0.5);
    ingest.push_scene(scene_frame(&e.scene, e.n_ref_valid, seq, 3).unwrap());
    ingest
        .push_plan(plan_frame(&parts, seq, seq, 3).unwrap())
        .unwrap()
        .clone()
}

#[test]
fn rollouts_with_another_sampler_are_refused() {
    let mut l = common::learner(7);
    let own = l.config().sampler;
    assert!(own.final_mean && own.stochastic());
    let scenes = common::scenes(4, 70);
    let rollouts = l.sample_rollouts(&scenes, 1).unwrap();
    let noisy_last = SamplerConfig {
        final_mean: false,
        ..own
    };
    let other_floor = SamplerConfig {
        std_floor: own.std_floor * 2.0,
        ..own
    };
    let batch = vec![
        through_frames(&rollouts[0], Some(own), 1),
        through_frames(&rollouts[1], Some(noisy_last), 2),
        through_frames(&rollouts[2], None, 3),
        through_frames(&rollouts[3], Some(own), 4),
    ];
    let carried = batch[1].sampler.expect("the frame carries the sampler");
    assert!(
        !carried.final_mean && diver_padg::sampler_info::mismatch(&carried, &noisy_last).is_none()
    );
    assert!(l.sampler_mismatch(&batch[0]).is_none());
    let why = l.sampler_mismatch(&batch[1]).unwrap();
    assert!(why.contains("final_mean"), "{why}");

    // A mixed batch trains on the matching rollouts only and counts the others.
    let r = l.grpo_update(&batch).unwrap();
    assert_eq!((r.refused, r.refused_total, r.batch), (2, 2, 2));
    assert_eq!(l.step(), 1);

    // A batch of mismatches is an error the process logs and skips, and nothing is updated.
    let bad = vec![
        through_frames(&rollouts[0], Some(other_floor), 5),
        through_frames(&rollouts[1], None, 6),
    ];
    let e = l.grpo_update(&bad).unwrap_err();
    assert!(
        matches!(e, diver_rewarder::Error::Refused(_)),
        "{e}: expected a refusal"
    );
    assert_eq!((l.step(), l.refused_rollouts()), (1, 4));

    // The learner keeps training on good rollouts afterwards.
    let r = l.grpo_update(&batch[..1]).unwrap();
    assert_eq!((r.refused, r.refused_total, l.step()), (0, 4, 2));
}

/// Issue #12's GRPO test: after imitation (π_ref), 100 online updates with the default
/// hybrid objective (normalised L_match, adaptive β, score head) and the paper's reward
/// weights raise the mean r_div of fresh rollouts in every one of four learner seeds, by
/// ≥ 10 % on average, while the mean r_safe falls by at most 0.01 on average. One seed's
/// measurement (4 scenes × 8 rollouts) is noisy: across seeds 1–6 r_div rose ×1.07–1.40 in
/// every run while r_safe moved by −0.010 to +0.022 (measured with the route token; ±0.02
/// without), so a single seed's r_safe says little, and the test used to pass at seed 5 only
/// by its draw. At a 3× higher rate or after 40 updates r_div still rises but r_safe falls
/// by 0.02–0.04 (measured before), the trade-off the issue is about.
#[test]
fn grpo_raises_diversity_without_losing_safety() {
    let cfg = common::tiny_config();
    let scenes = common::scenes(4, 40);
    // The recipe's anchors: k-means over the training scenes' expert references (closer
    // together than the hand-made fan, so imitation alone leaves room for diversity).
    let refs: Vec<Vec<f32>> = scenes
        .iter()
        .flat_map(|(s, _)| {
            s.ref_gts
                .data
                .chunks_exact(cfg.horizon * 2)
                .map(<[f32]>::to_vec)
        })
        .collect();
    let centres = diver_padg::kmeans(&refs, cfg.modes, 20, 1).unwrap();
    let anchors = diver_padg::Anchors::new(cfg.modes, cfg.horizon, vec![centres]).unwrap();
    let measure = |l: &mut Learner| {
        let rollouts = l.sample_rollouts(&scenes, 8).unwrap();
        let rows: Vec<_> = rollouts.iter().map(|e| l.rewards(e)).collect();
        RewardMeans::of(&rows)
    };
    let (mut ratios, mut safe_changes) = (Vec::new(), Vec::new());
    for seed in 1..=4u64 {
        let mut lc = LearnerConfig::default();
        lc.schedule.base_lr = 1e-3;
        lc.schedule.warmup_steps = 2;
        lc.grpo.samplings = 2;
        let mut l = Learner::new(cfg.clone(), anchors.clone(), lc, seed).unwrap();
        for _ in 0..40 {
            l.imitation_update(&scenes, ImitationKind::Matching)
                .unwrap();
        }
        l.reset_reference().unwrap();
        let before = measure(&mut l);
        let mut betas = Vec::new();
        for _ in 0..100 {
            let batch = l.sample_rollouts(&scenes, 2).unwrap();
            let r = l.grpo_update(&batch).unwrap();
            assert!(r.loss_total.is_finite() && r.grpo.kl.is_finite());
            assert!(r.loss_match.is_finite() && r.loss_match > 0.0);
            betas.push(r.beta);
        }
        let after = measure(&mut l);
        eprintln!(
            "seed {seed}: r_div {:.3} → {:.3}, r_safe {:.3} → {:.3}, β {:?} → {:?}",
            before.div,
            after.div,
            before.safe,
            after.safe,
            betas.first(),
            betas.last()
        );
        assert!((0.0..=1.0).contains(&before.div) && (0.0..=1.0).contains(&after.div));
        assert!(
            after.div > before.div,
            "seed {seed}: r_div {:.3} → {:.3}",
            before.div,
            after.div
        );
        ratios.push(after.div / before.div);
        safe_changes.push(after.safe - before.safe);
    }
    let mean = |v: &[f32]| v.iter().sum::<f32>() / v.len() as f32;
    assert!(mean(&ratios) >= 1.1, "r_div ×{ratios:?}");
    assert!(
        mean(&safe_changes) >= -0.01,
        "r_safe fell on average: {safe_changes:?}"
    );
}
