//! `diver train recipe`: both shipped checkpoints from one seed, as one command.
//!
//! 1. **Cache** — `diver train cache --split train --frames N --perturb P`: the expert drives
//!    `train`-split worlds in-process (start states perturbed, so its labels include
//!    recoveries) into MCAP shards on disk.
//! 2. **IL** — `diver train il --cache DIR --kmeans-anchors`: the shards streamed through a
//!    shuffle buffer, k-means anchors (k = M) from a seeded sample of the cache's expert
//!    trajectories (DiffusionDrive's recipe), the matching loss against the reference GTs, with
//!    reference dropout (`--ref-dropout`: a scene's reference branch is the anchors, the
//!    inference path, with that probability; written to `OUT/learner.json`, which GRPO's
//!    learner reads too, so its L_match trains the same way).
//! 3. **DAgger**, `--dagger-rounds` rounds (unless `--dagger-frames 0`) — `diver train cache
//!    --dagger LATEST_WEIGHTS`: a fraction of the episodes driven by the latest IL planner, every
//!    frame labelled by the expert for the state the planner reached; then `diver train il
//!    --cache DIR --cache DAGGER_DIR_1 … --init-weights LATEST_WEIGHTS` continues imitation on
//!    all caches so far (the IL anchors kept). Why with reference dropout: an imitation that
//!    never trains the inference path cannot learn from relabelled states what it does at
//!    inference (issue #12: a DAgger round without it made val worse, 0.41 → 0.36; with it, at
//!    the learner's rate 5e-5, val off-road fell from 0.51 to 0.25 in one round and 0.16 in
//!    two). The IL checkpoint is chosen on `val` among the first round and every DAgger round
//!    (`val-il`). `--from-il WEIGHTS --dagger-first-round R` continues an earlier run instead:
//!    no first imitation stage, rounds R, R + 1, … from those weights (their seeds past the
//!    earlier rounds'), the weights themselves a `val-il` candidate; `--dagger-scenario`
//!    draws the rounds' worlds from some families only.
//! 4. **DIVER** — a closed-loop launch (perception on `train`, the stochastic planner and the
//!    online GRPO learner, both starting from the chosen IL weights and their anchors) for a
//!    fixed time; the learner's weights are snapshotted `--grpo-snapshots` times on the way
//!    ([`snapshots`]); `val-grpo` evaluates the IL and then every snapshot in one run, and
//!    the snapshot that meets the most of the issue's DIVER targets against the IL (then the
//!    best driving score) is DIVER ([`choice::choose_on_val_by_targets`]).
//! 5. **Report on val** — `diver eval --split val` of both shipped checkpoints (deterministic
//!    planner); `test` is never looked at here.
//!
//! Each stage is the same `diver` subcommand a user would run (its command line is in the
//! recipe's JSON and each weights file's metadata); logs go to `OUT/logs/<stage>.log`.
//! `--toy` shrinks every stage so the whole chain runs in CI in about a minute; `--resume`
//! continues an interrupted run, its finished stages kept ([`resume`]).

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use diver_perception::map::EdgeSet;
use indicatif::{ProgressBar, ProgressStyle};
use sha2::{Digest, Sha256};

pub(crate) mod choice;
pub(crate) mod resume;
pub(crate) mod snapshots;

/// Learning rate of the recipe's imitation stages.
const IL_LR: f64 = 5e-5;

#[derive(clap::Args)]
pub struct RecipeArgs {
    /// Seed of every stage (expert worlds, weight init, sampling, perception).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Output folder: padg-il.safetensors, padg-diver.safetensors, eval-val.{json,md},
    /// recipe.json, logs/, and each stage's own folder. Must not exist or be empty.
    #[arg(long)]
    pub out: PathBuf,
    /// Expert scene frames cached for the imitation stage (the issue's ≥ 200 000 `train`
    /// scenes; 5.8 MB per 1000 on disk).
    #[arg(long, alias = "il-frames", default_value_t = 200_000)]
    pub cache_frames: u64,
    /// Start-state perturbation scale of the cached expert episodes (0 = off).
    #[arg(long, default_value_t = 0.5)]
    pub perturb: f64,
    /// Imitation updates.
    #[arg(long, default_value_t = 3000)]
    pub il_steps: u64,
    /// Probability that a training scene's reference branch is the anchors, the inference
    /// path (`ref_dropout` of the learner configuration), in imitation and in GRPO's L_match.
    /// 0 = the reference branch always sees the noised reference GTs.
    #[arg(long, default_value_t = 0.5)]
    pub ref_dropout: f64,
    /// DAgger frames per round (`--dagger-fraction` of the episodes driven by the latest IL
    /// planner, every frame labelled by the expert); 0 skips DAgger.
    #[arg(long, default_value_t = 15_000)]
    pub dagger_frames: u64,
    /// DAgger rounds: each relabels the states the previous round's planner visits.
    #[arg(long, default_value_t = 2, value_parser = clap::value_parser!(u64).range(1..))]
    pub dagger_rounds: u64,
    /// Share of the DAgger episodes the IL planner drives (the rest the expert).
    #[arg(long, default_value_t = 0.7)]
    pub dagger_fraction: f64,
    /// Longest expert-driven start of a planner-driven DAgger episode, in seconds (`diver train
    /// cache --dagger-handover`): the planner takes over at a seeded time in `[0, SECONDS]`.
    #[arg(long, default_value_t = 0.0, value_name = "SECONDS")]
    pub dagger_handover: f64,
    /// Imitation updates of each DAgger round (on the expert and all DAgger caches so far).
    #[arg(long, default_value_t = 2000)]
    pub dagger_steps: u64,
    /// Times each DAgger round's epoch reads the expert cache (`train il --cache-repeats N,1,…`):
    /// with N = 1 the later rounds train mostly on DAgger states (after five rounds of 15 000
    /// frames, 30 000 of 105 000 frames are the expert's own).
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u32).range(1..=100))]
    pub dagger_expert_repeats: u32,
    /// Scenario families the DAgger rounds' worlds are drawn from (comma list or `all`; the
    /// expert cache always draws from all).
    #[arg(long, default_value = "all")]
    pub dagger_scenario: String,
    /// Continue from these imitation weights (an earlier recipe's `padg-il`): the expert cache
    /// is still made (every DAgger round trains on it), the first imitation stage is skipped,
    /// and the DAgger rounds start from these weights and their anchors. The weights are a
    /// candidate of `val-il` themselves.
    #[arg(long)]
    pub from_il: Option<PathBuf>,
    /// Number of the first DAgger round (its cache seeds follow the rounds before it, so a run
    /// `--from-il` an earlier recipe's IL with `--dagger-first-round 3` never reuses the
    /// episodes of that recipe's rounds 1 and 2).
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u64).range(1..))]
    pub dagger_first_round: u64,
    /// More flags for GRPO's learner, as `diver rewarder` takes them (e.g. `--grpo-learner-args
    /// "--kl-target 8 --lambda-match 0.3"`); checked against the learner's parser before any
    /// stage runs.
    #[arg(long, default_value = "", allow_hyphen_values = true)]
    pub grpo_learner_args: String,
    /// More of the learner configuration every imitation stage and GRPO read (`OUT/learner.json`),
    /// as JSON merged into `{"ref_dropout": …}`: e.g. `'{"rewards":{"lambda_dac":0.3}}'`. A key
    /// the learner does not know is refused.
    #[arg(long, default_value = "{}")]
    pub learner_json: String,
    /// Seconds of closed-loop GRPO.
    #[arg(long, default_value_t = 1800)]
    pub grpo_seconds: u64,
    /// GRPO weight snapshots, evenly spaced over the run (the last at its end), among which
    /// DIVER is chosen on `val`.
    #[arg(long, default_value_t = 6, value_parser = clap::value_parser!(u64).range(1..))]
    pub grpo_snapshots: u64,
    /// Closed-loop `val` episodes per scenario family for the choice.
    #[arg(long, default_value_t = 10)]
    pub val_episodes: u64,
    /// Which road edges every stage's scenes carry (`diver train cache`, GRPO's perception and
    /// the `val` evaluations, `--map-edges`): `lane-bounds`, what the shipped pair trained on,
    /// or `drivable`, the drivable area's boundary (a junction's connector bounds left out).
    #[arg(long, value_enum, default_value_t = EdgeSet::default())]
    pub map_edges: EdgeSet,
    /// Every stage at toy size (CI: the chain runs end to end in about a minute).
    #[arg(long)]
    pub toy: bool,
    /// Continue the interrupted run in `--out` (same flags): the stages it finished with the
    /// same command lines are kept, the rest run ([`resume`]).
    #[arg(long)]
    pub resume: bool,
}

/// What the recipe ran and made (`OUT/recipe.json`).
#[derive(Debug, serde::Serialize)]
struct Report {
    seed: u64,
    toy: bool,
    stages: Vec<Stage>,
    il: FileInfo,
    diver: FileInfo,
    /// The val choices (`val-il` when DAgger ran, `val-grpo`): every candidate's numbers.
    choices: Vec<choice::Choice>,
    eval_val: PathBuf,
    total_s: f64,
    /// What the user must know of the result (a DIVER that drives worse than its IL).
    warnings: Vec<String>,
}

#[derive(Debug, serde::Serialize, serde::Deserialize)]
pub(crate) struct Stage {
    pub(crate) name: String,
    pub(crate) command: Vec<String>,
    pub(crate) seconds: f64,
    pub(crate) log: PathBuf,
    /// The git commit of the `diver` build that ran it ([`crate::provenance::BUILD`]; empty in
    /// records from before builds were recorded). A kept stage of another build is said, not
    /// refused: the command line, not the build, decides what a stage makes.
    #[serde(default)]
    pub(crate) build: String,
    /// Finished by an earlier run of the same command line and kept (`--resume`): `seconds` is
    /// that run's.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub(crate) kept: bool,
}

/// Where a run's stages go: a plain folder (each stage just runs) or the recipe's
/// [`resume::Ledger`] (each stage recorded, kept on `--resume`).
pub(crate) trait Stages {
    /// The run's output folder.
    fn out(&self) -> &Path;
    /// Runs (or keeps) stage `name`, `diver ARGS`.
    fn stage(&self, name: &str, args: &[String]) -> Result<Stage>;
}

impl Stages for Path {
    fn out(&self) -> &Path {
        self
    }

    fn stage(&self, name: &str, args: &[String]) -> Result<Stage> {
        stage(self, name, args)
    }
}

#[derive(Debug, serde::Serialize)]
pub(crate) struct FileInfo {
    pub(crate) path: PathBuf,
    pub(crate) sha256: String,
    pub(crate) bytes: u64,
}

/// Sizes of one run of the recipe.
pub(crate) struct Sizes {
    cache_frames: u64,
    shard_frames: u64,
    shuffle_buffer: u64,
    il_steps: u64,
    dagger_frames: u64,
    dagger_rounds: u64,
    dagger_fraction: f64,
    dagger_handover: f64,
    dagger_steps: u64,
    dagger_expert_repeats: u32,
    dagger_scenario: String,
    il_batch: u64,
    grpo: Duration,
    val_episodes: u64,
    open_loop: u64,
    episode_timeout: u64,
    map_edges: EdgeSet,
}

impl Sizes {
    fn val(&self) -> choice::ValSizes {
        choice::ValSizes {
            episodes: self.val_episodes,
            open_loop: self.open_loop,
            episode_timeout: self.episode_timeout,
            map_edges: self.map_edges,
        }
    }

    fn of(a: &RecipeArgs) -> Sizes {
        if a.toy {
            Sizes {
                cache_frames: 48,
                shard_frames: 24,
                shuffle_buffer: 16,
                il_steps: 4,
                dagger_frames: 24,
                dagger_rounds: 2,
                dagger_fraction: a.dagger_fraction,
                dagger_handover: a.dagger_handover,
                dagger_steps: 2,
                dagger_expert_repeats: a.dagger_expert_repeats,
                dagger_scenario: a.dagger_scenario.clone(),
                il_batch: 2,
                grpo: Duration::from_secs(12),
                val_episodes: 1,
                open_loop: 4,
                episode_timeout: 4,
                map_edges: a.map_edges,
            }
        } else {
            Sizes {
                cache_frames: a.cache_frames,
                shard_frames: 10_000,
                shuffle_buffer: 2000,
                il_steps: a.il_steps,
                dagger_frames: a.dagger_frames,
                dagger_rounds: a.dagger_rounds,
                dagger_fraction: a.dagger_fraction,
                dagger_handover: a.dagger_handover,
                dagger_steps: a.dagger_steps,
                dagger_expert_repeats: a.dagger_expert_repeats,
                dagger_scenario: a.dagger_scenario.clone(),
                il_batch: 8,
                grpo: Duration::from_secs(a.grpo_seconds),
                val_episodes: a.val_episodes,
                open_loop: 200,
                episode_timeout: 30,
                map_edges: a.map_edges,
            }
        }
    }
}

/// Creates `out` (with `out/logs`), refusing one that holds anything: a training run never
/// writes over an earlier one (`what` names the command in the error).
pub(crate) fn fresh_out_dir(out: &Path, what: &str) -> Result<()> {
    if out.exists()
        && std::fs::read_dir(out)
            .with_context(|| format!("reading {}", out.display()))?
            .next()
            .is_some()
    {
        bail!(
            "{} is not empty: the {what} never writes over an earlier run",
            out.display()
        );
    }
    std::fs::create_dir_all(out.join("logs")).with_context(|| format!("creating {}", out.display()))
}

/// The stage bar of a multi-stage run (`prefix` [elapsed] bar pos/len message).
pub(crate) fn stage_bar(prefix: &'static str, stages: u64) -> ProgressBar {
    let bar = ProgressBar::new(stages);
    bar.set_style(
        ProgressStyle::with_template("{prefix} [{elapsed_precise}] {bar:20} {pos}/{len} {msg}")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    bar.set_prefix(prefix);
    bar
}

pub fn run(args: RecipeArgs) -> Result<()> {
    if !(0.0..=1.0).contains(&args.ref_dropout) {
        bail!(
            "--ref-dropout is a probability in [0, 1], got {}",
            args.ref_dropout
        );
    }
    if !(0.0..=1.0).contains(&args.dagger_fraction) {
        bail!(
            "--dagger-fraction is a share in [0, 1], got {}",
            args.dagger_fraction
        );
    }
    if !(args.dagger_handover.is_finite() && args.dagger_handover >= 0.0) {
        bail!(
            "--dagger-handover is a number of seconds ≥ 0, got {}",
            args.dagger_handover
        );
    }
    let grpo_extra = grpo_learner_args(&args.grpo_learner_args)?;
    let learner_json = learner_config(args.ref_dropout, &args.learner_json)?;
    if let Some(w) = &args.from_il {
        check_from_il(w, args.map_edges)?;
    }
    let out = &args.out;
    let ledger = resume::Ledger::start(out, args.resume, "recipe")?;
    let sizes = Sizes::of(&args);
    let seed = args.seed.to_string();
    let started = Instant::now();
    let bar = stage_bar("recipe", 5);
    let mut stages = Vec::new();

    // The learner configuration every imitation stage and GRPO's L_match share.
    let learner_cfg = out.join("learner.json");
    ledger.write_input(&learner_cfg, &serde_json::to_string_pretty(&learner_json)?)?;
    let learner_args = vec![
        "--learner-config".to_string(),
        learner_cfg.display().to_string(),
    ];
    // Imitation at the learner's base rate 5e-5, not `train il`'s 5e-4: the reference-dropout
    // imitation and its DAgger rounds were measured at it (a learner configuration file sets the
    // rate; issue #12's note has the numbers).
    let il_args: Vec<String> = learner_args
        .iter()
        .cloned()
        .chain(["--lr".to_string(), IL_LR.to_string()])
        .collect();

    // 1. The expert's train-split frames on disk (perturbed starts).
    bar.set_message("scene cache (train cache)");
    let cache_dir = out.join("cache");
    let cache_cmd = cache_command(&sizes, &cache_dir, args.seed, args.perturb, None);
    // The cache continues its own unfinished shards: nothing to clear.
    stages.push(ledger.run("cache", &cache_cmd, &[])?);
    bar.inc(1);

    // 2. Imitation streamed from the cache, k-means anchors (or the weights to continue from,
    //    checked before anything ran).
    let mut il_weights = match &args.from_il {
        Some(w) => w.clone(),
        None => {
            bar.set_message("imitation (train il --cache)");
            let il_dir = out.join("il");
            let mut il_cmd = il_command(&sizes, sizes.il_steps, &[&cache_dir], &il_dir, &seed);
            il_cmd.push("--kmeans-anchors".into());
            il_cmd.extend(il_args.iter().cloned());
            stages.push(ledger.run("il", &il_cmd, &[&il_dir])?);
            il_dir.join("weights.safetensors")
        }
    };
    bar.inc(1);

    // 3. DAgger rounds: the latest IL planner drives, the expert labels the states it reaches;
    //    more imitation on every cache so far. Which round drives best is `val`'s to say.
    let mut choices = Vec::new();
    if sizes.dagger_frames > 0 {
        let mut caches = vec![cache_dir.clone()];
        let mut candidates = vec![il_weights.clone()];
        let first = args.dagger_first_round;
        for round in first..first + sizes.dagger_rounds {
            let suffix = if round == 1 {
                String::new()
            } else {
                format!("-{round}")
            };
            bar.set_message(format!(
                "DAgger round {round} (train cache --dagger, train il)"
            ));
            let dagger_dir = out.join(format!("cache-dagger{suffix}"));
            let latest = candidates[candidates.len() - 1].clone();
            let cmd = cache_command(
                &sizes,
                &dagger_dir,
                args.seed,
                args.perturb,
                Some((&latest, round)),
            );
            stages.push(ledger.run(&format!("cache-dagger{suffix}"), &cmd, &[])?);
            caches.push(dagger_dir);
            let il2_dir = out.join(format!("il-dagger{suffix}"));
            let cache_refs: Vec<&Path> = caches.iter().map(PathBuf::as_path).collect();
            let mut cmd = il_command(&sizes, sizes.dagger_steps, &cache_refs, &il2_dir, &seed);
            if sizes.dagger_expert_repeats > 1 {
                // The expert cache is always the first.
                let repeats: Vec<String> = std::iter::once(sizes.dagger_expert_repeats)
                    .chain(std::iter::repeat_n(1, cache_refs.len() - 1))
                    .map(|r| r.to_string())
                    .collect();
                cmd.extend(["--cache-repeats".into(), repeats.join(",")]);
            }
            cmd.extend(["--init-weights".into(), latest.display().to_string()]);
            cmd.extend(il_args.iter().cloned());
            stages.push(ledger.run(&format!("il-dagger{suffix}"), &cmd, &[&il2_dir])?);
            candidates.push(il2_dir.join("weights.safetensors"));
        }
        bar.set_message("IL rounds on val (eval)");
        let (st, chosen) = choice::choose_on_val(&ledger, "val-il", &sizes.val(), &candidates)?;
        stages.push(st);
        il_weights = chosen.chosen.clone();
        choices.push(chosen);
    }
    bar.inc(1);
    let il = copy_weights(&il_weights, &out.join("padg-il.safetensors"))?;

    // 4. Closed-loop GRPO from the IL weights (and their anchors), snapshotted on the way;
    //    DIVER is the snapshot that meets the most DIVER targets against the IL on val, then
    //    drives best.
    bar.set_message("closed-loop GRPO (launch)");
    let grpo_dir = out.join("grpo");
    let launch = out.join("grpo-launch.toml");
    ledger.write_input(
        &launch,
        &grpo_launch_text(
            &il.path,
            &seed,
            &GrpoLaunch {
                by: "diver train recipe",
                learner_args: &[learner_args.clone(), grpo_extra].concat(),
                learner_restart: "on-failure",
                map_edges: sizes.map_edges,
            },
        )?,
    )?;
    let grpo_cmd = launch_command(&launch, sizes.grpo, &grpo_dir);
    let snapshot_dir = out.join("grpo-snapshots");
    let (grpo, taken) = ledger.run_snapshotted(
        "grpo",
        &grpo_cmd,
        &grpo_dir,
        &snapshot_dir,
        sizes.grpo / u32::try_from(args.grpo_snapshots).unwrap_or(u32::MAX),
    )?;
    stages.push(grpo);
    if taken.is_empty() {
        // Names the folder and says why (no update made).
        latest_checkpoint(&grpo_dir.join("learner").join("checkpoints"))?;
        bail!("the GRPO stage left no weights to snapshot");
    }
    bar.set_message("GRPO snapshots on val (eval)");
    let (st, chosen) =
        choice::choose_on_val_by_targets(&ledger, "val-grpo", &sizes.val(), &il.path, &taken)?;
    stages.push(st);
    let diver = copy_weights(&chosen.chosen, &out.join("padg-diver.safetensors"))?;
    let warnings: Vec<String> = chosen.worse_than_il().into_iter().collect();
    for w in &warnings {
        tracing::warn!("{w}");
    }
    choices.push(chosen);
    bar.inc(1);

    // 5. Both shipped checkpoints on val, deterministic planner (test is never touched here).
    bar.set_message("eval on val");
    let (st, eval_json) =
        choice::eval_val(&ledger, "eval-val", &sizes.val(), &[&il.path, &diver.path])?;
    stages.push(st);
    bar.inc(1);
    bar.finish_with_message("done");

    let report = Report {
        seed: args.seed,
        toy: args.toy,
        stages,
        il,
        diver,
        choices,
        eval_val: eval_json,
        total_s: started.elapsed().as_secs_f64(),
        warnings,
    };
    let json = serde_json::to_string_pretty(&report)?;
    std::fs::write(out.join("recipe.json"), &json)
        .with_context(|| format!("writing {}", out.join("recipe.json").display()))?;
    println!("{json}");
    Ok(())
}

/// `diver train cache` of the recipe (DAgger round `r` of `dagger = (weights, r)`: the weights
/// drive `dagger_fraction` of the episodes).
fn cache_command(
    sizes: &Sizes,
    dir: &Path,
    seed: u64,
    perturb: f64,
    dagger: Option<(&Path, u64)>,
) -> Vec<String> {
    let frames = if dagger.is_some() {
        sizes.dagger_frames
    } else {
        sizes.cache_frames
    };
    let mut cmd: Vec<String> = vec![
        "train".into(),
        "cache".into(),
        "--split".into(),
        "train".into(),
        "--frames".into(),
        frames.to_string(),
        "--shard-frames".into(),
        sizes.shard_frames.to_string(),
        "--perturb".into(),
        perturb.to_string(),
        "--seed".into(),
        // A cache of N frames uses at most N episode seeds from its own, so DAgger round r
        // starts past the expert cache and the r − 1 rounds before it: no shared episodes.
        match dagger {
            Some((_, round)) => seed
                .wrapping_add(sizes.cache_frames)
                .wrapping_add(round.saturating_sub(1).wrapping_mul(sizes.dagger_frames)),
            None => seed,
        }
        .to_string(),
        "--out".into(),
        dir.display().to_string(),
    ];
    cmd.extend(sizes.map_edges.flag());
    if let Some((w, _)) = dagger {
        cmd.extend([
            "--dagger".into(),
            w.display().to_string(),
            "--dagger-fraction".into(),
            sizes.dagger_fraction.to_string(),
            "--scenario".into(),
            sizes.dagger_scenario.clone(),
        ]);
        if sizes.dagger_handover > 0.0 {
            cmd.extend([
                "--dagger-handover".into(),
                sizes.dagger_handover.to_string(),
            ]);
        }
    }
    cmd
}

/// `diver train il --cache ...` of the recipe.
fn il_command(sizes: &Sizes, steps: u64, caches: &[&Path], dir: &Path, seed: &str) -> Vec<String> {
    let mut cmd: Vec<String> = vec!["train".into(), "il".into()];
    for c in caches {
        cmd.extend(["--cache".into(), c.display().to_string()]);
    }
    cmd.extend([
        "--shuffle-buffer".into(),
        sizes.shuffle_buffer.to_string(),
        "--steps".into(),
        steps.to_string(),
        "--batch".into(),
        sizes.il_batch.to_string(),
        "--eval-every".into(),
        (steps / 10).max(1).to_string(),
        "--seed".into(),
        seed.to_string(),
        "--out".into(),
        dir.display().to_string(),
    ]);
    cmd
}

/// Runs `diver ARGS` to the end with its output in `OUT/logs/NAME.log`; a failure names the log.
pub(crate) fn stage(out: &Path, name: &str, args: &[String]) -> Result<Stage> {
    let exe = crate::self_exe::diver_exe()?;
    let log = out.join("logs").join(format!("{name}.log"));
    let file =
        std::fs::File::create(&log).with_context(|| format!("creating {}", log.display()))?;
    let err = file.try_clone()?;
    let mut cmd = Command::new(exe);
    cmd.args(args).stdin(Stdio::null()).stdout(file).stderr(err);
    tracing::info!(stage = name, command = %args.join(" "), "recipe stage");
    let t = Instant::now();
    let status = cmd
        .status()
        .with_context(|| format!("starting stage {name}"))?;
    if !status.success() {
        bail!(
            "recipe stage {name} failed ({status}); its log: {}",
            log.display()
        );
    }
    Ok(Stage {
        name: name.to_string(),
        command: resume::command_line(args),
        seconds: t.elapsed().as_secs_f64(),
        log,
        build: crate::provenance::BUILD.to_string(),
        kept: false,
    })
}

/// How a closed-loop GRPO launch differs between its users (the recipe, the ablation rows).
pub(crate) struct GrpoLaunch<'a> {
    /// Who wrote the file (its first comment line).
    pub by: &'a str,
    /// Extra learner flags (the ablation's `--reward-weights`, `--max-updates`).
    pub learner_args: &'a [String],
    /// The learner's restart policy: `never` ends the launch when the learner stops at its
    /// update budget.
    pub learner_restart: &'a str,
    /// The road edges of perception's scenes.
    pub map_edges: EdgeSet,
}

/// The launch file of closed-loop GRPO: the default pipeline's perception (train split,
/// learner-paced), the stochastic planner and the learner, both from `init`; no recorder (the
/// checkpoints are what is kept). Its text, which the caller writes through its
/// [`resume::Ledger`] (a resumed run refuses a launch file that differs from the first run's).
pub(crate) fn grpo_launch_text(init: &Path, seed: &str, how: &GrpoLaunch) -> Result<String> {
    let init = init
        .canonicalize()
        .with_context(|| format!("resolving {}", init.display()))?;
    let init = init.display();
    let extra: String = how
        .learner_args
        .iter()
        .map(|a| format!(", {}", toml::Value::String(a.clone())))
        .collect();
    let (by, restart) = (how.by, how.learner_restart);
    // Only a non-default set is spelled out: the default launch file is unchanged.
    let edges: String = how
        .map_edges
        .flag()
        .into_iter()
        .map(|a| format!(", {}", toml::Value::String(a)))
        .collect();
    let text = format!(
        r#"# Written by `{by}`: closed-loop GRPO from {init}.
[session]
seed = {seed}

[[node]]
name = "planner"
cmd = "planner"
args = ["--stochastic", "--seed", "{seed}", "--checkpoint", "{init}"]
env = {{ RAYON_NUM_THREADS = "1" }}
restart = "on-failure"

[[node]]
name = "rewarder"
cmd = "rewarder"
args = ["--publish-every", "4", "--init-weights", "{init}", "--seed", "{seed}", "--checkpoint-every-s", "10"{extra}]
env = {{ RAYON_NUM_THREADS = "1" }}
restart = "{restart}"
depends_on = ["planner"]
stop_timeout_s = 20

[[node]]
name = "perception"
cmd = "perception"
args = ["--worlds", "2", "--scenario", "all", "--split", "train", "--seed", "{seed}", "--learner-paced"{edges}]
restart = "on-failure"
depends_on = ["planner", "rewarder"]
"#
    );
    Ok(text)
}

/// `diver launch LAUNCH --for Ns --session-dir SESSION`: a GRPO stage's command line.
pub(crate) fn launch_command(launch: &Path, cap: Duration, session: &Path) -> Vec<String> {
    vec![
        "launch".into(),
        launch.display().to_string(),
        "--for".into(),
        format!("{}s", cap.as_secs()),
        "--session-dir".into(),
        session.display().to_string(),
    ]
}

/// `DIR/<latest>/weights.safetensors` of a learner's checkpoint folder.
pub(crate) fn latest_checkpoint(dir: &Path) -> Result<PathBuf> {
    let name = std::fs::read_to_string(dir.join("latest")).with_context(|| {
        format!(
            "the GRPO stage left no checkpoint in {} (did the learner make an update?)",
            dir.display()
        )
    })?;
    Ok(dir.join(name.trim()).join("weights.safetensors"))
}

/// `--grpo-learner-args` split into words, refused unless `diver rewarder` would take them (a
/// typo found after the imitation stages would cost their time).
pub(crate) fn grpo_learner_args(extra: &str) -> Result<Vec<String>> {
    #[derive(clap::Parser)]
    struct Cli {
        #[command(flatten)]
        args: diver_rewarder::RewarderArgs,
    }
    let words: Vec<String> = extra.split_whitespace().map(str::to_string).collect();
    let argv = std::iter::once("rewarder".to_string()).chain(words.iter().cloned());
    <Cli as clap::Parser>::try_parse_from(argv)
        .map_err(|e| anyhow::anyhow!("--grpo-learner-args {extra:?}: {e}"))?;
    Ok(words)
}

/// The recipe's learner configuration: `--ref-dropout` plus `--learner-json`, checked against
/// the learner's own type (which fills every key it is not given with its default, so a
/// misspelt key would otherwise be dropped without a word).
fn learner_config(ref_dropout: f64, extra: &str) -> Result<serde_json::Value> {
    let mut cfg: serde_json::Value = serde_json::from_str(extra)
        .map_err(|e| anyhow::anyhow!("--learner-json {extra:?}: {e}"))?;
    let obj = cfg
        .as_object_mut()
        .with_context(|| format!("--learner-json {extra:?} is not a JSON object"))?;
    anyhow::ensure!(
        !obj.contains_key("ref_dropout"),
        "--learner-json sets ref_dropout: use --ref-dropout"
    );
    obj.insert("ref_dropout".into(), ref_dropout.into());
    let typed: diver_rewarder::learner::LearnerConfig = serde_json::from_value(cfg.clone())
        .map_err(|e| anyhow::anyhow!("--learner-json {extra:?}: {e}"))?;
    let known = serde_json::to_value(typed)?;
    if let Some(key) = unknown_key(&cfg, &known, "") {
        bail!("--learner-json {extra:?}: the learner has no setting `{key}`");
    }
    Ok(cfg)
}

/// The first key of `given` (dotted path) that `known` lacks.
fn unknown_key(given: &serde_json::Value, known: &serde_json::Value, at: &str) -> Option<String> {
    let (Some(g), Some(k)) = (given.as_object(), known.as_object()) else {
        return None;
    };
    g.iter().find_map(|(key, v)| {
        let path = if at.is_empty() {
            key.clone()
        } else {
            format!("{at}.{key}")
        };
        match k.get(key) {
            None => Some(path),
            Some(kv) => unknown_key(v, kv, &path),
        }
    })
}

/// `--from-il` weights must carry anchors and have been trained on `train` only: every later
/// choice is made on `val`, and weights that saw it would make that choice meaningless. They
/// must also have learned the road edges this run's caches carry (`edges`): their DAgger rounds
/// would otherwise teach one token two meanings, and `val-il` could not evaluate them beside
/// the new rounds in one run.
fn check_from_il(w: &Path, edges: EdgeSet) -> Result<()> {
    let bytes = std::fs::read(w).with_context(|| format!("--from-il {}", w.display()))?;
    let meta = weights_metadata(&bytes, w).context("--from-il")?;
    anyhow::ensure!(
        meta.contains_key("diver.anchors"),
        "--from-il {} lacks `diver.anchors` in its metadata",
        w.display()
    );
    let trained = crate::eval::checkpoint::trained_map_edges(&meta);
    anyhow::ensure!(
        trained == edges.name(),
        "--from-il {} trained on road edges {trained}, this recipe's --map-edges is {}",
        w.display(),
        edges.name()
    );
    match meta.get("diver.split").map(String::as_str) {
        Some("train") => Ok(()),
        other => bail!(
            "--from-il {} was trained on split {other:?}, not `train`",
            w.display()
        ),
    }
}

/// The safetensors metadata of a weights file's bytes (`path` names it in the error).
fn weights_metadata(
    bytes: &[u8],
    path: &Path,
) -> Result<std::collections::HashMap<String, String>> {
    let (_, header) = safetensors::SafeTensors::read_metadata(bytes)
        .with_context(|| format!("{} is not a safetensors file", path.display()))?;
    Ok(header.metadata().clone().unwrap_or_default())
}

/// Copies a weights file to its shipped name after checking it is safetensors with the
/// provenance the evaluation relies on (split, anchors).
pub(crate) fn copy_weights(from: &Path, to: &Path) -> Result<FileInfo> {
    let bytes = std::fs::read(from).with_context(|| format!("reading {}", from.display()))?;
    let meta = weights_metadata(&bytes, from)?;
    for key in ["diver.split", "diver.anchors"] {
        if !meta.contains_key(key) {
            bail!("{} lacks `{key}` in its metadata", from.display());
        }
    }
    std::fs::write(to, &bytes).with_context(|| format!("writing {}", to.display()))?;
    Ok(FileInfo {
        path: to.to_path_buf(),
        sha256: format!("{:x}", Sha256::digest(&bytes)),
        bytes: bytes.len() as u64,
    })
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is how a test reports

    use super::*;
    use clap::Parser;

    #[derive(Parser)]
    struct Cli {
        #[command(flatten)]
        recipe: RecipeArgs,
    }

    fn args(extra: &[&str]) -> RecipeArgs {
        let mut argv = vec!["recipe", "--out", "/nonexistent", "--cache-frames", "30000"];
        argv.extend_from_slice(extra);
        Cli::try_parse_from(argv).unwrap().recipe
    }

    fn flag<'a>(cmd: &'a [String], f: &str) -> &'a str {
        let i = cmd
            .iter()
            .position(|a| a == f)
            .unwrap_or_else(|| panic!("{f} in {cmd:?}"));
        &cmd[i + 1]
    }

    /// Round r's episodes start past the expert cache and rounds 1 … r − 1, so a run continued
    /// `--from-il` an earlier recipe's IL at `--dagger-first-round 3` draws episodes neither
    /// recipe's rounds 1 and 2 drew; its worlds come from `--dagger-scenario`.
    #[test]
    fn dagger_rounds_draw_their_own_episodes_and_families() {
        let a = args(&["--dagger-scenario", "give_way,merging"]);
        let sizes = Sizes::of(&a);
        let w = Path::new("w.safetensors");
        let seeds: Vec<u64> = (1..=4)
            .map(|r| {
                let cmd = cache_command(&sizes, Path::new("d"), 7, 0.5, Some((w, r)));
                assert_eq!(flag(&cmd, "--scenario"), "give_way,merging");
                flag(&cmd, "--seed").parse().unwrap()
            })
            .collect();
        assert_eq!(seeds, [30_007, 45_007, 60_007, 75_007]);
        let expert = cache_command(&sizes, Path::new("c"), 7, 0.5, None);
        assert_eq!(flag(&expert, "--seed"), "7");
        assert!(!expert.contains(&"--scenario".to_string()), "{expert:?}");
        // No handover unless asked (earlier runs' command lines unchanged), then passed on.
        let round = cache_command(&sizes, Path::new("d"), 7, 0.5, Some((w, 1)));
        assert!(
            !round.contains(&"--dagger-handover".to_string()),
            "{round:?}"
        );
        let sizes = Sizes::of(&args(&["--dagger-handover", "8"]));
        let round = cache_command(&sizes, Path::new("d"), 7, 0.5, Some((w, 1)));
        assert_eq!(flag(&round, "--dagger-handover"), "8");
    }

    /// `--map-edges` reaches every stage that builds scenes: the caches, GRPO's perception and
    /// the `val` evaluations; the default writes the command lines of earlier runs unchanged.
    #[test]
    fn map_edges_reach_every_stage() {
        let w = Path::new("w.safetensors");
        for (extra, want) in [
            (&[][..], None),
            (&["--map-edges", "drivable"][..], Some("drivable")),
        ] {
            let a = args(extra);
            let sizes = Sizes::of(&a);
            let expert = cache_command(&sizes, Path::new("c"), 7, 0.5, None);
            let round = cache_command(&sizes, Path::new("d"), 7, 0.5, Some((w, 1)));
            let (eval, _) = choice::eval_command(Path::new("o"), "val-il", &sizes.val(), &[w]);
            for cmd in [&expert, &round, &eval] {
                match want {
                    Some(e) => assert_eq!(flag(cmd, "--map-edges"), e, "{cmd:?}"),
                    None => assert!(!cmd.contains(&"--map-edges".to_string()), "{cmd:?}"),
                }
            }
            let dir = tempfile::tempdir().unwrap();
            let (init, launch) = (
                dir.path().join("init.safetensors"),
                dir.path().join("l.toml"),
            );
            std::fs::write(&init, b"").unwrap();
            let how = GrpoLaunch {
                by: "test",
                learner_args: &[],
                learner_restart: "never",
                map_edges: sizes.map_edges,
            };
            std::fs::write(&launch, grpo_launch_text(&init, "7", &how).unwrap()).unwrap();
            let text = std::fs::read_to_string(&launch).unwrap();
            let parsed = crate::launch::config::LaunchFile::parse(&launch, text).unwrap();
            let perception = parsed.nodes.iter().find(|n| n.cmd == "perception").unwrap();
            match want {
                Some(e) => assert_eq!(flag(&perception.args, "--map-edges"), e),
                None => assert!(!perception.args.contains(&"--map-edges".to_string())),
            }
        }
    }

    /// GRPO's extra learner flags are the learner's own: taken word by word, a typo refused.
    #[test]
    fn grpo_learner_args_are_checked_by_the_learners_parser() {
        assert!(grpo_learner_args("").unwrap().is_empty());
        assert_eq!(
            grpo_learner_args(" --kl-target 8  --lambda-match 0.3 ").unwrap(),
            ["--kl-target", "8", "--lambda-match", "0.3"]
        );
        let err = format!("{:#}", grpo_learner_args("--kl-targt 8").unwrap_err());
        assert!(
            err.contains("--grpo-learner-args") && err.contains("kl-targt"),
            "{err}"
        );
    }

    /// `--learner-json` merges into the recipe's configuration; unknown or conflicting keys and
    /// non-objects are refused.
    #[test]
    fn learner_json_is_merged_and_checked() {
        let cfg = learner_config(
            0.5,
            r#"{"rewards":{"lambda_dac":0.3,"lambda_nc":0.5,"lambda_pdms":0.3},
                "grpo":{"kl_target":8},"imitation_inference_score_weight":1}"#,
        )
        .unwrap();
        assert_eq!(cfg["ref_dropout"], 0.5);
        assert_eq!(cfg["rewards"]["lambda_dac"], 0.3);
        assert_eq!(
            learner_config(0.25, "{}").unwrap(),
            serde_json::json!({"ref_dropout": 0.25})
        );
        for (bad, says) in [
            (r#"{"rewards":{"lambda_dca":0.3}}"#, "rewards.lambda_dca"),
            (r#"{"ref_dropout":0.1}"#, "--ref-dropout"),
            ("[1]", "not a JSON object"),
            ("{", "--learner-json"),
        ] {
            let err = format!("{:#}", learner_config(0.5, bad).unwrap_err());
            assert!(err.contains(says), "{bad}: {err}");
        }
    }

    /// Only `train`-split weights with anchors, trained on this run's road edges, can be
    /// continued from.
    #[test]
    fn from_il_needs_train_split_weights_with_anchors() {
        let lb = EdgeSet::LaneBounds;
        let shipped = concat!(env!("CARGO_MANIFEST_DIR"), "/models/padg-il.safetensors");
        check_from_il(Path::new(shipped), lb).unwrap();
        let err = format!(
            "{:#}",
            check_from_il(Path::new(shipped), EdgeSet::Drivable).unwrap_err()
        );
        assert!(
            err.contains("trained on road edges lane-bounds") && err.contains("drivable"),
            "{err}"
        );
        let drivable = concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/models/candidates/padg-il-drivable-s0.safetensors"
        );
        check_from_il(Path::new(drivable), EdgeSet::Drivable).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let write = |name: &str, meta: &[(&str, &str)]| {
            let meta: std::collections::HashMap<String, String> = meta
                .iter()
                .map(|(k, v)| ((*k).to_string(), (*v).to_string()))
                .collect();
            let no_tensors: Vec<(&str, safetensors::tensor::TensorView<'_>)> = Vec::new();
            let bytes = safetensors::serialize(no_tensors, Some(meta)).unwrap();
            let p = dir.path().join(name);
            std::fs::write(&p, bytes).unwrap();
            p
        };
        let val = write(
            "val.safetensors",
            &[("diver.split", "val"), ("diver.anchors", "[]")],
        );
        let err = format!("{:#}", check_from_il(&val, lb).unwrap_err());
        assert!(err.contains("\"val\"") && err.contains("train"), "{err}");
        let bare = write("bare.safetensors", &[("diver.split", "train")]);
        let err = format!("{:#}", check_from_il(&bare, lb).unwrap_err());
        assert!(err.contains("diver.anchors"), "{err}");
        let err = format!(
            "{:#}",
            check_from_il(&dir.path().join("none"), lb).unwrap_err()
        );
        assert!(err.contains("--from-il"), "{err}");
    }
}
