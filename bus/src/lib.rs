//! diver-bus: the message contract every diver process speaks, and its zero-copy transport.
//!
//! A frame is a `#[repr(C)]` [`FrameHeader`] (contract version, schema id, sequence, times,
//! frame id, weights version, tensor table) over a `[u8]` payload in iceoryx2 shared memory.
//! Writers loan a sample of exactly the right size and fill each named tensor in place;
//! readers get borrowed typed views after one validation pass. Subscribers sleep in a WaitSet,
//! woken by the event service paired with each topic.
//!
//! ```no_run
//! use std::time::Duration;
//! use diver_bus::{Bus, TensorsMut, schema::scene, topics};
//! # fn main() -> diver_bus::Result<()> {
//! let bus = Bus::new("example")?;
//! let mut publisher = bus.publisher(&topics::SCENE)?;
//! let mut subscriber = bus.subscriber(&topics::SCENE)?;
//! let sizes = scene::SceneSizes { waypoints: 6, ..Default::default() };
//! let mut loan = publisher.loan(&[scene::GT.spec(&sizes)?])?;
//! loan.header_mut().frame_id = 0;
//! loan.f32_mut(scene::GT.name)?.fill(1.0);
//! loan.send()?;
//! if let Some(frame) = subscriber.recv_timeout(Duration::from_millis(100))? {
//!     let gt = frame.f32(scene::GT.name)?;
//!     assert_eq!(gt.shape(), &[6, 2]);
//! }
//! # Ok(()) }
//! ```

pub mod contract;
pub mod error;
pub mod frame;
pub mod schema;
pub mod topics;
pub mod transport;

pub use contract::{CONTRACT_VERSION, DType, FrameHeader, HEADER_BYTES, TensorEntry};
pub use error::{BusError, Result};
pub use frame::{
    Element, FrameLayout, FrameView, OwnedFrame, RawTensor, TensorSpec, TensorView, TensorsMut,
    validate,
};
pub use topics::{Qos, TopicSpec};
pub use transport::{
    Bus, BusOptions, DEAD_SWEEP_EVERY, Frame, Loan, NODE_NAME_ENV, PREFIX_ENV, PubStats, Publisher,
    ReadyListener, SubStats, Subscriber, remove_dead_nodes,
};

impl BusError {
    /// Errors about one bad sample: log, count and continue with the next one.
    pub fn is_frame_error(&self) -> bool {
        matches!(
            self,
            BusError::InvalidFrame(_)
                | BusError::NonFinite { .. }
                | BusError::SchemaMismatch { .. }
                | BusError::MissingTensor(_)
                | BusError::WrongDType { .. }
        ) || matches!(self, BusError::ContractMismatch { topic, .. } if topic.starts_with("(frame"))
    }
}
