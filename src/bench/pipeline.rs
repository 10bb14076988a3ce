//! `diver bench pipeline`: does the learner keep up with an unpaced pipeline? Runs the launch
//! file (default `launch.toml`) with perception's `--rate` removed, for `--for` (60 s), and
//! reports what was produced and what was trained on, from the session the recorder wrote
//! (scene frames, the learner's last `metrics` record) and from `/proc` (each node's CPU share).
//!
//! `rollouts_trained / rollouts_offered` is the figure the performance issue sets its target on
//! (≥ 0.9 for an unpaced 2-world pipeline): a rollout is offered when its scene and plan are
//! paired, and it is either trained on or skipped because the learner was behind.

use std::collections::BTreeMap;
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use diver_bus::{schema, topics};
use diver_recorder::{Frames, Recorded};
use serde::Serialize;

#[derive(clap::Args)]
pub struct PipelineArgs {
    /// Launch file to run.
    #[arg(long, default_value = "launch.toml")]
    launch: PathBuf,
    /// How long the pipeline runs.
    #[arg(long = "for", default_value = "60s", value_parser = humantime::parse_duration)]
    run_for: Duration,
    /// CPU shares are measured from this long after the start (model loading excluded).
    #[arg(long, default_value = "10s", value_parser = humantime::parse_duration)]
    warmup: Duration,
    /// Keep perception's `--rate` (measure the paced pipeline instead).
    #[arg(long)]
    paced: bool,
    /// Also remove perception's `--learner-paced` (the learner's rate limiter): the
    /// free-running pipeline, where the learner drops what it cannot train on.
    #[arg(long, conflicts_with = "paced")]
    free_running: bool,
    /// Session folder (default: a new folder under sessions/).
    #[arg(long)]
    session_dir: Option<PathBuf>,
    /// Print one JSON object instead of a table.
    #[arg(long)]
    json: bool,
}

#[derive(Debug, Default, Serialize)]
pub struct PipelineReport {
    pub seconds: f64,
    pub paced: bool,
    /// Perception held its worlds for the learner (`--learner-paced` in the launch file run).
    pub learner_paced: bool,
    /// Scene frames perception produced (recorded; re-sent copies excluded).
    pub scenes: u64,
    pub scenes_per_s: f64,
    /// Rollouts (scene + plan pairs) the learner's ingest formed.
    pub rollouts_offered: u64,
    /// Of those, the ones a GRPO update used.
    pub rollouts_trained: u64,
    /// Dropped because the learner was behind.
    pub rollouts_skipped: u64,
    /// Refused for another sampler (see the learning issue).
    pub rollouts_refused: u64,
    /// Still in the learner's buffer when the run ended.
    pub rollouts_waiting: u64,
    pub trained_fraction: f64,
    pub rollouts_trained_per_s: f64,
    pub updates: u64,
    pub updates_per_s: f64,
    /// CPU use of each node after the warm-up, in cores (1.0 = one core busy).
    pub cpu_cores: BTreeMap<String, f64>,
    pub session: PathBuf,
}

/// The launch file with perception unpaced (its `--rate N` removed; with `free_running` its
/// `--learner-paced` too). Returns whether perception still waits for the learner.
fn unpaced(launch: &Path, out: &Path, free_running: bool) -> Result<bool> {
    let text =
        std::fs::read_to_string(launch).with_context(|| format!("reading {}", launch.display()))?;
    let mut doc: toml::Table =
        toml::from_str(&text).with_context(|| format!("parsing {}", launch.display()))?;
    let mut found = false;
    let mut learner_paced = false;
    if let Some(toml::Value::Array(nodes)) = doc.get_mut("node") {
        for node in nodes.iter_mut() {
            let Some(t) = node.as_table_mut() else {
                continue;
            };
            if t.get("cmd").and_then(|c| c.as_str()) != Some("perception") {
                continue;
            }
            found = true;
            if let Some(toml::Value::Array(args)) = t.get_mut("args") {
                let mut kept = Vec::new();
                let mut skip = false;
                for a in args.drain(..) {
                    if skip {
                        skip = false;
                        continue;
                    }
                    if a.as_str() == Some("--rate") {
                        skip = true;
                        continue;
                    }
                    if a.as_str() == Some("--learner-paced") {
                        if free_running {
                            continue;
                        }
                        learner_paced = true;
                    }
                    kept.push(a);
                }
                *args = kept;
            }
        }
    }
    if !found {
        bail!("{} has no perception node", launch.display());
    }
    std::fs::write(out, toml::to_string(&doc)?)
        .with_context(|| format!("writing {}", out.display()))?;
    Ok(learner_paced)
}

/// utime + stime of a process in seconds, if it is alive.
fn cpu_seconds(pid: i32) -> Option<f64> {
    let s = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    // The command name (field 2) may hold spaces: fields are counted after its ')'.
    let rest = s.rsplit_once(')')?.1;
    let f: Vec<&str> = rest.split_whitespace().collect();
    let (u, k): (f64, f64) = (f.get(11)?.parse().ok()?, f.get(12)?.parse().ok()?);
    // SAFETY: sysconf has no memory effects.
    let hz = unsafe { libc::sysconf(libc::_SC_CLK_TCK) } as f64;
    Some((u + k) / hz.max(1.0))
}

pub fn run(args: PipelineArgs) -> Result<()> {
    let r = pipeline(&args)?;
    if args.json {
        println!("{}", serde_json::to_string(&r)?);
        return Ok(());
    }
    println!(
        "{} s{}: {} scenes ({:.1}/s); rollouts offered {}, trained {} ({:.1} %), skipped {}, refused {}; {} updates ({:.2}/s)",
        r.seconds.round(),
        match (r.paced, r.learner_paced) {
            (true, _) => " (paced)",
            (false, true) => " unpaced, learner-paced",
            (false, false) => " free-running",
        },
        r.scenes,
        r.scenes_per_s,
        r.rollouts_offered,
        r.rollouts_trained,
        r.trained_fraction * 100.0,
        r.rollouts_skipped,
        r.rollouts_refused,
        r.updates,
        r.updates_per_s
    );
    for (node, c) in &r.cpu_cores {
        println!("  {node:<12} {:>5.1} % of a core", c * 100.0);
    }
    Ok(())
}

pub fn pipeline(args: &PipelineArgs) -> Result<PipelineReport> {
    let dir = match &args.session_dir {
        Some(d) => d.clone(),
        None => PathBuf::from(format!("sessions/bench-pipeline-{}", std::process::id())),
    };
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    let launch = dir.join("bench-launch.toml");
    let learner_paced = if args.paced {
        std::fs::copy(&args.launch, &launch)
            .with_context(|| format!("copying {}", args.launch.display()))?;
        false
    } else {
        unpaced(&args.launch, &launch, args.free_running)?
    };
    let exe = crate::self_exe::diver_exe()?;
    let mut child = Command::new(exe)
        .arg("launch")
        .arg(&launch)
        .arg("--for")
        .arg(format!("{}ms", args.run_for.as_millis()))
        .arg("--session-dir")
        .arg(&dir)
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .context("starting diver launch")?;
    // node → pid of its newest generation, from the launcher's "started node=… pid=…" lines.
    let pids: Arc<Mutex<BTreeMap<String, i32>>> = Arc::default();
    let reader = child.stderr.take().map(|err| {
        let pids = pids.clone();
        std::thread::spawn(move || {
            for line in BufReader::new(err).lines().map_while(Result::ok) {
                if line.starts_with('[') || !line.contains(" started") {
                    continue;
                }
                let node = super::faults::field(&line, "node=");
                let pid = super::faults::field(&line, "pid=").and_then(|p| p.parse().ok());
                if let (Some(node), Some(pid), Ok(mut m)) = (node, pid, pids.lock()) {
                    m.insert(node.to_string(), pid);
                }
            }
        })
    });
    let started = Instant::now();
    let pb = indicatif::ProgressBar::new(args.run_for.as_secs());
    if let Ok(style) = indicatif::ProgressStyle::with_template(
        "bench pipeline [{elapsed_precise}] {wide_bar} {pos}/{len} s",
    ) {
        pb.set_style(style);
    }
    // CPU seconds of each node at the end of the warm-up, then the newest sample.
    let mut first: BTreeMap<String, (Instant, f64)> = BTreeMap::new();
    let mut last: BTreeMap<String, (Instant, f64)> = BTreeMap::new();
    let status = loop {
        if let Some(s) = child.try_wait()? {
            break s;
        }
        pb.set_position(started.elapsed().as_secs());
        if started.elapsed() >= args.warmup {
            let now = Instant::now();
            let current: Vec<(String, i32)> = pids
                .lock()
                .map(|m| m.iter().map(|(k, v)| (k.clone(), *v)).collect())
                .unwrap_or_default();
            for (node, pid) in current {
                if let Some(c) = cpu_seconds(pid) {
                    first.entry(node.clone()).or_insert((now, c));
                    last.insert(node, (now, c));
                }
            }
        }
        std::thread::sleep(Duration::from_millis(500));
    };
    pb.finish_and_clear();
    if let Some(r) = reader {
        let _ = r.join();
    }
    if !status.success() {
        bail!(
            "diver launch exited with {status}; logs in {}",
            dir.display()
        );
    }
    let mut report = PipelineReport {
        seconds: started.elapsed().as_secs_f64(),
        paced: args.paced,
        learner_paced,
        session: dir.clone(),
        ..Default::default()
    };
    for (node, (t0, c0)) in &first {
        if let Some((t1, c1)) = last.get(node) {
            let wall = t1.duration_since(*t0).as_secs_f64();
            if wall > 1.0 {
                report
                    .cpu_cores
                    .insert(node.clone(), ((c1 - c0) / wall * 1000.0).round() / 1000.0);
            }
        }
    }
    read_session(&dir, &mut report)?;
    Ok(report)
}

/// Scene count and the learner's last metrics record, from the recorded session.
fn read_session(dir: &Path, r: &mut PipelineReport) -> Result<()> {
    let mut scenes = std::collections::HashSet::new();
    let mut last_metrics: Option<serde_json::Value> = None;
    for rec in
        Frames::open(dir).with_context(|| format!("reading the session {}", dir.display()))?
    {
        let Recorded::Frame(f) = rec? else { continue };
        let h = f.frame.header();
        if f.spec.name == topics::SCENE.name {
            // A re-sent copy has the same (world, sequence, wall time).
            scenes.insert((h.frame_id, h.sequence, h.wall_time_ns));
        } else if f.spec.name == topics::METRICS.name
            && let Ok(view) = f.frame.view(false)
            && let Ok(json) = view.u8(schema::json::JSON.name)
            && let Ok(v) = serde_json::from_slice::<serde_json::Value>(json.data)
        {
            last_metrics = Some(v);
        }
    }
    r.scenes = scenes.len() as u64;
    r.scenes_per_s = r.scenes as f64 / r.seconds.max(1e-9);
    let m = last_metrics.unwrap_or_default();
    let n = |v: &serde_json::Value| v.as_u64().unwrap_or(0);
    let ingest = &m["ingest"];
    r.rollouts_refused = n(&m["refused_total"]);
    r.rollouts_skipped = n(&ingest["skipped"]);
    // `accepted` counts every rollout put into the learner's buffer; `skipped` the ones pushed
    // out of it unused (the learner was behind); each update takes `batch` of the rest.
    let accepted = n(&ingest["accepted"]);
    r.rollouts_offered = accepted;
    let usable = accepted
        .saturating_sub(r.rollouts_skipped)
        .saturating_sub(r.rollouts_refused);
    r.rollouts_trained = (n(&m["step"]) * n(&m["batch"]).max(1)).min(usable);
    r.rollouts_waiting = usable - r.rollouts_trained;
    r.trained_fraction = r.rollouts_trained as f64 / r.rollouts_offered.max(1) as f64;
    r.rollouts_trained_per_s = r.rollouts_trained as f64 / r.seconds.max(1e-9);
    r.updates = n(&m["step"]);
    r.updates_per_s = r.updates as f64 / r.seconds.max(1e-9);
    Ok(())
}
