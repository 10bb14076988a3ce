//! `diver recover IN OUT`: rebuilds an indexed, finished file from an unfinished (writer
//! killed) or damaged one, keeping schema and channel ids, messages, metadata and attachments
//! as they were. Damaged chunks are skipped and reported; everything intact is kept.
//!
//! It reads the input twice: first for every schema and channel (a channel record can sit in
//! a damaged chunk while the summary of a finished file still repeats it), then to copy.

use std::collections::HashMap;
use std::fs::{File, OpenOptions};
use std::io::BufWriter;
use std::path::{Path, PathBuf};

use mcap::records::{MessageHeader, Metadata};
use mcap::{Attachment, WriteOptions};

use crate::damage::Damage;
use crate::error::{RecorderError, Result};
use crate::reader::{Ending, Item, McapFileReader};

/// What recovery found and wrote.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct RecoverReport {
    pub messages: u64,
    pub channels: u64,
    pub attachments: u64,
    pub metadata: u64,
    /// The input was already complete.
    pub input_complete: bool,
    /// Where and why the input stopped.
    pub input_warning: Option<String>,
    /// Damaged stretches of the input that were skipped.
    pub damage: Vec<Damage>,
    /// Messages whose channel record was lost to damage (not copied).
    pub orphaned: u64,
    pub output_bytes: u64,
}

impl RecoverReport {
    /// Messages known lost to damage (the damage whose count is unknown is not in it).
    pub fn lost_messages(&self) -> u64 {
        self.damage.iter().filter_map(|d| d.messages).sum::<u64>() + self.orphaned
    }
}

type Schemas = HashMap<u16, (String, String, Vec<u8>)>;
type Channels = HashMap<
    u16,
    (
        u16,
        String,
        String,
        std::collections::BTreeMap<String, String>,
    ),
>;

/// Every schema and channel record of the file, wherever it is.
fn catalogue(input: &Path) -> Result<(Schemas, Channels)> {
    let mut schemas = Schemas::new();
    let mut channels = Channels::new();
    for item in McapFileReader::open(input)?.quiet() {
        match item? {
            Item::Schema {
                id,
                name,
                encoding,
                data,
            } => {
                schemas.entry(id).or_insert((name, encoding, data));
            }
            Item::Channel {
                id,
                schema_id,
                topic,
                message_encoding,
                metadata,
            } => {
                channels
                    .entry(id)
                    .or_insert((schema_id, topic, message_encoding, metadata));
            }
            _ => {}
        }
    }
    Ok((schemas, channels))
}

/// Copies every readable record of `input` into a new, finished `output` (which must not
/// exist: recovering never overwrites a file).
pub fn recover(input: &Path, output: &Path) -> Result<RecoverReport> {
    let file = OpenOptions::new()
        .write(true)
        .create_new(true)
        .open(output)
        .map_err(|e| RecorderError::io("create", output, e))?;
    let res = copy(input, output, file);
    if res.is_err() {
        // Half a recovered file is worse than none: it would pass for a finished one.
        let _ = std::fs::remove_file(output);
    }
    res
}

fn copy(input: &Path, output: &Path, file: File) -> Result<RecoverReport> {
    let (schemas, channel_records) = catalogue(input)?;
    let mut reader = McapFileReader::open(input)?;
    let mut w = WriteOptions::new()
        .profile("diver")
        .library(concat!(
            "diver-recorder ",
            env!("CARGO_PKG_VERSION"),
            " (recover)"
        ))
        .compression_threads(1)
        .create(BufWriter::with_capacity(1 << 20, file))
        .map_err(RecorderError::write("header"))?;
    let mut report = RecoverReport::default();
    let mut written_schemas: HashMap<u16, u16> = HashMap::new();
    let mut channels: HashMap<u16, u16> = HashMap::new();
    // Writes channel `id` (and its schema) on first use; `None` when its record was lost.
    let mut channel = |w: &mut mcap::Writer<BufWriter<File>>,
                       report: &mut RecoverReport,
                       id: u16|
     -> Result<Option<u16>> {
        if let Some(c) = channels.get(&id) {
            return Ok(Some(*c));
        }
        let Some((schema_id, topic, encoding, metadata)) = channel_records.get(&id) else {
            return Ok(None);
        };
        let out_schema = match (written_schemas.get(schema_id), schemas.get(schema_id)) {
            (Some(s), _) => *s,
            (None, Some((name, enc, data))) if *schema_id != 0 => {
                let s = w
                    .add_schema_with_id(*schema_id, name, enc, data)
                    .map_err(RecorderError::write("schema"))?;
                written_schemas.insert(*schema_id, s);
                s
            }
            _ => 0,
        };
        let c = w
            .add_channel_with_id(id, out_schema, topic, encoding, metadata)
            .map_err(RecorderError::write("channel"))?;
        channels.insert(id, c);
        report.channels += 1;
        Ok(Some(c))
    };
    for item in reader.by_ref() {
        match item? {
            Item::Channel { id, .. } => {
                channel(&mut w, &mut report, id)?;
            }
            Item::Message {
                channel_id,
                sequence,
                log_time,
                publish_time,
                data,
            } => {
                let Some(id) = channel(&mut w, &mut report, channel_id)? else {
                    report.orphaned += 1;
                    continue;
                };
                w.write_to_known_channel(
                    &MessageHeader {
                        channel_id: id,
                        sequence,
                        log_time,
                        publish_time,
                    },
                    &data,
                )
                .map_err(RecorderError::write("message"))?;
                report.messages += 1;
            }
            Item::Attachment {
                log_time,
                create_time,
                name,
                media_type,
                data,
            } => {
                w.attach(&Attachment {
                    log_time,
                    create_time,
                    name,
                    media_type,
                    data: data.into(),
                })
                .map_err(RecorderError::write("attachment"))?;
                report.attachments += 1;
            }
            Item::Metadata { name, fields } => {
                w.write_metadata(&Metadata {
                    name,
                    metadata: fields,
                })
                .map_err(RecorderError::write("metadata"))?;
                report.metadata += 1;
            }
            Item::Schema { .. } | Item::Header { .. } | Item::Chunk { .. } => {}
        }
    }
    match reader.ending() {
        Some(Ending::Complete) => report.input_complete = true,
        Some(Ending::Truncated { at, why }) => {
            report.input_warning = Some(format!("{why}; recovered everything before byte {at}"))
        }
        None => {}
    }
    report.damage = reader.damage().to_vec();
    if report.orphaned > 0 {
        tracing::warn!(
            file = %input.display(),
            messages = report.orphaned,
            "messages whose channel record was lost to damage were not recovered"
        );
    }
    w.finish().map_err(RecorderError::write("finish"))?;
    let inner = w.into_inner();
    let file = inner
        .into_inner()
        .map_err(|e| RecorderError::io("flush", output, e.into_error()))?;
    file.sync_all()
        .map_err(|e| RecorderError::io("sync", output, e))?;
    report.output_bytes = std::fs::metadata(output).map(|m| m.len()).unwrap_or(0);
    Ok(report)
}

/// The temporary file an in-place recovery writes beside `path`.
pub fn recovering_path(path: &Path) -> PathBuf {
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    path.with_file_name(format!(".{name}.recovering"))
}

/// Makes an unfinished file whole where it lies: recovers it into a temporary file beside it,
/// then renames that over it. If recovery fails, the original stays as it was (and the
/// temporary file is removed).
pub fn recover_in_place(path: &Path) -> Result<RecoverReport> {
    let tmp = recovering_path(path);
    // A leftover of an earlier attempt that died half way is not a recording.
    match std::fs::remove_file(&tmp) {
        Ok(()) => {}
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
        Err(e) => return Err(RecorderError::io("remove", &tmp, e)),
    }
    let report = recover(path, &tmp)?;
    if let Err(e) = std::fs::rename(&tmp, path) {
        let _ = std::fs::remove_file(&tmp);
        return Err(RecorderError::io("rename recovered file over", path, e));
    }
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty())
        && let Ok(d) = File::open(dir)
    {
        // The rename itself survives a crash only once the folder is synced.
        let _ = d.sync_all();
    }
    Ok(report)
}
