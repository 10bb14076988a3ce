//! `diver replay FILE|SESSION_DIR`: republishes the recorded frames onto the bus in log-time order, header
//! and payload exactly as recorded (sequence, sim time, wall time, frame id, weights version),
//! with ros2-bag-play controls. A launch file can run it in place of perception, so planner
//! and learner run unchanged on a recorded session.

use std::collections::{BTreeMap, HashMap};
use std::io::{IsTerminal, Read};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use diver_bus::{Bus, Publisher, TopicSpec, topics};

use crate::error::{RecorderError, Result};
use crate::filter::TopicFilter;
use crate::layout;
use crate::reader::Item;
use crate::session::{Frames, Recorded, RecordedFrame, SessionItems};

#[derive(Debug, Clone, clap::Args)]
pub struct ReplayArgs {
    /// The session file, or a session folder (its files in order; a killed recording is read
    /// up to its last flush, damage is skipped with a warning).
    pub file: PathBuf,
    /// Playback speed factor (2 = twice as fast).
    #[arg(long, default_value_t = 1.0)]
    pub rate: f64,
    /// Start over at the end, until SIGINT/SIGTERM.
    #[arg(long = "loop")]
    pub looping: bool,
    /// Republish only topics matching these regexes (whole name).
    #[arg(long, num_args = 1..)]
    pub topics: Vec<String>,
    /// Do not republish topics matching these regexes.
    #[arg(long, num_args = 1..)]
    pub exclude: Vec<String>,
    /// Skip the first S seconds (static topics are re-sent first).
    #[arg(long, default_value_t = 0.0)]
    pub start_offset: f64,
    /// Play only D seconds (from the start offset).
    #[arg(long, alias = "playback-duration")]
    pub duration: Option<f64>,
    /// Wait for the space key (or a space on stdin) before playing; space toggles pause.
    #[arg(long)]
    pub start_paused: bool,
    /// Publish as fast as the subscribers take it (lossless topics still apply backpressure).
    #[arg(long)]
    pub as_fast_as_possible: bool,
    /// Wait this long (on top of a fixed 100 ms) after opening the publishers before the first
    /// frame, so subscribers that start at the same time connect first.
    #[arg(long, default_value_t = 0.0)]
    pub delay: f64,
    /// Instead of publishing, re-plan every scene and compare (`planner`); the `diver` binary
    /// wires the planner, see `verify::verify`.
    #[arg(long, value_name = "WHAT")]
    pub verify: Option<String>,
    /// Bus node name.
    #[arg(long, default_value = "replay")]
    pub node: String,
}

/// What a replay published.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct ReplayReport {
    pub published: BTreeMap<String, u64>,
    /// Static frames re-sent after an offset.
    pub static_resent: u64,
    pub loops: u64,
    pub wall_seconds: f64,
    /// Log-time span played, seconds.
    pub log_seconds: f64,
    /// A file was unfinished (read up to its last complete chunk) or damaged (skipped).
    pub warning: Option<String>,
}

/// Channels of exact topics and the first log time, from one pass over the session's files.
fn scan(path: &Path) -> Result<(Vec<&'static TopicSpec>, Option<u64>, Option<String>)> {
    let mut items = SessionItems::open(path)?;
    let mut specs = Vec::new();
    let mut first: Option<u64> = None;
    // (file, channel id) of exact channels: ids are per file.
    let mut exact = std::collections::HashSet::new();
    for item in items.by_ref() {
        match item? {
            (
                file,
                Item::Channel {
                    id,
                    topic,
                    message_encoding,
                    metadata,
                    ..
                },
            ) if message_encoding == layout::FRAME_ENCODING => {
                let name = metadata.get(layout::META_BUS_TOPIC).unwrap_or(&topic);
                if let Ok(spec) = topics::by_name(name)
                    && !specs.contains(&spec)
                {
                    specs.push(spec);
                }
                exact.insert((file, id));
            }
            (
                file,
                Item::Message {
                    channel_id,
                    log_time,
                    ..
                },
            ) if exact.contains(&(file, channel_id)) => {
                first = Some(first.map_or(log_time, |f| f.min(log_time)));
            }
            _ => {}
        }
    }
    let warnings: Vec<String> = items.read().iter().flat_map(|r| r.warnings()).collect();
    let warning = (!warnings.is_empty())
        .then(|| format!("replaying what is intact: {}", warnings.join("; ")));
    Ok((specs, first, warning))
}

/// Space on stdin toggles pause; in a terminal, the terminal is put in non-canonical mode so
/// one key press is enough (restored on drop).
struct PauseControl {
    paused: Arc<AtomicBool>,
    saved_tty: Option<String>,
}

impl PauseControl {
    fn new(start_paused: bool) -> PauseControl {
        let paused = Arc::new(AtomicBool::new(start_paused));
        let mut saved_tty = None;
        let stdin = std::io::stdin();
        if stdin.is_terminal() {
            let stty = |args: &[&str]| {
                std::process::Command::new("stty")
                    .args(args)
                    .stdin(std::process::Stdio::inherit())
                    .output()
                    .ok()
                    .filter(|o| o.status.success())
                    .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string())
            };
            saved_tty = stty(&["-g"]);
            if saved_tty.is_some() {
                let _ = stty(&["-icanon", "-echo", "min", "1"]);
            }
        }
        // Only read stdin when someone can press space: a launched replay leaves it alone.
        if !start_paused && !stdin.is_terminal() {
            return PauseControl { paused, saved_tty };
        }
        let flag = paused.clone();
        std::thread::spawn(move || {
            let mut byte = [0u8; 1];
            let mut input = std::io::stdin().lock();
            while let Ok(1) = input.read(&mut byte) {
                if byte[0] == b' ' {
                    let now = !flag.load(Ordering::Relaxed);
                    flag.store(now, Ordering::Relaxed);
                    tracing::info!(
                        paused = now,
                        "replay {}",
                        if now { "paused" } else { "resumed" }
                    );
                }
            }
        });
        if start_paused {
            tracing::info!("replay paused: press space to start");
        }
        PauseControl { paused, saved_tty }
    }

    fn paused(&self) -> bool {
        self.paused.load(Ordering::Relaxed)
    }
}

impl Drop for PauseControl {
    fn drop(&mut self) {
        if let Some(saved) = &self.saved_tty {
            let _ = std::process::Command::new("stty")
                .arg(saved)
                .stdin(std::process::Stdio::inherit())
                .status();
        }
    }
}

/// Time for subscribers woken by the new publishers to connect to them before the first frame.
const CONNECT_GRACE: Duration = Duration::from_millis(100);

/// Longest single sleep, so SIGINT and pause are noticed promptly.
const SLICE: Duration = Duration::from_millis(50);

/// Runs a replay; `--verify` must be handled by the caller (it needs the planner).
pub fn run(args: ReplayArgs) -> anyhow::Result<()> {
    if let Some(what) = &args.verify {
        anyhow::bail!(
            "--verify {what}: verification needs the planner; run it through the `diver` binary"
        );
    }
    let bus = Bus::new(&args.node)?;
    let report = replay(&bus, &args)?;
    tracing::info!(
        published = report.published.values().sum::<u64>(),
        wall_s = format!("{:.2}", report.wall_seconds),
        log_s = format!("{:.2}", report.log_seconds),
        "replay finished"
    );
    println!("{}", serde_json::to_string(&report)?);
    Ok(())
}

/// Publishes the file's frames on `bus` as `args` asks. Returns when the file (or
/// `--duration`) ends, or on SIGINT/SIGTERM.
pub fn replay(bus: &Bus, args: &ReplayArgs) -> Result<ReplayReport> {
    if !(args.rate > 0.0 && args.rate.is_finite()) {
        return Err(RecorderError::Invalid(format!(
            "--rate {} must be > 0",
            args.rate
        )));
    }
    let delay = Duration::try_from_secs_f64(args.delay).map_err(|_| {
        RecorderError::Invalid(format!(
            "--delay {} must be a finite number >= 0",
            args.delay
        ))
    })?;
    let filter = TopicFilter::new(&args.topics, &args.exclude)?;
    let (specs, first, warning) = scan(&args.file)?;
    let mut publishers: HashMap<&'static str, Publisher> = HashMap::new();
    for spec in specs.iter().filter(|s| filter.accepts(s.name)) {
        publishers.insert(spec.name, bus.publisher(spec)?);
    }
    bus.ready()?;
    // Opening a publisher wakes its subscribers so they connect (see `Bus::publisher`); give
    // them that moment, or an as-fast-as-possible replay overflows a subscriber that has not
    // connected yet and iceoryx2 drops the rest silently.
    std::thread::sleep(CONNECT_GRACE + delay);
    let mut report = ReplayReport {
        warning,
        ..Default::default()
    };
    let Some(first) = first else {
        tracing::warn!(file = %args.file.display(), "no recorded frames to replay");
        return Ok(report);
    };
    let start = first + (args.start_offset.max(0.0) * 1e9) as u64;
    let end = args.duration.map(|d| start + (d.max(0.0) * 1e9) as u64);
    let pause = PauseControl::new(args.start_paused);
    let started = Instant::now();
    'outer: loop {
        let mut statics: Vec<RecordedFrame> = Vec::new();
        let mut statics_sent = start <= first;
        // Wall instant that corresponds to log time `start`, shifted by pauses.
        let mut origin: Option<Instant> = None;
        for rec in Frames::open(&args.file)? {
            let Recorded::Frame(f) = rec? else { continue };
            if !publishers.contains_key(f.spec.name) {
                continue;
            }
            if f.log_time < start {
                if f.spec.is_static {
                    statics.retain(|s| s.spec.name != f.spec.name);
                    statics.push(*f);
                }
                continue;
            }
            if end.is_some_and(|e| f.log_time > e) {
                break;
            }
            if !statics_sent {
                statics_sent = true;
                for s in statics.drain(..) {
                    if let Some(p) = publishers.get_mut(s.spec.name) {
                        send(p, &s)?;
                        report.static_resent += 1;
                        *report.published.entry(s.spec.name.into()).or_insert(0) += 1;
                    }
                }
            }
            let origin = origin.get_or_insert_with(Instant::now);
            if !wait_until(bus, &pause, origin, f.log_time - start, args)? {
                break 'outer;
            }
            if let Some(p) = publishers.get_mut(f.spec.name) {
                send(p, &f)?;
            }
            *report.published.entry(f.spec.name.into()).or_insert(0) += 1;
            report.log_seconds = report.log_seconds.max((f.log_time - start) as f64 * 1e-9);
        }
        report.loops += 1;
        if !args.looping || bus.should_stop() {
            break;
        }
    }
    report.wall_seconds = started.elapsed().as_secs_f64();
    Ok(report)
}

fn send(publisher: &mut Publisher, f: &RecordedFrame) -> Result<()> {
    publisher
        .send_raw(f.frame.header(), f.frame.payload())
        .map_err(RecorderError::Bus)
}

/// Sleeps until log offset `offset_ns` is due (honouring rate and pauses). False on SIGINT.
fn wait_until(
    bus: &Bus,
    pause: &PauseControl,
    origin: &mut Instant,
    offset_ns: u64,
    args: &ReplayArgs,
) -> Result<bool> {
    loop {
        if bus.should_stop() {
            return Ok(false);
        }
        if pause.paused() {
            std::thread::sleep(SLICE);
            *origin += SLICE;
            continue;
        }
        if args.as_fast_as_possible {
            return Ok(true);
        }
        let due = *origin + Duration::from_secs_f64(offset_ns as f64 * 1e-9 / args.rate);
        let now = Instant::now();
        if now >= due {
            return Ok(true);
        }
        std::thread::sleep((due - now).min(SLICE));
    }
}
