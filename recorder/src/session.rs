//! Recorded frames out of a session (a folder of files read in order, or one file): resolves
//! channels to bus topics and turns exact messages back into frames, passing attachments and
//! metadata along in file order.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use diver_bus::{OwnedFrame, TopicSpec, topics};

use crate::error::{RecorderError, Result};
use crate::files;
use crate::layout;
use crate::reader::{Damage, Ending, Item, McapFileReader};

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

/// How one file of a session was read.
#[derive(Debug, Clone)]
pub struct FileRead {
    pub path: PathBuf,
    /// How it ended (`None` when it could not be opened, see `error`).
    pub ending: Option<Ending>,
    /// Damage skipped inside it.
    pub damage: Vec<Damage>,
    /// Why it was not read at all (a folder's file that is empty or not MCAP).
    pub error: Option<String>,
}

impl FileRead {
    /// What a reader should warn about for this file, if anything.
    pub fn warnings(&self) -> Vec<String> {
        let name = self.path.display();
        let mut out: Vec<String> = self
            .damage
            .iter()
            .map(|d| format!("{name}: {}", d.describe()))
            .collect();
        if let Some(Ending::Truncated { at, why }) = &self.ending {
            out.push(format!(
                "{name}: unfinished file: {why}; read up to byte {at}"
            ));
        }
        if let Some(e) = &self.error {
            out.push(format!("{name}: not read: {e}"));
        }
        out
    }
}

/// The items of a session's files in order (a session folder, or one file), each with the
/// index of its file. In a folder, a file that cannot be opened (empty, not MCAP) is skipped
/// with a warning; a single file that cannot be opened is an error.
pub struct SessionItems {
    files: Vec<PathBuf>,
    folder: bool,
    next: usize,
    current: Option<McapFileReader>,
    read: Vec<FileRead>,
}

impl SessionItems {
    pub fn open(path: &Path) -> Result<SessionItems> {
        let files = files::inputs(path)?;
        let folder = path.is_dir();
        let mut s = SessionItems {
            files,
            folder,
            next: 0,
            current: None,
            read: Vec::new(),
        };
        if !folder {
            // Open errors of a single file surface here, as they always did.
            s.current = Some(McapFileReader::open(&s.files[0])?);
            s.next = 1;
        }
        Ok(s)
    }

    /// The session's files, in order.
    pub fn files(&self) -> &[PathBuf] {
        &self.files
    }

    /// How each file already finished was read.
    pub fn read(&self) -> &[FileRead] {
        &self.read
    }

    /// Index (into [`Self::files`]) of the file being read.
    fn current_index(&self) -> usize {
        self.next.saturating_sub(1)
    }

    fn finish_current(&mut self) {
        if let Some(r) = self.current.take() {
            self.read.push(FileRead {
                path: r.path().to_path_buf(),
                ending: r.ending().cloned(),
                damage: r.damage().to_vec(),
                error: None,
            });
        }
    }
}

impl Iterator for SessionItems {
    type Item = Result<(usize, Item)>;

    fn next(&mut self) -> Option<Result<(usize, Item)>> {
        loop {
            if let Some(r) = self.current.as_mut() {
                match r.next() {
                    Some(Ok(item)) => return Some(Ok((self.current_index(), item))),
                    Some(Err(e)) => {
                        self.current = None;
                        return Some(Err(e));
                    }
                    None => self.finish_current(),
                }
            }
            let path = self.files.get(self.next)?.clone();
            self.next += 1;
            match McapFileReader::open(&path) {
                Ok(r) => self.current = Some(r),
                Err(e) if self.folder => {
                    tracing::warn!(file = %path.display(), error = %e, "session file skipped");
                    self.read.push(FileRead {
                        path,
                        ending: None,
                        damage: Vec::new(),
                        error: Some(e.to_string()),
                    });
                }
                Err(e) => return Some(Err(e)),
            }
        }
    }
}

/// Iterates the frames of a session (a folder's files in order, or one file; exact channels
/// only, Foxglove channels are skipped).
pub struct Frames {
    items: SessionItems,
    /// File whose channels `channels` holds (channel ids are per file).
    file: usize,
    /// Exact channel id → bus topic. Channels of topics unknown to this build are skipped.
    channels: HashMap<u16, &'static TopicSpec>,
}

impl Frames {
    pub fn open(path: &Path) -> Result<Frames> {
        Ok(Frames {
            items: SessionItems::open(path)?,
            file: 0,
            channels: HashMap::new(),
        })
    }

    /// How the last file read ended (after the iterator is exhausted).
    pub fn ending(&self) -> Option<&Ending> {
        self.items.read().last().and_then(|r| r.ending.as_ref())
    }

    /// How each file was read (complete after the iterator is exhausted).
    pub fn read(&self) -> &[FileRead] {
        self.items.read()
    }
}

impl Iterator for Frames {
    type Item = Result<Recorded>;

    fn next(&mut self) -> Option<Result<Recorded>> {
        loop {
            let (file, item) = match self.items.next()? {
                Ok(x) => x,
                Err(e) => return Some(Err(e)),
            };
            if file != self.file {
                self.file = file;
                self.channels.clear();
            }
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
