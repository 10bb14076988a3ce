//! Recorded frames out of a session file: resolves channels to bus topics and turns exact
//! messages back into frames, passing attachments and metadata along in file order.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use diver_bus::{OwnedFrame, TopicSpec, topics};

use crate::error::{RecorderError, Result};
use crate::layout;
use crate::reader::{Ending, Item, McapFileReader};

/// One exact-channel message, parsed back into a frame.
#[derive(Debug, Clone)]
pub struct RecordedFrame {
    /// The bus topic (from the channel's metadata), if this build knows it.
    pub spec: &'static TopicSpec,
    pub log_time: u64,
    pub frame: OwnedFrame,
}

/// What [`Frames`] yields.
#[derive(Debug, Clone)]
pub enum Recorded {
    Frame(Box<RecordedFrame>),
    Attachment {
        name: String,
        log_time: u64,
        data: Vec<u8>,
    },
    Metadata {
        name: String,
        fields: BTreeMap<String, String>,
    },
}

/// Iterates the frames of a session file (exact channels only; Foxglove channels are skipped).
pub struct Frames {
    reader: McapFileReader,
    /// Exact channel id → bus topic. Channels of topics unknown to this build are skipped.
    channels: HashMap<u16, &'static TopicSpec>,
}

impl Frames {
    pub fn open(path: &Path) -> Result<Frames> {
        Ok(Frames {
            reader: McapFileReader::open(path)?,
            channels: HashMap::new(),
        })
    }

    /// How the file ended (after the iterator is exhausted).
    pub fn ending(&self) -> Option<&Ending> {
        self.reader.ending()
    }
}

impl Iterator for Frames {
    type Item = Result<Recorded>;

    fn next(&mut self) -> Option<Result<Recorded>> {
        loop {
            let item = match self.reader.next()? {
                Ok(item) => item,
                Err(e) => return Some(Err(e)),
            };
            match item {
                Item::Channel {
                    id,
                    message_encoding,
                    metadata,
                    topic,
                    ..
                } if message_encoding == layout::FRAME_ENCODING => {
                    let name = metadata.get(layout::META_BUS_TOPIC).unwrap_or(&topic);
                    match topics::by_name(name) {
                        Ok(spec) => {
                            self.channels.insert(id, spec);
                        }
                        Err(_) => {
                            tracing::warn!(topic = %name, "recorded topic unknown to this build; skipped")
                        }
                    }
                }
                Item::Message {
                    channel_id,
                    log_time,
                    data,
                    ..
                } => {
                    let Some(spec) = self.channels.get(&channel_id).copied() else {
                        continue;
                    };
                    let frame = layout::split_message(&data)
                        .ok_or_else(|| {
                            diver_bus::BusError::InvalidFrame(format!(
                                "message of {} bytes is shorter than a header",
                                data.len()
                            ))
                        })
                        .and_then(|(h, p)| OwnedFrame::from_bytes(h, p));
                    return Some(match frame {
                        Ok(frame) => Ok(Recorded::Frame(Box::new(RecordedFrame {
                            spec,
                            log_time,
                            frame,
                        }))),
                        Err(source) => Err(RecorderError::BadFrame {
                            topic: spec.name.to_string(),
                            log_time,
                            source,
                        }),
                    });
                }
                Item::Attachment {
                    name,
                    log_time,
                    data,
                    ..
                } => {
                    return Some(Ok(Recorded::Attachment {
                        name,
                        log_time,
                        data,
                    }));
                }
                Item::Metadata { name, fields } => {
                    return Some(Ok(Recorded::Metadata { name, fields }));
                }
                _ => {}
            }
        }
    }
}
