//! The recorder process (`diver recorder` in a launch, `diver record` standalone): subscribes
//! losslessly to every bus topic (or a filtered set), one thread asleep in a WaitSet, and writes
//! `<session dir>/session.mcap` until SIGINT/SIGTERM, then finishes the file with its summary.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use anyhow::Context as _;
use diver_bus::{Bus, BusError, Subscriber, topics};

use crate::filter::TopicFilter;
use crate::writer::{SessionWriter, WriteStats, WriterOptions};

/// Environment variable a launcher sets to the session directory.
pub const SESSION_DIR_ENV: &str = "DIVER_SESSION_DIR";
/// Environment variable naming the launch file, embedded as metadata.
pub const LAUNCH_FILE_ENV: &str = "DIVER_LAUNCH_FILE";
/// How often a running recorder logs its counters.
const STATUS_EVERY: Duration = Duration::from_secs(10);
/// File name of the recording inside the session directory.
pub const SESSION_FILE: &str = "session.mcap";

#[derive(Debug, Clone, clap::Args)]
pub struct RecorderArgs {
    /// Session directory (default: $DIVER_SESSION_DIR, else sessions/<unix time>).
    #[arg(long)]
    pub session_dir: Option<PathBuf>,
    /// Write to this file instead of <session dir>/session.mcap.
    #[arg(long, short = 'o')]
    pub out: Option<PathBuf>,
    /// Record only topics matching these regexes (whole name), e.g. --topics 'scene|plan'.
    #[arg(long, num_args = 1..)]
    pub topics: Vec<String>,
    /// Do not record topics matching these regexes.
    #[arg(long, num_args = 1..)]
    pub exclude: Vec<String>,
    /// Longest time between chunk flushes in ms (what survives kill -9).
    #[arg(long, default_value_t = 1000)]
    pub flush_ms: u64,
    /// Only the exact channels (no Foxglove channels).
    #[arg(long)]
    pub no_foxglove: bool,
    /// zstd level of the chunks (0 = zstd default).
    #[arg(long, default_value_t = 0)]
    pub zstd_level: u32,
    /// Launch file to embed as metadata (default: $DIVER_LAUNCH_FILE).
    #[arg(long)]
    pub launch: Option<PathBuf>,
    /// Extra metadata, KEY=VALUE (repeatable), stored in the `diver.user` record.
    #[arg(long = "meta", value_name = "KEY=VALUE")]
    pub meta: Vec<String>,
    /// Stop by itself after this many seconds (default: until SIGINT/SIGTERM).
    #[arg(long)]
    pub duration: Option<f64>,
    /// Bus node name.
    #[arg(long, default_value = "recorder")]
    pub node: String,
}

/// What a recording did: written bytes, rates, drops.
#[derive(Debug, Clone, serde::Serialize)]
pub struct RecordReport {
    pub path: String,
    pub seconds: f64,
    pub stats: WriteStats,
    pub messages_per_s: f64,
    /// Frame bytes (uncompressed) recorded per second, MB/s.
    pub frame_mb_per_s: f64,
    /// Samples lost before the recorder saw them (sequence gaps), per topic.
    pub gaps: BTreeMap<String, u64>,
    /// Samples refused by validation, per topic.
    pub rejected: BTreeMap<String, u64>,
}

impl RecordReport {
    pub fn drops(&self) -> u64 {
        self.gaps.values().sum::<u64>() + self.rejected.values().sum::<u64>()
    }
}

fn now_ns() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_nanos() as u64)
        .unwrap_or(0)
}

/// The output file for these arguments.
pub fn output_path(args: &RecorderArgs) -> PathBuf {
    if let Some(out) = &args.out {
        return out.clone();
    }
    let dir = args
        .session_dir
        .clone()
        .or_else(|| std::env::var_os(SESSION_DIR_ENV).map(PathBuf::from))
        .unwrap_or_else(|| PathBuf::from(format!("sessions/{}", now_ns() / 1_000_000_000)));
    dir.join(SESSION_FILE)
}

/// The git revision of the working directory, if it is a git checkout.
fn git_revision() -> BTreeMap<String, String> {
    let run = |args: &[&str]| {
        std::process::Command::new("git")
            .args(args)
            .output()
            .ok()
            .filter(|o| o.status.success())
            .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string())
    };
    let mut m = BTreeMap::new();
    if let Ok(rev) = std::env::var("DIVER_GIT_REV") {
        m.insert("revision".into(), rev);
    } else if let Some(rev) = run(&["rev-parse", "HEAD"]) {
        m.insert("revision".into(), rev);
        let dirty = run(&["status", "--porcelain", "--untracked-files=no"])
            .map(|s| !s.is_empty())
            .unwrap_or(false);
        m.insert("dirty".into(), dirty.to_string());
    } else {
        m.insert("revision".into(), "unknown".into());
    }
    m
}

/// Session metadata written at the start: recorder, topics, git, launch file, user fields.
fn session_metadata(
    writer: &mut SessionWriter,
    args: &RecorderArgs,
    recorded: &[&str],
) -> anyhow::Result<()> {
    writer.write_metadata(
        "diver.session",
        BTreeMap::from([
            ("recorder".into(), env!("CARGO_PKG_VERSION").into()),
            (
                "contract_version".into(),
                diver_bus::CONTRACT_VERSION.to_string(),
            ),
            ("start_unix_ns".into(), now_ns().to_string()),
            ("topics".into(), recorded.join(",")),
        ]),
    )?;
    writer.write_metadata("diver.git", git_revision())?;
    let launch = args
        .launch
        .clone()
        .or_else(|| std::env::var_os(LAUNCH_FILE_ENV).map(PathBuf::from));
    if let Some(path) = launch {
        let text = std::fs::read_to_string(&path)
            .with_context(|| format!("reading launch file {}", path.display()))?;
        writer.write_metadata(
            "diver.launch",
            BTreeMap::from([
                ("path".into(), path.display().to_string()),
                ("toml".into(), text),
            ]),
        )?;
    }
    if !args.meta.is_empty() {
        let mut m = BTreeMap::new();
        for kv in &args.meta {
            let (k, v) = kv
                .split_once('=')
                .with_context(|| format!("--meta '{kv}' is not KEY=VALUE"))?;
            m.insert(k.to_string(), v.to_string());
        }
        writer.write_metadata("diver.user", m)?;
    }
    Ok(())
}

/// Runs the recorder until SIGINT/SIGTERM (or `--duration`), then finishes the file.
pub fn run(args: RecorderArgs) -> anyhow::Result<()> {
    let report = record(&args)?;
    tracing::info!(
        path = %report.path,
        seconds = format!("{:.1}", report.seconds),
        messages = report.stats.exact_messages(),
        foxglove = report.stats.foxglove,
        file_mib = format!("{:.2}", report.stats.file_bytes as f64 / 1048576.0),
        msgs_per_s = format!("{:.0}", report.messages_per_s),
        mb_per_s = format!("{:.2}", report.frame_mb_per_s),
        drops = report.drops(),
        "recording finished"
    );
    println!("{}", serde_json::to_string(&report)?);
    Ok(())
}

/// The recording loop; returns its report (used by `run` and by tests).
pub fn record(args: &RecorderArgs) -> anyhow::Result<RecordReport> {
    let filter = TopicFilter::new(&args.topics, &args.exclude)?;
    let path = output_path(args);
    let bus = Bus::new(&args.node)?;
    let mut subs: Vec<Subscriber> = Vec::new();
    for spec in topics::pipeline().filter(|t| filter.accepts(t.name)) {
        subs.push(bus.subscriber(spec)?);
    }
    anyhow::ensure!(!subs.is_empty(), "no bus topic matches --topics/--exclude");
    let names: Vec<&str> = subs.iter().map(|s| s.spec().name).collect();
    let opts = WriterOptions {
        flush_interval: Duration::from_millis(args.flush_ms.max(1)),
        foxglove: !args.no_foxglove,
        zstd_level: args.zstd_level,
        ..Default::default()
    };
    let mut writer = SessionWriter::create(&path, opts.clone())?;
    session_metadata(&mut writer, args, &names)?;
    writer.flush()?;
    bus.ready()?;
    tracing::info!(path = %path.display(), topics = ?names, "recording");
    let started = Instant::now();
    let deadline = args
        .duration
        .map(|s| started + Duration::from_secs_f64(s.max(0.0)));
    let wait = opts.flush_interval.min(Duration::from_millis(200));
    let mut last_status = Instant::now();
    loop {
        if deadline.is_some_and(|d| Instant::now() >= d) {
            break;
        }
        let refs: Vec<&Subscriber> = subs.iter().collect();
        match bus.wait_any(&refs, wait) {
            Ok(_) => {}
            Err(BusError::TerminationRequested) => break,
            Err(e) => return Err(e.into()),
        }
        match drain(&mut subs, &mut writer) {
            Ok(()) => {}
            Err(DrainError::Stop) => break,
            Err(DrainError::Other(e)) => return Err(e),
        }
        writer.tick(now_ns())?;
        if last_status.elapsed() >= STATUS_EVERY {
            last_status = Instant::now();
            let st = writer.stats();
            let secs = started.elapsed().as_secs_f64();
            tracing::info!(
                messages = st.exact_messages(),
                msgs_per_s = format!("{:.0}", st.exact_messages() as f64 / secs),
                mb_per_s = format!("{:.2}", st.frame_bytes as f64 / 1e6 / secs),
                file_mib = format!("{:.1}", st.file_bytes as f64 / 1048576.0),
                gaps = subs.iter().map(|s| s.stats().gaps).sum::<u64>(),
                "recording"
            );
        }
    }
    // Whatever is already queued belongs to the session too.
    match drain(&mut subs, &mut writer) {
        Ok(()) | Err(DrainError::Stop) => {}
        Err(DrainError::Other(e)) => return Err(e),
    }
    let seconds = started.elapsed().as_secs_f64();
    let stats = writer.finish()?;
    let mut gaps = BTreeMap::new();
    let mut rejected = BTreeMap::new();
    for s in &subs {
        let st = s.stats();
        gaps.insert(s.spec().name.to_string(), st.gaps);
        rejected.insert(s.spec().name.to_string(), st.rejected);
    }
    Ok(RecordReport {
        path: path.display().to_string(),
        seconds,
        messages_per_s: stats.exact_messages() as f64 / seconds.max(1e-9),
        frame_mb_per_s: stats.frame_bytes as f64 / 1e6 / seconds.max(1e-9),
        stats,
        gaps,
        rejected,
    })
}

enum DrainError {
    Stop,
    Other(anyhow::Error),
}

/// Writes every sample queued on every subscriber.
fn drain(subs: &mut [Subscriber], writer: &mut SessionWriter) -> Result<(), DrainError> {
    for sub in subs.iter_mut() {
        let spec = topics::by_name(sub.spec().name).map_err(|e| DrainError::Other(e.into()))?;
        loop {
            match sub.try_recv() {
                Ok(Some(frame)) => writer
                    .write_frame(spec, &frame.view(), now_ns())
                    .map_err(|e| DrainError::Other(e.into()))?,
                Ok(None) => break,
                Err(e) if e.is_frame_error() => {
                    tracing::warn!(topic = spec.name, error = %e, "rejected sample not recorded");
                }
                Err(BusError::TerminationRequested) => return Err(DrainError::Stop),
                Err(e) => return Err(DrainError::Other(e.into())),
            }
        }
    }
    Ok(())
}
