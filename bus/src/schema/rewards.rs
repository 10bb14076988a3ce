//! `rewards`: per-mode reward terms of each rollout plus a JSON summary (rewarder → recorder).

use super::{Dim, Size, TensorDef, TopicSchema};
use crate::contract::DType;
use crate::frame::TensorSpec;
use crate::topics;

pub const REWARDS: TensorDef = TensorDef::new(
    "rewards",
    DType::F32,
    &[Dim::Of(Size::Modes), Dim::Fixed(COLUMNS)],
    "reward terms of each mode (the rewarder's REWARD_COLUMNS)",
);
pub use super::json::JSON;

/// Columns of `rewards`.
pub const COLUMNS: usize = 6;

pub const SCHEMA: TopicSchema = TopicSchema {
    topic: &topics::REWARDS,
    tensors: &[REWARDS, JSON],
    slots: None,
};

/// The layout of a rewards frame of `modes` rows and a JSON summary of `json_bytes`.
pub fn layout(modes: usize, json_bytes: usize) -> Vec<TensorSpec> {
    vec![
        TensorSpec::new(REWARDS.name, REWARDS.dtype, &[modes, COLUMNS]),
        TensorSpec::new(JSON.name, JSON.dtype, &[json_bytes]),
    ]
}
