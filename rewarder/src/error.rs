//! Typed errors of the rewarder library.

use std::path::PathBuf;

#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
    #[error(transparent)]
    Assign(#[from] crate::hungarian::AssignError),
    #[error(transparent)]
    Padg(#[from] diver_padg::PadgError),
    #[error(transparent)]
    Bus(#[from] diver_bus::BusError),
    #[error(transparent)]
    Rollout(#[from] crate::rollout::RolloutError),
    #[error("non-finite value: {0}")]
    NonFinite(String),
    #[error("shape mismatch: {0}")]
    Shape(String),
    /// A learner configuration value outside its range.
    #[error("configuration: {0}")]
    Config(String),
    #[error("session: {0}")]
    Session(String),
    #[error("checkpoint: {0}")]
    Checkpoint(String),
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    /// Rollouts refused before training (sampler mismatch): the batch is skipped, not fatal.
    #[error("refused: {0}")]
    Refused(String),
    #[error("lock poisoned: {0}")]
    Poisoned(&'static str),
}

pub type Result<T, E = Error> = std::result::Result<T, E>;
