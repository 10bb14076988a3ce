//! Scene frames: where a frame is born. `SceneSource` runs N worlds; each planning step it
//! turns every world into one `SceneFrame` (the named tensors of the `scene` topic).

pub mod frame;
pub mod source;

pub use frame::{SceneConfig, SceneFrame, Tensor, TensorData};
pub use source::{Driver, SceneSource, SourceConfig, StepOutcome};
