//! `diver info FILE`: what a session file holds (like `mcap info`), read linearly and
//! tolerantly, so it also describes a file whose writer was killed.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::Path;

use crate::error::Result;
use crate::files;
use crate::reader::{Damage, Ending, Item, McapFileReader};

/// One channel's summary.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct ChannelInfo {
    pub id: u16,
    pub topic: String,
    pub message_encoding: String,
    pub schema_name: String,
    pub schema_encoding: String,
    pub messages: u64,
    pub bytes: u64,
    pub first_log_time: Option<u64>,
    pub last_log_time: Option<u64>,
}

/// One attachment's summary (its bytes stay in the file).
#[derive(Debug, Clone, serde::Serialize)]
pub struct AttachmentInfo {
    pub name: String,
    pub media_type: String,
    pub log_time: u64,
    pub bytes: u64,
}

/// Everything `diver info` reports.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct Info {
    pub path: String,
    pub file_bytes: u64,
    pub profile: String,
    pub library: String,
    pub complete: bool,
    /// Why reading stopped early (unfinished file).
    pub warning: Option<String>,
    /// Damaged stretches that were skipped (the rest was read).
    pub damage: Vec<Damage>,
    pub messages: u64,
    pub start_ns: Option<u64>,
    pub end_ns: Option<u64>,
    pub chunks: u64,
    pub compression: BTreeMap<String, (u64, u64)>,
    pub channels: Vec<ChannelInfo>,
    pub metadata: Vec<(String, BTreeMap<String, String>)>,
    pub attachments: Vec<AttachmentInfo>,
}

impl Info {
    pub fn duration_s(&self) -> f64 {
        match (self.start_ns, self.end_ns) {
            (Some(a), Some(b)) => (b.saturating_sub(a)) as f64 * 1e-9,
            _ => 0.0,
        }
    }

    pub fn channel(&self, topic: &str) -> Option<&ChannelInfo> {
        self.channels.iter().find(|c| c.topic == topic)
    }
}

/// Scans a file. Damage is skipped and listed in [`Info::damage`]; an unfinished file is read
/// up to its last complete record; only a file that is not MCAP at all (or unreadable) is an
/// error.
pub fn info(path: &Path) -> Result<Info> {
    let mut reader = McapFileReader::open(path)?;
    let mut out = Info {
        path: path.display().to_string(),
        file_bytes: std::fs::metadata(path).map(|m| m.len()).unwrap_or(0),
        ..Default::default()
    };
    let mut schemas: BTreeMap<u16, (String, String)> = BTreeMap::new();
    let mut channels: BTreeMap<u16, ChannelInfo> = BTreeMap::new();
    for item in reader.by_ref() {
        match item? {
            Item::Header { profile, library } => {
                out.profile = profile;
                out.library = library;
            }
            Item::Schema {
                id, name, encoding, ..
            } => {
                schemas.insert(id, (name, encoding));
            }
            Item::Channel {
                id,
                schema_id,
                topic,
                message_encoding,
                ..
            } => {
                let (schema_name, schema_encoding) =
                    schemas.get(&schema_id).cloned().unwrap_or_default();
                channels.entry(id).or_insert(ChannelInfo {
                    id,
                    topic,
                    message_encoding,
                    schema_name,
                    schema_encoding,
                    ..Default::default()
                });
            }
            Item::Message {
                channel_id,
                log_time,
                data,
                ..
            } => {
                out.messages += 1;
                out.start_ns = Some(out.start_ns.map_or(log_time, |s| s.min(log_time)));
                out.end_ns = Some(out.end_ns.map_or(log_time, |e| e.max(log_time)));
                let c = channels.entry(channel_id).or_insert_with(|| ChannelInfo {
                    id: channel_id,
                    topic: format!("(unknown channel {channel_id})"),
                    ..Default::default()
                });
                c.messages += 1;
                c.bytes += data.len() as u64;
                c.first_log_time.get_or_insert(log_time);
                c.last_log_time = Some(log_time);
            }
            Item::Attachment {
                name,
                media_type,
                log_time,
                data,
                ..
            } => out.attachments.push(AttachmentInfo {
                name,
                media_type,
                log_time,
                bytes: data.len() as u64,
            }),
            Item::Metadata { name, fields } => out.metadata.push((name, fields)),
            Item::Chunk {
                compression,
                compressed,
                uncompressed,
                ..
            } => {
                out.chunks += 1;
                let e = out.compression.entry(compression).or_insert((0, 0));
                e.0 += compressed;
                e.1 += uncompressed;
            }
        }
    }
    match reader.ending() {
        Some(Ending::Complete) => out.complete = true,
        Some(Ending::Truncated { at, why }) => {
            out.warning = Some(format!("unfinished file: {why}; read up to byte {at}"));
        }
        None => {}
    }
    out.damage = reader.damage().to_vec();
    out.channels = channels.into_values().collect();
    Ok(out)
}

/// One topic's totals over a session's files.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct TopicTotal {
    pub messages: u64,
    pub bytes: u64,
}

/// What `diver info` reports for a session folder: each file, and the totals.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct SessionInfo {
    pub path: String,
    pub files: Vec<Info>,
    /// Files of the folder that could not be read at all, with why.
    pub unreadable: Vec<(String, String)>,
    pub file_bytes: u64,
    pub messages: u64,
    pub start_ns: Option<u64>,
    pub end_ns: Option<u64>,
    /// Per topic over all files.
    pub topics: BTreeMap<String, TopicTotal>,
    /// Files that are not complete (no footer).
    pub unfinished: u64,
    /// Damaged stretches over all files.
    pub damaged: u64,
}

impl SessionInfo {
    pub fn duration_s(&self) -> f64 {
        match (self.start_ns, self.end_ns) {
            (Some(a), Some(b)) => (b.saturating_sub(a)) as f64 * 1e-9,
            _ => 0.0,
        }
    }
}

/// Scans every file of a session folder in order.
pub fn info_session(dir: &Path) -> Result<SessionInfo> {
    let mut out = SessionInfo {
        path: dir.display().to_string(),
        ..Default::default()
    };
    for file in files::inputs(dir)? {
        let i = match info(&file) {
            Ok(i) => i,
            Err(e) => {
                out.unreadable
                    .push((file.display().to_string(), e.to_string()));
                continue;
            }
        };
        out.file_bytes += i.file_bytes;
        out.messages += i.messages;
        out.start_ns = match (out.start_ns, i.start_ns) {
            (Some(a), Some(b)) => Some(a.min(b)),
            (a, b) => a.or(b),
        };
        out.end_ns = match (out.end_ns, i.end_ns) {
            (Some(a), Some(b)) => Some(a.max(b)),
            (a, b) => a.or(b),
        };
        for c in &i.channels {
            let t = out.topics.entry(c.topic.clone()).or_default();
            t.messages += c.messages;
            t.bytes += c.bytes;
        }
        out.unfinished += u64::from(!i.complete);
        out.damaged += i.damage.len() as u64;
        out.files.push(i);
    }
    Ok(out)
}

/// Renders a [`SessionInfo`]: each file as [`render`] does, then the session's totals.
pub fn render_session(info: &SessionInfo) -> String {
    let mut s = String::new();
    for (k, f) in info.files.iter().enumerate() {
        let _ = writeln!(s, "== file {} of {} ==", k + 1, info.files.len());
        s.push_str(&render(f));
        s.push('\n');
    }
    let _ = writeln!(s, "== session {} ==", info.path);
    let _ = writeln!(
        s,
        "files:       {} ({:.2} MiB), {} unfinished, {} damaged stretches",
        info.files.len(),
        mib(info.file_bytes),
        info.unfinished,
        info.damaged
    );
    for (path, why) in &info.unreadable {
        let _ = writeln!(s, "WARNING not read: {path}: {why}");
    }
    let _ = writeln!(s, "messages:    {}", info.messages);
    let _ = writeln!(s, "duration:    {:.3} s", info.duration_s());
    let _ = writeln!(s, "topics:");
    let width = info.topics.keys().map(String::len).max().unwrap_or(0);
    for (topic, t) in &info.topics {
        let _ = writeln!(
            s,
            "  {topic:<width$}  {:>8} msgs {:>9.2} MiB",
            t.messages,
            mib(t.bytes)
        );
    }
    s
}

fn secs(ns: u64) -> String {
    format!("{}.{:09}", ns / 1_000_000_000, ns % 1_000_000_000)
}

fn mib(b: u64) -> f64 {
    b as f64 / (1024.0 * 1024.0)
}

/// Longest metadata value shown in full.
const MAX_VALUE: usize = 120;

/// Renders an [`Info`] like `mcap info`.
pub fn render(info: &Info) -> String {
    let mut s = String::new();
    let _ = writeln!(
        s,
        "file:        {} ({:.2} MiB)",
        info.path,
        mib(info.file_bytes)
    );
    let _ = writeln!(s, "library:     {}", info.library);
    let _ = writeln!(s, "profile:     {}", info.profile);
    let status = match &info.warning {
        None if info.complete => "complete (summary and footer present)".to_string(),
        Some(w) => format!("WARNING {w}"),
        None => "unknown".to_string(),
    };
    let _ = writeln!(s, "status:      {status}");
    for d in &info.damage {
        let _ = writeln!(s, "WARNING {}", d.describe());
    }
    let _ = writeln!(s, "messages:    {}", info.messages);
    let _ = writeln!(s, "duration:    {:.3} s", info.duration_s());
    if let (Some(a), Some(b)) = (info.start_ns, info.end_ns) {
        let _ = writeln!(s, "start:       {} (UNIX s)", secs(a));
        let _ = writeln!(s, "end:         {} (UNIX s)", secs(b));
    }
    let _ = writeln!(s, "chunks:      {}", info.chunks);
    for (name, (c, u)) in &info.compression {
        let ratio = if *u > 0 {
            100.0 * *c as f64 / *u as f64
        } else {
            0.0
        };
        let name = if name.is_empty() { "none" } else { name };
        let _ = writeln!(
            s,
            "compression: {name}: {:.2} MiB / {:.2} MiB ({ratio:.1}%)",
            mib(*c),
            mib(*u)
        );
    }
    let _ = writeln!(s, "channels:");
    let width = info
        .channels
        .iter()
        .map(|c| c.topic.len())
        .max()
        .unwrap_or(0);
    let dur = info.duration_s();
    for c in &info.channels {
        let hz = if dur > 0.0 {
            c.messages as f64 / dur
        } else {
            0.0
        };
        let _ = writeln!(
            s,
            "  ({:>2}) {:<width$}  {:>7} msgs ({:>7.2} Hz) {:>9.2} MiB : {} [{}] / {}",
            c.id,
            c.topic,
            c.messages,
            hz,
            mib(c.bytes),
            c.schema_name,
            c.schema_encoding,
            c.message_encoding,
        );
    }
    let _ = writeln!(s, "metadata:    {}", info.metadata.len());
    for (name, fields) in &info.metadata {
        let _ = writeln!(s, "  {name}:");
        for (k, v) in fields {
            let one_line = v.replace('\n', "\\n");
            let shown = if one_line.chars().count() > MAX_VALUE {
                let cut: String = one_line.chars().take(MAX_VALUE).collect();
                format!("{cut}… ({} bytes)", v.len())
            } else {
                one_line
            };
            let _ = writeln!(s, "    {k}: {shown}");
        }
    }
    let _ = writeln!(s, "attachments: {}", info.attachments.len());
    for a in &info.attachments {
        let _ = writeln!(
            s,
            "  {} [{}] {} bytes at {}",
            a.name,
            a.media_type,
            a.bytes,
            secs(a.log_time)
        );
    }
    s
}
