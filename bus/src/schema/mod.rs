//! The one home of every topic's tensors: name, dtype and shape (in terms of the sizes a
//! session is configured with), and the meaning of the `info`-style integer slots.
//!
//! Writers lay a frame out with a topic's `layout` function and fill it by the constants'
//! names; readers look tensors up by the same constants and check them with [`TensorDef::check`]
//! (or a topic's `check`). The recorder's MCAP schema records and `diver topics --schema` are
//! generated from [`describe`], so the documentation cannot drift from the frames.
//!
//! Adding a tensor to a topic is one entry here (its constant and its place in the topic's
//! `TENSORS` list), plus the producer that fills it and the consumer that reads it.

pub mod bench;
pub mod json;
pub mod map;
pub mod plan;
pub mod rewards;
pub mod scene;
pub mod weights;

use crate::contract::DType;
use crate::error::{BusError, Result};
use crate::frame::{Element, FrameView, TensorSpec, TensorView};
use crate::topics::{self, TopicSpec};

/// A size a dimension is given in: a session-wide size (set by the scene/model configuration)
/// or one that varies per frame (a payload's byte count).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Size {
    /// Agent slots NA.
    Agents,
    /// Agent history samples H.
    History,
    /// Lane polylines NL.
    Lanes,
    /// Road-edge polylines NE.
    Edges,
    /// Points per polyline P.
    Points,
    /// Cameras NC.
    Cameras,
    /// Image height and width (pixels).
    ImageH,
    ImageW,
    /// Waypoints T of a trajectory.
    Waypoints,
    /// T + 1: a trajectory with its start (now) included.
    WaypointsPlusOne,
    /// Reference GTs K.
    Refs,
    /// Modes M.
    Modes,
    /// Stochastic denoising steps S (the chain has S + 1 states).
    Steps,
    /// S + 1.
    StepsPlusOne,
    /// Bytes of a variable-length payload (JSON, safetensors, benchmark data).
    Bytes,
}

impl Size {
    /// The symbol the documentation uses.
    pub const fn symbol(self) -> &'static str {
        match self {
            Size::Agents => "NA",
            Size::History => "H",
            Size::Lanes => "NL",
            Size::Edges => "NE",
            Size::Points => "P",
            Size::Cameras => "NC",
            Size::ImageH => "HH",
            Size::ImageW => "WW",
            Size::Waypoints => "T",
            Size::WaypointsPlusOne => "T+1",
            Size::Refs => "K",
            Size::Modes => "M",
            Size::Steps => "S",
            Size::StepsPlusOne => "S+1",
            Size::Bytes => "N",
        }
    }
}

/// One dimension of a tensor: a constant or one of the configured [`Size`]s.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Dim {
    Fixed(usize),
    Of(Size),
}

impl Dim {
    fn symbol(self) -> String {
        match self {
            Dim::Fixed(n) => n.to_string(),
            Dim::Of(s) => s.symbol().to_string(),
        }
    }
}

/// Values for the [`Size`]s of one frame; `None` where the caller does not know (or care).
pub trait Sizes {
    fn size(&self, s: Size) -> Option<usize>;
}

/// No sizes known: only the fixed dimensions are checked.
#[derive(Debug, Clone, Copy, Default)]
pub struct AnySize;

impl Sizes for AnySize {
    fn size(&self, _: Size) -> Option<usize> {
        None
    }
}

/// One tensor of a topic.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TensorDef {
    pub name: &'static str,
    pub dtype: DType,
    pub dims: &'static [Dim],
    /// What the tensor holds (units, frame, columns).
    pub doc: &'static str,
}

impl TensorDef {
    pub const fn new(
        name: &'static str,
        dtype: DType,
        dims: &'static [Dim],
        doc: &'static str,
    ) -> Self {
        TensorDef {
            name,
            dtype,
            dims,
            doc,
        }
    }

    /// The shape for these sizes; a size the caller does not give is an error.
    pub fn shape(&self, sizes: &impl Sizes) -> Result<Vec<usize>> {
        self.dims
            .iter()
            .map(|d| match d {
                Dim::Fixed(n) => Ok(*n),
                Dim::Of(s) => sizes.size(*s).ok_or_else(|| BusError::BadSpec {
                    name: self.name.to_string(),
                    why: format!("size {} not given", s.symbol()),
                }),
            })
            .collect()
    }

    /// The writer's spec for these sizes.
    pub fn spec(&self, sizes: &impl Sizes) -> Result<TensorSpec> {
        Ok(TensorSpec::new(self.name, self.dtype, &self.shape(sizes)?))
    }

    /// The expected shape, `None` where a size is not known.
    pub fn want(&self, sizes: &impl Sizes) -> Vec<Option<usize>> {
        self.dims
            .iter()
            .map(|d| match d {
                Dim::Fixed(n) => Some(*n),
                Dim::Of(s) => sizes.size(*s),
            })
            .collect()
    }

    /// The tensor of a frame, checked against this definition (dtype, rank, the fixed
    /// dimensions and every size `sizes` gives).
    pub fn check<'a, T: Element>(
        &self,
        v: &FrameView<'a>,
        sizes: &impl Sizes,
    ) -> Result<TensorView<'a, T>> {
        if T::DTYPE != self.dtype {
            return Err(BusError::WrongDType {
                tensor: self.name.to_string(),
                got: T::DTYPE,
                want: self.dtype,
            });
        }
        let t = v.tensor::<T>(self.name)?;
        t.expect_shape(self.name, &self.want(sizes))?;
        Ok(t)
    }

    /// Documentation form: `{"name", "dtype", "shape": ["NA", 10], "doc"}`.
    pub fn describe(&self) -> serde_json::Value {
        serde_json::json!({
            "name": self.name,
            "dtype": self.dtype.numpy(),
            "shape": self.dims.iter().map(|d| match d {
                Dim::Fixed(n) => serde_json::json!(n),
                Dim::Of(s) => serde_json::json!(s.symbol()),
            }).collect::<Vec<_>>(),
            "doc": self.doc,
        })
    }

    /// `name dtype [NA, 10]` for tables.
    pub fn shape_text(&self) -> String {
        let dims: Vec<String> = self.dims.iter().map(|d| d.symbol()).collect();
        format!("[{}]", dims.join(", "))
    }
}

/// Named integer slots of a small index tensor (`info`, `plan_info`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Slots {
    /// The tensor the slots index into.
    pub tensor: &'static str,
    /// Slot names by index.
    pub names: &'static [(&'static str, &'static str)],
}

/// One topic's tensors, in the order writers lay them out.
#[derive(Debug, Clone, Copy)]
pub struct TopicSchema {
    pub topic: &'static TopicSpec,
    pub tensors: &'static [TensorDef],
    pub slots: Option<Slots>,
}

impl TopicSchema {
    /// The definition of a tensor by name.
    pub fn tensor(&self, name: &str) -> Option<&'static TensorDef> {
        self.tensors.iter().find(|t| t.name == name)
    }

    /// The writer's specs for every tensor, in table order.
    pub fn layout(&self, sizes: &impl Sizes) -> Result<Vec<TensorSpec>> {
        self.tensors.iter().map(|t| t.spec(sizes)).collect()
    }
}

/// Every topic with a schema (the test topics carry free-form tensors).
pub const ALL: &[TopicSchema] = &[
    scene::SCHEMA,
    plan::SCHEMA,
    weights::SCHEMA,
    json::METRICS,
    rewards::SCHEMA,
    json::EPISODE,
    map::SCHEMA,
    json::CONFIG,
    bench::SCHEMA,
];

/// The schema of a topic, if it has one.
pub fn of(topic: &TopicSpec) -> Option<&'static TopicSchema> {
    ALL.iter().find(|s| s.topic.name == topic.name)
}

/// The schema of a topic by name.
pub fn by_name(name: &str) -> Result<&'static TopicSchema> {
    let topic = topics::by_name(name)?;
    of(topic).ok_or_else(|| BusError::UnknownTopic(format!("{name} (no schema)")))
}

/// Every tensor name of the pipeline topics (what no code outside this module spells out).
pub fn pipeline_tensor_names() -> impl Iterator<Item = &'static str> {
    ALL.iter()
        .filter(|s| s.topic.schema_id < 100)
        .flat_map(|s| s.tensors.iter().map(|t| t.name))
}

/// The JSON description of a topic's tensors and slots (MCAP schema records, `diver topics
/// --schema`); `null` for a topic without a schema.
pub fn describe(topic: &TopicSpec) -> serde_json::Value {
    let Some(s) = of(topic) else {
        return serde_json::Value::Null;
    };
    let sizes: Vec<&str> = s
        .tensors
        .iter()
        .flat_map(|t| t.dims.iter())
        .filter_map(|d| match d {
            Dim::Of(s) => Some(s.symbol()),
            Dim::Fixed(_) => None,
        })
        .fold(Vec::new(), |mut v, s| {
            if !v.contains(&s) {
                v.push(s);
            }
            v
        });
    let slots = s.slots.map(|sl| {
        serde_json::json!({
            "tensor": sl.tensor,
            "slots": sl.names.iter().enumerate().map(|(i, (n, doc))| serde_json::json!({
                "index": i, "name": n, "doc": doc,
            })).collect::<Vec<_>>(),
        })
    });
    serde_json::json!({
        "tensors": s.tensors.iter().map(TensorDef::describe).collect::<Vec<_>>(),
        "sizes": sizes,
        "slots": slots,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_topic_schema_is_unique_and_layoutable() {
        for s in ALL {
            for (i, a) in s.tensors.iter().enumerate() {
                assert!(
                    s.tensors[i + 1..].iter().all(|b| b.name != a.name),
                    "{}: {} twice",
                    s.topic.name,
                    a.name
                );
                assert!(a.name.len() <= crate::contract::MAX_NAME);
                assert!(a.dims.len() <= crate::contract::MAX_RANK);
            }
            assert!(s.tensors.len() <= crate::contract::MAX_TENSORS);
            if let Some(sl) = s.slots {
                assert!(s.tensor(sl.tensor).is_some(), "{}", sl.tensor);
            }
        }
        for t in topics::pipeline() {
            assert!(of(t).is_some(), "pipeline topic {} has no schema", t.name);
        }
    }

    #[test]
    fn describe_names_tensors_and_slots() {
        let d = describe(&topics::SCENE);
        assert_eq!(d["tensors"][0]["name"], "ego");
        assert_eq!(d["slots"]["slots"][7]["name"], "N_REF_VALID");
        assert!(describe(&topics::TEST_LATEST).is_null());
    }
}
