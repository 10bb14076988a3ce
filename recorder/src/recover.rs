//! `diver recover IN OUT`: rebuilds an indexed, finished file from an unfinished one (writer
//! killed), keeping schema and channel ids, messages, metadata and attachments as they were.

use std::collections::HashMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::Path;

use mcap::records::{MessageHeader, Metadata};
use mcap::{Attachment, WriteOptions};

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
    pub output_bytes: u64,
}

/// Copies every readable record of `input` into a new, finished `output`.
pub fn recover(input: &Path, output: &Path) -> Result<RecoverReport> {
    let mut reader = McapFileReader::open(input)?;
    let file = File::create(output).map_err(|e| RecorderError::io("create", output, e))?;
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
    let mut schemas: HashMap<u16, (String, String, Vec<u8>)> = HashMap::new();
    let mut written_schemas: HashMap<u16, u16> = HashMap::new();
    let mut channels: HashMap<u16, u16> = HashMap::new();
    for item in reader.by_ref() {
        match item? {
            Item::Schema {
                id,
                name,
                encoding,
                data,
            } => {
                schemas.insert(id, (name, encoding, data));
            }
            Item::Channel {
                id,
                schema_id,
                topic,
                message_encoding,
                metadata,
            } => {
                if channels.contains_key(&id) {
                    continue;
                }
                let out_schema = match (written_schemas.get(&schema_id), schemas.get(&schema_id)) {
                    (Some(s), _) => *s,
                    (None, Some((name, enc, data))) => {
                        let s = w
                            .add_schema_with_id(schema_id, name, enc, data)
                            .map_err(RecorderError::write("schema"))?;
                        written_schemas.insert(schema_id, s);
                        s
                    }
                    (None, None) => 0,
                };
                let c = w
                    .add_channel_with_id(id, out_schema, &topic, &message_encoding, &metadata)
                    .map_err(RecorderError::write("channel"))?;
                channels.insert(id, c);
                report.channels += 1;
            }
            Item::Message {
                channel_id,
                sequence,
                log_time,
                publish_time,
                data,
            } => {
                let Some(&id) = channels.get(&channel_id) else {
                    return Err(RecorderError::Invalid(format!(
                        "message on channel {channel_id} before its channel record"
                    )));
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
            Item::Header { .. } | Item::Chunk { .. } => {}
        }
    }
    match reader.ending() {
        Some(Ending::Complete) => report.input_complete = true,
        Some(Ending::Truncated { at, why }) => {
            report.input_warning = Some(format!("{why}; recovered everything before byte {at}"))
        }
        None => {}
    }
    w.finish().map_err(RecorderError::write("finish"))?;
    let mut inner = w.into_inner();
    std::io::Write::flush(&mut inner).map_err(|e| RecorderError::io("flush", output, e))?;
    report.output_bytes = std::fs::metadata(output).map(|m| m.len()).unwrap_or(0);
    Ok(report)
}
