//! Typed errors of the recorder library: everything that can go wrong with a file or a frame.

use thiserror::Error;

/// Errors of writing, reading, recovering and replaying session files.
#[derive(Debug, Error)]
pub enum RecorderError {
    /// Opening, reading or writing a file failed.
    #[error("{what} '{path}': {source}")]
    Io {
        what: &'static str,
        path: String,
        #[source]
        source: std::io::Error,
    },
    /// The MCAP library refused a record we tried to write.
    #[error("mcap write failed ({what}): {source}")]
    Write {
        what: &'static str,
        #[source]
        source: mcap::McapError,
    },
    /// Bytes in the file are not a valid MCAP record (bit rot, overwritten data). The tolerant
    /// reader skips such damage (see [`crate::damage::Damage`]) instead of returning this.
    #[error("corrupt MCAP at byte offset {offset} (0x{offset:x}): {why}")]
    Corrupt { offset: u64, why: String },
    /// The file does not start with the MCAP magic.
    #[error("'{path}' is not an MCAP file (bad magic)")]
    NotMcap { path: String },
    /// A recorded exact-channel message is not a valid diver frame.
    #[error("message on '{topic}' at log time {log_time} is not a valid frame: {source}")]
    BadFrame {
        topic: String,
        log_time: u64,
        #[source]
        source: diver_bus::BusError,
    },
    /// The bus refused an operation.
    #[error(transparent)]
    Bus(#[from] diver_bus::BusError),
    /// A `--topics`/`--exclude` pattern does not compile.
    #[error("bad topic pattern '{pattern}': {source}")]
    Pattern {
        pattern: String,
        #[source]
        source: regex::Error,
    },
    /// A protobuf message could not be encoded (buffer sizing bug; never expected).
    #[error("protobuf encode: {0}")]
    Encode(#[from] prost::EncodeError),
    /// Writing the session file failed part way (disk full, file size limit, I/O error).
    #[error(
        "recording stopped: writing '{path}' failed: {cause}. '{path}' stays readable up to its \
         last flush (byte {flushed_bytes}: {flushed_messages} messages, flushed {since_s:.1} s \
         before the failure); lost: the {lost_messages} messages written since then and the \
         frame being written, and the file's summary (a restarted recorder or `diver recover` \
         rebuilds it)"
    )]
    WriteFailed {
        path: String,
        cause: String,
        flushed_bytes: u64,
        flushed_messages: u64,
        lost_messages: u64,
        since_s: f64,
        #[source]
        source: Box<RecorderError>,
    },
    /// Anything else about the file's contents (missing channel, bad JSON, ...).
    #[error("{0}")]
    Invalid(String),
}

pub type Result<T, E = RecorderError> = std::result::Result<T, E>;

impl RecorderError {
    pub(crate) fn io(what: &'static str, path: &std::path::Path, source: std::io::Error) -> Self {
        RecorderError::Io {
            what,
            path: path.display().to_string(),
            source,
        }
    }

    pub(crate) fn write(what: &'static str) -> impl FnOnce(mcap::McapError) -> Self {
        move |source| RecorderError::Write { what, source }
    }
}
