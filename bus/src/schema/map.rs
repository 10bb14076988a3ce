//! `map`: lanes and road edges of the loaded map in world coordinates (static topic).

use super::{Dim, Size, Sizes, TensorDef, TopicSchema};
use crate::contract::DType;
use crate::error::Result;
use crate::frame::TensorSpec;
use crate::topics;

pub const LANES: TensorDef = TensorDef::new(
    "lanes",
    DType::F32,
    &[Dim::Of(Size::Lanes), Dim::Of(Size::Points), Dim::Fixed(3)],
    "lane centre polylines x, y, valid (world frame)",
);
pub const EDGES: TensorDef = TensorDef::new(
    "edges",
    DType::F32,
    &[Dim::Of(Size::Edges), Dim::Of(Size::Points), Dim::Fixed(3)],
    "road edge polylines x, y, valid (world frame)",
);

pub const SCHEMA: TopicSchema = TopicSchema {
    topic: &topics::MAP,
    tensors: &[LANES, EDGES],
    slots: None,
};

/// Sizes of a map frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct MapSizes {
    pub lanes: usize,
    pub edges: usize,
    pub points: usize,
}

impl Sizes for MapSizes {
    fn size(&self, s: Size) -> Option<usize> {
        Some(match s {
            Size::Lanes => self.lanes,
            Size::Edges => self.edges,
            Size::Points => self.points,
            _ => return None,
        })
    }
}

/// The layout of a map frame.
pub fn layout(sizes: &MapSizes) -> Result<Vec<TensorSpec>> {
    SCHEMA.layout(sizes)
}
