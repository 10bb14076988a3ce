//! The `diver perception` process: runs N worlds, publishes one `scene` frame per world per
//! planning step, waits for each world's `plan` (lockstep) and advances the worlds with it.
//! With `--driver expert` the worlds follow the expert's GT and no plans are awaited.
//!
//! A scene whose plan has not come within `--resend-timeout-ms` is sent again — the same frame
//! with the same sequence and wall time — because the planner that received it may have died
//! with it (a restarted planner never saw it) or be stopped. The planner answers by
//! `reply_to`, so a copy is harmless: the first plan for the awaited sequence is used, later
//! ones are counted and ignored. A world that gets no plan for `--plan-give-up-s` ends the
//! process with an error instead of holding forever.

use std::path::PathBuf;
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use diver_bus::{
    Bus, FrameHeader, FrameLayout, OwnedFrame, TensorSpec, TensorsMut, schema, topics,
};
use diver_geom::P2;

use crate::scenarios::{Catalog, Family};
use crate::scene::{Driver, SceneConfig, SceneFrame, SceneSource, SourceConfig, TensorData};
use crate::sensors::map_tokens::world_map;
use crate::world::{EpisodeSummary, WorldConfig};

#[derive(Debug, Clone, clap::Args)]
pub struct PerceptionArgs {
    /// Data root (holds commonroad/); else $DIVER_DATA, else ../shared/data.
    #[arg(long)]
    pub data: Option<PathBuf>,
    /// Worlds run in parallel (one frame per world per step).
    #[arg(long, default_value_t = 1)]
    pub worlds: usize,
    /// Who drives the ego: the planner's chosen plan, or the expert's GT.
    #[arg(long, value_enum, default_value_t = Driver::Planner)]
    pub driver: Driver,
    /// Scenario family, or `all` to cycle through every family.
    #[arg(long, default_value = "all")]
    pub scenario: String,
    /// Base seed. With `--split`, episode `e` (counted over all worlds) uses the split's seed
    /// `start + (seed + e) mod len`, so worlds never draw a seed of another split.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Restrict the worlds to one split of the split file: only its CommonRoad files, only its
    /// seed range (online RL and imitation data take `train`, so `diver eval` can hold out the
    /// rest). Without it every file under `commonroad/` and any seed is used.
    #[arg(long)]
    pub split: Option<String>,
    /// Split file for `--split` (default: the built-in splits/v1.toml).
    #[arg(long, requires = "split")]
    pub splits: Option<PathBuf>,
    /// How long to wait for a plan before saying so (the worlds keep holding, re-sending).
    #[arg(long, default_value_t = 2000)]
    pub plan_timeout_ms: u64,
    /// Re-send a world's scene when its plan has not come within this many ms (0 = never).
    #[arg(long, default_value_t = 500)]
    pub resend_timeout_ms: u64,
    /// Fail when a world has had no plan for this many seconds despite re-sending (0 = hold
    /// forever).
    #[arg(long, default_value_t = 120.0)]
    pub plan_give_up_s: f64,
    /// Stop after this many frames (all worlds together).
    #[arg(long)]
    pub max_frames: Option<u64>,
    /// Stop after this many finished episodes.
    #[arg(long)]
    pub max_episodes: Option<u64>,
    /// Stop after this many wall-clock seconds.
    #[arg(long)]
    pub duration: Option<f64>,
    /// Planning steps per second of wall time (default: as fast as possible).
    #[arg(long)]
    pub rate: Option<f64>,
    /// Step as fast as the online learner trains: hold the worlds while the learner's FIFO
    /// (the `backlog` of its `metrics`) has two batches waiting (see `learner_pace.rs`).
    /// Fails open when the learner is quiet for `--learner-quiet-s`.
    #[arg(long)]
    pub learner_paced: bool,
    /// With `--learner-paced`: step freely once the learner has published nothing this long.
    #[arg(long, default_value_t = 2.0)]
    pub learner_quiet_s: f64,
    /// Worker threads stepping the worlds.
    #[arg(long, default_value_t = 2)]
    pub threads: usize,
    /// Planning period (s) and waypoints per plan.
    #[arg(long, default_value_t = 0.5)]
    pub plan_dt: f64,
    #[arg(long, default_value_t = 6)]
    pub horizon: usize,
    /// Episode time limit (s).
    #[arg(long, default_value_t = 30.0)]
    pub episode_timeout: f64,
    /// Start-state perturbation of every episode (0 = off): at 1 the ego starts up to 1 m
    /// sideways, 0.15 rad off heading and ±30 % off speed, seeded by the episode's seed, so
    /// the expert's labels include recoveries (imitation data; `diver train cache --perturb`).
    #[arg(long, default_value_t = 0.0)]
    pub perturb: f64,
    /// Planning frames a missed detection's track is coasted for (0: a missed agent is absent
    /// from that frame; see `sensors/tracker.rs`).
    #[arg(long, default_value_t = crate::sensors::DetectionModel::default().max_coast)]
    pub coast_frames: usize,
    /// Leave out `agent_future`, the world's forecast of its agents that only the rewarder
    /// reads: it runs each world ahead over the plan horizon for every frame, which frames for
    /// imitation (`diver train cache`) and evaluation do not need.
    #[arg(long)]
    pub no_agent_future: bool,
    /// Which road edges the scene's `map_edges` tokens (and the `map` topic) carry:
    /// `lane-bounds` (every lane bound without a same-direction neighbour, a junction's
    /// connector bounds included; what the shipped checkpoints were trained on) or `drivable`
    /// (the drivable area's boundary, `perception/src/map/boundary.rs`).
    #[arg(long, value_enum, default_value_t = crate::map::EdgeSet::default())]
    pub map_edges: crate::map::EdgeSet,
    /// Write PNG renders (cameras, depth, BEV of GT + references) of each episode's first frame here.
    #[arg(long)]
    pub render_dir: Option<PathBuf>,
}

/// Perception's options from command-line words (those after `diver perception`), for callers
/// that build worlds in-process exactly as the process would: imitation frames, the scene
/// cache, benches. One parser, so their defaults never drift from the process's.
pub fn args_from<I, T>(words: I) -> Result<PerceptionArgs, clap::Error>
where
    I: IntoIterator<Item = T>,
    T: Into<std::ffi::OsString>,
{
    #[derive(clap::Parser)]
    struct Cli {
        #[command(flatten)]
        args: PerceptionArgs,
    }
    let argv = std::iter::once(std::ffi::OsString::from("perception"))
        .chain(words.into_iter().map(Into::into));
    Ok(<Cli as clap::Parser>::try_parse_from(argv)?.args)
}

/// Parses `--scenario`.
pub fn families(arg: &str) -> anyhow::Result<Vec<Family>> {
    if arg == "all" {
        return Ok(Family::ALL.to_vec());
    }
    arg.split(',')
        .map(|name| {
            Family::ALL
                .into_iter()
                .find(|f| f.name() == name.trim())
                .with_context(|| {
                    format!("unknown scenario family {name:?} (try `diver scenarios list`)")
                })
        })
        .collect()
}

/// Builds the scene source an `PerceptionArgs` describes.
pub fn source(args: &PerceptionArgs) -> anyhow::Result<SceneSource> {
    let data = crate::data_root(args.data.as_deref());
    let (catalog, seed_range) = match &args.split {
        Some(name) => {
            let splits = crate::splits::SplitSet::load(args.splits.as_deref())?;
            let split = splits.get(name)?;
            let catalog = split
                .catalog(&data)
                .with_context(|| format!("split {name} under data root {}", data.display()))?;
            (catalog, Some(split.seeds))
        }
        None => (
            Catalog::open(&data).with_context(|| format!("data root {}", data.display()))?,
            None,
        ),
    };
    let catalog = Arc::new(catalog);
    let world = WorldConfig {
        plan_dt: args.plan_dt,
        horizon: args.horizon,
        timeout_s: args.episode_timeout,
        ..WorldConfig::default()
    };
    let cfg = SourceConfig {
        worlds: args.worlds.max(1),
        families: families(&args.scenario)?,
        seed: args.seed,
        seed_range,
        driver: args.driver,
        threads: args.threads.max(1),
        world,
        perturb: crate::scenarios::Perturbation::scaled(args.perturb),
        detector: crate::sensors::DetectionModel {
            max_coast: args.coast_frames,
            ..crate::sensors::DetectionModel::default()
        },
        scene: SceneConfig {
            agent_future: !args.no_agent_future,
            edges: args.map_edges,
            ..SceneConfig::default()
        },
        ..SourceConfig::default()
    };
    Ok(SceneSource::new(cfg, catalog)?)
}

fn specs(frame: &SceneFrame) -> Vec<TensorSpec> {
    frame
        .tensors
        .iter()
        .map(|t| match &t.data {
            TensorData::F32(_) => TensorSpec::f32(t.name, &t.shape),
            TensorData::I32(_) => TensorSpec::i32(t.name, &t.shape),
            TensorData::U8(_) => TensorSpec::u8(t.name, &t.shape),
        })
        .collect()
}

/// Copies a scene's tensors into a loaned sample or an owned frame laid out by [`specs`].
fn fill_scene(out: &mut impl TensorsMut, frame: &SceneFrame) -> anyhow::Result<()> {
    for t in &frame.tensors {
        match &t.data {
            TensorData::F32(v) => out.f32_mut(t.name)?.copy_from_slice(v),
            TensorData::I32(v) => out.i32_mut(t.name)?.copy_from_slice(v),
            TensorData::U8(v) => out.u8_mut(t.name)?.copy_from_slice(v),
        }
    }
    Ok(())
}

fn loan_scene<'p>(
    publisher: &'p mut diver_bus::Publisher,
    frame: &SceneFrame,
) -> anyhow::Result<diver_bus::Loan<'p>> {
    let mut loan = publisher.loan(&specs(frame))?;
    loan.header_mut().sim_time_ns = frame.sim_time_ns;
    loan.header_mut().frame_id = frame.world as u64;
    fill_scene(&mut loan, frame)?;
    Ok(loan)
}

/// Publishes a scene; returns its header as sent (for a resend).
fn publish_scene(
    publisher: &mut diver_bus::Publisher,
    frame: &SceneFrame,
) -> anyhow::Result<FrameHeader> {
    Ok(loan_scene(publisher, frame)?.send_header()?)
}

/// Publishes `frame` again as the copy of the scene `sent` (same sequence and wall time).
fn resend_scene(
    publisher: &mut diver_bus::Publisher,
    frame: &SceneFrame,
    sent: &FrameHeader,
) -> anyhow::Result<()> {
    loan_scene(publisher, frame)?.resend(sent)?;
    Ok(())
}

/// A scene as the `scene` topic carries it (bus layout, header filled as `publish_scene`
/// would, wall time 0), for writers that keep frames instead of publishing them.
pub fn owned_scene(f: &SceneFrame, sequence: u64) -> anyhow::Result<OwnedFrame> {
    let layout = FrameLayout::new(&specs(f))?;
    let mut owned = OwnedFrame::with_layout(&layout);
    let h = owned.header_mut();
    h.schema_id = topics::SCENE.schema_id;
    h.sequence = sequence;
    h.sim_time_ns = f.sim_time_ns;
    h.frame_id = f.world as u64;
    fill_scene(&mut owned, f)?;
    Ok(owned)
}

/// `n` scene frames of expert-driven worlds, in memory and in the bus layout (what
/// `examples/launch/expert.toml` would record), for imitation learning without a session file.
/// The expert drives every ego, so no planner is involved.
pub fn expert_frames(
    args: &PerceptionArgs,
    n: u64,
    mut progress: impl FnMut(u64),
) -> anyhow::Result<Vec<OwnedFrame>> {
    let mut args = args.clone();
    args.driver = Driver::Expert;
    let mut src = source(&args)?;
    let worlds = src.worlds().count();
    let mut out = Vec::with_capacity(n as usize);
    let mut sequence = 0u64;
    while (out.len() as u64) < n {
        for f in src.frames() {
            if out.len() as u64 >= n {
                break;
            }
            out.push(owned_scene(&f, sequence)?);
            sequence += 1;
        }
        src.apply(&vec![None; worlds])?;
        progress(out.len() as u64);
    }
    Ok(out)
}

fn publish_json(
    publisher: &mut diver_bus::Publisher,
    world: usize,
    json: &[u8],
) -> anyhow::Result<()> {
    let mut loan = publisher.loan(&[TensorSpec::u8(schema::json::JSON.name, &[json.len()])])?;
    loan.header_mut().frame_id = world as u64;
    loan.u8_mut(schema::json::JSON.name)?.copy_from_slice(json);
    loan.send()?;
    Ok(())
}

fn publish_map(
    publisher: &mut diver_bus::Publisher,
    src: &SceneSource,
    world: usize,
) -> anyhow::Result<()> {
    let Some(w) = src.worlds().nth(world) else {
        return Ok(());
    };
    let p = src.cfg.scene.p;
    let (lanes, nl, edges, ne) = world_map(&w.map, src.cfg.scene.edges, p);
    let mut loan = publisher.loan(&[
        TensorSpec::f32(schema::map::LANES.name, &[nl, p, 3]),
        TensorSpec::f32(schema::map::EDGES.name, &[ne, p, 3]),
    ])?;
    loan.header_mut().frame_id = world as u64;
    loan.f32_mut(schema::map::LANES.name)?
        .copy_from_slice(&lanes);
    loan.f32_mut(schema::map::EDGES.name)?
        .copy_from_slice(&edges);
    loan.send()?;
    tracing::info!(world, map = %w.scene_name, lanes = nl, edges = ne, "map published");
    Ok(())
}

/// Running totals over finished episodes.
#[derive(Debug, Default)]
struct Totals {
    episodes: u64,
    successes: u64,
    score: f64,
}

impl Totals {
    fn add(&mut self, s: &EpisodeSummary) {
        self.episodes += 1;
        self.successes += u64::from(s.success);
        self.score += s.driving_score;
    }
}

/// How perception waits for plans.
#[derive(Debug, Clone, Copy)]
struct PlanWait {
    /// Say so (warn) after this long without a plan, and again every such period.
    warn_after: Duration,
    /// Re-send a world's scene after this long without its plan (`None`: never).
    resend_after: Option<Duration>,
    /// Fail after this long without a plan (`None`: hold forever).
    give_up_after: Option<Duration>,
}

/// Counters of the plan side, logged when perception stops.
#[derive(Debug, Default, Clone, Copy)]
struct PlanCounts {
    /// Scenes sent again because their plan was late.
    resends: u64,
    /// Further plans for a scene already answered (the answers to its copies).
    duplicate_plans: u64,
    /// Plans for a scene no longer awaited (an earlier step's copies, another perception's).
    stale_plans: u64,
}

/// One world's scene waiting for its plan.
#[derive(Debug, Clone, Copy)]
struct InFlight {
    sent: FrameHeader,
    first_sent: Instant,
    last_sent: Instant,
    resends: u32,
}

/// Collects one plan per world answering the scenes in `in_flight`; while any is missing it
/// re-sends that world's scene every `resend_after`, says so every `warn_after`, and fails
/// after `give_up_after`. Returns `None` on a termination request.
fn await_plans(
    bus: &Bus,
    sub: &mut diver_bus::Subscriber,
    scene_pub: &mut diver_bus::Publisher,
    frames: &[SceneFrame],
    in_flight: &mut [InFlight],
    horizon: usize,
    (wait, counts): (PlanWait, &mut PlanCounts),
) -> anyhow::Result<Option<Vec<Option<Vec<P2>>>>> {
    let mut plans: Vec<Option<Vec<P2>>> = vec![None; in_flight.len()];
    let mut warned = Instant::now();
    while plans.iter().any(Option::is_none) {
        if bus.should_stop() {
            return Ok(None);
        }
        // Asleep until a plan comes or the next resend is due.
        let now = Instant::now();
        let next_resend = wait.resend_after.and_then(|r| {
            in_flight
                .iter()
                .zip(&plans)
                .filter(|(_, p)| p.is_none())
                .map(|(f, _)| (f.last_sent + r).saturating_duration_since(now))
                .min()
        });
        let nap = next_resend
            .unwrap_or(Duration::from_millis(100))
            .clamp(Duration::from_millis(5), Duration::from_millis(100));
        let received = match sub.recv_timeout(nap) {
            Ok(f) => f,
            // SIGINT/SIGTERM while holding for a plan: a clean stop, not an error.
            Err(diver_bus::BusError::TerminationRequested) => return Ok(None),
            Err(e) if e.is_frame_error() => {
                tracing::warn!("rejected a plan frame: {e}");
                continue;
            }
            Err(e) => return Err(e.into()),
        };
        if let Some(frame) = received {
            let h = frame.header();
            let w = h.frame_id as usize;
            let awaited = in_flight
                .get(w)
                .is_some_and(|f| f.sent.sequence == h.reply_to);
            if !awaited {
                counts.stale_plans += 1;
                tracing::debug!(
                    world = w,
                    reply_to = h.reply_to,
                    "ignoring a plan for a scene no longer awaited"
                );
                continue;
            }
            if plans[w].is_some() {
                counts.duplicate_plans += 1;
                tracing::debug!(
                    world = w,
                    reply_to = h.reply_to,
                    "ignoring a duplicate plan"
                );
                continue;
            }
            let traj = frame.f32(schema::plan::TRAJECTORY.name)?;
            if traj.shape() != [horizon, 2] {
                bail!(
                    "plan for world {w} has trajectory shape {:?}, expected [{horizon}, 2]",
                    traj.shape()
                );
            }
            plans[w] = Some(
                traj.data
                    .chunks_exact(2)
                    .map(|c| P2::new(f64::from(c[0]), f64::from(c[1])))
                    .collect(),
            );
            if in_flight[w].resends > 0 {
                tracing::info!(
                    world = w,
                    scene = h.reply_to,
                    resends = in_flight[w].resends,
                    waited_ms = in_flight[w].first_sent.elapsed().as_millis() as u64,
                    "plan arrived after re-sending the scene"
                );
            }
            continue;
        }
        let now = Instant::now();
        let missing: Vec<usize> = (0..plans.len()).filter(|&w| plans[w].is_none()).collect();
        for &w in &missing {
            let f = &mut in_flight[w];
            if let Some(limit) = wait.give_up_after
                && now.duration_since(f.first_sent) >= limit
            {
                bail!(
                    "no plan for world {w} (scene {}) within {:.0} s, after {} resends: is a \
                     planner running on this bus?",
                    f.sent.sequence,
                    limit.as_secs_f64(),
                    f.resends
                );
            }
            if let Some(r) = wait.resend_after
                && now.duration_since(f.last_sent) >= r
            {
                resend_scene(scene_pub, &frames[w], &f.sent)?;
                f.last_sent = Instant::now();
                f.resends += 1;
                counts.resends += 1;
                if f.resends == 1 {
                    tracing::info!(
                        world = w,
                        scene = f.sent.sequence,
                        timeout_ms = r.as_millis() as u64,
                        "re-sent the scene: no plan within the resend timeout"
                    );
                }
            }
        }
        if warned.elapsed() >= wait.warn_after {
            let resends: Vec<u32> = missing.iter().map(|&w| in_flight[w].resends).collect();
            tracing::warn!(
                ?missing,
                ?resends,
                timeout_ms = wait.warn_after.as_millis() as u64,
                "no plan within the timeout: holding the worlds and re-sending their scenes"
            );
            warned = Instant::now();
        }
    }
    Ok(Some(plans))
}

/// `diver perception`.
pub fn run(args: PerceptionArgs) -> anyhow::Result<()> {
    let mut src = source(&args)?;
    let n = src.cfg.worlds;
    let bus = Bus::new("perception")?;
    let mut scene_pub = bus.publisher(&topics::SCENE)?;
    let mut episode_pub = bus.publisher(&topics::EPISODE)?;
    let mut map_pub = bus.publisher(&topics::MAP)?;
    let mut plan_sub = match args.driver {
        Driver::Planner => Some(bus.subscriber(&topics::PLAN)?),
        Driver::Expert => None,
    };
    let mut pace = match args.learner_paced {
        true => Some(crate::learner_pace::LearnerPace::new(
            &bus,
            Duration::try_from_secs_f64(args.learner_quiet_s)
                .context("--learner-quiet-s must be a non-negative number of seconds")?,
        )?),
        false => None,
    };
    bus.ready()?;
    tracing::info!(worlds = n, driver = args.driver.name(), scenario = %args.scenario, seed = args.seed, split = args.split.as_deref().unwrap_or("none"), "perception running");
    for w in 0..n {
        publish_map(&mut map_pub, &src, w)?;
    }
    if let Some(dir) = &args.render_dir {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let start = Instant::now();
    let mut frames_sent = 0u64;
    let mut totals = Totals::default();
    let mut rendered: std::collections::HashSet<u64> = std::collections::HashSet::new();
    let wait = PlanWait {
        warn_after: Duration::from_millis(args.plan_timeout_ms.max(1)),
        resend_after: (args.resend_timeout_ms > 0)
            .then(|| Duration::from_millis(args.resend_timeout_ms)),
        give_up_after: Duration::try_from_secs_f64(args.plan_give_up_s)
            .ok()
            .filter(|d| !d.is_zero()),
    };
    let mut counts = PlanCounts::default();
    'run: loop {
        if let Some(p) = pace.as_mut()
            && !p.wait_for_room(&bus, frames_sent, n as u64)?
        {
            break 'run;
        }
        let step_start = Instant::now();
        let frames = src.frames();
        let mut in_flight = Vec::with_capacity(n);
        for f in &frames {
            let sent = publish_scene(&mut scene_pub, f)?;
            let now = Instant::now();
            in_flight.push(InFlight {
                sent,
                first_sent: now,
                last_sent: now,
                resends: 0,
            });
        }
        frames_sent += frames.len() as u64;
        if let Some(dir) = &args.render_dir {
            for (i, w) in src.worlds().enumerate() {
                if rendered.insert(w.episode_id) {
                    let tag = format!("ep{:04}_{}", w.episode_id, w.family.name());
                    crate::render::write_all(&frames[i], dir, &tag)?;
                }
            }
        }
        let plans = match plan_sub.as_mut() {
            Some(sub) => match await_plans(
                &bus,
                sub,
                &mut scene_pub,
                &frames,
                &mut in_flight,
                src.cfg.world.horizon,
                (wait, &mut counts),
            )? {
                Some(p) => p,
                None => break 'run,
            },
            None => vec![None; n],
        };
        for (w, out) in src.apply(&plans)?.into_iter().enumerate() {
            if let Some(s) = &out.ended {
                totals.add(s);
                tracing::info!(world = w, episode = s.episode_id, family = %s.family, scene = %s.scene, end = ?s.end, score = s.driving_score, "episode finished");
                publish_json(&mut episode_pub, w, &serde_json::to_vec(s)?)?;
            }
            if out.new_map {
                publish_map(&mut map_pub, &src, w)?;
            }
        }
        let done = bus.should_stop()
            || args.max_frames.is_some_and(|m| frames_sent >= m)
            || args.max_episodes.is_some_and(|m| totals.episodes >= m)
            || args
                .duration
                .is_some_and(|d| start.elapsed().as_secs_f64() >= d);
        if done {
            break;
        }
        if let Some(rate) = args.rate.filter(|r| *r > 0.0) {
            let period = Duration::from_secs_f64(1.0 / rate);
            if let Some(rest) = period.checked_sub(step_start.elapsed()) {
                std::thread::sleep(rest);
            }
        }
    }
    let secs = start.elapsed().as_secs_f64();
    tracing::info!(
        frames = frames_sent,
        seconds = secs,
        frames_per_s = frames_sent as f64 / secs.max(1e-9),
        episodes = totals.episodes,
        success_rate = totals.successes as f64 / totals.episodes.max(1) as f64,
        mean_driving_score = totals.score / totals.episodes.max(1) as f64,
        resends = counts.resends,
        duplicate_plans = counts.duplicate_plans,
        stale_plans = counts.stale_plans,
        learner_holds = pace.as_ref().map_or(0, |p| p.stats.holds),
        learner_held_s = pace.as_ref().map_or(0.0, |p| p.stats.held.as_secs_f64()),
        learner_quiet_opens = pace.as_ref().map_or(0, |p| p.stats.stale_opens),
        "perception stopped"
    );
    Ok(())
}
