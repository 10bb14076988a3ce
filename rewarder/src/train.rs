//! Offline training: `diver train il` (matching loss or the single-GT L1 baseline),
//! `diver train anchors` (k-means of expert trajectories) and `diver train grpo` (GRPO on the
//! scenes of a recorded session). Each writes weights, a checkpoint, a CSV of its curves and
//! PNG plots into `--out`.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::Context;
use indicatif::{ProgressBar, ProgressStyle};
use rand::SeedableRng;
use rand::seq::{IndexedRandom, SliceRandom};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use crate::curves::Curves;
use crate::learner::{ImitationKind, ImitationScene, Learner};
use crate::session::{self, SessionReader};
use crate::setup::ModelArgs;
use crate::stream::Batches;

/// Imitation learns from scratch at a rate ten times the online GRPO default (5e-5); this is
/// the rate `models/padg-il.safetensors` was trained with.
pub const IL_DEFAULT_LR: f64 = 5e-4;

/// `diver train il` (learning rate 5e-4 unless `--lr` or `--learner-config` says otherwise).
#[derive(clap::Args, Debug, Clone)]
pub struct TrainIlArgs {
    /// Recorded session(s) (MCAP) whose scene frames carry the expert GT and reference GTs.
    #[arg(long, required_unless_present_any = ["expert_frames", "cache"])]
    pub session: Vec<PathBuf>,
    /// Instead of a session: run expert-driven perception worlds in-process for this many
    /// scene frames (2 worlds, every scenario family, seeded by `--seed`).
    #[arg(long, conflicts_with_all = ["session", "cache"])]
    pub expert_frames: Option<u64>,
    /// Instead of a session: stream the shards of scene caches (`diver train cache --out
    /// DIR`; repeat for several, e.g. expert + DAgger) through a shuffle buffer; the first
    /// `--val-scenes` scenes of the last shard are the held-out set (the split is the caches').
    #[arg(long, conflicts_with_all = ["session", "split"])]
    pub cache: Vec<PathBuf>,
    /// With `--cache`: scenes in the shuffle buffer (with the validation scenes, all that is
    /// held in memory; ~100 kB each).
    #[arg(long, default_value_t = 2000, requires = "cache")]
    pub shuffle_buffer: usize,
    /// With `--cache`: scenes where the expert pulls out or sets off (`decisions.rs`) are drawn
    /// this many times as often (1 = as they come).
    #[arg(long, default_value_t = 1, requires = "cache", value_parser = clap::value_parser!(u64).range(1..=100))]
    pub oversample_decisions: u64,
    /// With `--cache`: how many times an epoch reads each cache, one count per `--cache` in
    /// their order (default: once each). The stream draws a shard in proportion to the frames
    /// it has left, so `--cache-repeats 3,1` makes the first cache three times as frequent in
    /// every batch as its size alone would (e.g. the expert cache among DAgger rounds).
    #[arg(long, value_delimiter = ',', requires = "cache", value_parser = clap::value_parser!(u32).range(1..=100))]
    pub cache_repeats: Vec<u32>,
    /// With `--cache`: held-out scenes (from the last shard).
    #[arg(long, default_value_t = 256, requires = "cache")]
    pub val_scenes: usize,
    /// With `--cache --kmeans-anchors`: expert GTs sampled (seeded shard order) for k-means.
    #[arg(long, default_value_t = 20_000, requires = "cache")]
    pub anchor_sample: usize,
    /// Imitation loss: the paper's matching loss, or the L1 single-GT baseline.
    #[arg(long, value_enum, default_value = "matching")]
    pub loss: ImitationKind,
    #[arg(long, default_value_t = 1000)]
    pub steps: u64,
    /// Scenes per update.
    #[arg(long, default_value_t = 8)]
    pub batch: usize,
    /// Fraction of scenes held out for the validation curve (with `--cache`: `--val-scenes`).
    #[arg(long, default_value_t = 0.1)]
    pub val_fraction: f64,
    /// Evaluate the validation loss every N steps.
    #[arg(long, default_value_t = 50)]
    pub eval_every: u64,
    /// With `--expert-frames`: the split whose CommonRoad files and seed range the expert
    /// worlds use (recorded in the weights' metadata, so `diver eval` can refuse it).
    #[arg(long, requires = "expert_frames")]
    pub split: Option<String>,
    /// Split file for `--split` (default: the built-in splits/v1.toml).
    #[arg(long, requires = "split")]
    pub splits: Option<PathBuf>,
    #[arg(long, default_value = "sessions/train-il")]
    pub out: PathBuf,
    /// Anchors from k-means (k = M) over the training scenes' expert GTs (DiffusionDrive's
    /// recipe; the held-out scenes are not used), written to `OUT/anchors.json` and stored in
    /// the weights' metadata. Ignored when `--anchors` names a file.
    #[arg(long)]
    pub kmeans_anchors: bool,
    /// With `--kmeans-anchors`: one anchor set per navigation command (left, straight,
    /// right), each clustered from the GTs of its command's scenes. The global set of the
    /// shipped IL is six nearly straight lines at different speeds, so at junctions the model
    /// has no turning anchor to denoise from; per-command sets did not help on `val` though
    /// (issue #12: the recipe's IL + 2 DAgger rounds 0.578 against 0.601, give-way off-road
    /// 0.74 against 0.72), so the recipe keeps the global set.
    #[arg(long, requires = "kmeans_anchors")]
    pub per_command_anchors: bool,
    #[command(flatten)]
    pub model: ModelArgs,
    /// Set by the binary: written into the weights files' metadata.
    #[arg(skip)]
    pub provenance: Option<crate::Provenance>,
}

/// `diver train anchors`.
#[derive(clap::Args, Debug, Clone)]
pub struct TrainAnchorsArgs {
    #[arg(long, required = true)]
    pub session: Vec<PathBuf>,
    /// Anchors (modes); default: the model configuration's M.
    #[arg(long)]
    pub modes: Option<usize>,
    /// One anchor set per navigation command.
    #[arg(long)]
    pub per_command: bool,
    #[arg(long, default_value = "sessions/anchors.json")]
    pub out: PathBuf,
    #[command(flatten)]
    pub model: ModelArgs,
}

/// `diver train grpo`.
#[derive(clap::Args, Debug, Clone)]
pub struct TrainGrpoArgs {
    #[arg(long, required = true)]
    pub session: Vec<PathBuf>,
    #[arg(long, default_value_t = 200)]
    pub steps: u64,
    /// Scenes per update.
    #[arg(long, default_value_t = 2)]
    pub batch: usize,
    /// Repeated samplings G per scene (group = M·G modes).
    #[arg(long, default_value_t = 4)]
    pub samplings: usize,
    /// Train on the recorded plans instead of fresh rollouts of the current policy.
    #[arg(long)]
    pub recorded_plans: bool,
    #[arg(long, default_value = "sessions/train-grpo")]
    pub out: PathBuf,
    #[command(flatten)]
    pub model: ModelArgs,
    /// Set by the binary: written into the weights files' metadata.
    #[arg(skip)]
    pub provenance: Option<crate::Provenance>,
}

/// What an offline run ended with.
#[derive(Debug, Clone, Serialize)]
pub struct TrainSummary {
    /// Held-out scenes planned on the inference path (imitation only).
    pub inference: Option<crate::learner::InferenceMetrics>,
    pub steps: u64,
    pub scenes: usize,
    pub rejected_frames: usize,
    /// The most scenes held in memory at once (the whole set in memory; buffer + validation
    /// scenes when streaming a cache).
    pub resident_scenes: usize,
    /// Imitation updates per second of the training loop (validation included).
    pub steps_per_s: f64,
    pub first_loss: f32,
    pub last_loss: f32,
    pub weights: PathBuf,
}

fn bar(steps: u64, what: &str) -> ProgressBar {
    let pb = ProgressBar::new(steps);
    let style =
        ProgressStyle::with_template("{prefix} [{elapsed_precise}] {wide_bar} {pos}/{len} {msg}")
            .unwrap_or_else(|_| ProgressStyle::default_bar());
    pb.set_style(style);
    pb.set_prefix(what.to_string());
    pb
}

fn session_frames(
    reader: &dyn SessionReader,
    paths: &[PathBuf],
    topics: &[&str],
) -> anyhow::Result<Vec<(String, diver_bus::OwnedFrame)>> {
    let mut all = Vec::new();
    for p in paths {
        all.extend(
            reader
                .frames(p, topics)
                .with_context(|| format!("reading {}", p.display()))?,
        );
    }
    Ok(all)
}

/// Scenes grouped by their tensor counts (a batch needs equal NA, NL, NE, NC, H, W); the
/// largest group is kept.
fn uniform_scenes(scenes: Vec<ImitationScene>) -> Vec<ImitationScene> {
    let mut groups: BTreeMap<Vec<usize>, Vec<ImitationScene>> = BTreeMap::new();
    for s in scenes {
        groups
            .entry(crate::stream::shape_key(&s))
            .or_default()
            .push(s);
    }
    let n_groups = groups.len();
    let best = groups
        .into_values()
        .max_by_key(Vec::len)
        .unwrap_or_default();
    if n_groups > 1 {
        tracing::warn!(
            groups = n_groups,
            kept = best.len(),
            "scenes of different sizes: training on the largest group"
        );
    }
    best
}

fn write_weights(learner: &Learner, out: &Path) -> anyhow::Result<PathBuf> {
    let path = out.join("weights.safetensors");
    std::fs::write(&path, learner.weights_file()?)
        .with_context(|| format!("writing {}", path.display()))?;
    learner.save_checkpoint(&out.join("checkpoints"))?;
    Ok(path)
}

/// `diver train il` on recorded sessions, read by `reader`.
pub fn train_il(args: &TrainIlArgs, reader: &dyn SessionReader) -> anyhow::Result<TrainSummary> {
    anyhow::ensure!(
        !args.session.is_empty(),
        "train il needs --session FILE (or --expert-frames N from the diver binary)"
    );
    let frames = session_frames(reader, &args.session, &[diver_bus::topics::SCENE.name])?;
    let (scenes, rejected) = session::imitation_scenes(&frames);
    let mut s = train_il_on(args, scenes)?;
    s.rejected_frames += rejected;
    Ok(s)
}

/// `diver train il` on scenes from any source (e.g. expert-driven worlds run in-process).
pub fn train_il_on(
    args: &TrainIlArgs,
    scenes: Vec<ImitationScene>,
) -> anyhow::Result<TrainSummary> {
    let mut scenes = uniform_scenes(scenes);
    anyhow::ensure!(
        scenes.len() >= 2,
        "need at least 2 scenes, got {}",
        scenes.len()
    );
    let mut rng = ChaCha8Rng::seed_from_u64(args.model.seed);
    scenes.shuffle(&mut rng);
    let n_val = ((scenes.len() as f64 * args.val_fraction).round() as usize).min(scenes.len() - 1);
    let val: Vec<ImitationScene> = scenes.drain(..n_val).collect();
    let n_train = scenes.len();
    // Taken only when k-means anchors are asked for (the held-out scenes are not used).
    let trajectories: Vec<(Vec<f32>, i32)> = if args.kmeans_anchors && args.model.anchors.is_none()
    {
        scenes
            .iter()
            .map(|(s, _)| (s.gt.data.clone(), s.command))
            .collect()
    } else {
        Vec::new()
    };
    let mut batches = crate::stream::InMemory::new(scenes);
    run_il(
        args,
        val,
        n_train,
        move || Ok(trajectories),
        &mut batches,
        &mut rng,
    )
}

/// `diver train il --cache`: the cache's shards streamed through a shuffle buffer.
pub fn train_il_cached(
    args: &TrainIlArgs,
    cache: &crate::stream::SceneCache,
) -> anyhow::Result<TrainSummary> {
    let mut rng = ChaCha8Rng::seed_from_u64(args.model.seed);
    let (val, val_frames) = crate::stream::validation(cache, args.val_scenes)?;
    anyhow::ensure!(!val.is_empty(), "the cache's last shard has no valid scene");
    let key = val.first().map(crate::stream::shape_key);
    let val: Vec<ImitationScene> = val
        .into_iter()
        .filter(|s| Some(crate::stream::shape_key(s)) == key)
        .collect();
    let mut anchor_rng = ChaCha8Rng::seed_from_u64(args.model.seed ^ 0x616e_6368_6f72);
    let sample = args.anchor_sample;
    let anchors = || crate::stream::anchor_sample(cache, sample, val_frames, &mut anchor_rng);
    let mut batches =
        crate::stream::Streamed::new(cache, args.shuffle_buffer, val_frames, val.len(), key)
            .with_oversampled_decisions(
                args.oversample_decisions as usize,
                args.model.padg_config()?.dt,
            );
    let n_train = cache.training_frames(val_frames as u64) as usize;
    let mut s = run_il(args, val, n_train, anchors, &mut batches, &mut rng)?;
    s.rejected_frames += batches.rejected();
    tracing::info!(
        epochs = batches.epochs,
        peak_resident = s.resident_scenes,
        scenes_read = batches.scenes_read,
        decisions_read = batches.decisions_read,
        oversample_decisions = args.oversample_decisions,
        "streamed the cache"
    );
    Ok(s)
}

/// The imitation loop shared by every source: learning rate, k-means anchors (from
/// `anchor_gts`, the training scenes' expert GTs, only when asked), updates on `batches`, the
/// validation curve on `val`, weights, checkpoint, curves.
fn run_il(
    args: &TrainIlArgs,
    val: Vec<ImitationScene>,
    n_train: usize,
    anchor_gts: impl FnOnce() -> anyhow::Result<Vec<(Vec<f32>, i32)>>,
    batches: &mut dyn crate::stream::Batches,
    rng: &mut ChaCha8Rng,
) -> anyhow::Result<TrainSummary> {
    let mut setup = args.model.load()?;
    if args.model.lr.is_none() && args.model.learner_config.is_none() {
        setup.learner.schedule.base_lr = IL_DEFAULT_LR;
    }
    if setup.learner.schedule.decay_steps == 0 {
        setup.learner.schedule.decay_steps = args
            .steps
            .saturating_sub(setup.learner.schedule.warmup_steps);
    }
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    if args.kmeans_anchors && args.model.anchors.is_none() {
        let (trajectories, commands): (Vec<Vec<f32>>, Vec<i32>) = anchor_gts()?.into_iter().unzip();
        setup.anchors = diver_padg::train_anchors(
            &trajectories,
            args.per_command_anchors.then_some(commands.as_slice()),
            setup.padg.modes,
            setup.padg.horizon,
            args.model.seed,
        )?;
        let path = args.out.join("anchors.json");
        setup.anchors.save(&path)?;
        tracing::info!(path = %path.display(), scenes = trajectories.len(), "k-means anchors from the training scenes");
    }
    let mut learner = setup.new_learner()?;
    if let Some(p) = &args.provenance {
        learner.set_provenance(p.clone());
    }
    let mut curves = Curves::new(&[
        "step",
        "loss",
        "loss_imitation",
        "loss_score",
        "val_loss",
        "val_min_ade",
        "lr",
    ]);
    let pb = bar(args.steps, "train il");
    let (mut first, mut last, mut val_loss) = (f32::NAN, f32::NAN, f64::NAN);
    let mut val_min_ade = f64::NAN;
    let started = std::time::Instant::now();
    for step in 0..args.steps {
        let batch = batches.next_batch(rng, args.batch)?;
        let r = learner.imitation_update(&batch, args.loss)?;
        if step == 0 {
            first = r.loss_imitation;
        }
        last = r.loss_imitation;
        if !val.is_empty()
            && (step.is_multiple_of(args.eval_every.max(1)) || step + 1 == args.steps)
        {
            let chunk: Vec<ImitationScene> =
                val.iter().take(args.batch.max(1) * 2).cloned().collect();
            val_loss = f64::from(learner.imitation_loss(&chunk, args.loss)?);
            // The inference path (η = 0 from the anchors, what the planner runs), whose
            // error the training path's noisy-reference loss does not show.
            val_min_ade = learner.inference_metrics(&chunk)?.min_ade;
        }
        curves.push(&[
            step as f64,
            f64::from(r.loss_total),
            f64::from(r.loss_imitation),
            f64::from(r.loss_score),
            val_loss,
            val_min_ade,
            r.lr,
        ])?;
        pb.set_message(format!("loss {:.4} val {:.4}", r.loss_imitation, val_loss));
        pb.inc(1);
    }
    pb.finish();
    let steps_per_s = args.steps as f64 / started.elapsed().as_secs_f64().max(1e-9);
    tracing::info!(steps = args.steps, steps_per_s, "imitation loop done");
    curves.write_csv(&args.out.join("il_curves.csv"))?;
    let smooth = (curves.len() / 50).max(1);
    curves.write_png(
        &args.out.join("il_loss.png"),
        "imitation loss",
        "step",
        &["loss_imitation", "val_loss"],
        smooth,
    )?;
    let weights = write_weights(&learner, &args.out)?;
    // The whole held-out set on the inference path, once at the end.
    let inference = (!val.is_empty())
        .then(|| learner.inference_metrics(&val))
        .transpose()?;
    if let Some(i) = &inference {
        tracing::info!(
            scenes = i.scenes,
            min_ade = i.min_ade,
            top_ade = i.top_ade,
            div_avg = i.div.mean,
            "held-out scenes on the inference path (deterministic, from the anchors)"
        );
    }
    let resident_scenes = batches.peak_resident().max(val.len());
    Ok(TrainSummary {
        inference,
        steps: args.steps,
        scenes: n_train + val.len(),
        rejected_frames: 0,
        resident_scenes,
        steps_per_s,
        first_loss: first,
        last_loss: last,
        weights,
    })
}

/// `diver train anchors`: k-means over the GTs of recorded scenes.
pub fn train_anchors(
    args: &TrainAnchorsArgs,
    reader: &dyn SessionReader,
) -> anyhow::Result<PathBuf> {
    let setup = args.model.load()?;
    let frames = session_frames(reader, &args.session, &[diver_bus::topics::SCENE.name])?;
    let (scenes, _) = session::imitation_scenes(&frames);
    let trajectories: Vec<Vec<f32>> = scenes.iter().map(|(s, _)| s.gt.data.clone()).collect();
    let commands: Vec<i32> = scenes.iter().map(|(s, _)| s.command).collect();
    let modes = args.modes.unwrap_or(setup.padg.modes);
    let anchors = diver_padg::train_anchors(
        &trajectories,
        args.per_command.then_some(commands.as_slice()),
        modes,
        setup.padg.horizon,
        args.model.seed,
    )?;
    if let Some(dir) = args.out.parent() {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    anchors.save(&args.out)?;
    tracing::info!(path = %args.out.display(), scenes = scenes.len(), modes, "anchors written");
    Ok(args.out.clone())
}

/// `diver train grpo` on recorded sessions.
pub fn train_grpo(
    args: &TrainGrpoArgs,
    reader: &dyn SessionReader,
) -> anyhow::Result<TrainSummary> {
    let mut setup = args.model.load()?;
    let topics = [diver_bus::topics::SCENE.name, diver_bus::topics::PLAN.name];
    let frames = session_frames(reader, &args.session, &topics)?;
    let (scenes, rejected_scenes) = session::imitation_scenes(&frames);
    let scenes = uniform_scenes(scenes);
    let recorded = if args.recorded_plans {
        session::rollouts(frames, setup.padg.dt)
    } else {
        (Vec::new(), 0)
    };
    setup.learner.grpo.samplings = if args.recorded_plans {
        1
    } else {
        args.samplings.max(1)
    };
    let mut learner = setup.new_learner()?;
    if let Some(p) = &args.provenance {
        learner.set_provenance(p.clone());
    }
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    anyhow::ensure!(
        if args.recorded_plans {
            !recorded.0.is_empty()
        } else {
            !scenes.is_empty()
        },
        "the session holds no usable {}",
        if args.recorded_plans {
            "scene + plan pairs"
        } else {
            "scenes"
        }
    );
    let mut curves = Curves::new(&[
        "step",
        "loss",
        "loss_rl",
        "loss_match",
        "kl",
        "clip_fraction",
        "reward",
        "r_div",
        "r_safe",
        "r_tc",
        "r_lk",
        "div_mean",
    ]);
    let mut rng = ChaCha8Rng::seed_from_u64(args.model.seed ^ 0x6772_706f);
    let pb = bar(args.steps, "train grpo");
    let (mut first, mut last) = (f32::NAN, f32::NAN);
    for step in 0..args.steps {
        let batch = if args.recorded_plans {
            let idx: Vec<usize> = (0..recorded.0.len())
                .collect::<Vec<_>>()
                .choose_multiple(&mut rng, args.batch)
                .copied()
                .collect();
            idx.iter().map(|&i| recorded.0[i].clone()).collect()
        } else {
            let chosen: Vec<ImitationScene> = scenes
                .choose_multiple(&mut rng, args.batch)
                .cloned()
                .collect();
            learner.sample_rollouts(&chosen, args.samplings.max(1))?
        };
        let r = learner.grpo_update(&batch)?;
        if step == 0 {
            first = r.rewards.total;
        }
        last = r.rewards.total;
        let w = &r.rewards;
        curves.push(&[
            step as f64,
            f64::from(r.loss_total),
            f64::from(r.loss_rl),
            f64::from(r.loss_match),
            f64::from(r.grpo.kl),
            f64::from(r.grpo.clip_fraction),
            f64::from(w.total),
            f64::from(w.div),
            f64::from(w.safe),
            f64::from(w.tc),
            f64::from(w.lk),
            r.div.mean,
        ])?;
        pb.set_message(format!(
            "reward {:.3} div {:.3} kl {:.4}",
            w.total, r.div.mean, r.grpo.kl
        ));
        pb.inc(1);
    }
    pb.finish();
    curves.write_csv(&args.out.join("grpo_curves.csv"))?;
    let smooth = (curves.len() / 20).max(1);
    curves.write_png(
        &args.out.join("grpo_reward.png"),
        "mean reward per term",
        "step",
        &["reward", "r_div", "r_safe", "r_tc", "r_lk"],
        smooth,
    )?;
    curves.write_png(
        &args.out.join("grpo_div.png"),
        "Div^(t)",
        "step",
        &["div_mean"],
        smooth,
    )?;
    curves.write_png(
        &args.out.join("grpo_loss.png"),
        "losses",
        "step",
        &["loss", "loss_rl", "loss_match", "kl"],
        smooth,
    )?;
    let weights = write_weights(&learner, &args.out)?;
    Ok(TrainSummary {
        inference: None,
        steps: args.steps,
        scenes: scenes.len(),
        rejected_frames: rejected_scenes + recorded.1,
        resident_scenes: scenes.len(),
        steps_per_s: f64::NAN,
        first_loss: first,
        last_loss: last,
        weights,
    })
}
