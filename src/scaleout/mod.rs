//! Scale-out over zenoh: rollout actors on other hosts feeding one learner.
//!
//! An actor host runs perception + planner on its own iceoryx2 bus and `diver actor`, which
//! publishes every `scene`, `plan` and `episode` frame (the bus frame's exact bytes: header, then payload)
//! to `diver/<session>/rollout/<actor-id>` and republishes the weights it receives from
//! `diver/<session>/weights` onto its local `weights` topic. The learner host runs the rewarder
//! and recorder on its bus and `diver ingress`, which validates every remote frame with the bus
//! contract, republishes it onto the local `scene`/`plan`/`episode` topics (the one data path the rewarder
//! has) and egresses each local `weights` frame to zenoh. iceoryx2 stays the path inside a host;
//! zenoh is the only thing between hosts.

pub mod actor;
pub mod ingress;
pub mod probe;
pub mod wire;
pub mod zconf;
