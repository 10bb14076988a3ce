//! `diver eval stalls`: what a checkpoint plans on the cached frames where the ego stands and
//! the expert's plan goes.
//!
//! Why (issue #12): DAgger rounds made the IL stall at give-way lines, although the expert's
//! labels at those stalled states say go in 70–94 % of them (`examples/cache_stalls.py`). This
//! runs the deterministic planner (`diver eval`'s, the planner process's defaults) on exactly
//! those frames of a scene cache and says whether any of its modes goes, whether the executed
//! plan goes, and how the score head ranks the mode that reaches farthest — so a stall can be
//! told apart as missing modes, selection, or a plan too short to move the ego.

use std::path::PathBuf;

use anyhow::Context;
use diver_bus::schema::scene;
use serde::Serialize;

use crate::cache::shard;
use diver_rewarder::stream::ShardReader;

#[derive(Debug, Clone, clap::Args)]
pub struct StallsArgs {
    /// Checkpoints to plan with (one row each).
    #[arg(long, required = true)]
    pub checkpoint: Vec<PathBuf>,
    /// Scene caches (`diver train cache --out DIR`) whose frames are planned.
    #[arg(long, required = true)]
    pub cache: Vec<PathBuf>,
    /// Scenario family of the frames (`diver scenarios list`), or `all`.
    #[arg(long, default_value = "give_way")]
    pub family: String,
    /// The ego stands below this speed (m/s).
    #[arg(long, default_value_t = 0.5)]
    pub stand_mps: f32,
    /// A plan goes when its last waypoint is farther ahead than this (m).
    #[arg(long, default_value_t = 3.0)]
    pub go_m: f32,
    /// At most this many matching frames (the first ones, caches and shards in order).
    #[arg(long, default_value_t = 2000, value_parser = clap::value_parser!(u64).range(1..))]
    pub max_frames: u64,
    /// Planner flags for every checkpoint, as `diver planner` takes them (e.g. `--select-collision
    /// 0 --brake-fallback off` to see the score head's choice alone). Default: its defaults.
    #[arg(long, default_value = "", allow_hyphen_values = true)]
    pub planner_args: String,
    /// Also write the rows as JSON.
    #[arg(long)]
    pub json: Option<PathBuf>,
}

/// One checkpoint's plans on the matching frames.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct StallRow {
    pub checkpoint: String,
    pub planner_args: String,
    pub frames: usize,
    /// Share of frames where at least one mode goes.
    pub any_mode_goes: f64,
    /// Share of frames where the executed plan goes.
    pub executed_goes: f64,
    /// Share of frames where the executed plan ends within 1 m (stays).
    pub executed_stays: f64,
    /// Mean reach (m) of the executed plan's last and first waypoints, and of the expert's: the
    /// first waypoints say whether a going plan starts now or later (from a standstill, 0.5 s
    /// at 2 m/s² is 0.25 m), which is what moves the ego when only the plan's start is driven.
    pub executed_reach_m: f64,
    pub executed_first_m: f64,
    pub expert_reach_m: f64,
    pub expert_first_m: f64,
    /// Mean rank (0 = first) by score of the mode that reaches farthest.
    pub farthest_mode_rank: f64,
    /// Selection's lane compliance (share of waypoints near a lane and clear of the road edges)
    /// of the executed mode, and of the most compliant going mode (mean over the frames where
    /// one goes): where the second is low, selection stays because every going mode leaves
    /// the lanes it was given.
    pub executed_compliance: f64,
    pub best_going_compliance: f64,
    /// Share of frames where some going mode is collision-free under selection's check.
    pub going_collision_free: f64,
    /// The expert's plan under the same checks (same map tokens, agents and limits): its mean
    /// compliance and the share of frames where selection would call it a collision. A low
    /// compliance here blames the scene's lanes, not the model.
    pub expert_compliance: f64,
    pub expert_collision: f64,
    /// The expert plan's compliance apart: share of its waypoints near a lane centreline, and
    /// clear of the road edges.
    pub expert_in_lane: f64,
    pub expert_clear_of_edges: f64,
}

/// The expert's plans under selection's checks: the same for every checkpoint (they share
/// `--planner-args`), so computed once.
#[derive(Debug, Clone, Copy, Default)]
struct ExpertChecks {
    compliance: f64,
    in_lane: f64,
    clear_of_edges: f64,
    collision: f64,
}

/// Means over `scenes` of the expert's plan (the GT) under the checks `cfg`'s selection makes.
fn expert_checks(
    scenes: &[diver_padg::SceneInputs],
    cfg: &diver_planner::PlannerConfig,
) -> ExpertChecks {
    let mut sum = ExpertChecks::default();
    for s in scenes {
        let geometry = diver_planner::selection::SelectionScene::new(s, cfg.model.dt);
        let limits = cfg
            .limits
            .at_speed(s.ego.get(scene::ego::SPEED).copied().unwrap_or(0.0));
        let gt: Vec<[f64; 2]> =
            s.gt.data
                .chunks_exact(2)
                .map(|w| [f64::from(w[0]), f64::from(w[1])])
                .collect();
        let parts = geometry.compliance_parts(&gt, &limits);
        sum.compliance += f64::from(parts.both);
        sum.in_lane += f64::from(parts.in_lane);
        sum.clear_of_edges += f64::from(parts.clear_of_edges);
        sum.collision += f64::from(geometry.collision(&gt, &limits));
    }
    let n = scenes.len().max(1) as f64;
    ExpertChecks {
        compliance: sum.compliance / n,
        in_lane: sum.in_lane / n,
        clear_of_edges: sum.clear_of_edges / n,
        collision: sum.collision / n,
    }
}

/// The matching frames of the caches: family, standing ego, expert GT that goes.
fn matching_scenes(a: &StallsArgs) -> anyhow::Result<Vec<diver_padg::SceneInputs>> {
    let families: Vec<i32> = diver_perception::process::families(&a.family)?
        .into_iter()
        .map(|f| f.id())
        .collect();
    let mut out = Vec::new();
    for dir in &a.cache {
        let (_, _, shards, reader) = shard::open(dir)?;
        for path in &shards {
            for f in reader.frames(path)? {
                if out.len() as u64 >= a.max_frames {
                    return Ok(out);
                }
                let f = f?;
                let v = f
                    .view(true)
                    .with_context(|| format!("a frame of {}", path.display()))?;
                let info = v.i32(scene::INFO.name)?;
                let family = info.data.get(scene::info::FAMILY).copied().unwrap_or(-1);
                if !families.contains(&family) {
                    continue;
                }
                let s = diver_padg::bus_frames::scene_inputs_from_frame(&v)
                    .with_context(|| format!("a scene of {}", path.display()))?;
                let gt = &s.gt.data;
                let Some(&reach) = gt.len().checked_sub(2).and_then(|i| gt.get(i)) else {
                    continue;
                };
                let speed = s.ego.get(scene::ego::SPEED).copied().unwrap_or(f32::NAN);
                if speed < a.stand_mps && reach > a.go_m {
                    out.push(s);
                }
            }
        }
    }
    Ok(out)
}

/// Plans `scenes` with `planner`, the deterministic planner of `checkpoint` (and
/// `--planner-args`).
fn row(
    checkpoint: &std::path::Path,
    planner: &diver_planner::Planner,
    scenes: &[diver_padg::SceneInputs],
    a: &StallsArgs,
    experts: ExpertChecks,
    pb: &indicatif::ProgressBar,
) -> anyhow::Result<StallRow> {
    let go_m = a.go_m;
    let (mut any, mut exec, mut stays) = (0usize, 0usize, 0usize);
    let (mut reach, mut first, mut expert, mut rank) = (0.0, 0.0, 0.0, 0.0);
    let mut expert_first = 0.0;
    let (mut exec_c, mut going_c, mut going_free) = (0.0, 0.0, 0usize);
    for (i, chunk) in scenes.chunks(16).enumerate() {
        let seeds: Vec<u64> = (0..chunk.len())
            .map(|k| planner.frame_seed((i * 16 + k) as u64))
            .collect();
        let plans = planner.plan_batch(chunk, &seeds)?;
        for (s, p) in chunk.iter().zip(&plans) {
            let t = p.horizon();
            let m = p.n_modes();
            anyhow::ensure!(
                t > 0 && m > 0 && p.modes.len() == m * t * 2,
                "the planner returned {m} modes of {t} waypoints in {} values",
                p.modes.len()
            );
            let mode_reach = |j: usize| p.modes[(j * t + t - 1) * 2];
            let farthest = (0..m)
                .max_by(|&x, &y| mode_reach(x).total_cmp(&mode_reach(y)))
                .unwrap_or(0);
            any += usize::from((0..m).any(|j| mode_reach(j) > go_m));
            let r = p.trajectory[(t - 1) * 2];
            exec += usize::from(r > go_m);
            stays += usize::from(r < 1.0);
            reach += f64::from(r);
            first += f64::from(p.trajectory[0]);
            expert += f64::from(s.gt.data[s.gt.data.len() - 2]);
            expert_first += f64::from(s.gt.data[0]);
            rank += p.scores.iter().filter(|&&x| x > p.scores[farthest]).count() as f64;
            let going: Vec<&diver_planner::ModeScore> = (0..m)
                .filter(|&j| mode_reach(j) > go_m)
                .filter_map(|j| p.selection.get(j))
                .collect();
            exec_c += p
                .selection
                .get(p.chosen)
                .map_or(0.0, |r| f64::from(r.compliance));
            going_c += going
                .iter()
                .map(|r| f64::from(r.compliance))
                .fold(0.0, f64::max);
            going_free += usize::from(going.iter().any(|r| r.collision == 0.0));
        }
        pb.inc(chunk.len() as u64);
    }
    let n = scenes.len().max(1) as f64;
    Ok(StallRow {
        checkpoint: checkpoint.display().to_string(),
        planner_args: a.planner_args.clone(),
        frames: scenes.len(),
        any_mode_goes: any as f64 / n,
        executed_goes: exec as f64 / n,
        executed_stays: stays as f64 / n,
        executed_reach_m: reach / n,
        executed_first_m: first / n,
        expert_reach_m: expert / n,
        expert_first_m: expert_first / n,
        farthest_mode_rank: rank / n,
        executed_compliance: exec_c / n,
        best_going_compliance: going_c / (any.max(1) as f64),
        going_collision_free: going_free as f64 / n,
        expert_compliance: experts.compliance,
        expert_collision: experts.collision,
        expert_in_lane: experts.in_lane,
        expert_clear_of_edges: experts.clear_of_edges,
    })
}

/// `diver eval stalls`.
pub fn run(a: StallsArgs) -> anyhow::Result<()> {
    let scenes = matching_scenes(&a)?;
    tracing::info!(
        frames = scenes.len(),
        family = %a.family,
        "frames where the ego stands and the expert goes"
    );
    let planners = a
        .checkpoint
        .iter()
        .map(|c| super::planner_with(c, &a.planner_args))
        .collect::<anyhow::Result<Vec<_>>>()?;
    let experts = planners
        .first()
        .map(|p| expert_checks(&scenes, p.config()))
        .unwrap_or_default();
    let pb = indicatif::ProgressBar::new((scenes.len() * a.checkpoint.len()) as u64);
    let rows = a
        .checkpoint
        .iter()
        .zip(&planners)
        .map(|(c, p)| row(c, p, &scenes, &a, experts, &pb))
        .collect::<anyhow::Result<Vec<_>>>()?;
    pb.finish_and_clear();
    println!(
        "Frames of {} where the ego stands (< {} m/s) and the expert's plan goes (> {} m): {}\n",
        a.family,
        a.stand_mps,
        a.go_m,
        scenes.len()
    );
    println!(
        "| checkpoint | frames | any mode goes | executed goes | executed stays | executed reach / first (m) | expert reach / first (m) | farthest mode's rank | compliance executed / best going / expert | expert in lane / clear of edges | a going mode collision-free | expert collides |"
    );
    println!("|---|---|---|---|---|---|---|---|---|---|---|---|");
    for r in &rows {
        println!(
            "| {} | {} | {:.3} | {:.3} | {:.3} | {:.2} / {:.2} | {:.2} / {:.2} | {:.2} | {:.3} / {:.3} / {:.3} | {:.3} / {:.3} | {:.3} | {:.3} |",
            r.checkpoint,
            r.frames,
            r.any_mode_goes,
            r.executed_goes,
            r.executed_stays,
            r.executed_reach_m,
            r.executed_first_m,
            r.expert_reach_m,
            r.expert_first_m,
            r.farthest_mode_rank,
            r.executed_compliance,
            r.best_going_compliance,
            r.expert_compliance,
            r.expert_in_lane,
            r.expert_clear_of_edges,
            r.going_collision_free,
            r.expert_collision
        );
    }
    if let Some(path) = &a.json {
        std::fs::write(path, serde_json::to_vec_pretty(&rows)?)
            .with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}
