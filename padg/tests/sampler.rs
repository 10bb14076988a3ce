//! Sampler: the stochastic step's log-prob is the hand-computed Gaussian density; the learner's
//! recomputation matches the rollout; deterministic sampling is bit-identical across runs and
//! thread counts.

#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is how a test reports

mod common;

use candle_core::Tensor;
use diver_padg::SamplerConfig;
use diver_padg::schedule::gaussian_log_density;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

fn to_vec(t: &Tensor) -> Vec<f32> {
    t.flatten_all().unwrap().to_vec1::<f32>().unwrap()
}

/// ᾱ_t straight from the paper's schedule: β = linspace(√1e-4, √0.02, 1000)².
fn alpha_bar(t: usize) -> f64 {
    (0..=t)
        .map(|i| {
            let s = 1e-4f64.sqrt() + (0.02f64.sqrt() - 1e-4f64.sqrt()) * i as f64 / 999.0;
            1.0 - s * s
        })
        .product()
}

#[test]
fn stochastic_log_prob_is_the_gaussian_density() {
    let fx = common::fixture(2, 1, 5);
    let ctx = fx.context();
    let sampler = SamplerConfig {
        trunc_step: 8,
        steps: 2,
        eta: 1.0,
        std_floor: 0.04,
        final_mean: false,
        anchor_noise: true,
    };
    let mut rng = ChaCha8Rng::seed_from_u64(99);
    let r = fx.model.sample(&ctx, &sampler, &mut rng).unwrap();
    assert_eq!(r.timesteps, vec![8, 4, 0]);
    let lp = to_vec(&r.log_probs);
    for (i, pair) in r.timesteps.windows(2).enumerate() {
        let (t, prev) = (pair[0], pair[1]);
        let x_t = r.chain.get(i).unwrap();
        let (x0, _) = fx
            .model
            .denoise(&ctx, &x_t, &[t], &ctx.anchors, None)
            .unwrap();
        let x0: Vec<f64> = to_vec(&x0)
            .iter()
            .map(|&v| f64::from(v.clamp(-1.0, 1.0)))
            .collect();
        let xt: Vec<f64> = to_vec(&x_t).iter().map(|&v| f64::from(v)).collect();
        let next: Vec<f64> = to_vec(&r.chain.get(i + 1).unwrap())
            .iter()
            .map(|&v| f64::from(v))
            .collect();
        let a_t = alpha_bar(t);
        let a_prev = if i + 1 == r.timesteps.len() - 1 {
            1.0
        } else {
            alpha_bar(prev)
        };
        let sigma = ((1.0 - a_prev) / (1.0 - a_t)).sqrt() * (1.0 - a_t / a_prev).sqrt();
        let std = sigma.max(0.04);
        for m in 0..2 {
            let mut want = 0.0;
            for k in 0..12 {
                let j = m * 12 + k;
                let eps = (xt[j] - a_t.sqrt() * x0[j]) / (1.0 - a_t).sqrt();
                let mu = a_prev.sqrt() * x0[j] + (1.0 - a_prev - sigma * sigma).sqrt() * eps;
                want += gaussian_log_density(next[j], mu, std);
            }
            let got = f64::from(lp[i * 2 + m]);
            assert!(
                (got - want).abs() < 1e-3 * want.abs().max(1.0),
                "step {i} mode {m}: {got} vs {want}"
            );
        }
    }
    let recomputed = fx
        .model
        .chain_log_prob(&ctx, &r.chain, &r.timesteps, &sampler)
        .unwrap();
    for (a, b) in to_vec(&recomputed).iter().zip(&lp) {
        assert!((a - b).abs() < 1e-4, "recomputed {a} vs rollout {b}");
    }
}

fn deterministic_bits(seed: u64) -> Vec<u32> {
    let fx = common::fixture(6, 2, 7);
    let ctx = fx.context();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let r = fx
        .model
        .sample(&ctx, &SamplerConfig::default(), &mut rng)
        .unwrap();
    let mut bits: Vec<u32> = to_vec(&r.chain).iter().map(|v| v.to_bits()).collect();
    bits.extend(to_vec(&r.scores).iter().map(|v| v.to_bits()));
    bits
}

#[test]
fn deterministic_sampling_is_bit_identical_across_runs() {
    assert_eq!(deterministic_bits(42), deterministic_bits(42));
    assert_ne!(
        deterministic_bits(42),
        deterministic_bits(43),
        "the seed must matter"
    );
}

/// Without anchor noise the rollout starts at √ᾱ·anchors, and a deterministic planner's modes
/// no longer depend on the seed; a stochastic one's steps still draw, the same draws as with
/// anchor noise (ε of x_T is drawn and dropped, so the streams line up).
#[test]
fn without_anchor_noise_the_rollout_starts_at_the_anchors() {
    let fx = common::fixture(6, 2, 7);
    let ctx = fx.context();
    let quiet = SamplerConfig {
        anchor_noise: false,
        ..SamplerConfig::default()
    };
    let run = |s: &SamplerConfig, seed: u64| {
        fx.model
            .sample(&ctx, s, &mut ChaCha8Rng::seed_from_u64(seed))
            .unwrap()
    };
    let a = run(&quiet, 42);
    let scale = alpha_bar(quiet.trunc_step).sqrt() as f32;
    let want: Vec<f32> = to_vec(&ctx.anchors).iter().map(|v| v * scale).collect();
    let start = to_vec(&a.chain.get(0).unwrap());
    assert_eq!(start.len(), want.len());
    for (g, w) in start.iter().zip(&want) {
        assert!((g - w).abs() < 1e-6, "x_T {g} vs √ᾱ·anchor {w}");
    }
    assert_eq!(
        to_vec(&a.chain),
        to_vec(&run(&quiet, 43).chain),
        "seed mattered"
    );
    assert_ne!(
        to_vec(&run(&SamplerConfig::default(), 42).chain),
        to_vec(&a.chain),
        "anchor noise changed nothing"
    );
    // Stochastic: the steps' noise is the same draw with and without anchor noise. A step's
    // log-prob is the Gaussian density of its draw ξ (−½|ξ|² − n ln σ − …), so the same ξ gives
    // the same log-prob whatever x_T was, and another seed's ξ another one.
    let noisy = SamplerConfig {
        eta: 1.0,
        ..SamplerConfig::default()
    };
    let drawn = SamplerConfig {
        anchor_noise: false,
        ..noisy
    };
    assert_eq!(
        noisy.deterministic(),
        quiet,
        "the deterministic planner's sampler"
    );
    let (p, q, r) = (run(&drawn, 5), run(&drawn, 6), run(&noisy, 5));
    assert_ne!(
        to_vec(&r.chain.get(0).unwrap()),
        to_vec(&p.chain.get(0).unwrap())
    );
    let first = |r: &diver_padg::sampler::Rollout| to_vec(&r.log_probs.get(0).unwrap());
    for (a, b) in first(&r).iter().zip(first(&p)) {
        assert!(
            (a - b).abs() < 1e-3 * a.abs().max(1.0),
            "step 0 drew {a} vs {b}"
        );
    }
    assert!(
        first(&p)
            .iter()
            .zip(first(&q))
            .any(|(a, b)| (a - b).abs() > 1e-2),
        "another seed drew the same noise"
    );
}

/// Child half of the thread-count test: prints the bits when asked to by the parent.
#[test]
#[ignore = "run by deterministic_sampling_is_bit_identical_across_thread_counts"]
fn determinism_child() {
    if let Ok(path) = std::env::var("PADG_DETERMINISM_OUT") {
        let bits = deterministic_bits(42);
        let text: Vec<String> = bits.iter().map(|b| b.to_string()).collect();
        std::fs::write(path, text.join(",")).unwrap();
    }
}

#[test]
fn deterministic_sampling_is_bit_identical_across_thread_counts() {
    let exe = std::env::current_exe().unwrap();
    let dir = std::env::temp_dir();
    let mut outputs = Vec::new();
    for threads in [1, 2] {
        let out = dir.join(format!("padg-det-{}-{threads}.txt", std::process::id()));
        let status = std::process::Command::new(&exe)
            .args([
                "--exact",
                "determinism_child",
                "--include-ignored",
                "--test-threads",
                "1",
            ])
            .env("RAYON_NUM_THREADS", threads.to_string())
            .env("PADG_DETERMINISM_OUT", &out)
            .status()
            .unwrap();
        assert!(status.success());
        outputs.push(std::fs::read_to_string(&out).unwrap());
        let _ = std::fs::remove_file(&out);
    }
    assert!(!outputs[0].is_empty());
    assert_eq!(outputs[0], outputs[1], "1 vs 2 threads differ");
}

/// With `final_mean` the executed modes are the last step's mean: the same seed gives the same
/// chain up to the last state, the last state differs from the drawn one by the floor noise
/// only (σ = 0.04 normalised, ≈ 1 m), and the last log-prob is the density at the mean.
#[test]
fn final_mean_executes_the_mean_of_the_last_step() {
    let fx = common::fixture(2, 1, 5);
    let ctx = fx.context();
    let drawn = SamplerConfig {
        eta: 1.0,
        final_mean: false,
        ..SamplerConfig::default()
    };
    let mean = SamplerConfig {
        final_mean: true,
        ..drawn
    };
    assert_eq!((drawn.actions(2), mean.actions(2)), (2, 1));
    let a = fx
        .model
        .sample(&ctx, &drawn, &mut ChaCha8Rng::seed_from_u64(4))
        .unwrap();
    let b = fx
        .model
        .sample(&ctx, &mean, &mut ChaCha8Rng::seed_from_u64(4))
        .unwrap();
    let s = a.timesteps.len() - 1;
    for i in 0..s {
        assert_eq!(
            to_vec(&a.chain.get(i).unwrap()),
            to_vec(&b.chain.get(i).unwrap()),
            "state {i}"
        );
    }
    let (xa, xb) = (
        to_vec(&a.chain.get(s).unwrap()),
        to_vec(&b.chain.get(s).unwrap()),
    );
    let rms = (xa
        .iter()
        .zip(&xb)
        .map(|(p, q)| (p - q).powi(2))
        .sum::<f32>()
        / xa.len() as f32)
        .sqrt();
    assert!((0.02..0.07).contains(&rms), "floor noise rms {rms}");
    // Density of the mean itself: −Σ (ln σ + ½ ln 2π) over the T·2 coordinates of a mode.
    let coords = (xa.len() / 2) as f64;
    let at_mean = -coords * (0.04f64.ln() + 0.5 * (2.0 * std::f64::consts::PI).ln());
    let lp = to_vec(&b.log_probs);
    for m in 0..2 {
        let got = f64::from(lp[(s - 1) * 2 + m]);
        assert!(
            (got - at_mean).abs() < 1e-3 * at_mean.abs(),
            "{got} vs {at_mean}"
        );
    }
}
