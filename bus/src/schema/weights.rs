//! `weights`: planner weights as safetensors bytes (rewarder → planner); the version is the
//! header's `weights_version`.

use super::{Dim, Size, TensorDef, TopicSchema};
use crate::contract::DType;
use crate::frame::TensorSpec;
use crate::topics;

pub const SAFETENSORS: TensorDef = TensorDef::new(
    "safetensors",
    DType::U8,
    &[Dim::Of(Size::Bytes)],
    "the weights file's bytes",
);

pub const SCHEMA: TopicSchema = TopicSchema {
    topic: &topics::WEIGHTS,
    tensors: &[SAFETENSORS],
    slots: None,
};

/// The layout of a weights frame of `bytes` bytes.
pub fn layout(bytes: usize) -> Vec<TensorSpec> {
    vec![TensorSpec::new(
        SAFETENSORS.name,
        SAFETENSORS.dtype,
        &[bytes],
    )]
}
