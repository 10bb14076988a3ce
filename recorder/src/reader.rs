//! A tolerant, streaming MCAP reader that knows where it is in the file.
//!
//! mcap's own readers either need the summary (absent after `kill -9`) or report errors
//! without a byte offset. This walks the top-level records itself, tracking each record's
//! offset, and hands record bodies to `mcap::parse_record` / `mcap::read::ChunkReader` (which
//! also checks chunk CRCs). A file that simply stops (a killed writer: an unfinished chunk, a
//! half-written record, no footer) ends the stream with a warning at the last complete
//! record; bytes that cannot be a record are an error naming their offset.

use std::collections::{BTreeMap, VecDeque};
use std::fs::File;
use std::io::{BufReader, Read};
use std::path::{Path, PathBuf};

use mcap::records::Record;

use crate::error::{RecorderError, Result};

const MAGIC: &[u8; 8] = b"\x89MCAP0\r\n";
const OP_CHUNK: u8 = 0x06;
const OP_DATA_END: u8 = 0x0F;
/// Largest uncompressed chunk accepted (the writer targets 8 MiB; a frame is at most 32 MiB).
const MAX_CHUNK: u64 = 1 << 30;

/// One record of interest, owned.
#[derive(Debug, Clone)]
pub enum Item {
    Schema {
        id: u16,
        name: String,
        encoding: String,
        data: Vec<u8>,
    },
    Channel {
        id: u16,
        schema_id: u16,
        topic: String,
        message_encoding: String,
        metadata: BTreeMap<String, String>,
    },
    Message {
        channel_id: u16,
        sequence: u32,
        log_time: u64,
        publish_time: u64,
        data: Vec<u8>,
    },
    Attachment {
        log_time: u64,
        create_time: u64,
        name: String,
        media_type: String,
        data: Vec<u8>,
    },
    Metadata {
        name: String,
        fields: BTreeMap<String, String>,
    },
    /// The file header.
    Header { profile: String, library: String },
    /// A chunk was opened (for statistics).
    Chunk {
        offset: u64,
        compression: String,
        compressed: u64,
        uncompressed: u64,
    },
}

/// How the file ended.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Ending {
    /// Footer and closing magic present.
    Complete,
    /// The file stops early (writer killed); everything before `at` was read.
    Truncated { at: u64, why: String },
}

/// Streams [`Item`]s out of a file, in file order.
pub struct McapFileReader {
    path: PathBuf,
    source: BufReader<File>,
    file_len: u64,
    offset: u64,
    pending: VecDeque<Item>,
    in_summary: bool,
    ending: Option<Ending>,
    failed: bool,
}

impl McapFileReader {
    pub fn open(path: &Path) -> Result<McapFileReader> {
        let file = File::open(path).map_err(|e| RecorderError::io("open", path, e))?;
        let file_len = file
            .metadata()
            .map_err(|e| RecorderError::io("stat", path, e))?
            .len();
        let mut source = BufReader::with_capacity(1 << 20, file);
        let mut magic = [0u8; 8];
        let got =
            read_up_to(&mut source, &mut magic).map_err(|e| RecorderError::io("read", path, e))?;
        if got < 8 || &magic != MAGIC {
            return Err(RecorderError::NotMcap {
                path: path.display().to_string(),
            });
        }
        Ok(McapFileReader {
            path: path.to_path_buf(),
            source,
            file_len,
            offset: 8,
            pending: VecDeque::new(),
            in_summary: false,
            ending: None,
            failed: false,
        })
    }

    /// How the file ended; `None` until the stream is exhausted.
    pub fn ending(&self) -> Option<&Ending> {
        self.ending.as_ref()
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    fn truncated(&mut self, why: String) {
        tracing::warn!(
            file = %self.path.display(),
            at = self.offset,
            "unfinished MCAP: {why}; read everything up to byte {}",
            self.offset
        );
        self.ending = Some(Ending::Truncated {
            at: self.offset,
            why,
        });
    }

    fn corrupt(&self, offset: u64, why: impl Into<String>) -> RecorderError {
        RecorderError::Corrupt {
            offset,
            why: why.into(),
        }
    }

    /// Reads the next top-level record and queues its items. Returns false at the end.
    fn advance(&mut self) -> Result<bool> {
        let at = self.offset;
        let mut head = [0u8; 9];
        let got = read_up_to(&mut self.source, &mut head)
            .map_err(|e| RecorderError::io("read", &self.path, e))?;
        if got == 0 {
            self.truncated("no footer (the writer did not finish)".into());
            return Ok(false);
        }
        if got < 9 {
            self.truncated(format!("record header cut off at byte {at}"));
            return Ok(false);
        }
        let op = head[0];
        let mut len_bytes = [0u8; 8];
        len_bytes.copy_from_slice(&head[1..]);
        let len = u64::from_le_bytes(len_bytes);
        let known = (0x01..=0x0F).contains(&op) || op >= 0x80;
        if !known {
            return Err(self.corrupt(at, format!("byte 0x{op:02x} is not an MCAP opcode")));
        }
        if op == OP_CHUNK && len == u64::MAX {
            self.truncated(format!("chunk at byte {at} was never closed"));
            return Ok(false);
        }
        let remaining = self.file_len.saturating_sub(at + 9);
        if len > remaining {
            self.truncated(format!(
                "record 0x{op:02x} at byte {at} needs {len} bytes, the file has {remaining} left"
            ));
            return Ok(false);
        }
        let mut body = vec![0u8; len as usize];
        self.source
            .read_exact(&mut body)
            .map_err(|e| RecorderError::io("read", &self.path, e))?;
        self.offset = at + 9 + len;
        let record = mcap::parse_record(op, &body)
            .map_err(|e| self.corrupt(at, format!("record 0x{op:02x}: {e}")))?;
        match record {
            Record::Chunk { header, data } => {
                // The decompressor allocates `uncompressed_size` up front: refuse absurd sizes
                // (a damaged header) before it does.
                if header.uncompressed_size > MAX_CHUNK
                    || (header.compression.is_empty()
                        && header.uncompressed_size != header.compressed_size)
                {
                    return Err(self.corrupt(
                        at,
                        format!(
                            "chunk claims {} uncompressed bytes from {} ({})",
                            header.uncompressed_size, header.compressed_size, header.compression
                        ),
                    ));
                }
                self.pending.push_back(Item::Chunk {
                    offset: at,
                    compression: header.compression.clone(),
                    compressed: header.compressed_size,
                    uncompressed: header.uncompressed_size,
                });
                let raw = decompress_chunk(&header, &data).map_err(|why| self.corrupt(at, why))?;
                parse_chunk_records(&raw, &mut self.pending)
                    .map_err(|why| self.corrupt(at, format!("chunk: {why}")))?;
            }
            Record::Footer(_) => {
                let mut magic = [0u8; 8];
                let got = read_up_to(&mut self.source, &mut magic)
                    .map_err(|e| RecorderError::io("read", &self.path, e))?;
                if got < 8 {
                    self.truncated("closing magic cut off".into());
                } else if &magic != MAGIC {
                    return Err(self.corrupt(self.offset, "bad closing magic"));
                } else {
                    self.ending = Some(Ending::Complete);
                }
                return Ok(false);
            }
            rec => {
                if op == OP_DATA_END {
                    self.in_summary = true;
                } else if !self.in_summary
                    && let Some(item) = to_item(rec)
                {
                    self.pending.push_back(item);
                }
            }
        }
        Ok(true)
    }
}

impl Iterator for McapFileReader {
    type Item = Result<Item>;

    fn next(&mut self) -> Option<Result<Item>> {
        loop {
            if let Some(item) = self.pending.pop_front() {
                return Some(Ok(item));
            }
            if self.ending.is_some() || self.failed {
                return None;
            }
            match self.advance() {
                Ok(_) => {}
                Err(e) => {
                    self.failed = true;
                    return Some(Err(e));
                }
            }
        }
    }
}

fn to_item(rec: Record<'_>) -> Option<Item> {
    Some(match rec {
        Record::Schema { header, data } => Item::Schema {
            id: header.id,
            name: header.name,
            encoding: header.encoding,
            data: data.into_owned(),
        },
        Record::Channel(c) => Item::Channel {
            id: c.id,
            schema_id: c.schema_id,
            topic: c.topic,
            message_encoding: c.message_encoding,
            metadata: c.metadata,
        },
        Record::Message { header, data } => Item::Message {
            channel_id: header.channel_id,
            sequence: header.sequence,
            log_time: header.log_time,
            publish_time: header.publish_time,
            data: data.into_owned(),
        },
        Record::Attachment { header, data, .. } => Item::Attachment {
            log_time: header.log_time,
            create_time: header.create_time,
            name: header.name,
            media_type: header.media_type,
            data: data.into_owned(),
        },
        Record::Header(h) => Item::Header {
            profile: h.profile,
            library: h.library,
        },
        Record::Metadata(m) => Item::Metadata {
            name: m.name,
            fields: m.metadata,
        },
        _ => return None,
    })
}

/// Reads into `buf` until it is full or the source ends; returns the bytes read.
fn read_up_to(r: &mut impl Read, buf: &mut [u8]) -> std::io::Result<usize> {
    let mut n = 0;
    while n < buf.len() {
        match r.read(&mut buf[n..]) {
            Ok(0) => break,
            Ok(k) => n += k,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(e) => return Err(e),
        }
    }
    Ok(n)
}

/// Decompresses a chunk and checks its length and CRC, so its records are parsed only from
/// bytes known to be what the writer wrote.
fn decompress_chunk(
    header: &mcap::records::ChunkHeader,
    data: &[u8],
) -> std::result::Result<Vec<u8>, String> {
    let raw = match header.compression.as_str() {
        "" => data.to_vec(),
        "zstd" => zstd::bulk::decompress(data, header.uncompressed_size as usize)
            .map_err(|e| format!("chunk does not decompress: {e}"))?,
        other => return Err(format!("unsupported chunk compression '{other}'")),
    };
    if raw.len() as u64 != header.uncompressed_size {
        return Err(format!(
            "chunk decompresses to {} bytes, its header says {}",
            raw.len(),
            header.uncompressed_size
        ));
    }
    if header.uncompressed_crc != 0 {
        let crc = crc32fast::hash(&raw);
        if crc != header.uncompressed_crc {
            return Err(format!(
                "chunk CRC mismatch: stored 0x{:08x}, computed 0x{crc:08x}",
                header.uncompressed_crc
            ));
        }
    }
    Ok(raw)
}

/// The records inside a decompressed chunk.
fn parse_chunk_records(raw: &[u8], out: &mut VecDeque<Item>) -> std::result::Result<(), String> {
    let mut pos = 0usize;
    while pos < raw.len() {
        let Some(head) = raw.get(pos..pos + 9) else {
            return Err(format!("record header cut off at chunk byte {pos}"));
        };
        let op = head[0];
        let mut len = [0u8; 8];
        len.copy_from_slice(&head[1..]);
        let len = u64::from_le_bytes(len);
        let body = usize::try_from(len)
            .ok()
            .and_then(|n| raw.get(pos + 9..(pos + 9).checked_add(n)?))
            .ok_or_else(|| format!("record at chunk byte {pos} overruns the chunk"))?;
        let rec = mcap::parse_record(op, body)
            .map_err(|e| format!("record 0x{op:02x} at chunk byte {pos}: {e}"))?;
        if let Some(item) = to_item(rec) {
            out.push_back(item);
        }
        pos += 9 + body.len();
    }
    Ok(())
}
