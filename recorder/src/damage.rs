//! Damage inside an MCAP file and how the tolerant reader finds its way past it.
//!
//! A chunk whose CRC fails or that does not decompress still has an intact length field most
//! of the time, so the reader steps over it and reads on. When the length field itself (or
//! any other record) is damaged, the next record boundary is unknown: [`find_record`] scans
//! forward for the next offset where an MCAP record plausibly starts (known opcode, a length
//! that fits the file, a body that parses, and a plausible record header right after it), so
//! one bad byte costs one record instead of the rest of the file.

use std::fs::File;
use std::os::unix::fs::FileExt;

use mcap::records::Record;

/// One damaged stretch of a file that the reader skipped.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize)]
pub struct Damage {
    /// Index of the damaged chunk among the file's chunk records (0 = first), when the bad
    /// bytes start at a chunk record.
    pub chunk: Option<u64>,
    /// Byte range skipped, `start..end`.
    pub start: u64,
    pub end: u64,
    /// What was wrong.
    pub why: String,
    /// Messages lost, from the message index records after the chunk; `None` when unknown.
    pub messages: Option<u64>,
    /// Log-time range of the lost messages (chunk header, else the message indexes).
    pub log_time: Option<(u64, u64)>,
}

impl Damage {
    /// One line for logs and reports.
    pub fn describe(&self) -> String {
        let what = match self.chunk {
            Some(i) => format!("chunk {i}"),
            None => "records".to_string(),
        };
        let lost = match self.messages {
            Some(n) => format!("{n} messages lost"),
            None => "messages lost: unknown".to_string(),
        };
        let time = match self.log_time {
            Some((a, b)) => format!(
                ", log time {}.{:09}..{}.{:09} s",
                a / 1_000_000_000,
                a % 1_000_000_000,
                b / 1_000_000_000,
                b % 1_000_000_000
            ),
            None => String::new(),
        };
        format!(
            "skipped damaged {what} at bytes {}..{} ({} bytes): {}; {lost}{time}",
            self.start,
            self.end,
            self.end - self.start,
            self.why
        )
    }

    /// Adds the entries of a message index record that follows the damaged chunk.
    pub(crate) fn count_index(&mut self, entries: &[mcap::records::MessageIndexEntry]) {
        *self.messages.get_or_insert(0) += entries.len() as u64;
        for e in entries {
            self.log_time = Some(match self.log_time {
                Some((a, b)) => (a.min(e.log_time), b.max(e.log_time)),
                None => (e.log_time, e.log_time),
            });
        }
    }
}

/// Opcodes a top-level record can have once the file header is behind us.
pub(crate) fn is_record_op(op: u8) -> bool {
    (0x02..=0x0F).contains(&op)
}

/// mcap 0.26's `parse_record` slices an attachment body as `[header_len..len - 4]` without
/// checking that the header left 4 bytes for the CRC, and panics on a damaged one. True when
/// an attachment body is long enough for its own header (checked before parsing it).
pub(crate) fn attachment_fits(body: &[u8]) -> bool {
    let u32_at = |at: usize| -> Option<usize> {
        let b = body.get(at..at.checked_add(4)?)?;
        Some(u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as usize)
    };
    let header_len = (|| {
        let name = u32_at(16)?;
        let media_at = 20usize.checked_add(name)?;
        let media = u32_at(media_at)?;
        media_at.checked_add(4)?.checked_add(media)?.checked_add(8)
    })();
    header_len.is_some_and(|h| h.checked_add(4).is_some_and(|n| n <= body.len()))
}

/// Parses a record body the way the reader does, refusing bodies mcap would panic on.
pub(crate) fn parse(op: u8, body: &[u8]) -> Result<Record<'_>, String> {
    if op == 0x09 && !attachment_fits(body) {
        return Err("attachment header overruns its record".into());
    }
    mcap::parse_record(op, body).map_err(|e| e.to_string())
}

/// Largest record a resync candidate may claim (bigger claims are not tried).
const MAX_CANDIDATE: u64 = 1 << 31;
/// Bytes scanned per read while resynchronising.
const WINDOW: usize = 1 << 20;

/// The next offset at or after `from` where a plausible record starts, or `None` when the rest
/// of the file holds none (a truncated tail, or garbage to the end).
pub(crate) fn find_record(file: &File, from: u64, file_len: u64) -> std::io::Result<Option<u64>> {
    let mut window = vec![0u8; WINDOW + 9];
    let mut base = from;
    while base + 9 <= file_len {
        let want = ((file_len - base) as usize).min(window.len());
        let buf = &mut window[..want];
        file.read_exact_at(buf, base)?;
        let last = want.saturating_sub(9);
        for i in 0..=last {
            if !is_record_op(buf[i]) {
                continue;
            }
            let at = base + i as u64;
            let mut len = [0u8; 8];
            len.copy_from_slice(&buf[i + 1..i + 9]);
            // Cheap test on the window first; only a length that fits is worth a read.
            if u64::from_le_bytes(len) > file_len - at - 9 {
                continue;
            }
            if plausible_at(file, at, file_len)? {
                return Ok(Some(at));
            }
        }
        base += (last + 1) as u64;
    }
    Ok(None)
}

/// The 9-byte record header at `at`: (opcode, length), if it fits the file.
fn header_at(file: &File, at: u64, file_len: u64) -> std::io::Result<Option<(u8, u64)>> {
    if at + 9 > file_len {
        return Ok(None);
    }
    let mut head = [0u8; 9];
    file.read_exact_at(&mut head, at)?;
    let mut len = [0u8; 8];
    len.copy_from_slice(&head[1..]);
    Ok(Some((head[0], u64::from_le_bytes(len))))
}

/// Whether a record plausibly starts at `at`: a known opcode, a length that fits, a body that
/// parses (a chunk's sizes add up), and either the end of the file or another plausible record
/// header right after it.
fn plausible_at(file: &File, at: u64, file_len: u64) -> std::io::Result<bool> {
    let Some((op, len)) = header_at(file, at, file_len)? else {
        return Ok(false);
    };
    let remaining = file_len - at - 9;
    if !is_record_op(op) || len > remaining || len > MAX_CANDIDATE {
        return Ok(false);
    }
    let mut body = vec![0u8; len as usize];
    file.read_exact_at(&mut body, at + 9)?;
    let ok = match parse(op, &body) {
        Ok(Record::Chunk { header, data }) => chunk_sizes_add_up(&header, data.len(), body.len()),
        Ok(_) => true,
        Err(_) => false,
    };
    if !ok {
        return Ok(false);
    }
    let next = at + 9 + len;
    if next == file_len || op == 0x02 {
        return Ok(true);
    }
    Ok(match header_at(file, next, file_len)? {
        Some((op, len)) => is_record_op(op) && len <= file_len - next - 9,
        // Fewer than 9 bytes left: a cut-off tail right after a whole record.
        None => true,
    })
}

/// A chunk record's body is exactly its header plus `compressed_size` bytes.
pub(crate) fn chunk_sizes_add_up(
    header: &mcap::records::ChunkHeader,
    data_len: usize,
    body_len: usize,
) -> bool {
    let fixed = 8 + 8 + 8 + 4 + 4 + header.compression.len() + 8;
    header.compressed_size == data_len as u64 && fixed + data_len == body_len
}
