//! Typed errors of the bus: everything that can go wrong with a sample from another process.

use thiserror::Error;

/// Errors returned by the contract (frame layout, validation) and by the transport.
#[derive(Debug, Error)]
pub enum BusError {
    /// The peer speaks another version of the message contract.
    #[error(
        "contract version mismatch on topic '{topic}': this process speaks diver contract v{ours}, the service was created with v{theirs}"
    )]
    ContractMismatch {
        topic: String,
        ours: u32,
        theirs: String,
    },
    /// A received sample carries another topic's schema.
    #[error("schema mismatch on topic '{topic}': expected schema id {expected}, got {got}")]
    SchemaMismatch {
        topic: String,
        expected: u32,
        got: u32,
    },
    /// The tensor table of a sample is inconsistent with its payload.
    #[error("invalid frame: {0}")]
    InvalidFrame(String),
    /// An f32/f64 tensor holds NaN or infinity while finite-checking is on.
    #[error("non-finite value in tensor '{tensor}' at element {index}")]
    NonFinite { tensor: String, index: usize },
    /// A named tensor is not in the frame.
    #[error("tensor '{0}' is not in this frame")]
    MissingTensor(String),
    /// A tensor exists but with another dtype than asked for.
    #[error("tensor '{tensor}' has dtype {got:?}, asked for {want:?}")]
    WrongDType {
        tensor: String,
        got: crate::DType,
        want: crate::DType,
    },
    /// A tensor spec given to a writer is not representable.
    #[error("bad tensor spec '{name}': {why}")]
    BadSpec { name: String, why: String },
    /// The frame would exceed the topic's maximum payload.
    #[error("frame of {size} bytes exceeds the max payload {max} of topic '{topic}'")]
    TooLarge {
        topic: String,
        size: usize,
        max: usize,
    },
    /// An iceoryx2 call failed (service, port, loan, send, receive, wait).
    #[error("iceoryx2 {op} failed on '{topic}': {detail}")]
    Ipc {
        op: &'static str,
        topic: String,
        detail: String,
    },
    /// The process was asked to terminate (SIGINT/SIGTERM) while waiting.
    #[error("termination requested")]
    TerminationRequested,
    /// Unknown topic name.
    #[error("unknown topic '{0}' (see `diver topics`)")]
    UnknownTopic(String),
}

pub type Result<T, E = BusError> = std::result::Result<T, E>;

impl BusError {
    pub(crate) fn ipc(op: &'static str, topic: &str, e: impl std::fmt::Debug) -> Self {
        BusError::Ipc {
            op,
            topic: topic.to_string(),
            detail: format!("{e:?}"),
        }
    }
}
