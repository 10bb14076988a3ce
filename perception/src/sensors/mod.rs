//! Sensors: semantic/depth cameras by ray casting, noisy detections as agent tokens (missed
//! ones coasted by a tracker, when asked), lane polylines as map tokens, the route command and
//! the route near the ego.

pub mod cameras;
pub mod command;
pub mod detections;
pub mod ground;
pub mod map_tokens;
pub mod route;
pub mod tracker;

pub use cameras::{CameraRig, RigConfig};
pub use command::{Command, route_command};
pub use detections::{DetectionModel, Detections};
pub use ground::{GroundCache, GroundClass};
pub use map_tokens::{MapTokens, map_tokens};
pub use route::route_tokens;
pub use tracker::Tracker;
