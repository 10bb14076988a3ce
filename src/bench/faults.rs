//! `diver bench faults`: a real pipeline under fault injection. It runs `diver launch` on a
//! launch file, SIGKILLs the nodes one after another (the launcher restarts them), SIGSTOPs one
//! node for longer than the plan timeout, samples every node's RSS, and then reads the session
//! back to check what the crash-safety work promises:
//!
//! - every message published while the recorder was alive is in the session's files: sequence
//!   gaps (from the frame headers, per publisher run) may only fall across a recorder restart
//!   (a kill between the two frames' recording: the dead recorder's unflushed tail and downtime);
//! - the learner resumes: the weights versions recorded after its restart are greater than all
//!   before it, and no node logs a refused (older) weights version;
//! - after a planner or perception restart (and after a SIGCONT) plans flow again, and how soon;
//! - RSS per node generation stays flat: the peak of the second half of its life is within
//!   ±10 % of the first half's (after a warm-up).
//!
//! `tests/faults.rs` runs this at CI size and asserts on its JSON; the note quotes a 10-minute run.

use std::collections::BTreeMap;
use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use anyhow::{Context, Result, bail};
use diver_recorder::{Frames, Recorded};
use serde::Serialize;

#[derive(clap::Args)]
pub struct FaultsArgs {
    /// Launch file to run (the default pipeline).
    #[arg(long, default_value = "launch.toml")]
    launch: PathBuf,
    /// How long the pipeline runs in all.
    #[arg(long = "for", default_value = "600s", value_parser = humantime::parse_duration)]
    run_for: Duration,
    /// Time before the first fault and between two faults.
    #[arg(long, default_value = "15s", value_parser = humantime::parse_duration)]
    every: Duration,
    /// Nodes to SIGKILL, in this order (comma separated).
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "planner,rewarder,perception,recorder"
    )]
    kill: Vec<String>,
    /// Repeat the kill sequence this many times (0: until the run ends).
    #[arg(long, default_value_t = 1)]
    rounds: u32,
    /// Node to SIGSTOP after the kills ("" for none), then SIGCONT after --stop-for.
    #[arg(long, default_value = "planner")]
    stop: String,
    /// How long the stopped node stays stopped (longer than the plan timeout).
    #[arg(long, default_value = "3s", value_parser = humantime::parse_duration)]
    stop_for: Duration,
    /// Session folder (default: a new folder under sessions/).
    #[arg(long)]
    session_dir: Option<PathBuf>,
    /// RSS of a node generation is judged from this long after its start (warm-up excluded).
    #[arg(long, default_value = "30s", value_parser = humantime::parse_duration)]
    rss_warmup: Duration,
    /// Print one JSON object instead of a table.
    #[arg(long)]
    json: bool,
}

/// One injected fault.
#[derive(Debug, Clone, Serialize)]
pub struct Fault {
    pub node: String,
    pub signal: &'static str,
    pub pid: i32,
    /// Seconds since the run started.
    pub at_s: f64,
    #[serde(skip)]
    at_unix_ns: i64,
    /// When the node was running again (its next generation started, or SIGCONT), s since start.
    pub back_at_s: Option<f64>,
    #[serde(skip)]
    back_unix_ns: Option<i64>,
    /// Seconds from the node running again to the first plan published after it.
    pub first_plan_after_s: Option<f64>,
}

/// A node generation the launcher started.
#[derive(Debug, Clone)]
struct Generation {
    node: String,
    pid: i32,
    generation: u32,
    started: Instant,
    started_unix_ns: i64,
}

/// What the launcher's output told us, shared with the reader thread.
#[derive(Default)]
struct Observed {
    generations: Vec<Generation>,
    /// Lines that say a node refused an older weights version.
    rejected_weights: Vec<String>,
    /// Lines that say perception held its worlds without a plan.
    holds: u64,
    /// Lines with ERROR.
    errors: Vec<String>,
    /// When each recorder generation started recording (unix ns).
    recording: Vec<i64>,
}

impl Observed {
    fn live_pid(&self, node: &str) -> Option<i32> {
        self.generations
            .iter()
            .rev()
            .find(|g| g.node == node)
            .map(|g| g.pid)
    }
}

/// RSS of one node generation.
#[derive(Debug, Clone, Serialize)]
pub struct RssReport {
    pub node: String,
    pub generation: u32,
    pub lived_s: f64,
    /// RSS (MiB) at the end of the warm-up, at the end, and the largest seen after warm-up.
    pub after_warmup_mib: f64,
    pub last_mib: f64,
    pub max_mib: f64,
    /// last / after-warm-up − 1 (two point samples: moves with the scene in memory).
    pub change: f64,
    /// Peak RSS (MiB) in the first and the second half of the life after warm-up, and
    /// second / first − 1: a leak raises the later peak, a scene-dependent working set does not.
    pub first_half_peak_mib: f64,
    pub second_half_peak_mib: f64,
    pub peak_growth: f64,
    /// (seconds since the generation started, MiB), one sample per 10 s.
    pub series_mib: Vec<(f64, f64)>,
}

/// Messages of one topic across the session's files.
#[derive(Debug, Clone, Default, Serialize)]
pub struct TopicReport {
    pub messages: u64,
    /// Publisher runs seen (a sequence that starts again means a restarted publisher).
    pub publisher_runs: u64,
    /// Frames seen twice (a re-sent scene: the same sequence and publisher wall time again).
    pub duplicates: u64,
    /// Frames missing across a recorder restart: the killed recorder's unflushed tail and what
    /// was published until its successor subscribed.
    pub missing_in_recorder_downtime: u64,
    /// Frames missing while the recorder was alive: lost.
    pub missing_while_recording: u64,
    /// Each gap, in the order the session holds them (where to look when one is lost).
    pub gaps: Vec<Gap>,
}

/// Frames missing between two consecutive recorded frames of one publisher run.
#[derive(Debug, Clone, Serialize)]
pub struct Gap {
    /// Sequence of the frame recorded before the gap; `missing` sequences follow it.
    pub after_sequence: u64,
    pub missing: u64,
    /// When the frames on either side were published and recorded, s since the run started.
    pub published_s: (f64, f64),
    pub recorded_s: (f64, f64),
    /// A recorder kill falls between the two frames' recording: the gap is the dead
    /// recorder's unflushed tail and its downtime, not a loss while recording.
    pub across_recorder_restart: bool,
}

/// One file of the session.
#[derive(Debug, Clone, Serialize)]
pub struct FileReport {
    pub file: String,
    pub messages: u64,
    pub complete: bool,
    pub warning: Option<String>,
}

#[derive(Debug, Clone, Serialize)]
pub struct FaultsReport {
    pub session: String,
    pub seconds: f64,
    pub launcher_exit: Option<i32>,
    pub faults: Vec<Fault>,
    pub files: Vec<FileReport>,
    pub topics: BTreeMap<String, TopicReport>,
    /// Frames lost while the recorder was alive, all topics.
    pub lost_while_recording: u64,
    /// Largest weights version recorded before each learner kill, and the smallest after it.
    pub weights_before_restart: Vec<u64>,
    pub weights_after_restart: Vec<Option<u64>>,
    pub weights_monotonic: bool,
    pub rejected_weights_logged: u64,
    pub plan_holds_logged: u64,
    /// Longest time from a planner/perception (re)start or SIGCONT to the next plan, s.
    pub worst_plan_resume_s: Option<f64>,
    pub rss: Vec<RssReport>,
    pub rss_flat: bool,
    pub errors_logged: Vec<String>,
}

fn unix_ns() -> i64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_nanos() as i64)
        .unwrap_or(0)
}

fn signal(pid: i32, sig: i32) -> Result<()> {
    // SAFETY: kill(2) with a pid the launcher reported for its own child; no memory involved.
    let rc = unsafe { libc::kill(pid, sig) };
    if rc != 0 {
        bail!("kill({pid}, {sig}): {}", std::io::Error::last_os_error());
    }
    Ok(())
}

/// VmRSS of a process in KiB, if it is alive.
fn rss_kib(pid: i32) -> Option<u64> {
    let s = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    s.lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))
        .and_then(|v| v.split_whitespace().next())
        .and_then(|v| v.parse().ok())
}

/// The value of `key=` in a tracing line.
pub(super) fn field<'a>(line: &'a str, key: &str) -> Option<&'a str> {
    line.split_whitespace()
        .find_map(|w| w.strip_prefix(key))
        .map(|v| v.trim_matches('"'))
}

/// Reads the launcher's output: node generations, refused weights, holds, errors.
fn watch(stream: impl std::io::Read, seen: Arc<Mutex<Observed>>, log: Arc<Mutex<std::fs::File>>) {
    for line in BufReader::new(stream).lines().map_while(Result::ok) {
        if let Ok(mut f) = log.lock() {
            let _ = writeln!(f, "{line}");
        }
        let Ok(mut o) = seen.lock() else { return };
        // The launcher's own lines; a node's output comes prefixed with `[name]`.
        if !line.starts_with('[')
            && line.contains(" started")
            && let (Some(node), Some(pid), Some(generation)) = (
                field(&line, "node="),
                field(&line, "pid=").and_then(|p| p.parse().ok()),
                field(&line, "generation=").and_then(|g| g.parse().ok()),
            )
        {
            o.generations.push(Generation {
                node: node.to_string(),
                pid,
                generation,
                started: Instant::now(),
                started_unix_ns: unix_ns(),
            });
        }
        // The recorder logs "recording path=…" once it is subscribed (after any recovery).
        if line.starts_with("[recorder]") && line.contains(" recording path=") {
            o.recording.push(unix_ns());
        }
        if line.contains("rejected weights version") {
            o.rejected_weights.push(line.clone());
        }
        if line.contains("no plan within the timeout") {
            o.holds += 1;
        }
        if line.contains("ERROR") {
            o.errors.push(line.clone());
        }
    }
}

/// One recorded frame, reduced to what the checks need.
struct Seen {
    topic: &'static str,
    sequence: u64,
    /// Publisher's wall time (frame header).
    wall_ns: i64,
    /// When the recorder received it (MCAP log time).
    log_ns: i64,
    weights_version: u64,
}

/// When a recorder fault began (unix ns): its SIGKILLs, and a SIGSTOP if `--stop recorder`
/// (a stopped recorder drops what overflows its buffers like a dead one).
fn recorder_kills(faults: &[Fault]) -> Vec<i64> {
    faults
        .iter()
        .filter(|f| f.node == "recorder")
        .map(|f| f.at_unix_ns)
        .collect()
}

/// One topic's frames in session order: its publisher runs, duplicates and sequence gaps.
///
/// A gap is the recorder's own downtime when a recorder kill (`kills`, unix ns) falls between
/// the two frames' *recording* (log times): the frames the killed recorder had not flushed and
/// those published until its successor subscribed. Publish times cannot tell: a latest-only
/// topic's history hands the new recorder a frame published before the kill while the one
/// before it died unflushed in the old recorder (seen once in CI on `metrics`).
fn sequence_gaps(seen: &[&Seen], kills: &[i64], started_ns: i64) -> TopicReport {
    let at_s = |t: i64| (t - started_ns) as f64 / 1e9;
    let mut t = TopicReport {
        messages: seen.len() as u64,
        ..Default::default()
    };
    let mut last: Option<&Seen> = None;
    // A re-sent scene (and the weights history a restarted recorder receives again) is the
    // same frame twice: same sequence and the same publisher wall time.
    let mut copies: std::collections::HashSet<(u64, i64)> = Default::default();
    for &f in seen {
        if !copies.insert((f.sequence, f.wall_ns)) {
            t.duplicates += 1;
            continue;
        }
        match last {
            Some(p) if f.sequence > p.sequence => {
                let missing = f.sequence - p.sequence - 1;
                if missing > 0 {
                    let across = kills.iter().any(|&k| p.log_ns < k && f.log_ns > k);
                    if across {
                        t.missing_in_recorder_downtime += missing;
                    } else {
                        t.missing_while_recording += missing;
                    }
                    t.gaps.push(Gap {
                        after_sequence: p.sequence,
                        missing,
                        published_s: (at_s(p.wall_ns), at_s(f.wall_ns)),
                        recorded_s: (at_s(p.log_ns), at_s(f.log_ns)),
                        across_recorder_restart: across,
                    });
                }
            }
            _ => t.publisher_runs += 1,
        }
        last = Some(f);
    }
    t
}

/// Reads the session back and checks it; `started_ns` is the run's start (unix ns).
fn analyse(
    dir: &Path,
    started_ns: i64,
    faults: &mut [Fault],
    report: &mut FaultsReport,
) -> Result<()> {
    let mut frames: Vec<Seen> = Vec::new();
    for path in diver_recorder::files::inputs(dir)? {
        let mut n = 0u64;
        let mut reader = Frames::open(&path)?;
        let mut warning = None;
        for item in reader.by_ref() {
            match item {
                Ok(Recorded::Frame(f)) => {
                    let h = f.frame.header();
                    n += 1;
                    frames.push(Seen {
                        topic: f.spec.name,
                        sequence: h.sequence,
                        wall_ns: h.wall_time_ns,
                        log_ns: i64::try_from(f.log_time).unwrap_or(i64::MAX),
                        weights_version: h.weights_version,
                    });
                }
                Ok(_) => {}
                Err(e) => {
                    warning = Some(e.to_string());
                    break;
                }
            }
        }
        let complete = matches!(
            reader.ending(),
            Some(diver_recorder::reader::Ending::Complete)
        );
        if let Some(diver_recorder::reader::Ending::Truncated { why, .. }) = reader.ending() {
            warning.get_or_insert_with(|| why.clone());
        }
        report.files.push(FileReport {
            file: path.display().to_string(),
            messages: n,
            complete,
            warning,
        });
    }
    anyhow::ensure!(
        !frames.is_empty(),
        "the session in {} holds no frames",
        dir.display()
    );

    let kills = recorder_kills(faults);
    let mut by_topic: BTreeMap<&str, Vec<&Seen>> = BTreeMap::new();
    for f in &frames {
        by_topic.entry(f.topic).or_default().push(f);
    }
    for (topic, seen) in &by_topic {
        let t = sequence_gaps(seen, &kills, started_ns);
        report.lost_while_recording += t.missing_while_recording;
        report.topics.insert(topic.to_string(), t);
    }

    // The learner resumes: weights after its restart are newer than all before.
    let weights: Vec<&Seen> = by_topic.get("weights").cloned().unwrap_or_default();
    report.weights_monotonic = true;
    for f in faults.iter().filter(|f| f.node == "rewarder") {
        let before = weights
            .iter()
            .filter(|w| w.wall_ns < f.at_unix_ns)
            .map(|w| w.weights_version)
            .max()
            .unwrap_or(0);
        let after = weights
            .iter()
            .filter(|w| w.wall_ns > f.at_unix_ns)
            .map(|w| w.weights_version)
            .min();
        if after.is_some_and(|a| a <= before) {
            report.weights_monotonic = false;
        }
        report.weights_before_restart.push(before);
        report.weights_after_restart.push(after);
    }

    // Plans flow again after a planner/perception restart or a SIGCONT.
    let plans: Vec<i64> = by_topic
        .get("plan")
        .map(|v| v.iter().map(|f| f.wall_ns).collect())
        .unwrap_or_default();
    for f in faults.iter_mut() {
        if !(f.node == "planner" || f.node == "perception" || f.signal == "SIGSTOP") {
            continue;
        }
        if let Some(back) = f.back_unix_ns {
            f.first_plan_after_s = plans
                .iter()
                .filter(|&&t| t > back)
                .min()
                .map(|&t| (t - back) as f64 / 1e9);
        }
    }
    report.worst_plan_resume_s = faults
        .iter()
        .filter_map(|f| f.first_plan_after_s)
        .fold(None, |m: Option<f64>, v| Some(m.map_or(v, |m| m.max(v))));
    Ok(())
}

pub fn run(args: FaultsArgs) -> Result<()> {
    let report = faults(&args)?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        print_table(&report);
    }
    Ok(())
}

fn print_table(r: &FaultsReport) {
    println!("session {} ({:.0} s)", r.session, r.seconds);
    for f in &r.faults {
        println!(
            "  {:>7.1} s  {:<8} {:<10} pid {:<7} back {:>6}  first plan after {}",
            f.at_s,
            f.signal,
            f.node,
            f.pid,
            f.back_at_s.map_or("-".into(), |b| format!("{b:.1} s")),
            f.first_plan_after_s
                .map_or("-".into(), |p| format!("{p:.2} s"))
        );
    }
    for f in &r.files {
        println!(
            "  file {} : {} messages{}",
            f.file,
            f.messages,
            if f.complete { "" } else { " (unfinished)" }
        );
    }
    for (t, s) in &r.topics {
        println!(
            "  {t:<10} {:>7} msgs, {} runs, {} duplicates, missing {} in recorder downtime, {} while recording",
            s.messages,
            s.publisher_runs,
            s.duplicates,
            s.missing_in_recorder_downtime,
            s.missing_while_recording
        );
    }
    println!(
        "  weights monotonic across learner restarts: {} (before {:?}, after {:?}); refused weights logged: {}",
        r.weights_monotonic,
        r.weights_before_restart,
        r.weights_after_restart,
        r.rejected_weights_logged
    );
    for m in &r.rss {
        println!(
            "  rss {:<10} gen {} lived {:>5.0} s: {:>7.1} → {:>7.1} MiB (max {:.1}, {:+.1} %); peaks {:.1} / {:.1} MiB ({:+.1} %)",
            m.node,
            m.generation,
            m.lived_s,
            m.after_warmup_mib,
            m.last_mib,
            m.max_mib,
            m.change * 100.0,
            m.first_half_peak_mib,
            m.second_half_peak_mib,
            m.peak_growth * 100.0
        );
    }
}

/// Runs the pipeline with faults and returns the report.
pub fn faults(args: &FaultsArgs) -> Result<FaultsReport> {
    anyhow::ensure!(
        args.launch.is_file(),
        "launch file {} not found",
        args.launch.display()
    );
    let dir = match &args.session_dir {
        Some(d) => d.clone(),
        None => PathBuf::from(format!("sessions/faults-{}", unix_ns() / 1_000_000_000)),
    };
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    let exe = crate::self_exe::diver_exe()?;
    let log = Arc::new(Mutex::new(
        std::fs::File::create(dir.join("faults-launcher.log"))
            .with_context(|| format!("creating the launcher log in {}", dir.display()))?,
    ));
    let mut child = Command::new(exe)
        .arg("launch")
        .arg(&args.launch)
        .arg("--for")
        .arg(format!("{}ms", args.run_for.as_millis()))
        .arg("--session-dir")
        .arg(&dir)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .context("starting diver launch")?;
    let seen = Arc::new(Mutex::new(Observed::default()));
    let mut readers = Vec::new();
    if let Some(out) = child.stdout.take() {
        let (s, l) = (seen.clone(), log.clone());
        readers.push(std::thread::spawn(move || watch(out, s, l)));
    }
    if let Some(err) = child.stderr.take() {
        let (s, l) = (seen.clone(), log.clone());
        readers.push(std::thread::spawn(move || watch(err, s, l)));
    }
    let started = Instant::now();
    let started_ns = unix_ns();
    let since = |t: i64| (t - started_ns) as f64 / 1e9;

    // The fault schedule: kills every `every`, then one SIGSTOP/SIGCONT.
    let mut plan: Vec<(String, &'static str)> = Vec::new();
    let rounds = if args.rounds == 0 {
        u32::MAX
    } else {
        args.rounds
    };
    // Faults at every, 2·every, … with one `every` left at the end for the pipeline to settle.
    let slots = ((args.run_for.as_secs_f64() / args.every.as_secs_f64().max(0.1)) as usize)
        .saturating_sub(1);
    let kill_slots = slots.saturating_sub(usize::from(!args.stop.is_empty()));
    'outer: for _ in 0..rounds {
        for n in &args.kill {
            if plan.len() >= kill_slots {
                break 'outer;
            }
            plan.push((n.clone(), "SIGKILL"));
        }
    }
    if !args.stop.is_empty() {
        plan.push((args.stop.clone(), "SIGSTOP"));
    }

    let pb = indicatif::ProgressBar::new(args.run_for.as_secs());
    if let Ok(style) = indicatif::ProgressStyle::with_template(
        "bench faults [{elapsed_precise}] {wide_bar} {pos}/{len} s {msg}",
    ) {
        pb.set_style(style);
    }
    let mut faults: Vec<Fault> = Vec::new();
    let mut rss: BTreeMap<(String, u32), Vec<(f64, u64)>> = BTreeMap::new();
    let mut next_fault = args.every;
    let mut pending_cont: Option<(i32, Instant)> = None;
    let exit = loop {
        if let Some(status) = child.try_wait()? {
            break status.code();
        }
        let now = started.elapsed();
        pb.set_position(now.as_secs());
        if let Some((pid, at)) = pending_cont
            && Instant::now() >= at
        {
            signal(pid, libc::SIGCONT)?;
            if let Some(f) = faults.last_mut() {
                let t = unix_ns();
                f.back_unix_ns = Some(t);
                f.back_at_s = Some(since(t));
            }
            pending_cont = None;
        }
        if now >= next_fault && pending_cont.is_none() && !plan.is_empty() {
            let (node, sig) = plan.remove(0);
            let pid = seen.lock().ok().and_then(|o| o.live_pid(&node));
            let Some(pid) = pid else {
                bail!(
                    "node '{node}' was never started by the launcher (is it in the launch file?)"
                );
            };
            let t = unix_ns();
            match sig {
                "SIGKILL" => signal(pid, libc::SIGKILL)?,
                _ => {
                    signal(pid, libc::SIGSTOP)?;
                    pending_cont = Some((pid, Instant::now() + args.stop_for));
                }
            }
            pb.set_message(format!("{sig} {node}"));
            tracing::info!(node = %node, pid, signal = sig, "fault injected");
            faults.push(Fault {
                node,
                signal: sig,
                pid,
                at_s: since(t),
                at_unix_ns: t,
                back_at_s: None,
                back_unix_ns: None,
                first_plan_after_s: None,
            });
            next_fault = now + args.every;
        }
        if let Ok(o) = seen.lock() {
            let mut live: BTreeMap<&str, &Generation> = BTreeMap::new();
            for g in &o.generations {
                live.insert(&g.node, g);
            }
            for g in live.values() {
                if let Some(kib) = rss_kib(g.pid) {
                    rss.entry((g.node.clone(), g.generation))
                        .or_default()
                        .push((g.started.elapsed().as_secs_f64(), kib));
                }
            }
        }
        std::thread::sleep(Duration::from_millis(250));
    };
    pb.finish_and_clear();
    for r in readers {
        let _ = r.join();
    }
    let seconds = started.elapsed().as_secs_f64();
    let observed = std::mem::take(&mut *seen.lock().map_err(|_| anyhow::anyhow!("poisoned"))?);

    // A killed node is back when its next generation started; the recorder only when it is
    // ready again (subscribed), since what is published before that is not recorded.
    for f in faults.iter_mut().filter(|f| f.signal == "SIGKILL") {
        let back = if f.node == "recorder" {
            observed
                .recording
                .iter()
                .find(|t| **t > f.at_unix_ns)
                .copied()
        } else {
            observed
                .generations
                .iter()
                .find(|g| g.node == f.node && g.started_unix_ns > f.at_unix_ns)
                .map(|g| g.started_unix_ns)
        };
        if let Some(t) = back {
            f.back_unix_ns = Some(t);
            f.back_at_s = Some(since(t));
        }
    }
    let mut report = FaultsReport {
        session: dir.display().to_string(),
        seconds,
        launcher_exit: exit,
        faults: Vec::new(),
        files: Vec::new(),
        topics: BTreeMap::new(),
        lost_while_recording: 0,
        weights_before_restart: Vec::new(),
        weights_after_restart: Vec::new(),
        weights_monotonic: true,
        rejected_weights_logged: observed.rejected_weights.len() as u64,
        plan_holds_logged: observed.holds,
        worst_plan_resume_s: None,
        rss: Vec::new(),
        rss_flat: true,
        errors_logged: observed.errors.clone(),
    };
    analyse(&dir, started_ns, &mut faults, &mut report)?;
    report.faults = faults;
    let warmup = args.rss_warmup.as_secs_f64();
    for ((node, generation), samples) in rss {
        let Some(&(lived, last)) = samples.last() else {
            continue;
        };
        let Some(&(_, first)) = samples.iter().find(|(t, _)| *t >= warmup) else {
            continue;
        };
        let max = samples
            .iter()
            .filter(|(t, _)| *t >= warmup)
            .map(|&(_, k)| k)
            .max()
            .unwrap_or(last);
        let change = last as f64 / first.max(1) as f64 - 1.0;
        let mid = warmup + (lived - warmup) / 2.0;
        let peak = |keep: &dyn Fn(f64) -> bool| {
            samples
                .iter()
                .filter(|(t, _)| *t >= warmup && keep(*t))
                .map(|&(_, k)| k)
                .max()
                .unwrap_or(0)
        };
        let (p1, p2) = (peak(&|t| t < mid), peak(&|t| t >= mid));
        let peak_growth = p2 as f64 / p1.max(1) as f64 - 1.0;
        // Judge only generations that lived well past their warm-up.
        if lived >= 2.0 * warmup && peak_growth.abs() > 0.10 {
            report.rss_flat = false;
        }
        let mut series_mib = Vec::new();
        let mut next = 0.0;
        for &(t, k) in &samples {
            if t >= next {
                series_mib.push(((t * 10.0).round() / 10.0, k as f64 / 1024.0));
                next = t + 10.0;
            }
        }
        report.rss.push(RssReport {
            node,
            generation,
            lived_s: lived,
            after_warmup_mib: first as f64 / 1024.0,
            last_mib: last as f64 / 1024.0,
            max_mib: max as f64 / 1024.0,
            change,
            first_half_peak_mib: p1 as f64 / 1024.0,
            second_half_peak_mib: p2 as f64 / 1024.0,
            peak_growth,
            series_mib,
        });
    }
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;

    const S: i64 = 1_000_000_000;

    fn seen(sequence: u64, published_s: f64, recorded_s: f64) -> Seen {
        Seen {
            topic: "metrics",
            sequence,
            wall_ns: (published_s * 1e9) as i64,
            log_ns: (recorded_s * 1e9) as i64,
            weights_version: 0,
        }
    }

    /// The CI case: the killed recorder (36.2 s) never flushed sequence 11; its successor got
    /// sequence 12 from the topic's history, published before the kill. A downtime gap, though
    /// both neighbours were published while the recorder was alive.
    #[test]
    fn a_history_frame_from_before_the_kill_makes_a_downtime_gap() {
        let frames = [
            seen(10, 35.8, 35.8),
            seen(12, 36.1, 36.7),
            seen(13, 36.9, 36.9),
        ];
        let refs: Vec<&Seen> = frames.iter().collect();
        let t = sequence_gaps(&refs, &[36 * S + S / 5], 0);
        assert_eq!(t.missing_in_recorder_downtime, 1);
        assert_eq!(t.missing_while_recording, 0);
        assert_eq!(t.gaps.len(), 1);
        assert!(t.gaps[0].across_recorder_restart);
        assert_eq!(t.gaps[0].after_sequence, 10);
    }

    /// A gap between two frames one recorder received is a loss, whatever else was killed.
    #[test]
    fn a_gap_inside_one_recorder_generation_is_lost() {
        let frames = [
            seen(10, 20.0, 20.0),
            seen(12, 20.5, 20.5),
            seen(0, 21.0, 21.0),
        ];
        let refs: Vec<&Seen> = frames.iter().collect();
        let t = sequence_gaps(&refs, &[36 * S], 0);
        assert_eq!(t.missing_while_recording, 1);
        assert_eq!(t.missing_in_recorder_downtime, 0);
        assert!(!t.gaps[0].across_recorder_restart);
        // Sequence 0 after 12: a restarted publisher, not a gap.
        assert_eq!(t.publisher_runs, 2);
    }

    /// The same (sequence, publish time) twice is a re-sent frame, not a gap or a run.
    #[test]
    fn a_resent_frame_is_a_duplicate() {
        let frames = [seen(5, 1.0, 1.0), seen(5, 1.0, 1.2), seen(6, 1.3, 1.3)];
        let refs: Vec<&Seen> = frames.iter().collect();
        let t = sequence_gaps(&refs, &[], 0);
        assert_eq!((t.duplicates, t.publisher_runs, t.gaps.len()), (1, 1, 0));
    }
}
