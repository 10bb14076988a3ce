//! Typed errors of the PADG crate.

use thiserror::Error;

#[derive(Debug, Error)]
pub enum PadgError {
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
    #[error("invalid configuration: {0}")]
    Config(String),
    #[error("scene input `{name}`: {reason}")]
    Input { name: String, reason: String },
    #[error("weights rejected: {0}")]
    Weights(String),
    #[error("anchors: {0}")]
    Anchors(String),
    /// The I/O error is the source (printed once by `{:#}` chains), not part of the message.
    #[error("{path}")]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },
    #[error("json: {0}")]
    Json(#[from] serde_json::Error),
}

pub type Result<T> = std::result::Result<T, PadgError>;
