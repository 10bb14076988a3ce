//! The planner: reproducible plans, checkpoint round trip, atomic weight swap with rejection.

#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is how a test reports

use diver_padg::synthetic::{SyntheticSizes, synthetic_scene};
use diver_padg::{Anchors, PadgConfig, SamplerConfig, save_checkpoint, weights_to_safetensors};
use diver_planner::{
    Planner, PlannerConfig, PlannerError, SelectionLimits, SelectionWeights, WeightsOrigin,
};

fn config(seed: u64, eta: f64) -> PlannerConfig {
    PlannerConfig {
        model: PadgConfig::default(),
        sampler: SamplerConfig {
            eta,
            ..SamplerConfig::default()
        },
        weights: SelectionWeights::default(),
        limits: SelectionLimits::default(),
        seed,
        forward_only: false,
        drive: diver_planner::Drive::Sampled,
    }
}

fn planner(seed: u64, eta: f64) -> Planner {
    let cfg = config(seed, eta);
    let anchors = Anchors::default_fan(cfg.model.modes, cfg.model.horizon, cfg.model.dt);
    Planner::new(cfg, anchors, None).unwrap()
}

/// `diver planner`'s flags, as the binary parses them.
#[derive(clap::Parser)]
struct Cli {
    #[command(flatten)]
    args: diver_planner::PlannerArgs,
}

/// The planner `diver planner FLAGS…` builds.
fn from_flags(flags: &[&str]) -> Planner {
    use clap::Parser;
    let cli = Cli::try_parse_from(std::iter::once("planner").chain(flags.iter().copied())).unwrap();
    diver_planner::planner_from_args(&cli.args).unwrap()
}

fn scene(seed: u64) -> diver_padg::SceneInputs {
    synthetic_scene(&PadgConfig::default(), &SyntheticSizes::default(), seed)
}

#[test]
fn plans_are_reproducible_and_shaped_like_the_plan_frame() {
    for eta in [0.0, 1.0] {
        let p = planner(3, eta);
        let s = scene(8);
        let seed = p.frame_seed(17);
        assert_eq!(seed, p.frame_seed(17));
        assert_ne!(seed, p.frame_seed(18));
        let a = p.plan(&s, seed).unwrap();
        let b = p.plan(&s, seed).unwrap();
        assert_eq!(a, b, "same scene + seed must give the same plan");
        assert_eq!(a.modes.len(), 6 * 6 * 2);
        assert_eq!(a.chain.len(), 3 * 6 * 6 * 2);
        assert_eq!(a.log_probs.len(), 2 * 6);
        assert_eq!(a.timesteps, vec![8, 4, 0]);
        assert_eq!(a.stochastic, eta > 0.0);
        assert_eq!(
            &a.trajectory[..],
            &a.modes[a.chosen * 12..(a.chosen + 1) * 12]
        );
        assert!(a.modes.iter().chain(&a.log_probs).all(|v| v.is_finite()));
        let batched = p.plan_batch(&[s.clone(), scene(9)], &[seed, 5]).unwrap();
        for (x, y) in batched[0].modes.iter().zip(&a.modes) {
            assert!((x - y).abs() < 1e-3, "batched plan differs: {x} vs {y}");
        }
    }
}

#[test]
fn checkpoint_save_load_gives_identical_plans() {
    let trained = planner(11, 1.0);
    let path =
        std::env::temp_dir().join(format!("planner-ckpt-{}.safetensors", std::process::id()));
    save_checkpoint(trained.varmap(), &path).unwrap();
    let cfg = config(99, 1.0);
    let anchors = Anchors::default_fan(6, 6, 0.5);
    let loaded = Planner::new(cfg, anchors, Some(&path)).unwrap();
    let _ = std::fs::remove_file(&path);
    assert!(matches!(loaded.origin(), WeightsOrigin::Checkpoint(_)));
    let s = scene(4);
    assert_eq!(
        trained.plan(&s, 7).unwrap().modes,
        loaded.plan(&s, 7).unwrap().modes
    );
    assert_ne!(
        planner(99, 1.0).plan(&s, 7).unwrap().modes,
        loaded.plan(&s, 7).unwrap().modes
    );
}

#[test]
fn bad_weights_are_rejected_and_the_planner_keeps_planning() {
    let mut p = planner(1, 0.0);
    let s = scene(2);
    let before = p.plan(&s, 3).unwrap();
    let other = planner(2, 0.0);
    let good = weights_to_safetensors(other.varmap()).unwrap();

    assert!(matches!(
        p.swap_weights(b"not safetensors", 1),
        Err(PlannerError::Padg(_))
    ));
    // a model of another size: every name matches, the shapes do not
    let small = diver_padg::PadgConfig {
        d_model: 32,
        n_heads: 2,
        ..PadgConfig::default()
    };
    let (vm, _) = diver_padg::build_seeded(&small, 0, &candle_core::Device::Cpu).unwrap();
    let wrong_shapes = weights_to_safetensors(&vm).unwrap();
    let err = p.swap_weights(&wrong_shapes, 1).unwrap_err();
    assert!(err.to_string().contains("shape"), "{err}");
    assert_eq!(p.weights_version(), 0);
    assert_eq!(
        p.plan(&s, 3).unwrap(),
        before,
        "a rejected swap must leave the weights alone"
    );

    p.swap_weights(&good, 5).unwrap();
    assert_eq!(p.weights_version(), 5);
    let swapped = p.plan(&s, 3).unwrap();
    assert_ne!(swapped.modes, before.modes);
    assert_eq!(swapped.weights_version, 5);
    assert_eq!(swapped.modes, other.plan(&s, 3).unwrap().modes);

    let stale = weights_to_safetensors(planner(1, 0.0).varmap()).unwrap();
    assert!(matches!(
        p.swap_weights(&stale, 5),
        Err(PlannerError::StaleWeights { got: 5, live: 5 })
    ));
    assert!(matches!(
        p.swap_weights(&stale, 4),
        Err(PlannerError::StaleWeights { .. })
    ));
    assert_eq!(p.plan(&s, 3).unwrap().modes, swapped.modes);
}

/// The no-reversing projection (`--reversing`, on for the deterministic planner): every
/// published mode is its own projection, the chain and log-probs are what the sampler drew, and
/// the untrained weights' modes (which do step backwards) are changed only where they reverse.
#[test]
fn forward_only_publishes_modes_that_never_reverse_and_keeps_the_chain() {
    let s = scene(8);
    let raw_planner = planner(3, 1.0);
    let seed = raw_planner.frame_seed(17);
    let raw = raw_planner.plan(&s, seed).unwrap();
    let cfg = PlannerConfig {
        forward_only: true,
        ..config(3, 1.0)
    };
    let anchors = Anchors::default_fan(cfg.model.modes, cfg.model.horizon, cfg.model.dt);
    let fwd = Planner::new(cfg, anchors, None)
        .unwrap()
        .plan(&s, seed)
        .unwrap();
    assert_eq!(fwd.chain, raw.chain);
    assert_eq!(fwd.log_probs, raw.log_probs);
    let mut expected = raw.modes.clone();
    expected
        .chunks_exact_mut(12)
        .for_each(diver_planner::forward_only::project);
    assert_eq!(fwd.modes, expected);
    assert_ne!(
        fwd.modes, raw.modes,
        "the untrained modes do reverse somewhere"
    );
    for mode in fwd.modes.chunks_exact(12) {
        let mut again = mode.to_vec();
        diver_planner::forward_only::project(&mut again);
        assert_eq!(again, mode, "a projected mode is its own projection");
    }
    assert_eq!(
        &fwd.trajectory[..],
        &fwd.modes[fwd.chosen * 12..(fwd.chosen + 1) * 12]
    );
    // `diver planner` projects by default, a `--stochastic` one (GRPO's rollouts) does not;
    // `--reversing` overrides either.
    for (argv, projects) in [
        (&["planner"][..], true),
        (&["planner", "--stochastic"][..], false),
        (
            &["planner", "--stochastic", "--reversing", "project"][..],
            true,
        ),
        (&["planner", "--reversing", "allow"][..], false),
    ] {
        let p = from_flags(&argv[1..]);
        assert_eq!(p.config().forward_only, projects, "{argv:?}");
    }
}

/// `--anchor-noise auto` (the default) starts the deterministic planner from the anchors, so
/// one scene plans the same modes whatever the frame's seed; a `--stochastic` planner, or
/// `--anchor-noise on`, noises them as DiffusionDrive does.
#[test]
fn the_deterministic_planner_plans_without_anchor_noise_by_default() {
    let build = from_flags;
    let noise = |p: &Planner| p.config().sampler.anchor_noise;
    let quiet = build(&[]);
    assert!(!noise(&quiet));
    assert!(noise(&build(&["--stochastic"])));
    assert!(noise(&build(&["--anchor-noise", "on"])));
    assert!(!noise(&build(&["--stochastic", "--anchor-noise", "off"])));
    let s = scene(8);
    let a = quiet.plan(&s, quiet.frame_seed(1)).unwrap();
    let b = quiet.plan(&s, quiet.frame_seed(2)).unwrap();
    assert_eq!(
        a.modes, b.modes,
        "the frame's seed moved a deterministic plan"
    );
    let noisy = build(&["--anchor-noise", "on"]);
    let c = noisy.plan(&s, noisy.frame_seed(1)).unwrap();
    let d = noisy.plan(&s, noisy.frame_seed(2)).unwrap();
    assert_ne!(c.modes, d.modes, "anchor noise did not reach the plan");
    use clap::Parser;
    assert!(Cli::try_parse_from(["planner", "--anchor-noise", "sometimes"]).is_err());
}

/// `--execute deterministic`: the world drives the plan the deterministic planner (`diver
/// eval`) makes of the scene, while the published modes, chain, log-probs and sampler are the
/// stochastic planner's bit for bit (the learner's group); `chosen` is the group's mode nearest
/// the driven plan. Without `--stochastic` it is the deterministic planner.
#[test]
fn execute_deterministic_drives_the_evaluated_plan_and_publishes_the_group() {
    let group = from_flags(&["--stochastic"]);
    let eval = from_flags(&[]);
    let both = from_flags(&["--stochastic", "--execute", "deterministic"]);
    let mut apart = 0;
    for k in 0..6 {
        let s = scene(8 + k);
        let seed = both.frame_seed(17 + k);
        let g = group.plan(&s, seed).unwrap();
        let d = eval.plan(&s, seed).unwrap();
        let b = both.plan(&s, seed).unwrap();
        assert!(b.drives_deterministic && !g.drives_deterministic && !d.drives_deterministic);
        assert_eq!(b.modes, g.modes);
        assert_eq!(b.scores, g.scores);
        assert_eq!(b.chain, g.chain);
        assert_eq!(b.log_probs, g.log_probs);
        assert_eq!(b.selection, g.selection);
        assert_eq!(b.sampler, g.sampler);
        assert!(b.stochastic);
        assert_eq!(
            b.trajectory, d.trajectory,
            "drives what the evaluated planner drives"
        );
        assert_eq!(b.brake.is_some(), d.brake.is_some());
        let driven_mode = &d.modes[d.chosen * 12..(d.chosen + 1) * 12];
        assert_eq!(
            b.chosen,
            diver_planner::planner::nearest_mode(&b.modes, driven_mode)
        );
        if b.trajectory[..] != b.modes[b.chosen * 12..(b.chosen + 1) * 12] {
            apart += 1;
        }
        let plain = from_flags(&["--execute", "deterministic"])
            .plan(&s, seed)
            .unwrap();
        assert_eq!(plain, d);
    }
    assert!(
        apart > 0,
        "the driven plan was exactly a sampled mode in every scene"
    );
}

#[test]
fn the_nearest_mode_is_by_mean_waypoint_distance_and_never_a_non_finite_one() {
    use diver_planner::planner::nearest_mode;
    // two modes of two waypoints
    let modes = [0.0, 0.0, 1.0, 0.0, 0.0, 3.0, 1.0, 3.0];
    assert_eq!(nearest_mode(&modes, &[0.0, 0.5, 1.0, 0.5]), 0);
    assert_eq!(nearest_mode(&modes, &[0.0, 2.0, 1.0, 2.0]), 1);
    let nan = [f32::NAN, 0.0, 1.0, 0.0, 0.0, 3.0, 1.0, 3.0];
    assert_eq!(nearest_mode(&nan, &[0.0, 0.5, 1.0, 0.5]), 1);
}
