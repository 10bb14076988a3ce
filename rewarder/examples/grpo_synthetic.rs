//! Offline GRPO on seeded synthetic scenes (no perception needed): writes `grpo_synthetic.csv`
//! and reward / Div PNG curves into the given folder.
//! `cargo run -p diver-rewarder --example grpo_synthetic -- OUT_DIR STEPS`

#![allow(clippy::unwrap_used, clippy::expect_used)] // a short example: a failure panics with its cause

use diver_padg::synthetic::{SyntheticSizes, synthetic_scene};
use diver_padg::{Anchors, PadgConfig};
use diver_rewarder::curves::Curves;
use diver_rewarder::learner::{ImitationScene, Learner, LearnerConfig};

fn main() -> anyhow::Result<()> {
    let mut args = std::env::args().skip(1);
    let out = std::path::PathBuf::from(
        args.next()
            .unwrap_or_else(|| "sessions/grpo-synthetic".into()),
    );
    let steps: usize = args.next().map(|s| s.parse()).transpose()?.unwrap_or(60);
    std::fs::create_dir_all(&out)?;
    let cfg = PadgConfig::default();
    let anchors = Anchors::default_fan(cfg.modes, cfg.horizon, cfg.dt);
    let mut lc = LearnerConfig::default();
    lc.grpo.samplings = 2;
    lc.schedule.base_lr = std::env::var("LR")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(1e-4);
    // Optional third argument: λ_match (0 = pure GRPO).
    if let Some(l) = args.next() {
        lc.grpo.lambda_match = l.parse()?;
        lc.score_weight = 0.0;
    }
    let mut learner = Learner::new(cfg.clone(), anchors, lc, 7)?;
    let sizes = SyntheticSizes::default();
    let scenes: Vec<ImitationScene> = (0..16)
        .map(|i| (synthetic_scene(&cfg, &sizes, 500 + i), sizes.ref_gts))
        .collect();
    let mut curves = Curves::new(&[
        "step",
        "reward",
        "r_div",
        "r_safe",
        "r_tc",
        "r_lk",
        "div_mean",
        "kl",
        "clip_fraction",
    ]);
    for step in 0..steps {
        let batch: Vec<ImitationScene> = (0..2)
            .map(|k| scenes[(2 * step + k) % scenes.len()].clone())
            .collect();
        let rollouts = learner.sample_rollouts(&batch, 2)?;
        let r = learner.grpo_update(&rollouts)?;
        let w = &r.rewards;
        curves.push(&[
            step as f64,
            f64::from(w.total),
            f64::from(w.div),
            f64::from(w.safe),
            f64::from(w.tc),
            f64::from(w.lk),
            r.div.mean,
            f64::from(r.grpo.kl),
            f64::from(r.grpo.clip_fraction),
        ])?;
        println!(
            "step {step:3} reward {:.3} div {:.3} kl {:.5} clip {:.2}",
            w.total, r.div.mean, r.grpo.kl, r.grpo.clip_fraction
        );
    }
    curves.write_csv(&out.join("grpo_synthetic.csv"))?;
    let smooth = (steps / 10).max(1);
    curves.write_png(
        &out.join("grpo_synthetic_reward.png"),
        "reward",
        "step",
        &["reward", "r_div", "r_safe", "r_lk"],
        smooth,
    )?;
    curves.write_png(
        &out.join("grpo_synthetic_div.png"),
        "Div^(t)",
        "step",
        &["div_mean"],
        smooth,
    )?;
    Ok(())
}
