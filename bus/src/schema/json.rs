//! Topics whose frame is one JSON document (`metrics`, `episode`, `config`).

use super::{Dim, Size, TensorDef, TopicSchema};
use crate::contract::DType;
use crate::frame::{FrameView, TensorSpec};
use crate::topics;

pub const JSON: TensorDef = TensorDef::new(
    "json",
    DType::U8,
    &[Dim::Of(Size::Bytes)],
    "UTF-8 JSON document",
);

pub const METRICS: TopicSchema = TopicSchema {
    topic: &topics::METRICS,
    tensors: &[JSON],
    slots: None,
};
pub const EPISODE: TopicSchema = TopicSchema {
    topic: &topics::EPISODE,
    tensors: &[JSON],
    slots: None,
};
pub const CONFIG: TopicSchema = TopicSchema {
    topic: &topics::CONFIG,
    tensors: &[JSON],
    slots: None,
};

/// The layout of a JSON frame of `bytes` bytes.
pub fn layout(bytes: usize) -> Vec<TensorSpec> {
    vec![TensorSpec::new(JSON.name, JSON.dtype, &[bytes])]
}

/// Whether a frame is exactly one `json` byte tensor (a JSON topic's frame).
pub fn is_json_frame(v: &FrameView<'_>) -> bool {
    let mut it = v.tensors();
    matches!((it.next(), it.next()), (Some(t), None) if t.name == JSON.name && t.dtype == JSON.dtype)
}
