//! `diver rewarder`: the online learner process.
//!
//! A receive thread (its own bus node: iceoryx2 ports are `!Send`) drains `scene` and `plan`
//! as they arrive, pairs them, validates them, publishes each rollout's per-mode `rewards` and
//! queues it in a bounded FIFO ([`Ingest`]); when the learner is behind, the oldest rollouts are
//! dropped and counted, so the lossless topics never push back on inference. The main thread
//! trains on batches from the FIFO, publishes `metrics` after every update and `weights` every
//! `--publish-every` updates, and checkpoints to the session directory (every
//! `--checkpoint-every` updates and every `--checkpoint-every-s` seconds).
//!
//! A restarted learner resumes by default from the newest readable checkpoint of its session
//! (weights, π_ref, AdamW, step, RNG) and publishes at once a version above every one published
//! before the crash ([`crate::published`]), so the running planner takes it; `--fresh` starts
//! over from the initial weights at version 1.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};

use anyhow::Context;
use diver_bus::{
    Bus, BusError, BusOptions, OwnedFrame, Publisher, TensorSpec, TensorsMut, schema, topics,
};
use serde::Serialize;

use crate::checkpoint;
use crate::curves::Curves;
use crate::ingest::{Ingest, IngestStats};
use crate::learner::{Learner, UpdateReport};
use crate::published::PublishedVersion;
use crate::replay::Replay;
use crate::rewards::{self, REWARD_COLUMNS, RewardConfig};
use crate::stream::SceneCache;

// The rewards topic schema documents the columns the reward terms fill.
const _: () = assert!(REWARD_COLUMNS == schema::rewards::COLUMNS);
use crate::setup::ModelArgs;
use crate::weights_out::WeightsPublisher;

/// Options of the learner process.
#[derive(clap::Args, Debug, Clone)]
pub struct RewarderArgs {
    /// Session directory: checkpoints, metrics CSV and PNG curves go under `<dir>/learner`.
    #[arg(long, default_value = "sessions/latest")]
    pub session_dir: PathBuf,
    /// Resume from this checkpoint folder (or the newest readable one in a checkpoints
    /// folder). Default: the newest readable checkpoint of the session, if it has any.
    #[arg(long, alias = "checkpoint", conflicts_with = "fresh")]
    pub resume: Option<PathBuf>,
    /// Start from the initial weights at step 0, version 1, even when the session holds
    /// checkpoints (they are moved aside to `learner/checkpoints-replaced-<unix time>`).
    #[arg(long)]
    pub fresh: bool,
    #[command(flatten)]
    pub model: ModelArgs,
    /// Set by the binary (from the perception node of the launch file it runs under): written
    /// into the checkpoints' weights metadata.
    #[arg(skip)]
    pub provenance: Option<crate::Provenance>,
    /// Rollouts per GRPO update.
    #[arg(long, default_value_t = 4)]
    pub batch: usize,
    /// Publish the weights every N updates.
    #[arg(long, default_value_t = 5)]
    pub publish_every: u64,
    /// Write a checkpoint (and the curves) every N updates.
    #[arg(long, default_value_t = 50)]
    pub checkpoint_every: u64,
    /// Also write one when this many seconds passed since the last (and an update was made
    /// since), so a crash loses at most this much training; 0 = by update count only.
    #[arg(long, default_value_t = 30.0)]
    pub checkpoint_every_s: f64,
    /// Checkpoints kept in the session (the newest N and `latest`); 0 keeps all.
    #[arg(long, default_value_t = 5)]
    pub keep_checkpoints: usize,
    /// Rollouts kept for training; older ones are dropped (and counted) when full.
    #[arg(long, default_value_t = 16)]
    pub buffer: usize,
    /// Stop after this many updates (default: run until SIGINT/SIGTERM).
    #[arg(long)]
    pub max_updates: Option<u64>,
    /// Scene caches of the IL (`diver train cache`, repeatable) to replay: every update takes
    /// L_match and the score loss over `--replay-batch` scenes drawn from a shuffle buffer
    /// over all their shards, instead of over the rollouts' own scenes (see
    /// [`crate::replay`]). The binary opens them (it alone reads the shard format) and hands
    /// them to [`run`]; they must hold the perception node's split and road edges.
    #[arg(long)]
    pub replay_cache: Vec<PathBuf>,
    /// With `--replay-cache`: imitation scenes per update.
    #[arg(long, default_value_t = 8)]
    pub replay_batch: usize,
    /// With `--replay-cache`: scenes in the replay's shuffle buffer.
    #[arg(long, default_value_t = 2000)]
    pub replay_buffer: usize,
}

/// One line of the `metrics` topic (and of the metrics CSV).
#[derive(Debug, Clone, Serialize)]
pub struct Metrics {
    #[serde(flatten)]
    pub update: UpdateReport,
    pub weights_version: u64,
    pub updates_per_s: f64,
    pub scenes_per_s: f64,
    pub failed_updates: u64,
    pub ingest: IngestStats,
    /// The FIFO as these metrics leave: what a learner-paced perception steps by.
    pub backlog: Backlog,
}

/// Rollouts waiting in the learner's FIFO when its metrics are published, the FIFO's size and
/// the batch an update takes. Perception's `--learner-paced` holds its worlds while
/// `waiting` (plus what it sent since) would leave no room, so rollouts are trained on instead
/// of dropped when the learner is the slow stage (the rate limiter of Reverb-style replay).
#[derive(Debug, Clone, Copy, Default, Serialize)]
pub struct Backlog {
    pub waiting: u64,
    pub capacity: u64,
    pub batch: u64,
}

/// A FIFO that holds what r_CL releases when episodes end (two worlds, 30 plans of 0.5 s
/// each, twice over).
const OUTCOME_BUFFER: usize = 128;

/// State shared by the receive and training threads.
struct Shared {
    ingest: Mutex<Ingest>,
    arrived: Condvar,
    stop: AtomicBool,
}

/// Columns of the learner's metrics CSV. New ones go at the end: a session resumed by a newer
/// build keeps its rows (`Curves::resume_csv`).
const CURVE_COLUMNS: [&str; 20] = [
    "step",
    "time_s",
    "weights_version",
    "loss_total",
    "loss_match",
    "loss_rl",
    "kl",
    "clip_fraction",
    "reward_total",
    "r_div",
    "r_safe",
    "r_tc",
    "r_lk",
    "r_pdms",
    "div_mean",
    "div_3s",
    "updates_per_s",
    "r_ep",
    "r_cl",
    "credited",
];

/// The learner a run starts with: resumed (explicitly, or from the session's own checkpoints)
/// or fresh.
fn start_learner(
    args: &RewarderArgs,
    setup: &crate::setup::Setup,
    out_dir: &Path,
) -> anyhow::Result<Learner> {
    let ck_dir = out_dir.join("checkpoints");
    let published = PublishedVersion::in_dir(out_dir);
    let resume_from = |dir: &Path| {
        Learner::resume(
            setup.padg.clone(),
            setup.anchors.clone(),
            setup.learner.clone(),
            dir,
        )
    };
    let mut learner = if let Some(p) = &args.resume {
        // A missing path is a missing input (exit 66: the launcher does not retry it).
        std::fs::metadata(p).with_context(|| format!("--resume {}", p.display()))?;
        resume_from(p).with_context(|| format!("resuming from {}", p.display()))?
    } else if !args.fresh && checkpoint::has_checkpoints(&ck_dir) {
        resume_from(&ck_dir).with_context(|| {
            format!(
                "the session's checkpoints in {} cannot be resumed; pass --fresh to start over",
                ck_dir.display()
            )
        })?
    } else {
        if args.fresh && ck_dir.exists() {
            let secs = std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map(|d| d.as_secs())
                .unwrap_or(0);
            let aside = out_dir.join(format!("checkpoints-replaced-{secs}"));
            std::fs::rename(&ck_dir, &aside)
                .with_context(|| format!("moving {} aside", ck_dir.display()))?;
            tracing::warn!(
                moved_to = %aside.display(),
                "--fresh: starting over at version 1; the session's checkpoints were moved aside \
                 (a planner still running with a newer version will refuse these weights)"
            );
        }
        if args.fresh {
            published.clear()?;
        }
        if setup.init_weights.is_none() {
            tracing::warn!(
                "no --init-weights: GRPO starts from the seeded random initialisation, whose \
                 modes are noise; start from imitation (e.g. models/padg-il.safetensors)"
            );
        }
        setup.new_learner()?
    };
    if let Some(v) = published.read().filter(|v| *v > learner.weights_version()) {
        tracing::info!(
            checkpoint_version = learner.weights_version(),
            published = v,
            "versions continue above the last one published before the restart"
        );
        learner.continue_versions_after(v);
    }
    Ok(learner)
}

/// The learner process. `replay` is the opened `--replay-cache` (the binary reads the shard
/// format); passing caches without it, or it without caches, is a caller's error.
pub fn run(args: RewarderArgs, replay: Option<&SceneCache>) -> anyhow::Result<()> {
    anyhow::ensure!(
        args.replay_cache.is_empty() == replay.is_none(),
        "--replay-cache needs the caches opened by the binary (`diver rewarder`)"
    );
    let setup = args.model.load()?;
    let out_dir = args.session_dir.join("learner");
    std::fs::create_dir_all(&out_dir).with_context(|| format!("creating {}", out_dir.display()))?;
    let mut learner = start_learner(&args, &setup, &out_dir)?;
    if let Some(p) = &args.provenance {
        learner.set_provenance(p.clone());
    }
    let bus = Bus::new("rewarder")?;
    let mut out = Outputs {
        weights: WeightsPublisher::start(BusOptions::default())?,
        metrics: bus.publisher(&topics::METRICS)?,
        published: PublishedVersion::in_dir(&out_dir),
        dir: out_dir,
    };
    let shared = Arc::new(Shared {
        ingest: Mutex::new({
            let ingest = Ingest::new(args.buffer, 64, setup.padg.dt);
            match learner.config().rewards.credits_outcomes() {
                true => ingest.with_outcome_credit(learner.config().rewards.outcome),
                false => ingest,
            }
        }),
        arrived: Condvar::new(),
        stop: AtomicBool::new(false),
    });
    if learner.config().rewards.credits_outcomes() && args.buffer < OUTCOME_BUFFER {
        tracing::warn!(
            buffer = args.buffer,
            "r_CL releases an episode's rollouts into the FIFO at once: a FIFO this small drops \
             credited ones (--buffer {OUTCOME_BUFFER} holds two worlds' episodes of 15 s)"
        );
    }
    let rx = spawn_receiver(&shared, learner.config().rewards.clone())?;
    // A fresh version at start: the planner only accepts versions above its live one, and this
    // aligns its weights with the learner's π_θ before the first rollout.
    learner.bump_weights_version();
    publish_weights(&out.weights, &learner, &out.published)?;
    bus.ready()?;
    tracing::info!(
        step = learner.step(),
        version = learner.weights_version(),
        "rewarder ready"
    );

    let mut replay = replay.map(|cache| {
        let cfg = learner.config();
        if cfg.grpo.lambda_match <= 0.0 && cfg.score_weight <= 0.0 {
            tracing::warn!(
                "--replay-cache with λ_match and the score weight both 0: nothing uses the replay"
            );
        }
        tracing::info!(
            shards = cache.shards.len(),
            frames = cache.frames(),
            batch = args.replay_batch,
            buffer = args.replay_buffer,
            manifest_sha256 = %cache.manifest_sha256,
            "L_match on scenes replayed from the IL's caches"
        );
        Replay::new(
            cache,
            args.replay_buffer,
            args.replay_batch,
            args.model.seed,
            learner.step(),
        )
    });
    let mut state = UpdateLoop::new(&learner, &out.dir);
    // With r_CL the FIFO can stay empty while rollouts wait for their episode to end, and a
    // learner-paced perception steps only on the learner's metrics: see `UpdateLoop::heartbeat`.
    let holds_for_outcomes = learner.config().rewards.credits_outcomes();
    // Idle heartbeats every 50 ms then (each lets perception step about two batches on).
    let wait = Duration::from_millis(if holds_for_outcomes { 50 } else { 200 });
    let result = loop {
        if bus.should_stop() || shared.stop.load(Ordering::SeqCst) {
            break Ok(());
        }
        if args.max_updates.is_some_and(|m| state.updates_here >= m) {
            break Ok(());
        }
        let Some((batch, ingest_stats)) = take_batch(&shared, args.batch, wait)? else {
            if holds_for_outcomes {
                state.heartbeat(&args, &learner, &mut out, &shared)?;
            }
            continue;
        };
        // A damaged shard ends the run like any fatal error: checkpoint written, receiver
        // joined (below), never trained on in part.
        let scenes = match replay.as_mut().map(Replay::next_batch) {
            Some(Ok(s)) => Some(s),
            Some(Err(e)) => break Err(e.context("replaying the IL's scene caches")),
            None => None,
        };
        let report = match learner.grpo_update_with(&batch, scenes.as_deref()) {
            Ok(r) => r,
            Err(e) => {
                state.failed += 1;
                tracing::warn!(error = %e, "GRPO update failed; batch dropped");
                continue;
            }
        };
        // The FIFO now, not at the take: rollouts that came during the update count.
        let (_, backlog) = fifo_now(&shared, &args)?;
        state.after_update(
            &args,
            &mut learner,
            &mut out,
            &report,
            batch.len(),
            (ingest_stats, backlog),
        )?;
    };
    shared.stop.store(true, Ordering::SeqCst);
    let rx_result = rx
        .join()
        .map_err(|_| anyhow::anyhow!("receive thread panicked"))?;
    write_checkpoint(&learner, &state.curves, &out.dir, args.keep_checkpoints)?;
    if let Ok(ingest) = shared.ingest.lock() {
        tracing::info!(stats = ?ingest.stats, "rewarder stopped");
    }
    if let Some(r) = &replay {
        tracing::info!(
            scenes_read = r.scenes_read(),
            rejected = r.rejected(),
            "replay stopped"
        );
    }
    result.and(rx_result)
}

/// Where the learner's results go: the `weights` and `metrics` topics and its directory.
struct Outputs {
    /// In its own thread, so a (re)started planner gets the newest weights during an update.
    weights: WeightsPublisher,
    metrics: Publisher,
    published: PublishedVersion,
    dir: PathBuf,
}

/// Starts the receive thread and waits until it is subscribed: the receive side must be
/// subscribed before the rewarder announces readiness.
fn spawn_receiver(
    shared: &Arc<Shared>,
    cfg: RewardConfig,
) -> anyhow::Result<std::thread::JoinHandle<anyhow::Result<()>>> {
    let (ready_tx, ready_rx) = std::sync::mpsc::channel();
    let rx = {
        let shared = Arc::clone(shared);
        std::thread::Builder::new()
            .name("rewarder-rx".into())
            .spawn(move || {
                let r = receive(&shared, &cfg, ready_tx);
                shared.stop.store(true, Ordering::SeqCst);
                shared.arrived.notify_all();
                r
            })
            .context("spawning the receive thread")?
    };
    if ready_rx.recv_timeout(Duration::from_secs(30)).is_err() {
        shared.stop.store(true, Ordering::SeqCst);
        return match rx.join() {
            Ok(Err(e)) => Err(e.context("receive thread failed to start")),
            _ => Err(anyhow::anyhow!("receive thread failed to start")),
        };
    }
    Ok(rx)
}

/// A batch of `n` rollouts (and the ingest counters at that moment), waiting up to `wait` for
/// the receive thread to queue them; `None` when there are not enough yet.
fn take_batch(
    shared: &Shared,
    n: usize,
    wait: Duration,
) -> anyhow::Result<Option<(Vec<crate::experience::Experience>, IngestStats)>> {
    let guard = shared
        .ingest
        .lock()
        .map_err(|_| anyhow::anyhow!("ingest lock poisoned"))?;
    let (mut guard, _) = shared
        .arrived
        .wait_timeout_while(guard, wait, |i| {
            i.len() < n && !shared.stop.load(Ordering::SeqCst)
        })
        .map_err(|_| anyhow::anyhow!("ingest lock poisoned"))?;
    if guard.len() < n {
        return Ok(None);
    }
    Ok(Some((guard.take(n), guard.stats)))
}

/// What the update loop keeps between updates: rates, counters, the curves.
struct UpdateLoop {
    curves: Curves,
    /// Time of a resumed run's last curve row: its curves go on from there.
    time_offset: f64,
    started: Instant,
    window: std::collections::VecDeque<(Instant, usize)>,
    failed: u64,
    updates_here: u64,
    last_checkpoint: Instant,
    /// The last update's report (the default before the first), for heartbeats.
    last_report: UpdateReport,
}

impl UpdateLoop {
    fn new(learner: &Learner, out_dir: &Path) -> Self {
        // A resumed run continues the session's curves from its checkpoint's step.
        let curves = Curves::resume_csv(
            &CURVE_COLUMNS,
            &out_dir.join("metrics.csv"),
            "step",
            learner.step() as f64,
        );
        let time_offset = curves.last("time_s").unwrap_or(0.0);
        UpdateLoop {
            curves,
            time_offset,
            started: Instant::now(),
            window: std::collections::VecDeque::new(),
            failed: 0,
            updates_here: 0,
            last_checkpoint: Instant::now(),
            last_report: UpdateReport::default(),
        }
    }

    /// After one update of `batch` rollouts: weights (every `--publish-every`), metrics, a
    /// curve row, and a checkpoint when one is due.
    fn after_update(
        &mut self,
        args: &RewarderArgs,
        learner: &mut Learner,
        out: &mut Outputs,
        report: &UpdateReport,
        batch: usize,
        (ingest, backlog): (IngestStats, Backlog),
    ) -> anyhow::Result<()> {
        self.updates_here += 1;
        let now = Instant::now();
        self.window.push_back((now, batch));
        while self.window.len() > 20 {
            self.window.pop_front();
        }
        let (ups, _) = rates(&self.window);
        if learner.step().is_multiple_of(args.publish_every.max(1)) {
            learner.bump_weights_version();
            publish_weights(&out.weights, learner, &out.published)?;
        }
        self.last_report = *report;
        self.publish_metrics(learner, out, (ingest, backlog))?;
        let r = &report.rewards;
        self.curves.push(&[
            report.step as f64,
            self.time_offset + self.started.elapsed().as_secs_f64(),
            learner.weights_version() as f64,
            f64::from(report.loss_total),
            f64::from(report.loss_match),
            f64::from(report.loss_rl),
            f64::from(report.grpo.kl),
            f64::from(report.grpo.clip_fraction),
            f64::from(r.total),
            f64::from(r.div),
            f64::from(r.safe),
            f64::from(r.tc),
            f64::from(r.lk),
            f64::from(r.pdms),
            report.div.mean,
            report.div.at_3s,
            ups,
            f64::from(r.ep),
            // NaN, not 0, for a batch with nothing credited: no point is drawn.
            if r.credited > 0 {
                f64::from(r.cl)
            } else {
                f64::NAN
            },
            r.credited as f64,
        ])?;
        let by_time = args.checkpoint_every_s > 0.0
            && self.last_checkpoint.elapsed().as_secs_f64() >= args.checkpoint_every_s;
        if learner.step().is_multiple_of(args.checkpoint_every.max(1)) || by_time {
            write_checkpoint(learner, &self.curves, &out.dir, args.keep_checkpoints)?;
            self.last_checkpoint = Instant::now();
        }
        tracing::info!(
            step = report.step,
            loss = report.loss_total,
            reward = r.total,
            div = report.div.mean,
            r_ep = r.ep,
            credited = r.credited,
            kl = report.grpo.kl,
            skipped = ingest.skipped,
            "update"
        );
        Ok(())
    }
}

impl UpdateLoop {
    fn publish_metrics(
        &self,
        learner: &Learner,
        out: &mut Outputs,
        (ingest, backlog): (IngestStats, Backlog),
    ) -> anyhow::Result<()> {
        let (ups, sps) = rates(&self.window);
        let metrics = Metrics {
            update: self.last_report,
            weights_version: learner.weights_version(),
            updates_per_s: ups,
            scenes_per_s: sps,
            failed_updates: self.failed,
            ingest,
            backlog,
        };
        publish_json(
            &mut out.metrics,
            &metrics,
            learner.step(),
            learner.weights_version(),
        )
    }

    /// No batch came within the wait while rollouts wait for their episodes' outcomes: the
    /// metrics again (the last update's, the FIFO as it is now), so that a learner-paced
    /// perception, which holds its worlds until the learner says its FIFO has room, steps the
    /// episodes on to their ends. Without it the two wait on each other until perception's
    /// quiet timeout.
    fn heartbeat(
        &self,
        args: &RewarderArgs,
        learner: &Learner,
        out: &mut Outputs,
        shared: &Shared,
    ) -> anyhow::Result<()> {
        let now = fifo_now(shared, args)?;
        self.publish_metrics(learner, out, now)
    }
}

/// The ingest counters and the FIFO's backlog as they are now.
fn fifo_now(shared: &Shared, args: &RewarderArgs) -> anyhow::Result<(IngestStats, Backlog)> {
    let ingest = lock(shared)?;
    Ok((
        ingest.stats,
        Backlog {
            waiting: ingest.len() as u64,
            capacity: args.buffer as u64,
            batch: args.batch as u64,
        },
    ))
}

fn rates(window: &std::collections::VecDeque<(Instant, usize)>) -> (f64, f64) {
    match (window.front(), window.back()) {
        (Some(a), Some(b)) if window.len() > 1 => {
            let dt = b.0.duration_since(a.0).as_secs_f64().max(1e-9);
            let scenes: usize = window.iter().skip(1).map(|w| w.1).sum();
            ((window.len() - 1) as f64 / dt, scenes as f64 / dt)
        }
        _ => (0.0, 0.0),
    }
}

/// Checkpoint + metrics CSV + PNG curves.
fn write_checkpoint(
    learner: &Learner,
    curves: &Curves,
    out_dir: &Path,
    keep: usize,
) -> anyhow::Result<()> {
    let dir = out_dir.join("checkpoints");
    let path = learner.save_checkpoint(&dir)?;
    let pruned = crate::checkpoint::prune(&dir, keep)?;
    tracing::info!(path = %path.display(), pruned, "checkpoint");
    if curves.is_empty() {
        return Ok(());
    }
    curves.write_csv(&out_dir.join("metrics.csv"))?;
    let smooth = (curves.len() / 20).max(1);
    curves.write_png(
        &out_dir.join("reward.png"),
        "mean reward per term",
        "step",
        &["reward_total", "r_div", "r_safe", "r_tc", "r_lk"],
        smooth,
    )?;
    curves.write_png(
        &out_dir.join("div.png"),
        "Div^(t) of the current modes",
        "step",
        &["div_mean", "div_3s"],
        smooth,
    )?;
    curves.write_png(
        &out_dir.join("loss.png"),
        "losses",
        "step",
        &["loss_total", "loss_match", "loss_rl"],
        smooth,
    )?;
    Ok(())
}

/// Publishes the learner's weights under its current version, recorded first (see
/// [`crate::published`]).
fn publish_weights(
    publisher: &WeightsPublisher,
    learner: &Learner,
    published: &PublishedVersion,
) -> anyhow::Result<()> {
    let bytes = learner.weights_safetensors()?;
    let len = bytes.len();
    published.record(learner.weights_version())?;
    publisher.publish(learner.weights_version(), bytes)?;
    tracing::info!(
        version = learner.weights_version(),
        bytes = len,
        "published weights"
    );
    Ok(())
}

fn publish_json<T: Serialize>(
    publisher: &mut Publisher,
    value: &T,
    step: u64,
    version: u64,
) -> anyhow::Result<()> {
    let json = serde_json::to_vec(value)?;
    let mut loan = publisher.loan(&[TensorSpec::u8(schema::json::JSON.name, &[json.len()])])?;
    loan.header_mut().weights_version = version;
    loan.header_mut().frame_id = step;
    loan.u8_mut(schema::json::JSON.name)?.copy_from_slice(&json);
    loan.send()?;
    Ok(())
}

/// Receive loop: scene + plan → Ingest; publishes each accepted rollout's rewards.
fn receive(
    shared: &Shared,
    cfg: &RewardConfig,
    ready: std::sync::mpsc::Sender<()>,
) -> anyhow::Result<()> {
    let bus = Bus::new("rewarder-rx")?;
    let mut scenes = bus.subscriber(&topics::SCENE)?;
    let mut plans = bus.subscriber(&topics::PLAN)?;
    scenes.set_finite_check(true);
    plans.set_finite_check(true);
    let mut rewards_pub = bus.publisher(&topics::REWARDS)?;
    // Episode outcomes only when r_CL is on: without it nothing waits for them.
    let mut episodes = match cfg.credits_outcomes() {
        true => Some(bus.subscriber(&topics::EPISODE)?),
        false => None,
    };
    let _ = ready.send(());
    let mut said_forecast = false;
    while !shared.stop.load(Ordering::SeqCst) {
        let mut subs = vec![&scenes, &plans];
        subs.extend(episodes.as_ref());
        match bus.wait_any(&subs, Duration::from_millis(200)) {
            Ok(_) => {}
            Err(BusError::TerminationRequested) => break,
            Err(e) => return Err(e.into()),
        }
        // Scenes first: a plan's scene was sent before it.
        while let Some(frame) = next(&mut scenes, shared)? {
            lock(shared)?.push_scene(frame);
        }
        while let Some(frame) = next(&mut plans, shared)? {
            let (header, accepted) = {
                let header = *frame.header();
                let mut ingest = lock(shared)?;
                match ingest.push_plan(frame) {
                    Ok(exp) => {
                        if !said_forecast {
                            said_forecast = true;
                            tracing::info!(
                                kind = ?cfg.agent_forecast,
                                world_forecast_in_scene = exp.reward_scene.forecast.is_some(),
                                "the rewards' agent forecast"
                            );
                        }
                        // Scored once: published here, reused by the update's advantages.
                        let rows = rewards::score_modes(cfg, &exp.reward_scene, &exp.modes);
                        exp.rewards = Some(rows.clone());
                        (header, Some(rows))
                    }
                    Err(e) => {
                        tracing::debug!(error = %e, "plan not used");
                        (header, None)
                    }
                }
            };
            if let Some(rows) = accepted {
                shared.arrived.notify_all();
                publish_rewards(&mut rewards_pub, &header, &rows)?;
            }
        }
        // Outcomes last: the plans of an episode's final scene came before its outcome.
        if let Some(sub) = episodes.as_mut() {
            while let Some(frame) = next(sub, shared)? {
                receive_outcome(shared, &frame)?;
            }
        }
    }
    Ok(())
}

/// An `episode` frame: the rollouts that waited for it go to the FIFO, credited. A frame that
/// is no episode summary is counted as rejected and logged, never fatal.
fn receive_outcome(shared: &Shared, frame: &OwnedFrame) -> anyhow::Result<()> {
    let world = frame.header().frame_id;
    let json = frame
        .view(false)
        .ok()
        .and_then(|v| v.u8(schema::json::JSON.name).ok().map(|t| t.data.to_vec()));
    let mut ingest = lock(shared)?;
    let Some(json) = json else {
        ingest.count_rejected();
        tracing::warn!(world, "episode frame without its JSON");
        return Ok(());
    };
    match ingest.push_outcome(world, &json) {
        Ok(0) => {}
        Ok(n) => {
            tracing::debug!(world, released = n, "episode outcome credited");
            shared.arrived.notify_all();
        }
        Err(e) => {
            ingest.count_rejected();
            tracing::warn!(world, error = %e, "episode frame not used");
        }
    }
    Ok(())
}

fn lock(shared: &Shared) -> anyhow::Result<std::sync::MutexGuard<'_, Ingest>> {
    shared
        .ingest
        .lock()
        .map_err(|_| anyhow::anyhow!("ingest lock poisoned"))
}

/// The next valid frame copied out of shared memory; invalid ones are counted and skipped.
fn next(sub: &mut diver_bus::Subscriber, shared: &Shared) -> anyhow::Result<Option<OwnedFrame>> {
    loop {
        match sub.try_recv() {
            Ok(Some(f)) => return Ok(Some(OwnedFrame::from_parts(*f.header(), f.payload_bytes()))),
            Ok(None) => return Ok(None),
            Err(e) if e.is_frame_error() => {
                tracing::warn!(topic = sub.spec().name, error = %e, "rejected frame");
                lock(shared)?.count_rejected();
            }
            Err(e) => return Err(e.into()),
        }
    }
}

fn publish_rewards(
    publisher: &mut Publisher,
    plan: &diver_bus::FrameHeader,
    rows: &[rewards::ModeReward],
) -> anyhow::Result<()> {
    let json = serde_json::to_vec(&serde_json::json!({ "modes": rows }))?;
    let mut loan = publisher.loan(&[
        TensorSpec::f32(schema::rewards::REWARDS.name, &[rows.len(), REWARD_COLUMNS]),
        TensorSpec::u8(schema::json::JSON.name, &[json.len()]),
    ])?;
    let h = loan.header_mut();
    h.frame_id = plan.frame_id;
    h.reply_to = plan.sequence;
    h.weights_version = plan.weights_version;
    h.sim_time_ns = plan.sim_time_ns;
    let flat: Vec<f32> = rows.iter().flat_map(|r| r.row()).collect();
    loan.f32_mut(schema::rewards::REWARDS.name)?
        .copy_from_slice(&flat);
    loan.u8_mut(schema::json::JSON.name)?.copy_from_slice(&json);
    loan.send()?;
    Ok(())
}
