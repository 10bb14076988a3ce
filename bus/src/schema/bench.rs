//! `bench`: IPC benchmark payloads (not a pipeline topic).

use super::{Dim, Size, TensorDef, TopicSchema};
use crate::contract::DType;
use crate::topics;

pub const DATA: TensorDef =
    TensorDef::new("data", DType::U8, &[Dim::Of(Size::Bytes)], "payload bytes");
pub const X: TensorDef = TensorDef::new(
    "x",
    DType::F32,
    &[Dim::Fixed(6), Dim::Fixed(2)],
    "a trajectory-sized stamp (node benchmarks)",
);

pub const SCHEMA: TopicSchema = TopicSchema {
    topic: &topics::BENCH,
    tensors: &[DATA, X],
    slots: None,
};
