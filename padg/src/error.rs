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

/// "`what` PATH", with the directory a relative path was resolved against (launch files name
/// paths relative to where the launcher runs): the `path` of a [`PadgError::Io`]. Lives here,
/// next to the error it describes, so that anchors and weights do not import each other.
pub(crate) fn describe_path(what: &str, path: &std::path::Path) -> String {
    match std::env::current_dir() {
        Ok(cwd) if path.is_relative() => {
            format!("{what} {} (relative to {})", path.display(), cwd.display())
        }
        _ => format!("{what} {}", path.display()),
    }
}
