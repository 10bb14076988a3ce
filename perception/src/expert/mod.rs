//! The expert: a sampling-based Frenet lattice planner (target lanes × target speeds × lateral
//! offsets), checked against agent predictions and the road, that gives each frame its
//! ground-truth future and K distinct feasible reference trajectories.

pub mod lattice;

pub use lattice::{Candidate, ExpertConfig, ExpertOutput, Manoeuvre, TargetLane, plan};
