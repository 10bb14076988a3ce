//! `diver eval ablation`: the paper's table of components, trained and evaluated by one command.
//!
//! Four rows, each trained from the same seed on the same imitation data (the expert's frames of
//! the `train` split are a function of the seed, and so are their k-means anchors):
//!
//! 1. `IL-L1` — `train il --loss l1`: the best mode against the single GT;
//! 2. `IL + matching` — `train il --loss matching`: the same frames, steps and anchors, the
//!    Hungarian matching loss against the reference GTs;
//! 3. `+ GRPO (r_div + r_safe)` — closed-loop GRPO from row 2's weights with λ_TC = λ_LK = 0;
//! 4. `+ r_TC + r_LK (DIVER)` — the same launch with all four terms at the paper's λ.
//!
//! Both GRPO rows get the same budget: a number of learner updates (the learner stops there and
//! the launch ends with it) under the same wall-clock cap, in each of `--grpo-runs` runs. One
//! run's closed loop is one sample of a wide distribution (its rollouts depend on process
//! timing), so each run's weights are snapshotted on the way and reduced to the best snapshot on
//! `val`, the row is the run whose choice scored best on `val` (the recipe's rule for DIVER), and
//! every run is evaluated on the split so the table shows the spread next to the row's number.
//! Each row is then evaluated by the very
//! `diver eval` command a user runs (deterministic planner, the split's fixed seeds), so the
//! table compares rows on exactly the numbers `diver eval` reports. Every stage is a `diver`
//! child process run by the recipe's stage runner; its command line lands in `ablation-run.json`
//! and, through the trainers, in each weights file's `diver.command` metadata.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use diver_rewarder::rewards::RewardConfig;
use serde_json::Value;

use crate::recipe::choice::{self, Scored, ValSizes};
use crate::recipe::resume::Ledger;
use crate::recipe::snapshots;
use crate::recipe::{self, FileInfo, Stage, Stages};

#[derive(Debug, Clone, clap::Args)]
pub struct AblationArgs {
    /// Seed of every row (expert worlds, weight init, sampling, perception).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Output folder (must not exist or be empty): ablation.{md,json}, ablation-run.json,
    /// figures/, rows/<row>/{weights.safetensors,eval.json,eval.md}, logs/.
    #[arg(long)]
    pub out: PathBuf,
    /// Split the rows are evaluated on (`test`; `val` for choosing without touching `test`).
    #[arg(long, default_value = "test", value_parser = ["test", "val"])]
    pub split: String,
    /// Expert scene frames both imitation rows train on.
    #[arg(long, default_value_t = 20_000)]
    pub il_frames: u64,
    /// Imitation updates of each imitation row.
    #[arg(long, default_value_t = 3000)]
    pub il_steps: u64,
    /// Learner updates of each GRPO row.
    #[arg(long, default_value_t = 4000)]
    pub grpo_updates: u64,
    /// Wall-clock cap of each GRPO row (s); a row stopped by it says so in ablation-run.json.
    #[arg(long, default_value_t = 1800)]
    pub grpo_seconds: u64,
    /// Independent GRPO runs of each GRPO row (run r, from 1, launches with seed `--seed + r − 1`;
    /// all from the same `IL + matching` weights). One run's closed loop is one sample of a wide
    /// distribution (two runs of one configuration differed by 0.37 of driving score), so a row
    /// is several runs, each reduced to its best snapshot on `val`.
    #[arg(long, default_value_t = 3)]
    pub grpo_runs: u64,
    /// Weight snapshots of each GRPO run, evenly spaced by update (the last at its end), among
    /// which `val` chooses, as the recipe chooses DIVER. 1 = the run's last weights, no choice.
    #[arg(long, default_value_t = 4)]
    pub grpo_snapshots: u64,
    /// Closed-loop `val` episodes per scenario family of the GRPO rows' snapshot choice.
    #[arg(long, default_value_t = 30)]
    pub val_episodes: u64,
    /// Closed-loop episodes per scenario family of each row's evaluation.
    #[arg(long, default_value_t = 50)]
    pub episodes: u64,
    /// Open-loop samples of each row's evaluation.
    #[arg(long, default_value_t = 300)]
    pub open_loop: u64,
    /// Recorded frames of the BEV figure (IL + matching vs DIVER, side by side).
    #[arg(long, default_value_t = 4)]
    pub bev_frames: usize,
    /// Every stage at toy size (CI: the whole table in about a minute; numbers mean nothing).
    #[arg(long)]
    pub toy: bool,
    /// Take both imitation rows (weights and curves) from an earlier ablation's output folder
    /// trained from the same seed instead of training them again (they are the slow rows); the
    /// GRPO rows and every evaluation run anew.
    #[arg(long)]
    pub from_il: Option<PathBuf>,
    /// Extra `diver rewarder` flags of both GRPO rows, e.g. the recipe's trust region
    /// `--kl-target 8 --lambda-match 0.3` (the rows otherwise run at the learner's defaults).
    /// Checked by the learner's own parser before any stage runs; `--reward-weights` and
    /// `--max-updates` are the rows' own and are refused here.
    #[arg(long, default_value = "", allow_hyphen_values = true)]
    pub grpo_learner_args: String,
    /// Redraw the figures of the finished ablation in `--out` from its rows (curves, weights,
    /// evaluations) and stop: nothing is trained or evaluated (a changed figure, a lost PNG).
    #[arg(long, conflicts_with_all = ["from_il", "toy"])]
    pub replot: bool,
    /// Continue the interrupted ablation in `--out` (same flags): the stages it finished with
    /// the same command lines are kept, the rest run (as `diver train recipe --resume`).
    #[arg(long, conflicts_with = "replot")]
    pub resume: bool,
}

/// `--grpo-learner-args` as words, refused before any stage runs when the learner would not
/// take them or when they set what each row sets itself (its λ and its update budget).
fn extra_learner_args(extra: &str) -> Result<Vec<String>> {
    let words = recipe::grpo_learner_args(extra)?;
    for own in ["--reward-weights", "--max-updates"] {
        if words
            .iter()
            .any(|w| w == own || w.starts_with(&format!("{own}=")))
        {
            bail!("--grpo-learner-args {extra:?} sets {own}, which each GRPO row sets itself");
        }
    }
    Ok(words)
}

/// How a row is trained.
#[derive(Debug, Clone, Copy)]
enum Training {
    /// `train il --loss <loss>` from the seed.
    Imitation { loss: &'static str },
    /// Closed-loop GRPO from the `IL + matching` weights with λ = (div, safe, TC, LK).
    Grpo { lambda: [f32; 4] },
}

/// One row of the table.
struct RowSpec {
    name: &'static str,
    /// Folder under `rows/` and the training stage's log name.
    slug: &'static str,
    eval_stage: &'static str,
    training: Training,
}

/// The four rows, in the table's order; λ are the learner's defaults (the paper's).
fn rows() -> [RowSpec; 4] {
    let d = RewardConfig::default();
    let paper = [d.lambda_div, d.lambda_safe, d.lambda_tc, d.lambda_lk];
    [
        RowSpec {
            name: "IL-L1",
            slug: "il-l1",
            eval_stage: "eval-il-l1",
            training: Training::Imitation { loss: "l1" },
        },
        RowSpec {
            name: "IL + matching",
            slug: "il-matching",
            eval_stage: "eval-il-matching",
            training: Training::Imitation { loss: "matching" },
        },
        RowSpec {
            name: "+ GRPO (r_div + r_safe)",
            slug: "grpo-div-safe",
            eval_stage: "eval-grpo-div-safe",
            training: Training::Grpo {
                lambda: [paper[0], paper[1], 0.0, 0.0],
            },
        },
        RowSpec {
            name: "+ r_TC + r_LK (DIVER)",
            slug: "diver",
            eval_stage: "eval-diver",
            training: Training::Grpo { lambda: paper },
        },
    ]
}

/// The sizes of one run.
struct Sizes {
    il_frames: u64,
    il_steps: u64,
    il_batch: u64,
    grpo_updates: u64,
    grpo_cap: Duration,
    grpo_runs: u64,
    grpo_snapshots: u64,
    val: ValSizes,
    episodes: u64,
    open_loop: u64,
    episode_timeout: u64,
    bev_frames: usize,
}

impl Sizes {
    fn of(a: &AblationArgs) -> Sizes {
        if a.toy {
            Sizes {
                il_frames: 48,
                il_steps: 4,
                il_batch: 2,
                grpo_updates: 2,
                grpo_cap: Duration::from_secs(25),
                grpo_runs: a.grpo_runs.clamp(1, 2),
                grpo_snapshots: a.grpo_snapshots.clamp(1, 2),
                val: ValSizes {
                    episodes: 1,
                    open_loop: 0,
                    episode_timeout: 4,
                    map_edges: Default::default(),
                },
                episodes: 1,
                open_loop: 4,
                episode_timeout: 4,
                bev_frames: a.bev_frames.min(2),
            }
        } else {
            Sizes {
                il_frames: a.il_frames,
                il_steps: a.il_steps,
                il_batch: 8,
                grpo_updates: a.grpo_updates,
                grpo_cap: Duration::from_secs(a.grpo_seconds),
                grpo_runs: a.grpo_runs.max(1),
                grpo_snapshots: a.grpo_snapshots.max(1),
                val: ValSizes {
                    episodes: a.val_episodes,
                    open_loop: 0,
                    episode_timeout: 30,
                    map_edges: Default::default(),
                },
                episodes: a.episodes,
                open_loop: a.open_loop,
                episode_timeout: 30,
                bev_frames: a.bev_frames,
            }
        }
    }
}

/// What one row was trained with and produced (`ablation-run.json`).
#[derive(Debug, serde::Serialize)]
struct RowRun {
    name: &'static str,
    slug: &'static str,
    kind: &'static str,
    /// The imitation loss (`l1` / `matching`), or the loss of the weights GRPO started from.
    imitation_loss: &'static str,
    /// λ (div, safe, TC, LK) of the GRPO rows; none for the imitation rows.
    reward_weights: Option<[f32; 4]>,
    /// The `diver` command line that trained the row.
    command: Vec<String>,
    /// The weights file's own `diver.command` metadata (what the trainer says made it).
    weights_command: String,
    weights: FileInfo,
    /// Learner updates the row made (the imitation steps for the imitation rows).
    updates: u64,
    /// A GRPO row that hit the wall-clock cap before its update budget.
    stopped_by_time_cap: bool,
    /// The earlier ablation folder an imitation row was taken from (`--from-il`).
    reused_from: Option<PathBuf>,
    eval_json: PathBuf,
    /// The curves the training figure draws (`il_curves.csv`, or the chosen GRPO run's
    /// learner `metrics.csv`).
    curves: PathBuf,
    /// The learner step of the GRPO row's chosen snapshot, and its run (from 1).
    chosen_step: Option<u64>,
    chosen_run: Option<u64>,
    /// The stage whose `val` evaluation chose among the GRPO row's snapshots (its JSON is
    /// `OUT/<stage>.json`); none when there was one candidate.
    val_choice: Option<String>,
    /// Every GRPO run of the row, each with its snapshots, `val` numbers and split evaluation.
    runs: Vec<GrpoRun>,
}

/// One GRPO run of a GRPO row (`rows/<row>/run-<r>/`).
#[derive(Debug, serde::Serialize)]
struct GrpoRun {
    run: u64,
    seed: u64,
    command: Vec<String>,
    updates: u64,
    stopped_by_time_cap: bool,
    /// The thinned snapshots `val` chose among, oldest first.
    snapshots: Vec<PathBuf>,
    /// This run's best snapshot on `val` (the row's choice is the best of these).
    weights: PathBuf,
    chosen_step: Option<u64>,
    /// Its `val` numbers; none when the run had the row's only candidate.
    val: Option<Scored>,
    /// Its evaluation on the ablation's split (`--split`).
    eval_json: PathBuf,
    curves: PathBuf,
}

/// What a GRPO row's runs produced and which run `val` chose.
struct GrpoRow {
    runs: Vec<GrpoRun>,
    chosen: usize,
    choice: Option<choice::Choice>,
}

/// The runs of one GRPO row: each a launch from `init` snapshotted on the way and thinned to
/// `--grpo-snapshots`; then one `val` evaluation of every run's snapshots (`val-<row>`), each
/// run's best evaluated on the split, and the best on `val` of all is the row's checkpoint.
/// Choosing on `val` and reporting every run on the split keeps the split out of the choice
/// and shows the spread between runs next to the row's number.
#[allow(clippy::too_many_arguments)]
fn grpo_row(
    ledger: &Ledger,
    spec: &RowSpec,
    sizes: &Sizes,
    args: &AblationArgs,
    init: &Path,
    lambda: [f32; 4],
    extra: &[String],
    stages: &mut Vec<Stage>,
) -> Result<GrpoRow> {
    let row_dir = ledger.out().join("rows").join(spec.slug);
    let mut runs = Vec::new();
    let mut candidates: Vec<(usize, PathBuf)> = Vec::new();
    for r in 1..=sizes.grpo_runs {
        let run_dir = row_dir.join(format!("run-{r}"));
        let session = run_dir.join("grpo");
        let launch = run_dir.join("grpo-launch.toml");
        std::fs::create_dir_all(&run_dir)
            .with_context(|| format!("creating {}", run_dir.display()))?;
        let seed = args
            .seed
            .checked_add(r - 1)
            .with_context(|| format!("--seed {} leaves no seed for GRPO run {r}", args.seed))?;
        ledger.write_input(
            &launch,
            &grpo_launch_text(init, seed, lambda, sizes.grpo_updates, extra)?,
        )?;
        let cmd = recipe::launch_command(&launch, sizes.grpo_cap, &session);
        let learner = session.join("learner");
        let name = format!("{}-run-{r}", spec.slug);
        // Every checkpoint the learner writes (it keeps only its newest few), copied as it
        // comes and thinned afterwards: the run's speed is not known beforehand. A kept run's
        // snapshots were thinned when it finished; thinning them again keeps them all.
        let (stage, taken) = ledger.run_snapshotted(
            &name,
            &cmd,
            &session,
            &run_dir.join("snapshots"),
            Duration::from_secs(2),
        )?;
        let command = stage.command.clone();
        stages.push(stage);
        let updates = learner_updates(&learner.join("metrics.csv"))?;
        if taken.is_empty() {
            // Names the folder and says why (no update made).
            recipe::latest_checkpoint(&learner.join("checkpoints"))?;
            bail!("GRPO run {r} of {} left no weights to snapshot", spec.name);
        }
        let kept = snapshots::thin(taken, sizes.grpo_snapshots as usize);
        tracing::info!(row = spec.name, run = r, updates, kept = ?kept, "GRPO run snapshots");
        candidates.extend(kept.iter().map(|p| (runs.len(), p.clone())));
        runs.push(GrpoRun {
            run: r,
            seed,
            command,
            updates,
            stopped_by_time_cap: updates < sizes.grpo_updates,
            weights: kept.last().cloned().unwrap_or_default(),
            chosen_step: kept.last().and_then(|p| snapshots::step_of(p)),
            snapshots: kept,
            val: None,
            eval_json: run_dir.join("eval.json"),
            curves: learner.join("metrics.csv"),
        });
    }

    // One val evaluation of all candidates; each run's best, and the best of those.
    let mut chosen = runs.len() - 1;
    let mut choice = None;
    if candidates.len() > 1 {
        let paths: Vec<PathBuf> = candidates.iter().map(|(_, p)| p.clone()).collect();
        let (st, c) =
            choice::choose_on_val(ledger, &format!("val-{}", spec.slug), &sizes.val, &paths)?;
        stages.push(st);
        for (i, run) in runs.iter_mut().enumerate() {
            let mine: Vec<Scored> = c
                .candidates
                .iter()
                .zip(&candidates)
                .filter(|(_, (j, _))| *j == i)
                .map(|(s, _)| s.clone())
                .collect();
            if let Some(b) = choice::best(&mine) {
                run.weights = b.checkpoint.clone();
                run.chosen_step = snapshots::step_of(&b.checkpoint);
                run.val = Some(b.clone());
            }
        }
        chosen = runs
            .iter()
            .position(|r| r.weights == c.chosen)
            .context("the val choice is none of the runs' snapshots")?;
        choice = Some(c);
    }
    for run in &runs {
        let dir = row_dir.join(format!("run-{}", run.run));
        let cmd = eval_command(sizes, &args.split, &run.weights, &run.eval_json, &dir);
        stages.push(ledger.run(&format!("eval-{}-run-{}", spec.slug, run.run), &cmd, &[])?);
    }
    Ok(GrpoRow {
        runs,
        chosen,
        choice,
    })
}

#[derive(Debug, serde::Serialize)]
struct RunReport {
    seed: u64,
    split: String,
    toy: bool,
    grpo_update_budget: u64,
    grpo_cap_s: u64,
    /// `--grpo-learner-args`, as passed to both GRPO rows' learner.
    grpo_learner_args: Vec<String>,
    /// `IL + matching` (where every GRPO run starts) on the GRPO choices' `val` episodes.
    val_start: Option<Scored>,
    rows: Vec<RowRun>,
    stages: Vec<Stage>,
    figures: Vec<PathBuf>,
    total_s: f64,
}

/// What a figure needs of one row: its name and folder under `rows/`, its kind and its eval.
struct FigureRow {
    name: String,
    slug: String,
    imitation: bool,
    eval: Value,
    /// The row's curves CSV and the step its evaluated weights are from (none: the last).
    curves: PathBuf,
    eval_step: Option<u64>,
}

/// Both figures of an ablation folder from its rows (in the table's order): the training curves
/// from each row's curves CSV, the BEV of `IL + matching` against DIVER from their weights.
fn draw_figures(
    out: &Path,
    split: &str,
    bev_frames: usize,
    rows: &[FigureRow],
) -> Result<Vec<PathBuf>> {
    let figures_dir = out.join("figures");
    std::fs::create_dir_all(&figures_dir)
        .with_context(|| format!("creating {}", figures_dir.display()))?;
    let row_dir = |r: &FigureRow| out.join("rows").join(&r.slug);
    let curves: Vec<super::ablation_figures::RowCurves> = rows
        .iter()
        .map(|r| super::ablation_figures::RowCurves {
            name: r.name.clone(),
            csv: r.curves.clone(),
            imitation: r.imitation,
            eval_step: r.eval_step,
            driving_score: num(&r.eval, &["closed_loop", "driving_score"]).unwrap_or(f64::NAN),
            div_avg: num(&r.eval, &["open_loop", "div", "avg"]).unwrap_or(f64::NAN),
        })
        .collect();
    let mut figures = vec![super::ablation_figures::training_curves(
        &curves,
        &figures_dir.join("training_curves.png"),
    )?];
    let [_, il, _, diver] = rows else {
        bail!("an ablation has four rows, {} found", rows.len());
    };
    let (il_w, diver_w) = (
        row_dir(il).join("weights.safetensors"),
        row_dir(diver).join("weights.safetensors"),
    );
    figures.push(super::ablation_figures::bev_comparison(
        split,
        [
            (il.name.as_str(), il_w.as_path()),
            (diver.name.as_str(), diver_w.as_path()),
        ],
        bev_frames,
        &figures_dir.join("bev_il_vs_diver.png"),
    )?);
    Ok(figures)
}

/// `--replot`: the figures of a finished ablation folder again, from what it holds.
fn replot(args: &AblationArgs) -> Result<()> {
    let out = &args.out;
    let read = |name: &str| -> Result<Value> {
        let p = out.join(name);
        let text = std::fs::read_to_string(&p).with_context(|| {
            format!(
                "reading {} (--replot needs a finished ablation folder)",
                p.display()
            )
        })?;
        serde_json::from_str(&text).with_context(|| format!("parsing {}", p.display()))
    };
    let (run, evals) = (read("ablation-run.json")?, read("ablation.json")?);
    let split = run["split"]
        .as_str()
        .context("ablation-run.json has no `split`")?;
    let rows = run["rows"]
        .as_array()
        .context("ablation-run.json has no `rows`")?
        .iter()
        .map(|r| {
            let field = |k: &str| {
                r[k].as_str()
                    .map(str::to_string)
                    .with_context(|| format!("a row of ablation-run.json has no `{k}`"))
            };
            let name = field("name")?;
            let (slug, imitation) = (field("slug")?, field("kind")? == "imitation");
            // Folders of the layout before the GRPO runs (one run, `rows/<row>/grpo/`) have no
            // `curves` field; their curves are where that layout put them.
            let curves = match r["curves"].as_str() {
                Some(c) => PathBuf::from(c),
                None if imitation => out.join("rows").join(&slug).join("train/il_curves.csv"),
                None => out
                    .join("rows")
                    .join(&slug)
                    .join("grpo/learner/metrics.csv"),
            };
            Ok(FigureRow {
                curves,
                eval_step: r["chosen_step"].as_u64(),
                eval: evals
                    .get(&name)
                    .cloned()
                    .with_context(|| format!("ablation.json has no row `{name}`"))?,
                slug,
                imitation,
                name,
            })
        })
        .collect::<Result<Vec<_>>>()?;
    let bev_frames = if run["toy"].as_bool() == Some(true) {
        args.bev_frames.min(2)
    } else {
        args.bev_frames
    };
    for f in draw_figures(out, split, bev_frames, &rows)? {
        println!("{}", f.display());
    }
    Ok(())
}

pub fn run(args: AblationArgs) -> Result<()> {
    if args.replot {
        return replot(&args);
    }
    let out = &args.out;
    let extra = extra_learner_args(&args.grpo_learner_args)?;
    let ledger = Ledger::start(out, args.resume, "ablation")?;
    let sizes = Sizes::of(&args);
    let started = Instant::now();
    let specs = rows();
    let bar = recipe::stage_bar("ablation", 2 * specs.len() as u64 + 1);
    let mut stages = Vec::new();
    let mut runs = Vec::new();
    let mut matching_weights: Option<PathBuf> = None;
    let mut val_start: Option<Scored> = None;
    for spec in &specs {
        bar.set_message(format!("training {}", spec.name));
        let row_dir = out.join("rows").join(spec.slug);
        std::fs::create_dir_all(&row_dir)
            .with_context(|| format!("creating {}", row_dir.display()))?;
        let mut grpo: Option<GrpoRow> = None;
        let (command, stage, weights_src, imitation_loss, updates, capped) = match spec.training {
            Training::Imitation { loss } => match &args.from_il {
                Some(earlier) => {
                    let (command, updates, weights) =
                        reuse_imitation(earlier, spec, args.seed, &row_dir)?;
                    (command, None, weights, loss, updates, false)
                }
                None => {
                    let train_dir = row_dir.join("train");
                    let cmd = imitation_command(&sizes, args.seed, loss, &train_dir);
                    let stage = ledger.run(spec.slug, &cmd, &[&train_dir])?;
                    (
                        stage.command.clone(),
                        Some(stage),
                        train_dir.join("weights.safetensors"),
                        loss,
                        sizes.il_steps,
                        false,
                    )
                }
            },
            Training::Grpo { lambda } => {
                let init = matching_weights.as_deref().context(
                    "the GRPO rows start from the `IL + matching` row, which is missing",
                )?;
                let row = grpo_row(
                    &ledger,
                    spec,
                    &sizes,
                    &args,
                    init,
                    lambda,
                    &extra,
                    &mut stages,
                )?;
                let chosen = &row.runs[row.chosen];
                let fields = (
                    chosen.command.clone(),
                    None,
                    chosen.weights.clone(),
                    "matching",
                    chosen.updates,
                    row.runs.iter().any(|r| r.stopped_by_time_cap),
                );
                grpo = Some(row);
                fields
            }
        };
        stages.extend(stage);
        let weights = recipe::copy_weights(&weights_src, &row_dir.join("weights.safetensors"))?;
        if let Training::Imitation { loss: "matching" } = spec.training {
            matching_weights = Some(weights.path.clone());
        }
        bar.inc(1);
        // The weights every GRPO run starts from, on the same `val` episodes as the snapshots:
        // what a `val` choice has to beat for GRPO to have added anything there.
        if let Training::Imitation { loss: "matching" } = spec.training
            && sizes.grpo_runs * sizes.grpo_snapshots > 1
        {
            bar.set_message(format!("{} on val", spec.name));
            let (st, scored) = choice::scored_on_val(
                &ledger,
                "val-il-matching",
                &sizes.val,
                std::slice::from_ref(&weights.path),
            )?;
            stages.push(st);
            val_start = scored.into_iter().next();
        }

        let eval_json = row_dir.join("eval.json");
        match &grpo {
            // Each run's choice was evaluated on the split already; the row's is the chosen run's.
            Some(row) => {
                let from = &row.runs[row.chosen].eval_json;
                for (f, t) in [
                    (from.clone(), eval_json.clone()),
                    (from.with_extension("md"), row_dir.join("eval.md")),
                ] {
                    std::fs::copy(&f, &t)
                        .with_context(|| format!("copying {} to {}", f.display(), t.display()))?;
                }
            }
            None => {
                bar.set_message(format!("evaluating {} on {}", spec.name, args.split));
                let cmd = eval_command(&sizes, &args.split, &weights.path, &eval_json, &row_dir);
                stages.push(ledger.run(spec.eval_stage, &cmd, &[])?);
            }
        }
        bar.inc(1);
        let curves = match spec.training {
            Training::Imitation { .. } => row_dir.join("train/il_curves.csv"),
            Training::Grpo { .. } => grpo
                .as_ref()
                .map(|g| g.runs[g.chosen].curves.clone())
                .unwrap_or_default(),
        };
        runs.push(RowRun {
            name: spec.name,
            slug: spec.slug,
            kind: match spec.training {
                Training::Imitation { .. } => "imitation",
                Training::Grpo { .. } => "grpo",
            },
            imitation_loss,
            reward_weights: match spec.training {
                Training::Grpo { lambda } => Some(lambda),
                Training::Imitation { .. } => None,
            },
            command,
            weights_command: weights_command(&weights.path)?,
            weights,
            updates,
            stopped_by_time_cap: capped,
            reused_from: match spec.training {
                Training::Imitation { .. } => args.from_il.clone(),
                Training::Grpo { .. } => None,
            },
            eval_json,
            curves,
            chosen_step: grpo.as_ref().and_then(|g| g.runs[g.chosen].chosen_step),
            chosen_run: grpo.as_ref().map(|g| g.runs[g.chosen].run),
            val_choice: grpo
                .as_ref()
                .and_then(|g| g.choice.as_ref().map(|c| c.stage.clone())),
            runs: grpo.map(|g| g.runs).unwrap_or_default(),
        });
    }

    // The table and the JSON: row name → that row's `diver eval` JSON.
    let mut evals = serde_json::Map::new();
    let mut loaded = Vec::new();
    for r in &runs {
        let text = std::fs::read_to_string(&r.eval_json)
            .with_context(|| format!("reading {}", r.eval_json.display()))?;
        let v: Value = serde_json::from_str(&text)
            .with_context(|| format!("parsing {}", r.eval_json.display()))?;
        evals.insert(r.name.to_string(), v.clone());
        loaded.push((r, v));
    }
    let md = markdown(&args, &loaded, val_start.as_ref())?;
    write(&out.join("ablation.md"), md.as_bytes())?;
    write(
        &out.join("ablation.json"),
        &serde_json::to_vec_pretty(&Value::Object(evals))?,
    )?;

    bar.set_message("figures");
    let figure_rows: Vec<FigureRow> = loaded
        .iter()
        .map(|(r, v)| FigureRow {
            name: r.name.to_string(),
            slug: r.slug.to_string(),
            imitation: r.kind == "imitation",
            eval: v.clone(),
            curves: r.curves.clone(),
            eval_step: r.chosen_step,
        })
        .collect();
    let figures = draw_figures(out, &args.split, sizes.bev_frames, &figure_rows)?;
    bar.inc(1);
    bar.finish_with_message("done");

    let report = RunReport {
        seed: args.seed,
        split: args.split.clone(),
        toy: args.toy,
        grpo_update_budget: sizes.grpo_updates,
        grpo_cap_s: sizes.grpo_cap.as_secs(),
        grpo_learner_args: extra,
        val_start,
        rows: runs,
        stages,
        figures,
        total_s: started.elapsed().as_secs_f64(),
    };
    let json = serde_json::to_string_pretty(&report)?;
    write(&out.join("ablation-run.json"), json.as_bytes())?;
    println!("{md}");
    println!(
        "ablation written to {} in {:.1} s",
        out.display(),
        report.total_s
    );
    Ok(())
}

fn write(path: &Path, bytes: &[u8]) -> Result<()> {
    std::fs::write(path, bytes).with_context(|| format!("writing {}", path.display()))
}

/// An imitation row of an earlier ablation (`--from-il`): its command line and steps from that
/// run's `ablation-run.json`, its curves copied into `row_dir`, the path of its weights. Refused
/// when that run had another seed: the table's rows must come from one seed.
fn reuse_imitation(
    earlier: &Path,
    spec: &RowSpec,
    seed: u64,
    row_dir: &Path,
) -> Result<(Vec<String>, u64, PathBuf)> {
    let run_json = earlier.join("ablation-run.json");
    let text = std::fs::read_to_string(&run_json).with_context(|| {
        format!(
            "--from-il {}: no finished ablation there ({})",
            earlier.display(),
            run_json.display()
        )
    })?;
    let run: Value =
        serde_json::from_str(&text).with_context(|| format!("parsing {}", run_json.display()))?;
    let theirs = run.get("seed").and_then(Value::as_u64);
    if theirs != Some(seed) {
        bail!(
            "--from-il {}: its rows were trained from seed {theirs:?}, this run's seed is {seed}",
            earlier.display()
        );
    }
    let row = run
        .get("rows")
        .and_then(Value::as_array)
        .and_then(|rows| {
            rows.iter()
                .find(|r| r.get("slug").and_then(Value::as_str) == Some(spec.slug))
        })
        .with_context(|| format!("{} has no row {}", run_json.display(), spec.slug))?;
    let command: Vec<String> = row
        .get("command")
        .and_then(Value::as_array)
        .map(|c| {
            c.iter()
                .filter_map(|a| a.as_str().map(String::from))
                .collect()
        })
        .unwrap_or_default();
    let updates = row.get("updates").and_then(Value::as_u64).unwrap_or(0);
    let from = earlier.join("rows").join(spec.slug);
    let train_dir = row_dir.join("train");
    std::fs::create_dir_all(&train_dir)
        .with_context(|| format!("creating {}", train_dir.display()))?;
    let csv = from.join("train").join("il_curves.csv");
    std::fs::copy(&csv, train_dir.join("il_curves.csv"))
        .with_context(|| format!("copying {}", csv.display()))?;
    Ok((command, updates, from.join("weights.safetensors")))
}

/// `train il` of an imitation row: the recipe's imitation stage with the row's loss.
fn imitation_command(sizes: &Sizes, seed: u64, loss: &str, out: &Path) -> Vec<String> {
    [
        "train",
        "il",
        "--loss",
        loss,
        "--expert-frames",
        &sizes.il_frames.to_string(),
        "--split",
        "train",
        "--kmeans-anchors",
        "--steps",
        &sizes.il_steps.to_string(),
        "--batch",
        &sizes.il_batch.to_string(),
        "--eval-every",
        &(sizes.il_steps / 10).max(1).to_string(),
        "--seed",
        &seed.to_string(),
        "--out",
        &out.display().to_string(),
    ]
    .map(String::from)
    .to_vec()
}

/// `diver eval` of one row: the same code path, split seeds and sizes for every row.
fn eval_command(
    sizes: &Sizes,
    split: &str,
    weights: &Path,
    json: &Path,
    row_dir: &Path,
) -> Vec<String> {
    [
        "eval",
        "--split",
        split,
        "--checkpoint",
        &weights.display().to_string(),
        "--episodes",
        &sizes.episodes.to_string(),
        "--open-loop",
        &sizes.open_loop.to_string(),
        "--episode-timeout",
        &sizes.episode_timeout.to_string(),
        "--json",
        &json.display().to_string(),
        "--md",
        &row_dir.join("eval.md").display().to_string(),
    ]
    .map(String::from)
    .to_vec()
}

/// The λ flag value as the rewarder parses it (`0.5,0.3,0,0`).
fn lambda_flag(l: [f32; 4]) -> String {
    l.map(|v| v.to_string()).join(",")
}

/// The launch file of a GRPO row: the recipe's closed-loop GRPO with the row's λ, an update
/// budget and the run's extra learner flags. The learner is `restart = "never"`: when it stops
/// at its budget the launch ends cleanly, so both GRPO rows stop after the same number of
/// updates.
fn grpo_launch_text(
    init: &Path,
    seed: u64,
    lambda: [f32; 4],
    updates: u64,
    extra: &[String],
) -> Result<String> {
    let own = [
        "--reward-weights".into(),
        lambda_flag(lambda),
        "--max-updates".into(),
        updates.to_string(),
    ];
    recipe::grpo_launch_text(
        init,
        &seed.to_string(),
        &recipe::GrpoLaunch {
            by: "diver eval ablation",
            learner_args: &[&own[..], extra].concat(),
            learner_restart: "never",
            map_edges: Default::default(),
        },
    )
}

/// Updates the learner made: the last `step` of its metrics CSV (0 without a row).
fn learner_updates(csv: &Path) -> Result<u64> {
    let text = match std::fs::read_to_string(csv) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(0),
        Err(e) => return Err(e).with_context(|| format!("reading {}", csv.display())),
    };
    let mut lines = text.lines();
    let step = lines
        .next()
        .and_then(|h| h.split(',').position(|c| c == "step"))
        .with_context(|| format!("{} has no `step` column", csv.display()))?;
    Ok(lines
        .filter_map(|l| l.split(',').nth(step)?.parse::<f64>().ok())
        .fold(0.0f64, f64::max) as u64)
}

/// The `diver.command` metadata of a weights file.
fn weights_command(path: &Path) -> Result<String> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    let (_, header) = safetensors::SafeTensors::read_metadata(&bytes)
        .with_context(|| format!("{} is not a safetensors file", path.display()))?;
    Ok(header
        .metadata()
        .as_ref()
        .and_then(|m| m.get(diver_rewarder::provenance::COMMAND_KEY).cloned())
        .unwrap_or_default())
}

/// A number at `path` of an eval JSON; a missing key is an error naming it.
fn num(v: &Value, path: &[&str]) -> Result<f64> {
    let mut cur = v;
    for k in path {
        cur = cur
            .get(k)
            .with_context(|| format!("eval JSON has no `{}`", path.join(".")))?;
    }
    cur.as_f64()
        .with_context(|| format!("eval JSON `{}` is not a number", path.join(".")))
}

/// The ablation table (Markdown), from each row's eval JSON.
fn markdown(
    args: &AblationArgs,
    rows: &[(&RowRun, Value)],
    val_start: Option<&Scored>,
) -> Result<String> {
    let mut s = format!(
        "# Ablation of components (seed {}, `{}` split{})\n\n",
        args.seed,
        args.split,
        if args.toy {
            ", toy size: the numbers mean nothing"
        } else {
            ""
        }
    );
    s.push_str("| row | training | Div avg | Div 1s / 2s / 3s | mode feasibility | L2 1s / 2s / 3s (m) | collision | off-road | driving score | success |\n");
    s.push_str("|---|---|---|---|---|---|---|---|---|---|\n");
    for (r, v) in rows {
        let training = match r.reward_weights {
            Some(l) => {
                let mut t = format!("GRPO λ = ({}), {} updates", lambda_flag(l), r.updates);
                if !args.grpo_learner_args.trim().is_empty() {
                    t.push_str(&format!(", `{}`", args.grpo_learner_args.trim()));
                }
                if let (Some(run), Some(step)) = (r.chosen_run, r.chosen_step) {
                    t.push_str(&format!(
                        ", run {run} of {} at step {step}{}",
                        r.runs.len(),
                        if r.val_choice.is_some() {
                            " (chosen on val)"
                        } else {
                            ""
                        }
                    ));
                }
                t
            }
            None => format!("IL `--loss {}`, {} steps", r.imitation_loss, r.updates),
        };
        let o = |k: &[&str]| num(v, &[&["open_loop"], k].concat());
        let c = |k: &str| num(v, &["closed_loop", k]);
        s.push_str(&format!(
            "| {} | {} | {:.3} | {:.3} / {:.3} / {:.3} | {:.3} | {:.2} / {:.2} / {:.2} | {:.3} | {:.3} | {:.3} | {:.3} |\n",
            r.name,
            training,
            o(&["div", "avg"])?,
            o(&["div", "1s"])?,
            o(&["div", "2s"])?,
            o(&["div", "3s"])?,
            o(&["mode_feasibility"])?,
            o(&["l2_m", "1s"])?,
            o(&["l2_m", "2s"])?,
            o(&["l2_m", "3s"])?,
            c("collision_rate")?,
            c("offroad_rate")?,
            c("driving_score")?,
            c("success_rate")?,
        ));
    }
    s.push_str(&runs_table(&args.split, rows, val_start)?);
    s.push_str(
        "\nDiv, mode feasibility and L2 are open loop (recorded scenes at t0); collision, off-road, \
         driving score and success are closed-loop rates over all episodes. Each row's full \
         `diver eval` report is `rows/<row>/eval.{json,md}`; `ablation-run.json` has every \
         stage's command line and time.\n",
    );
    Ok(s)
}

/// The GRPO rows' runs: each run's `val` choice and its numbers on the split, and the spread
/// of the driving score over a row's runs (what one run's number is a sample of).
fn runs_table(
    split: &str,
    rows: &[(&RowRun, Value)],
    val_start: Option<&Scored>,
) -> Result<String> {
    let start = val_start.map_or(String::new(), |v| {
        format!(
            " On the same `val` episodes the `IL + matching` weights every run starts from score \
             {:.3} (success {:.3}, collision {:.3}, off-road {:.3}).",
            v.driving_score, v.success_rate, v.collision_rate, v.offroad_rate
        )
    });
    let mut s = format!(
        "\n## GRPO runs\n\nEach run's best snapshot on `val` (closed-loop driving score), evaluated on \
         `{split}`; the row above is the run whose choice scored best on `val`.{start}\n\n\
         | row | run | seed | updates | step | val score | Div avg | mode feasibility | collision | off-road | driving score | success |\n\
         |---|---|---|---|---|---|---|---|---|---|---|---|\n"
    );
    let mut spreads = String::new();
    for (r, _) in rows {
        let mut scores = Vec::new();
        for run in &r.runs {
            let text = std::fs::read_to_string(&run.eval_json)
                .with_context(|| format!("reading {}", run.eval_json.display()))?;
            let v: Value = serde_json::from_str(&text)
                .with_context(|| format!("parsing {}", run.eval_json.display()))?;
            let c = |k: &str| num(&v, &["closed_loop", k]);
            scores.push(c("driving_score")?);
            s.push_str(&format!(
                "| {} | {}{} | {} | {} | {} | {} | {:.3} | {:.3} | {:.3} | {:.3} | {:.3} | {:.3} |\n",
                r.name,
                run.run,
                if Some(run.run) == r.chosen_run { " (row)" } else { "" },
                run.seed,
                run.updates,
                run.chosen_step.map_or("last".into(), |x| x.to_string()),
                run.val
                    .as_ref()
                    .map_or("–".into(), |x| format!("{:.3}", x.driving_score)),
                num(&v, &["open_loop", "div", "avg"])?,
                num(&v, &["open_loop", "mode_feasibility"])?,
                c("collision_rate")?,
                c("offroad_rate")?,
                c("driving_score")?,
                c("success_rate")?,
            ));
        }
        if scores.len() > 1 {
            let n = scores.len() as f64;
            let mean = scores.iter().sum::<f64>() / n;
            let sd = (scores.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0)).sqrt();
            let (lo, hi) = scores
                .iter()
                .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &x| {
                    (a.min(x), b.max(x))
                });
            spreads.push_str(&format!(
                "- {}: driving score over {} runs {mean:.3} ± {sd:.3} (sd), {lo:.3} … {hi:.3}\n",
                r.name,
                scores.len()
            ));
        }
    }
    if spreads.is_empty() && !rows.iter().any(|(r, _)| !r.runs.is_empty()) {
        return Ok(String::new());
    }
    s.push('\n');
    s.push_str(&spreads);
    Ok(s)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The rows differ in exactly what the ablation ablates: the imitation loss, then λ_TC and
    /// λ_LK; the GRPO rows keep the paper's λ_div and λ_safe.
    #[test]
    fn rows_ablate_one_component_each() {
        let r = rows();
        let names: Vec<&str> = r.iter().map(|r| r.name).collect();
        assert_eq!(
            names,
            [
                "IL-L1",
                "IL + matching",
                "+ GRPO (r_div + r_safe)",
                "+ r_TC + r_LK (DIVER)"
            ]
        );
        let d = RewardConfig::default();
        match (r[2].training, r[3].training) {
            (Training::Grpo { lambda: a }, Training::Grpo { lambda: b }) => {
                assert_eq!(a, [d.lambda_div, d.lambda_safe, 0.0, 0.0]);
                assert_eq!(b, [d.lambda_div, d.lambda_safe, d.lambda_tc, d.lambda_lk]);
                assert!(b[2] > 0.0 && b[3] > 0.0);
            }
            _ => panic!("rows 3 and 4 must be GRPO rows"),
        }
        assert_eq!(lambda_flag([0.5, 0.3, 0.0, 0.0]), "0.5,0.3,0,0");
    }

    /// Extra learner flags reach both GRPO rows' launch after the row's own λ and budget; flags
    /// the learner does not know, and the rows' own, are refused before anything is trained.
    #[test]
    fn extra_learner_flags_are_checked_and_reach_the_launch() {
        assert!(extra_learner_args("").unwrap().is_empty());
        let extra = extra_learner_args("--kl-target 8 --lambda-match 0.3").unwrap();
        assert_eq!(extra, ["--kl-target", "8", "--lambda-match", "0.3"]);
        for bad in [
            "--kl-targt 8",
            "--reward-weights 1,1,1,1",
            "--max-updates=5",
        ] {
            assert!(extra_learner_args(bad).is_err(), "{bad} was taken");
        }
        let dir = tempfile::TempDir::new().unwrap();
        let launch = dir.path().join("l.toml");
        let init = dir.path().join("init.safetensors");
        std::fs::write(&init, b"").unwrap();
        let text = grpo_launch_text(&init, 3, [0.5, 0.3, 0.0, 0.0], 40, &extra).unwrap();
        std::fs::write(&launch, text).unwrap();
        let text = std::fs::read_to_string(&launch).unwrap();
        let at = |w: &str| {
            text.find(w)
                .unwrap_or_else(|| panic!("{w} missing:\n{text}"))
        };
        assert!(at("\"0.5,0.3,0,0\"") < at("\"--kl-target\""), "{text}");
        assert!(at("\"--max-updates\"") < at("\"--lambda-match\""), "{text}");
    }

    #[test]
    fn learner_updates_reads_the_last_step() {
        let dir = tempfile::TempDir::new().unwrap();
        let p = dir.path().join("metrics.csv");
        assert_eq!(learner_updates(&p).unwrap(), 0);
        std::fs::write(&p, "step,time_s\n1,0.5\n2,1.0\n3,1.5\n").unwrap();
        assert_eq!(learner_updates(&p).unwrap(), 3);
    }
}
