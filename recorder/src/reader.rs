//! A tolerant, streaming MCAP reader that knows where it is in the file.
//!
//! mcap's own readers either need the summary (absent after `kill -9`) or stop at the first
//! bad record. This walks the top-level records itself, tracking each record's offset, and
//! hands record bodies to `mcap::parse_record`; it decompresses chunks and checks their CRC
//! itself. A file that simply stops (a killed writer: an unfinished chunk, a half-written
//! record, no footer) ends the stream with a warning at the last complete record. Damage in
//! the middle (a chunk whose CRC fails or that does not decompress, a record that does not
//! parse, a damaged length field) is skipped and reported as a [`Damage`]: the reader goes on
//! at the next record (see [`crate::damage`]), so everything intact is read.

use std::collections::{BTreeMap, VecDeque};
use std::fs::File;
use std::io::{BufReader, Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};

use mcap::records::Record;

pub use crate::damage::Damage;
use crate::damage::{chunk_sizes_add_up, find_record, is_record_op, parse};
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

/// Streams [`Item`]s out of a file, in file order, stepping over damage (see [`Damage`]).
pub struct McapFileReader {
    path: PathBuf,
    /// A second handle for positioned reads while resynchronising.
    file: File,
    source: BufReader<File>,
    file_len: u64,
    offset: u64,
    pending: VecDeque<Item>,
    in_summary: bool,
    ending: Option<Ending>,
    failed: bool,
    /// Chunk records met so far (the index of the next one).
    chunks: u64,
    /// Damage skipped so far; the last one may still be counting its message indexes.
    damage: Vec<Damage>,
    /// The last damage still takes the message index records that follow it.
    damage_open: bool,
    /// Log each damage and the ending as a warning.
    log: bool,
}

impl McapFileReader {
    pub fn open(path: &Path) -> Result<McapFileReader> {
        let file = File::open(path).map_err(|e| RecorderError::io("open", path, e))?;
        let file_len = file
            .metadata()
            .map_err(|e| RecorderError::io("stat", path, e))?
            .len();
        let scan = file
            .try_clone()
            .map_err(|e| RecorderError::io("open", path, e))?;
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
            file: scan,
            source,
            file_len,
            offset: 8,
            pending: VecDeque::new(),
            in_summary: false,
            ending: None,
            failed: false,
            chunks: 0,
            damage: Vec::new(),
            damage_open: false,
            log: true,
        })
    }

    /// No warnings in the log (a caller that reads the file twice reports once).
    pub fn quiet(mut self) -> McapFileReader {
        self.log = false;
        self
    }

    /// How the file ended; `None` until the stream is exhausted.
    pub fn ending(&self) -> Option<&Ending> {
        self.ending.as_ref()
    }

    /// The damaged stretches skipped so far (complete once the stream is exhausted).
    pub fn damage(&self) -> &[Damage] {
        &self.damage
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    fn truncated(&mut self, at: u64, why: String) {
        self.close_damage();
        if self.log {
            tracing::warn!(
                file = %self.path.display(),
                at,
                "unfinished MCAP: {why}; read everything up to byte {at}"
            );
        }
        self.ending = Some(Ending::Truncated { at, why });
    }

    /// The last damage has taken all its message indexes: log it.
    fn close_damage(&mut self) {
        if !self.damage_open {
            return;
        }
        self.damage_open = false;
        if self.log
            && let Some(d) = self.damage.last()
        {
            tracing::warn!(file = %self.path.display(), "{}", d.describe());
        }
    }

    fn seek_to(&mut self, at: u64) -> Result<()> {
        self.source
            .seek(SeekFrom::Start(at))
            .map_err(|e| RecorderError::io("seek", &self.path, e))?;
        self.offset = at;
        Ok(())
    }

    /// Records damage from `at` and goes on at the next plausible record after it; with none,
    /// the file ends at `at` (`why_end` says why when there was nothing to skip to).
    fn resync(&mut self, at: u64, chunk: Option<u64>, why: String, why_end: String) -> Result<()> {
        let next = find_record(&self.file, at + 1, self.file_len)
            .map_err(|e| RecorderError::io("read", &self.path, e))?;
        match next {
            Some(next) => {
                self.skip(at, next, chunk, why, None)?;
                self.seek_to(next)
            }
            None => {
                self.truncated(at, why_end);
                Ok(())
            }
        }
    }

    /// Records damage `start..end` (the reader is already at or past `end`).
    fn skip(
        &mut self,
        start: u64,
        end: u64,
        chunk: Option<u64>,
        why: String,
        log_time: Option<(u64, u64)>,
    ) -> Result<()> {
        self.close_damage();
        self.damage.push(Damage {
            chunk,
            start,
            end,
            why,
            messages: None,
            log_time,
        });
        self.damage_open = true;
        Ok(())
    }

    /// Reads the next top-level record and queues its items. Returns false at the end.
    fn advance(&mut self) -> Result<bool> {
        let at = self.offset;
        let mut head = [0u8; 9];
        let got = read_up_to(&mut self.source, &mut head)
            .map_err(|e| RecorderError::io("read", &self.path, e))?;
        if got == 0 {
            self.truncated(at, "no footer (the writer did not finish)".into());
            return Ok(false);
        }
        if got < 9 {
            self.truncated(at, format!("record header cut off at byte {at}"));
            return Ok(false);
        }
        let op = head[0];
        let mut len_bytes = [0u8; 8];
        len_bytes.copy_from_slice(&head[1..]);
        let len = u64::from_le_bytes(len_bytes);
        let chunk = (op == OP_CHUNK).then_some(self.chunks);
        if op == OP_CHUNK {
            self.chunks += 1;
        }
        // The header (0x01) opens the file; private records (0x80+) are allowed and ignored.
        let known = op == 0x01 || is_record_op(op) || op >= 0x80;
        if !known {
            let why = format!("byte 0x{op:02x} is not an MCAP opcode");
            self.resync(
                at,
                None,
                why.clone(),
                format!("{why}, nor is anything after it"),
            )?;
            return Ok(self.ending.is_none());
        }
        if op == OP_CHUNK && len == u64::MAX {
            self.truncated(at, format!("chunk at byte {at} was never closed"));
            return Ok(false);
        }
        let remaining = self.file_len.saturating_sub(at + 9);
        if len > remaining {
            // A cut-off tail, or a damaged length field with whole records after it.
            self.resync(
                at,
                chunk,
                format!("record 0x{op:02x} claims {len} bytes, the file has {remaining} left"),
                format!(
                    "record 0x{op:02x} at byte {at} needs {len} bytes, the file has {remaining} left"
                ),
            )?;
            return Ok(self.ending.is_none());
        }
        let mut body = vec![0u8; len as usize];
        self.source
            .read_exact(&mut body)
            .map_err(|e| RecorderError::io("read", &self.path, e))?;
        self.offset = at + 9 + len;
        let record = match parse(op, &body) {
            Ok(r) => r,
            Err(e) => {
                let why = format!("record 0x{op:02x} does not parse: {e}");
                self.resync(
                    at,
                    chunk,
                    why.clone(),
                    format!("{why}, nor does anything after it"),
                )?;
                return Ok(self.ending.is_none());
            }
        };
        match record {
            Record::Chunk { header, data } => {
                let times = Some((header.message_start_time, header.message_end_time));
                if !chunk_sizes_add_up(&header, data.len(), body.len()) {
                    // The length field disagrees with the chunk's own sizes: one of them is
                    // damaged, so the record boundary cannot be trusted.
                    let why = format!(
                        "chunk length {len} disagrees with its compressed size {}",
                        header.compressed_size
                    );
                    self.resync(at, chunk, why.clone(), format!("{why}, no record after it"))?;
                    return Ok(self.ending.is_none());
                }
                let end = self.offset;
                // The decompressor would allocate `uncompressed_size` up front: refuse absurd
                // sizes (a damaged header) before it does.
                if header.uncompressed_size > MAX_CHUNK
                    || (header.compression.is_empty()
                        && header.uncompressed_size != header.compressed_size)
                {
                    let why = format!(
                        "chunk claims {} uncompressed bytes from {} ({})",
                        header.uncompressed_size, header.compressed_size, header.compression
                    );
                    self.skip(at, end, chunk, why, times)?;
                    return Ok(true);
                }
                let mut items = VecDeque::new();
                let parsed = decompress_chunk(&header, &data).and_then(|raw| {
                    parse_chunk_records(&raw, &mut items).map_err(|why| format!("chunk: {why}"))
                });
                if let Err(why) = parsed {
                    self.skip(at, end, chunk, why, times)?;
                    return Ok(true);
                }
                self.close_damage();
                self.pending.push_back(Item::Chunk {
                    offset: at,
                    compression: header.compression.clone(),
                    compressed: header.compressed_size,
                    uncompressed: header.uncompressed_size,
                });
                self.pending.append(&mut items);
            }
            Record::MessageIndex(index) => {
                if self.damage_open
                    && let Some(d) = self.damage.last_mut()
                {
                    // The damaged chunk's own index: its times replace the header's guess
                    // only when the header was unreadable.
                    let keep = d.log_time;
                    d.count_index(&index.records);
                    if keep.is_some() {
                        d.log_time = keep;
                    }
                }
            }
            Record::Footer(_) => {
                self.close_damage();
                let mut magic = [0u8; 8];
                let got = read_up_to(&mut self.source, &mut magic)
                    .map_err(|e| RecorderError::io("read", &self.path, e))?;
                if got < 8 {
                    self.truncated(self.offset, "closing magic cut off".into());
                } else if &magic != MAGIC {
                    self.truncated(self.offset, "bad closing magic".into());
                } else {
                    self.ending = Some(Ending::Complete);
                }
                return Ok(false);
            }
            rec => {
                self.close_damage();
                if op == OP_DATA_END {
                    self.in_summary = true;
                } else if let Some(item) = to_item(rec) {
                    // The summary repeats schemas and channels: a reader whose channel record
                    // was in a damaged chunk still learns it there. Everything else in the
                    // summary is an index of what was already read.
                    let summary_ok = matches!(item, Item::Schema { .. } | Item::Channel { .. });
                    if !self.in_summary || summary_ok {
                        self.pending.push_back(item);
                    }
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
        "zstd" => {
            // Streamed, so a damaged `uncompressed_size` cannot make us allocate it up front;
            // one byte more than claimed is read to notice a chunk that is longer.
            let mut raw = Vec::new();
            zstd::stream::read::Decoder::new(data)
                .and_then(|d| d.take(header.uncompressed_size + 1).read_to_end(&mut raw))
                .map_err(|e| format!("chunk does not decompress: {e}"))?;
            raw
        }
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
        let rec =
            parse(op, body).map_err(|e| format!("record 0x{op:02x} at chunk byte {pos}: {e}"))?;
        if let Some(item) = to_item(rec) {
            out.push_back(item);
        }
        pos += 9 + body.len();
    }
    Ok(())
}
