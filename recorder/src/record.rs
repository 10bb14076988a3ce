//! The recorder process (`diver recorder` in a launch, `diver record` standalone): subscribes
//! losslessly to every bus topic (or a filtered set), one thread asleep in a WaitSet, and writes
//! `<session dir>/session.mcap` until SIGINT/SIGTERM, then finishes the file with its summary.
//!
//! It never writes over a recording: started on a session folder that already has files (a
//! restart after `kill -9`, a second recorder), it writes the next file (`session-001.mcap`,
//! `session-002.mcap`, …, see `crate::files`) while a thread makes the unfinished one whole in
//! place. `--max-file-size`/`--max-duration` start the next file the same way.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use anyhow::Context as _;
use diver_bus::{Bus, BusError, Subscriber, topics};

use crate::error::RecorderError;
use crate::files::{self, Series};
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
    /// Write to this file instead of <session dir>/session.mcap (if it exists: the next of
    /// its series, FILE-001.mcap, …).
    #[arg(long, short = 'o')]
    pub out: Option<PathBuf>,
    /// Start the next file of the session once the current one reaches this many bytes
    /// (checked at each flush, so a file ends up to a chunk larger).
    #[arg(long, value_name = "BYTES")]
    pub max_file_size: Option<u64>,
    /// Start the next file of the session after this many seconds of recording into one.
    #[arg(long, value_name = "SECONDS")]
    pub max_duration: Option<f64>,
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
    /// The first file written.
    pub path: String,
    /// Every file written, in order (more than one after a split).
    pub files: Vec<String>,
    /// Unfinished files of the session found at start and made whole in place.
    pub recovered: Vec<String>,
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

/// The series of files these arguments record into.
pub fn output_series(args: &RecorderArgs) -> Series {
    if let Some(out) = &args.out {
        return Series::of_file(out);
    }
    let dir = args
        .session_dir
        .clone()
        .or_else(|| std::env::var_os(SESSION_DIR_ENV).map(PathBuf::from))
        .unwrap_or_else(|| PathBuf::from(format!("sessions/{}", now_ns() / 1_000_000_000)));
    Series::in_dir(&dir)
}

/// The first file these arguments would write if the series were empty.
pub fn output_path(args: &RecorderArgs) -> PathBuf {
    match &args.out {
        Some(out) => out.clone(),
        None => output_series(args).path(0),
    }
}

/// The files of the series that were not finished (a recorder killed before its summary).
fn unfinished(series: &Series) -> anyhow::Result<Vec<PathBuf>> {
    let mut out = Vec::new();
    for (_, path) in series.existing()? {
        if !files::is_finished(&path)? {
            out.push(path);
        }
    }
    Ok(out)
}

/// Makes unfinished files whole in place. A file that cannot be recovered is left as it was,
/// with a warning. Runs in its own thread while the new file records: recovering a large file
/// takes seconds, and a recorder that does not drain its subscribers meanwhile would hold back
/// the lossless topics of a running pipeline.
fn recover_files(paths: Vec<PathBuf>) -> Vec<String> {
    let mut done = Vec::new();
    for path in paths {
        match crate::recover::recover_in_place(&path) {
            Ok(r) => {
                tracing::info!(
                    file = %path.display(),
                    messages = r.messages,
                    damaged = r.damage.len(),
                    "unfinished recording made whole in place"
                );
                done.push(path.display().to_string());
            }
            Err(e) => tracing::warn!(
                file = %path.display(),
                error = %e,
                "could not recover the unfinished recording; it is left as it was (read it with \
                 `diver info`/`diver replay`, or retry `diver recover`)"
            ),
        }
    }
    done
}

/// The recovery thread; joined when the recording ends, also when it ends in an error, so a
/// recovery under way is finished rather than cut off by the exit.
struct Recovery(Option<std::thread::JoinHandle<Vec<String>>>);

impl Recovery {
    /// The files made whole.
    fn join(&mut self) -> Vec<String> {
        match self.0.take().map(std::thread::JoinHandle::join) {
            None => Vec::new(),
            Some(Ok(done)) => done,
            Some(Err(_)) => {
                tracing::warn!(
                    "the recovery thread panicked; the unfinished files are left as they were"
                );
                Vec::new()
            }
        }
    }
}

impl Drop for Recovery {
    fn drop(&mut self) {
        self.join();
    }
}

/// Opens the next free file of the series (create-new: a file that appeared meanwhile, e.g.
/// from a second recorder, is skipped, never truncated).
fn open_next(
    series: &Series,
    from: u32,
    opts: &WriterOptions,
) -> anyhow::Result<(u32, SessionWriter)> {
    let mut index = from.max(series.next_index()?);
    loop {
        let path = series.path(index);
        match SessionWriter::create(&path, opts.clone()) {
            Ok(w) => return Ok((index, w)),
            Err(RecorderError::Io { source, .. })
                if source.kind() == std::io::ErrorKind::AlreadyExists && index < u32::MAX =>
            {
                index += 1;
            }
            Err(e) => return Err(e.into()),
        }
    }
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
    file_index: u32,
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
            ("file_index".into(), file_index.to_string()),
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

/// Why the current file ends before the recording does.
fn split_due(
    args: &RecorderArgs,
    writer: &SessionWriter,
    file_started: Instant,
) -> Option<&'static str> {
    if let Some(max) = args.max_file_size {
        let len = std::fs::metadata(writer.path())
            .map(|m| m.len())
            .unwrap_or(0);
        if len >= max {
            return Some("max-file-size");
        }
    }
    if let Some(max) = args.max_duration
        && file_started.elapsed().as_secs_f64() >= max
    {
        return Some("max-duration");
    }
    None
}

/// Adds one file's statistics to the session's.
fn add_stats(total: &mut WriteStats, s: WriteStats) {
    for (k, v) in s.exact {
        *total.exact.entry(k).or_insert(0) += v;
    }
    total.foxglove += s.foxglove;
    total.frame_bytes += s.frame_bytes;
    total.attachments += s.attachments;
    total.metadata += s.metadata;
    total.flushes += s.flushes;
    total.file_bytes += s.file_bytes;
}

/// The recording loop; returns its report (used by `run` and by tests).
pub fn record(args: &RecorderArgs) -> anyhow::Result<RecordReport> {
    // A file size limit (RLIMIT_FSIZE) kills a process with SIGXFSZ by default, silently and
    // mid-chunk; ignored, the write fails with EFBIG and the recorder says what was lost.
    // SAFETY: installs SIG_IGN for one signal; no handler code runs.
    unsafe {
        libc::signal(libc::SIGXFSZ, libc::SIG_IGN);
    }
    let filter = TopicFilter::new(&args.topics, &args.exclude)?;
    anyhow::ensure!(args.max_file_size != Some(0), "--max-file-size must be > 0");
    anyhow::ensure!(
        args.max_duration.is_none_or(|d| d.is_finite() && d > 0.0),
        "--max-duration must be a number of seconds > 0"
    );
    let series = output_series(args);
    let bus = Bus::new(&args.node)?;
    let mut subs: Vec<Subscriber> = Vec::new();
    for spec in topics::pipeline().filter(|t| filter.accepts(t.name)) {
        subs.push(bus.subscriber(spec)?);
    }
    anyhow::ensure!(!subs.is_empty(), "no bus topic matches --topics/--exclude");
    let names: Vec<&str> = subs.iter().map(|s| s.spec().name).collect();
    let mut opts = WriterOptions {
        flush_interval: Duration::from_millis(args.flush_ms.max(1)),
        foxglove: !args.no_foxglove,
        zstd_level: args.zstd_level,
        ..Default::default()
    };
    if let Some(max) = args.max_file_size {
        // Chunks well below the limit, so a file ends close to it.
        opts.chunk_size = opts.chunk_size.min((max / 4).max(64 << 10));
    }
    let to_recover = unfinished(&series)?;
    // The next file's index is taken before recovery renames anything: the unfinished files
    // keep their names, so it cannot collide.
    let (mut index, mut writer) = open_next(&series, 0, &opts)?;
    let mut files = vec![writer.path().display().to_string()];
    session_metadata(&mut writer, args, &names, index)?;
    writer.flush().map_err(|e| writer.explain(e))?;
    let mut recovery = Recovery(if to_recover.is_empty() {
        None
    } else {
        Some(
            std::thread::Builder::new()
                .name("recover".into())
                .spawn(move || recover_files(to_recover))
                .context("starting the recovery thread")?,
        )
    });
    bus.ready()?;
    tracing::info!(path = %writer.path().display(), topics = ?names, "recording");
    let started = Instant::now();
    let mut file_started = started;
    let mut total = WriteStats::default();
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
            Err(DrainError::Write(e)) => return Err(writer.explain(e).into()),
            Err(DrainError::Other(e)) => return Err(e),
        }
        writer.tick(now_ns()).map_err(|e| writer.explain(e))?;
        if let Some(why) = split_due(args, &writer, file_started) {
            let carry = writer.carry();
            let (next, new) = open_next(&series, index + 1, &opts)?;
            let done = std::mem::replace(&mut writer, new);
            let done_path = done.path().display().to_string();
            add_stats(&mut total, done.finish()?);
            session_metadata(&mut writer, args, &names, next)?;
            writer
                .resume(carry, now_ns())
                .map_err(|e| writer.explain(e))?;
            writer.flush().map_err(|e| writer.explain(e))?;
            tracing::info!(finished = %done_path, next = %writer.path().display(), reason = why, "next file of the session");
            index = next;
            file_started = Instant::now();
            files.push(writer.path().display().to_string());
        }
        if last_status.elapsed() >= STATUS_EVERY {
            last_status = Instant::now();
            let st = writer.stats();
            let secs = started.elapsed().as_secs_f64();
            tracing::info!(
                messages = st.exact_messages() + total.exact_messages(),
                msgs_per_s = format!(
                    "{:.0}",
                    (st.exact_messages() + total.exact_messages()) as f64 / secs
                ),
                mb_per_s = format!(
                    "{:.2}",
                    (st.frame_bytes + total.frame_bytes) as f64 / 1e6 / secs
                ),
                file_mib = format!("{:.1}", st.file_bytes as f64 / 1048576.0),
                gaps = subs.iter().map(|s| s.stats().gaps).sum::<u64>(),
                "recording"
            );
        }
    }
    // Whatever is already queued belongs to the session too.
    match drain(&mut subs, &mut writer) {
        Ok(()) | Err(DrainError::Stop) => {}
        Err(DrainError::Write(e)) => return Err(writer.explain(e).into()),
        Err(DrainError::Other(e)) => return Err(e),
    }
    let seconds = started.elapsed().as_secs_f64();
    let flushed = writer.flushed();
    let path = writer.path().to_path_buf();
    add_stats(
        &mut total,
        writer.finish().map_err(|e| {
            // `finish` consumed the writer; name the same facts `explain` would.
            RecorderError::WriteFailed {
                path: path.display().to_string(),
                cause: e.to_string(),
                flushed_bytes: flushed.bytes,
                flushed_messages: flushed.messages,
                lost_messages: 0,
                since_s: flushed.at.elapsed().as_secs_f64(),
                source: Box::new(e),
            }
        })?,
    );
    let stats = total;
    let recovered = recovery.join();
    let mut gaps = BTreeMap::new();
    let mut rejected = BTreeMap::new();
    for s in &subs {
        let st = s.stats();
        gaps.insert(s.spec().name.to_string(), st.gaps);
        rejected.insert(s.spec().name.to_string(), st.rejected);
    }
    Ok(RecordReport {
        path: files[0].clone(),
        files,
        recovered,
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
    /// Writing failed: the caller explains it with the writer's state.
    Write(RecorderError),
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
                    .map_err(DrainError::Write)?,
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
