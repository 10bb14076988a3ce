//! The session writer: one MCAP file with an exact channel per bus topic (header + payload as
//! received), the Foxglove channels derived from them and metadata records. Weights are stored
//! once, on the exact `weights` channel (replay needs them there); only the first file of a
//! split's continuation repeats the newest version, as an attachment, so that file opens alone.
//! Chunks are closed at least every `flush_interval`, so a `kill -9` loses at most that much.

use std::collections::{BTreeMap, HashMap};
use std::fs::{File, OpenOptions};
use std::io::BufWriter;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use diver_bus::{FrameView, OwnedFrame, TopicSpec, schema, topics};
use mcap::records::{MessageHeader, Metadata};
use mcap::{Attachment, WriteOptions};

use crate::derive::VizDeriver;
use crate::error::{RecorderError, Result};
use crate::layout;
use crate::viz::{self, VizKind, VizMessage};

/// Name of the attachment holding the weights of `version`.
pub fn weights_attachment_name(version: u64) -> String {
    format!("weights/v{version}.safetensors")
}

/// Media type of weights attachments.
pub const SAFETENSORS_MEDIA_TYPE: &str = "application/x-safetensors";
/// Metadata record carrying the session's `config` topic (launch file, seeds, model config).
pub const META_CONFIG: &str = "diver.config";

/// How the writer chunks, compresses and flushes.
#[derive(Debug, Clone)]
pub struct WriterOptions {
    /// Longest time between chunk closes (what survives a `kill -9`).
    pub flush_interval: Duration,
    /// Target uncompressed chunk size; a chunk also closes when it grows past this.
    pub chunk_size: u64,
    /// zstd level (0 = library default).
    pub zstd_level: u32,
    /// Foxglove channels next to the exact ones.
    pub foxglove: bool,
    /// How often the map and the per-world lanes are (re)published for Foxglove's seek.
    pub lanes_period: Duration,
}

impl Default for WriterOptions {
    fn default() -> Self {
        WriterOptions {
            flush_interval: Duration::from_secs(1),
            chunk_size: 8 << 20,
            zstd_level: 0,
            foxglove: true,
            lanes_period: Duration::from_secs(1),
        }
    }
}

/// What a finished (or running) writer has written.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct WriteStats {
    /// Exact-channel messages per bus topic.
    pub exact: BTreeMap<String, u64>,
    /// Foxglove messages in total.
    pub foxglove: u64,
    /// Frame bytes (header + payload) written to exact channels, before compression.
    pub frame_bytes: u64,
    pub attachments: u64,
    pub metadata: u64,
    pub flushes: u64,
    /// Size of the file on disk at the last flush or finish.
    pub file_bytes: u64,
}

impl WriteStats {
    pub fn exact_messages(&self) -> u64 {
        self.exact.values().sum()
    }
}

/// Writes one session file.
pub struct SessionWriter {
    path: PathBuf,
    mcap: mcap::Writer<BufWriter<File>>,
    opts: WriterOptions,
    exact_channels: HashMap<&'static str, u16>,
    viz_schemas: HashMap<VizKind, u16>,
    viz_channels: HashMap<(String, VizKind), u16>,
    sequences: HashMap<u16, u32>,
    buf: Vec<u8>,
    last_flush: Instant,
    last_log_time: u64,
    /// When the Foxglove view's periodic messages (lanes, map) are due.
    viz: VizDeriver,
    /// The newest map frame, for the next file of a split (also without the Foxglove view).
    map: Option<OwnedFrame>,
    /// The newest weights seen (version, safetensors): a split's next file starts with them.
    last_weights: Option<(u64, Vec<u8>)>,
    /// The newest `config` metadata: a split's next file starts with it.
    last_config: Option<BTreeMap<String, String>>,
    /// What was on disk at the last flush.
    flushed: Flushed,
    stats: WriteStats,
}

/// The state of the file at its last flush: what a crash or a failed write leaves readable.
#[derive(Debug, Clone, Copy)]
pub struct Flushed {
    /// File size at the flush.
    pub bytes: u64,
    /// Messages (exact and Foxglove) written before it.
    pub messages: u64,
    pub at: Instant,
}

/// What the next file of a split session starts with, so it stands alone: the map (for the
/// Foxglove view; exact channels carry each frame once per session, so the map frame itself is
/// not repeated), the newest weights attachment (for `--verify`) and the newest config.
#[derive(Debug, Clone, Default)]
pub struct Carry {
    map: Option<OwnedFrame>,
    weights: Option<(u64, Vec<u8>)>,
    config: Option<BTreeMap<String, String>>,
}

impl SessionWriter {
    /// Creates the file and its parent directories. An existing file is an error, never
    /// truncated: a recording is written once (see [`crate::files`] for the next name).
    pub fn create(path: &Path, opts: WriterOptions) -> Result<SessionWriter> {
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).map_err(|e| RecorderError::io("create dir", dir, e))?;
        }
        let file = OpenOptions::new()
            .write(true)
            .create_new(true)
            .open(path)
            .map_err(|e| RecorderError::io("create", path, e))?;
        let mcap = WriteOptions::new()
            .profile("diver")
            .library(concat!("diver-recorder ", env!("CARGO_PKG_VERSION")))
            .chunk_size(Some(opts.chunk_size))
            .compression_level(opts.zstd_level)
            // One zstd worker thread: compression runs beside the receive loop.
            .compression_threads(1)
            .create(BufWriter::with_capacity(1 << 20, file))
            .map_err(RecorderError::write("header"))?;
        let lanes_period = opts.lanes_period;
        Ok(SessionWriter {
            path: path.to_path_buf(),
            mcap,
            opts,
            exact_channels: HashMap::new(),
            viz_schemas: HashMap::new(),
            viz_channels: HashMap::new(),
            sequences: HashMap::new(),
            buf: Vec::new(),
            last_flush: Instant::now(),
            last_log_time: 0,
            viz: VizDeriver::new(lanes_period),
            map: None,
            last_weights: None,
            last_config: None,
            flushed: Flushed {
                bytes: 0,
                messages: 0,
                at: Instant::now(),
            },
            stats: WriteStats::default(),
        })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    pub fn stats(&self) -> &WriteStats {
        &self.stats
    }

    /// The exact channel of a topic, created on first use.
    fn exact_channel(&mut self, spec: &'static TopicSpec) -> Result<u16> {
        if let Some(id) = self.exact_channels.get(spec.name) {
            return Ok(*id);
        }
        let schema = self
            .mcap
            .add_schema(
                &layout::schema_name(spec),
                layout::LAYOUT_ENCODING,
                &layout::layout_schema(spec),
            )
            .map_err(RecorderError::write("schema"))?;
        let id = self
            .mcap
            .add_channel(
                schema,
                spec.name,
                layout::FRAME_ENCODING,
                &layout::channel_metadata(spec),
            )
            .map_err(RecorderError::write("channel"))?;
        self.exact_channels.insert(spec.name, id);
        Ok(id)
    }

    fn viz_channel(&mut self, topic: &str, kind: VizKind) -> Result<u16> {
        if let Some(id) = self.viz_channels.get(&(topic.to_string(), kind)) {
            return Ok(*id);
        }
        let schema = match self.viz_schemas.get(&kind) {
            Some(id) => *id,
            None => {
                let s = viz::schema(kind);
                let id = self
                    .mcap
                    .add_schema(&s.name, &s.encoding, &s.data)
                    .map_err(RecorderError::write("schema"))?;
                self.viz_schemas.insert(kind, id);
                id
            }
        };
        let encoding = viz::encoding(kind);
        let id = self
            .mcap
            .add_channel(schema, topic, encoding, &BTreeMap::new())
            .map_err(RecorderError::write("channel"))?;
        self.viz_channels.insert((topic.to_string(), kind), id);
        Ok(id)
    }

    fn put(
        &mut self,
        channel_id: u16,
        log_time: u64,
        publish_time: u64,
        data: &[u8],
    ) -> Result<()> {
        let seq = self.sequences.entry(channel_id).or_insert(0);
        let header = MessageHeader {
            channel_id,
            sequence: *seq,
            log_time,
            publish_time,
        };
        *seq = seq.wrapping_add(1);
        self.mcap
            .write_to_known_channel(&header, data)
            .map_err(RecorderError::write("message"))
    }

    fn put_viz(&mut self, msg: VizMessage, log_time: u64) -> Result<()> {
        let id = self.viz_channel(&msg.topic, msg.kind)?;
        self.put(id, log_time, log_time, &msg.data)?;
        self.stats.foxglove += 1;
        Ok(())
    }

    /// Records one frame of `spec` received at `log_time_ns` (UNIX ns): the exact message, its
    /// Foxglove messages, and for weights/config frames an attachment/metadata record. Log
    /// times are kept non-decreasing, so file order is log-time order.
    pub fn write_frame(
        &mut self,
        spec: &'static TopicSpec,
        view: &FrameView<'_>,
        log_time_ns: u64,
    ) -> Result<()> {
        let log_time = log_time_ns.max(self.last_log_time);
        self.last_log_time = log_time;
        let id = self.exact_channel(spec)?;
        let mut buf = std::mem::take(&mut self.buf);
        buf.clear();
        buf.extend_from_slice(view.header().as_bytes());
        buf.extend_from_slice(view.payload_bytes());
        let publish_time = u64::try_from(view.header().wall_time_ns).unwrap_or(0);
        let res = self.put(id, log_time, publish_time, &buf);
        self.stats.frame_bytes += buf.len() as u64;
        self.buf = buf;
        res?;
        *self.stats.exact.entry(spec.name.to_string()).or_insert(0) += 1;
        self.derive(spec, view, log_time)?;
        self.tick(log_time)
    }

    /// The Foxglove messages, attachments and metadata a frame implies.
    fn derive(&mut self, spec: &TopicSpec, view: &FrameView<'_>, log_time: u64) -> Result<()> {
        match spec.name {
            n if n == topics::WEIGHTS.name => {
                // The exact channel already holds the bytes; an attachment would store every
                // version twice (510 of 529 MB of a 3-minute session). Keep the newest only in
                // memory, for the next file of a split.
                let version = view.header().weights_version;
                if self
                    .last_weights
                    .as_ref()
                    .is_none_or(|(v, _)| *v != version)
                    && let Ok(bytes) = view.u8(schema::weights::SAFETENSORS.name)
                {
                    self.last_weights = Some((version, bytes.data.to_vec()));
                }
            }
            n if n == topics::CONFIG.name => {
                if let Ok(json) = view.u8(schema::json::JSON.name) {
                    let fields = config_metadata(json.data);
                    self.write_metadata(META_CONFIG, fields.clone())?;
                    self.last_config = Some(fields);
                }
            }
            _ => {}
        }
        if spec.name == topics::MAP.name {
            self.map = Some(view.to_owned());
        }
        if !self.opts.foxglove {
            return Ok(());
        }
        for msg in self.viz.frame(spec, view, log_time) {
            self.put_viz(msg, log_time)?;
        }
        Ok(())
    }

    /// Periodic work at log time `now_ns`: re-publish the map for Foxglove's seek, and close
    /// the chunk when the flush interval has passed. Call it also when no frame arrives.
    pub fn tick(&mut self, now_ns: u64) -> Result<()> {
        let now = now_ns.max(self.last_log_time);
        if self.opts.foxglove {
            let due = self.viz.tick(now);
            if !due.is_empty() {
                self.last_log_time = now;
            }
            for msg in due {
                self.put_viz(msg, now)?;
            }
        }
        if self.last_flush.elapsed() >= self.opts.flush_interval {
            self.flush()?;
        }
        Ok(())
    }

    /// Closes the current chunk and pushes it to the OS: everything so far survives a crash.
    pub fn flush(&mut self) -> Result<()> {
        self.mcap.flush().map_err(RecorderError::write("flush"))?;
        self.last_flush = Instant::now();
        self.stats.flushes += 1;
        self.stats.file_bytes = std::fs::metadata(&self.path).map(|m| m.len()).unwrap_or(0);
        self.flushed = Flushed {
            bytes: self.stats.file_bytes,
            messages: self.messages(),
            at: self.last_flush,
        };
        Ok(())
    }

    /// Messages written so far, exact and Foxglove.
    pub fn messages(&self) -> u64 {
        self.stats.exact_messages() + self.stats.foxglove
    }

    /// What the file held at its last flush.
    pub fn flushed(&self) -> Flushed {
        self.flushed
    }

    /// Turns a failed write into an error that names the file, what stays readable (up to the
    /// last flush) and what was lost; disk full (ENOSPC) and the file size limit (EFBIG) are
    /// named as such.
    pub fn explain(&self, error: RecorderError) -> RecorderError {
        if matches!(error, RecorderError::WriteFailed { .. }) {
            return error;
        }
        // mcap's I/O error does not print its cause: name the OS error here.
        let code = os_error(&error);
        let os = code.map(std::io::Error::from_raw_os_error);
        let cause = match (code, os) {
            (Some(libc::ENOSPC), Some(os)) => format!("the disk is full (ENOSPC: {os}) in {error}"),
            (Some(libc::EFBIG), Some(os)) => {
                format!("the file size limit was reached (EFBIG: {os}) in {error}")
            }
            (_, Some(os)) => format!("{os} in {error}"),
            _ => error.to_string(),
        };
        RecorderError::WriteFailed {
            path: self.path.display().to_string(),
            cause,
            flushed_bytes: self.flushed.bytes,
            flushed_messages: self.flushed.messages,
            lost_messages: self.messages().saturating_sub(self.flushed.messages),
            since_s: self.flushed.at.elapsed().as_secs_f64(),
            source: Box::new(error),
        }
    }

    /// What the next file of a split session needs to stand alone.
    pub fn carry(&self) -> Carry {
        Carry {
            map: self.map.clone(),
            weights: self.last_weights.clone(),
            config: self.last_config.clone(),
        }
    }

    /// Starts this (new) file with what the previous file of the session carried: the map view
    /// at once, the newest weights attachment and config metadata.
    pub fn resume(&mut self, carry: Carry, now_ns: u64) -> Result<()> {
        let now = now_ns.max(self.last_log_time);
        if let Some((version, bytes)) = carry.weights {
            // An attachment, not a second exact message: replaying the folder must publish each
            // version once, while `--verify` of this file alone still finds its weights.
            self.attach(
                &weights_attachment_name(version),
                SAFETENSORS_MEDIA_TYPE,
                &bytes,
                now,
            )?;
            self.last_weights = Some((version, bytes));
        }
        if let Some(fields) = carry.config {
            self.write_metadata(META_CONFIG, fields.clone())?;
            self.last_config = Some(fields);
        }
        if let Some(map) = carry.map {
            let due = self.viz.resume_map(map.clone(), now);
            if self.opts.foxglove {
                for msg in due {
                    self.last_log_time = now;
                    self.put_viz(msg, now)?;
                }
            }
            self.map = Some(map);
        }
        Ok(())
    }

    /// Writes a metadata record (e.g. launch file, git revision, seeds, model config).
    pub fn write_metadata(&mut self, name: &str, fields: BTreeMap<String, String>) -> Result<()> {
        self.mcap
            .write_metadata(&Metadata {
                name: name.to_string(),
                metadata: fields,
            })
            .map_err(RecorderError::write("metadata"))?;
        self.stats.metadata += 1;
        Ok(())
    }

    /// Writes an attachment (e.g. `weights/v3.safetensors`).
    pub fn attach(
        &mut self,
        name: &str,
        media_type: &str,
        data: &[u8],
        log_time: u64,
    ) -> Result<()> {
        self.mcap
            .attach(&Attachment {
                log_time,
                create_time: log_time,
                name: name.to_string(),
                media_type: media_type.to_string(),
                data: std::borrow::Cow::Borrowed(data),
            })
            .map_err(RecorderError::write("attachment"))?;
        self.stats.attachments += 1;
        Ok(())
    }

    /// Writes the summary section (schemas, channels, statistics, indexes) and the footer.
    pub fn finish(mut self) -> Result<WriteStats> {
        self.mcap.finish().map_err(RecorderError::write("finish"))?;
        let mut inner = self.mcap.into_inner();
        std::io::Write::flush(&mut inner).map_err(|e| RecorderError::io("flush", &self.path, e))?;
        let file = inner
            .into_inner()
            .map_err(|e| RecorderError::io("flush", &self.path, e.into_error()))?;
        file.sync_all()
            .map_err(|e| RecorderError::io("sync", &self.path, e))?;
        self.stats.file_bytes = std::fs::metadata(&self.path).map(|m| m.len()).unwrap_or(0);
        Ok(self.stats)
    }
}

/// The OS error code anywhere in an error's chain.
fn os_error(e: &(dyn std::error::Error + 'static)) -> Option<i32> {
    let mut cur: Option<&(dyn std::error::Error + 'static)> = Some(e);
    while let Some(err) = cur {
        if let Some(code) = err
            .downcast_ref::<std::io::Error>()
            .and_then(std::io::Error::raw_os_error)
        {
            return Some(code);
        }
        if let Some(mcap::McapError::Io(io)) = err.downcast_ref::<mcap::McapError>()
            && let Some(code) = io.raw_os_error()
        {
            return Some(code);
        }
        // A write that fails inside a record surfaces as `McapError::Parse(binrw::Error::Io)`
        // ("Record parse failed"), whose source chain ends at the binrw error, not the io one.
        if let Some(binrw::Error::Io(io)) = err.downcast_ref::<binrw::Error>()
            && let Some(code) = io.raw_os_error()
        {
            return Some(code);
        }
        cur = err.source();
    }
    None
}

/// Flattens the `config` topic's JSON object into metadata fields: strings as they are, other
/// values as JSON text (so `seeds`, `model` and `launch` each land in one field).
pub fn config_metadata(json: &[u8]) -> BTreeMap<String, String> {
    match serde_json::from_slice::<serde_json::Value>(json) {
        Ok(serde_json::Value::Object(map)) => map
            .into_iter()
            .map(|(k, v)| match v {
                serde_json::Value::String(s) => (k, s),
                other => (k, other.to_string()),
            })
            .collect(),
        _ => BTreeMap::from([(
            "raw".to_string(),
            String::from_utf8_lossy(json).into_owned(),
        )]),
    }
}
