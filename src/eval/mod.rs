//! `diver eval`: how well a checkpoint drives and how diverse and feasible its modes are, on a
//! split it never trained on. Closed loop: the checkpoint drives perception's worlds in this
//! process (the planner's inference path, deterministic); open loop: one plan per recorded
//! pseudo-ego against its log. `--export` writes every closed-loop episode as CommonRoad XML for
//! an independent referee (`tests/referee.rs`).

pub mod ablation;
pub mod ablation_figures;
pub mod checkpoint;
pub mod compare;
pub mod contacts;
pub mod episode;
pub mod report;
pub mod scenes;
pub mod stalls;
pub mod targets;

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Instant;

use anyhow::{Context, bail};
use diver_perception::map::EdgeSet;
use diver_perception::scenarios::{Catalog, Family};
use diver_perception::scene::SceneConfig;
use diver_perception::sensors::{CameraRig, DetectionModel, RigConfig};
use diver_perception::splits::SplitSet;
use diver_perception::world::{EpisodeSummary, WorldConfig};
use serde::Serialize;

use checkpoint::Checkpoint;
use episode::{Driver, Job, JobResult, OpenResult, Setup};
use report::Row;

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum DriverArg {
    /// Each `--checkpoint`, through the planner's inference path.
    Planner,
    /// The Frenet-lattice expert (the ceiling).
    Expert,
}

#[derive(Debug, Clone, clap::Args)]
#[command(args_conflicts_with_subcommands = true)]
pub struct EvalArgs {
    /// `diver eval ablation`: the table of components (trains its rows, then evaluates them).
    #[command(subcommand)]
    pub command: Option<EvalCommand>,
    /// PADG checkpoint(s) to evaluate, one table row each.
    #[arg(long, default_value = "models/padg-diver.safetensors")]
    pub checkpoint: Vec<PathBuf>,
    /// Rows to produce: `planner` (one per checkpoint) and/or `expert`.
    #[arg(long, value_enum, default_values_t = [DriverArg::Planner])]
    pub driver: Vec<DriverArg>,
    /// Split to evaluate on.
    #[arg(long, default_value = "test")]
    pub split: String,
    /// Split file (default: the built-in splits/v1.toml).
    #[arg(long)]
    pub splits: Option<PathBuf>,
    /// Evaluate these CommonRoad files (or every *.xml under these folders) instead of the
    /// split's files: closed loop around a pseudo-ego per file, open loop where it has a log.
    #[arg(long, num_args = 1..)]
    pub scenarios: Vec<PathBuf>,
    /// Family seeds `A..B` (half-open, inside the split's seed range); default: the first
    /// `--episodes` seeds of the split.
    #[arg(long)]
    pub seeds: Option<String>,
    /// Closed-loop episodes per scenario family (the default keeps `--split test` with one
    /// checkpoint and the expert to a few minutes on 2 cores, release build).
    #[arg(long, default_value_t = 50)]
    pub episodes: u64,
    /// Open-loop samples (recorded pseudo-egos at t0).
    #[arg(long, default_value_t = 300)]
    pub open_loop: u64,
    /// Families to run (comma list or `all`).
    #[arg(long, default_value = "all")]
    pub scenario: String,
    /// Episode time limit (s).
    #[arg(long, default_value_t = 30.0)]
    pub episode_timeout: f64,
    /// Planning frames a missed detection's track is coasted for (0: a missed agent is absent
    /// from that frame, as before tracking; see `perception/src/sensors/tracker.rs`).
    #[arg(long, default_value_t = DetectionModel::default().max_coast)]
    pub coast_frames: usize,
    /// Which road edges the scenes' edge tokens carry, and so what selection's lane compliance
    /// keeps plans clear of (`lane-bounds`: every bound without a same-direction neighbour, a
    /// junction's connector bounds included, what the shipped checkpoints were trained on;
    /// `drivable`: the drivable area's boundary). Episode outcomes are judged on the drivable
    /// area either way. Without it, the set the checkpoints trained on (their `diver.map_edges`
    /// metadata; refused when they differ, since every row of a run sees the same scenes), or
    /// `lane-bounds` for the expert alone: weights read tokens of the set they learned unless
    /// a user asks for another.
    #[arg(long, value_enum)]
    pub map_edges: Option<EdgeSet>,
    /// Worker threads over episodes (changes only the wall time).
    #[arg(long, default_value_t = 2)]
    pub workers: usize,
    #[arg(long)]
    pub json: Option<PathBuf>,
    #[arg(long)]
    pub md: Option<PathBuf>,
    /// Write every closed-loop episode as CommonRoad 2020a XML plus index.json here.
    #[arg(long)]
    pub export: Option<PathBuf>,
    /// Data root (holds commonroad/); else $DIVER_DATA, else ../shared/data.
    #[arg(long)]
    pub data: Option<PathBuf>,
    /// Planner flags for every checkpoint row, as `diver planner` takes them (e.g.
    /// `--planner-args "--brake-fallback off --select-compliance 2"`): evaluates the same
    /// weights under another selection. Recorded in each row. Default: the planner's defaults.
    #[arg(long, default_value = "", allow_hyphen_values = true)]
    pub planner_args: String,
}

#[derive(Debug, Clone, clap::Subcommand)]
pub enum EvalCommand {
    /// The paper's ablation of components: IL-L1, + matching loss, + GRPO (r_div + r_safe),
    /// + r_TC + r_LK, each trained from the same seed and data, then evaluated on one split.
    Ablation(ablation::AblationArgs),
    /// What checkpoints plan on a scene cache's frames where the ego stands and the expert's
    /// plan goes (does a mode go, does the executed plan, where the score head ranks it).
    Stalls(stalls::StallsArgs),
    /// Two `--export` folders of the same seeds (e.g. other `--planner-args`), paired episode
    /// by episode: each row's differences with per-episode and by-map standard errors.
    Compare(compare::CompareArgs),
}

/// Parses `A..B`.
fn parse_seeds(s: &str) -> anyhow::Result<(u64, u64)> {
    let (a, b) = s
        .split_once("..")
        .with_context(|| format!("--seeds {s:?}: expected A..B"))?;
    let a: u64 = a.trim().parse().with_context(|| format!("--seeds {s:?}"))?;
    let b: u64 = b.trim().parse().with_context(|| format!("--seeds {s:?}"))?;
    if a >= b {
        bail!("--seeds {s:?}: empty range");
    }
    Ok((a, b))
}

/// One entry of the export's index.json (`diver eval compare` reads them back).
#[derive(Debug, Serialize, serde::Deserialize)]
pub(crate) struct IndexEntry {
    pub(crate) episode: usize,
    /// `<row tag>_<episode>.xml`: the row tag names the driver and checkpoint.
    pub(crate) file: String,
    pub(crate) driver: String,
    pub(crate) family: String,
    pub(crate) scene: String,
    pub(crate) seed: u64,
    pub(crate) end: diver_perception::world::EndReason,
    pub(crate) ego_obstacle_id: i64,
    pub(crate) collision_step: Option<usize>,
    pub(crate) offroad_step: Option<usize>,
    /// The episode's own numbers, so that two exports of the same seeds (another checkpoint,
    /// other `--planner-args`) can be compared episode by episode, paired.
    pub(crate) driving_score: f64,
    pub(crate) success: bool,
    pub(crate) route_completion: f64,
}

/// What one row drives with.
enum RowDriver {
    Expert,
    Planner(Box<diver_planner::Planner>, Checkpoint),
}

pub(crate) fn planner_for(ck: &Path) -> anyhow::Result<diver_planner::Planner> {
    planner_with(ck, "")
}

/// The planner of `ck` with `diver planner` flags `extra` (whitespace-separated) over the
/// process's defaults.
pub(crate) fn planner_with(ck: &Path, extra: &str) -> anyhow::Result<diver_planner::Planner> {
    #[derive(clap::Parser)]
    struct Cli {
        #[command(flatten)]
        args: diver_planner::PlannerArgs,
    }
    // Exactly the planner process's defaults (deterministic: η = 0, seed 0) but the checkpoint.
    let argv = std::iter::once("planner").chain(extra.split_whitespace());
    let mut cli = <Cli as clap::Parser>::try_parse_from(argv)
        .map_err(|e| anyhow::anyhow!("--planner-args {extra:?}: {e}"))?;
    cli.args.checkpoint = Some(ck.to_path_buf());
    diver_planner::planner_from_args(&cli.args)
        .with_context(|| format!("checkpoint {}", ck.display()))
}

/// Runs `jobs` on `workers` threads; results come back in job order whatever the worker count.
fn run_jobs(
    setup: &Setup,
    driver: Driver,
    jobs: &[Job],
    workers: usize,
    pb: &indicatif::ProgressBar,
) -> Vec<anyhow::Result<JobResult>> {
    let next = AtomicUsize::new(0);
    let slots: Vec<Mutex<Option<anyhow::Result<JobResult>>>> =
        jobs.iter().map(|_| Mutex::new(None)).collect();
    std::thread::scope(|s| {
        for _ in 0..workers.max(1).min(jobs.len().max(1)) {
            s.spawn(|| {
                loop {
                    let i = next.fetch_add(1, Ordering::Relaxed);
                    let Some(job) = jobs.get(i) else { break };
                    let r = episode::run(setup, driver, *job, i as u64);
                    if let Ok(mut slot) = slots[i].lock() {
                        *slot = Some(r);
                    }
                    pb.inc(1);
                }
            });
        }
    });
    slots
        .into_iter()
        .map(|m| {
            m.into_inner()
                .ok()
                .flatten()
                .unwrap_or_else(|| Err(anyhow::anyhow!("job did not run")))
        })
        .collect()
}

fn job_name(job: &Job, catalog: &Catalog) -> String {
    match job {
        Job::Closed { family, seed } => format!("closed-loop {} seed {seed}", family.name()),
        Job::Open { seed } => format!("open-loop recorded seed {seed}"),
        Job::FileClosed { index } => format!("closed-loop {}", catalog.name(*index)),
        Job::FileOpen { index } => format!("open-loop {}", catalog.name(*index)),
        Job::MapFamily {
            index,
            family,
            seed,
        } => format!(
            "closed-loop {} on {} seed {seed}",
            family.name(),
            catalog.name(*index)
        ),
    }
}

/// `diver eval`.
pub fn run(mut args: EvalArgs) -> anyhow::Result<()> {
    match args.command.take() {
        Some(EvalCommand::Ablation(a)) => return ablation::run(a),
        Some(EvalCommand::Stalls(a)) => return stalls::run(a),
        Some(EvalCommand::Compare(a)) => return compare::run(a),
        None => {}
    }
    let started = Instant::now();
    let data = diver_perception::data_root(args.data.as_deref());
    let splits = SplitSet::load(args.splits.as_deref())?;
    let split = splits.get(&args.split)?.clone();
    let families = diver_perception::process::families(&args.scenario)?;
    let mut rows_to_run: Vec<RowDriver> = Vec::new();
    for d in &args.driver {
        match d {
            DriverArg::Expert => rows_to_run.push(RowDriver::Expert),
            DriverArg::Planner => {
                for path in &args.checkpoint {
                    let ck = Checkpoint::open(path)?;
                    println!("{}", ck.provenance_line());
                    ck.check_split(&splits, &args.split)?;
                    let planner = planner_with(path, &args.planner_args)?;
                    rows_to_run.push(RowDriver::Planner(Box::new(planner), ck));
                }
            }
        }
    }
    if rows_to_run.is_empty() {
        bail!("nothing to evaluate: give --driver planner (with --checkpoint) or --driver expert");
    }
    let trained: Vec<(&Path, &str)> = rows_to_run
        .iter()
        .filter_map(|r| match r {
            RowDriver::Planner(_, ck) => Some((ck.path.as_path(), ck.map_edges())),
            RowDriver::Expert => None,
        })
        .collect();
    let map_edges = road_edges(args.map_edges, &trained)?;
    for (path, set) in &trained {
        if *set != map_edges.name() {
            // A measurement a user may want (weights on another edge set), never a silent one:
            // the row's edge tokens mean something else to the model.
            println!(
                "note: {} trained on road edges {set}, evaluated with --map-edges {}",
                path.display(),
                map_edges.name()
            );
        }
    }
    let world = WorldConfig {
        timeout_s: args.episode_timeout,
        ..WorldConfig::default()
    };
    let (catalog, jobs, notes): (Arc<Catalog>, Vec<Job>, Vec<String>) = if args.scenarios.is_empty()
    {
        let catalog = Arc::new(
            split
                .catalog(&data)
                .with_context(|| format!("data root {}", data.display()))?,
        );
        let (a, b) = match &args.seeds {
            Some(s) => parse_seeds(s)?,
            None => (split.seeds.0, split.seeds.0.saturating_add(args.episodes)),
        };
        if !(split.contains_seed(a) && split.contains_seed(b - 1)) {
            bail!(
                "--seeds {a}..{b} leaves split {}'s seed range [{}, {})",
                split.name,
                split.seeds.0,
                split.seeds.1
            );
        }
        let mut jobs: Vec<Job> = families
            .iter()
            .flat_map(|&family| (a..b).map(move |seed| Job::Closed { family, seed }))
            .collect();
        if families.contains(&Family::Recorded) {
            let o = split.seeds.0;
            jobs.extend((o..o.saturating_add(args.open_loop)).map(|seed| Job::Open { seed }));
        }
        (catalog, jobs, Vec::new())
    } else {
        scenes::user_jobs(
            &args,
            &data,
            &splits,
            &rows_to_run_splits(&rows_to_run),
            &families,
        )?
    };
    for n in &notes {
        println!("{n}");
    }
    let rig = CameraRig::new(&RigConfig::default());
    let setup = Setup {
        catalog: &catalog,
        world,
        // The planner reads no `agent_future`; building it would only cost eval time.
        scene: SceneConfig {
            agent_future: false,
            edges: map_edges,
            ..SceneConfig::default()
        },
        expert: Default::default(),
        rig: &rig,
        detector: DetectionModel {
            max_coast: args.coast_frames,
            ..DetectionModel::default()
        },
        export: args.export.is_some(),
    };
    let pb = indicatif::ProgressBar::new((jobs.len() * rows_to_run.len()) as u64);
    if let Ok(style) = indicatif::ProgressStyle::with_template(
        "{prefix} [{elapsed_precise}] {wide_bar} {pos}/{len} episodes, ETA {eta}",
    ) {
        pb.set_style(style);
    }
    pb.set_prefix("eval");
    let mut rows: Vec<Row> = Vec::new();
    // Per row, each job's result (see `row_closed` below), for the pairing.
    let mut closed_by_job: Vec<Vec<Option<EpisodeSummary>>> = Vec::new();
    let mut open_by_job: Vec<Vec<Option<OpenResult>>> = Vec::new();
    let mut index = Vec::new();
    if let Some(dir) = &args.export {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    for rd in &rows_to_run {
        let (driver, ck) = match rd {
            RowDriver::Expert => (Driver::Expert, None),
            RowDriver::Planner(p, ck) => (Driver::Planner(p), Some(ck)),
        };
        let row_tag = match ck {
            Some(c) => format!("planner-{}", &c.sha256[..12]),
            None => "expert".to_string(),
        };
        let results = run_jobs(&setup, driver, &jobs, args.workers, &pb);
        let mut failed = Vec::new();
        // Each job's result by job index (None: the other kind, or it failed): the row's
        // reports and the pairing with the first row both read these.
        let mut row_closed: Vec<Option<EpisodeSummary>> = vec![None; jobs.len()];
        let mut row_open: Vec<Option<OpenResult>> = vec![None; jobs.len()];
        for (i, (job, r)) in jobs.iter().zip(results).enumerate() {
            match r {
                Ok(JobResult::Closed(c)) => {
                    if let (Some(dir), Some((ex, verdict))) = (&args.export, &c.export) {
                        let file = format!("{row_tag}_{i:05}.xml");
                        std::fs::write(dir.join(&file), &ex.xml)
                            .with_context(|| format!("writing {}", dir.join(&file).display()))?;
                        index.push(IndexEntry {
                            episode: i,
                            file,
                            driver: driver.name().to_string(),
                            family: c.summary.family.clone(),
                            scene: c.summary.scene.clone(),
                            seed: c.summary.seed,
                            end: c.summary.end,
                            ego_obstacle_id: ex.ego_id,
                            collision_step: verdict.collision_step,
                            offroad_step: verdict.offroad_step,
                            driving_score: c.summary.driving_score,
                            success: c.summary.success,
                            route_completion: c.summary.route_completion,
                        });
                    }
                    row_closed[i] = Some(c.summary);
                }
                Ok(JobResult::Open(o)) => row_open[i] = Some(o),
                Err(e) => {
                    let line = format!("{}: {e:#}", job_name(job, &catalog));
                    pb.suspend(|| tracing::warn!("not evaluated: {line}"));
                    failed.push(line);
                }
            }
        }
        let summaries: Vec<&EpisodeSummary> = row_closed.iter().flatten().collect();
        let open: Vec<&OpenResult> = row_open.iter().flatten().collect();
        rows.push(Row {
            driver: driver.name().to_string(),
            checkpoint: ck.map(|c| c.path.display().to_string()),
            checkpoint_sha256: ck.map(|c| c.sha256.clone()),
            planner_args: ck.map(|_| args.planner_args.clone()),
            split: if args.scenarios.is_empty() {
                split.name.clone()
            } else {
                "scenarios".to_string()
            },
            coast_frames: args.coast_frames,
            road_edges: map_edges,
            diver_build: crate::provenance::BUILD.to_string(),
            episodes: summaries.len(),
            closed_loop: report::closed_loop(&summaries),
            open_loop: report::open_loop(&open),
            paired: None,
            targets: None,
            of_expert: None,
            success_possible_every_row: None,
            failed,
        });
        closed_by_job.push(row_closed);
        open_by_job.push(row_open);
    }
    let views: Vec<report::ByJob> = closed_by_job
        .iter()
        .zip(&open_by_job)
        .map(|(c, o)| report::ByJob {
            closed: c.iter().map(Option::as_ref).collect(),
            open: o.iter().map(Option::as_ref).collect(),
        })
        .collect();
    if let (Some(first), Some(base)) = (rows.first(), views.first()) {
        let against = first
            .checkpoint
            .clone()
            .unwrap_or_else(|| first.driver.clone());
        for (row, jobs) in rows.iter_mut().zip(&views).skip(1) {
            row.paired = report::paired(against.clone(), base, jobs);
        }
    }
    for (row, common) in rows.iter_mut().zip(report::common_possible(&views)) {
        row.success_possible_every_row = common;
    }
    targets::annotate(&mut rows);
    pb.finish_and_clear();
    if let Some(dir) = &args.export {
        let p = dir.join("index.json");
        std::fs::write(&p, serde_json::to_vec_pretty(&index)?)
            .with_context(|| format!("writing {}", p.display()))?;
    }
    let md = report::markdown(&rows);
    println!("{md}");
    if let Some(p) = &args.json {
        let bytes = match rows.as_slice() {
            [one] => serde_json::to_vec_pretty(one)?,
            many => serde_json::to_vec_pretty(many)?,
        };
        std::fs::write(p, bytes).with_context(|| format!("writing {}", p.display()))?;
    }
    if let Some(p) = &args.md {
        std::fs::write(p, &md).with_context(|| format!("writing {}", p.display()))?;
    }
    println!(
        "wall time {:.1} s ({} jobs × {} rows, {} workers)",
        started.elapsed().as_secs_f64(),
        jobs.len(),
        rows.len(),
        args.workers
    );
    Ok(())
}

/// The road-edge set of a run's scenes: `--map-edges` where given, else the one set every
/// checkpoint (path, `diver.map_edges`) trained on, else the default (the expert alone reads no
/// edge tokens that could disagree).
fn road_edges(flag: Option<EdgeSet>, trained: &[(&Path, &str)]) -> anyhow::Result<EdgeSet> {
    if let Some(set) = flag {
        return Ok(set);
    }
    let Some((_, first)) = trained.first() else {
        return Ok(EdgeSet::default());
    };
    if let Some((path, other)) = trained.iter().find(|(_, s)| s != first) {
        bail!(
            "the checkpoints trained on different road edges ({} on {first}, {} on {other}) and \
             every row of one run sees the same scenes: give --map-edges, or evaluate them in \
             separate runs (`diver eval compare --pair` pairs rows across runs)",
            trained[0].0.display(),
            path.display()
        );
    }
    EdgeSet::from_name(first).with_context(|| {
        format!(
            "{}: diver.map_edges = {first:?} is not a road-edge set this build knows ({})",
            trained[0].0.display(),
            diver_bus::schema::scene::EDGE_SETS.join(", ")
        )
    })
}

/// The training splits the checkpoints under evaluation name (for `--scenarios` overlap checks).
fn rows_to_run_splits(rows: &[RowDriver]) -> Vec<String> {
    rows.iter()
        .filter_map(|r| match r {
            RowDriver::Planner(_, ck) => ck.training_split().map(str::to_string),
            RowDriver::Expert => None,
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The flag wins; without it the checkpoints' one set, the default for the expert alone,
    /// and a refusal naming both files when they trained on different sets.
    #[test]
    fn road_edges_follow_the_checkpoints() {
        let (a, b) = (Path::new("a.safetensors"), Path::new("b.safetensors"));
        let drivable = [(a, "drivable"), (b, "drivable")];
        assert_eq!(road_edges(None, &drivable).unwrap(), EdgeSet::Drivable);
        assert_eq!(road_edges(None, &[]).unwrap(), EdgeSet::default());
        let flag = Some(EdgeSet::LaneBounds);
        assert_eq!(road_edges(flag, &drivable).unwrap(), EdgeSet::LaneBounds);
        let mixed = [(a, "lane-bounds"), (b, "drivable")];
        let e = road_edges(None, &mixed).unwrap_err().to_string();
        assert!(
            e.contains("a.safetensors on lane-bounds") && e.contains("b.safetensors on drivable"),
            "{e}"
        );
        assert_eq!(road_edges(flag, &mixed).unwrap(), EdgeSet::LaneBounds);
        let e = road_edges(None, &[(a, "kerbs")]).unwrap_err().to_string();
        assert!(e.contains("\"kerbs\""), "{e}");
    }
}
