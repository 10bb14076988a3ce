//! Rewarder: the DIVER rewards, the Hungarian matching loss, GRPO and the online learner.
//!
//! Paper map: [`rewards`] (§"Reinforcement Learning for Trajectory Planning": r_div, r_safe, r_TC,
//! r_LK, PDMS), [`matching`] (§"Matching Loss for Diverse Trajectories"), [`grpo`] (§"Overview of
//! Group Relative Policy Optimization" and the total objective).

pub mod bench;
pub mod checkpoint;
pub mod curves;
pub mod decisions;
pub mod error;
pub mod experience;
pub mod frames;
pub mod geometry;
pub mod grpo;
pub mod hungarian;
pub mod ingest;
pub mod learner;
pub mod matching;
pub mod optim;
pub mod outcome;
pub mod process;
pub mod provenance;
pub mod published;
pub mod replay;
pub mod rewards;
pub mod rollout;
pub mod scene;
pub mod schedule;
pub mod session;
pub mod setup;
pub mod stream;
pub mod train;
pub mod weights_out;

pub use bench::{BenchArgs, BenchReport, bench};
pub use error::{Error, Result};
pub use process::{RewarderArgs, run};
pub use provenance::Provenance;
pub use train::{
    TrainAnchorsArgs, TrainGrpoArgs, TrainIlArgs, TrainSummary, train_anchors, train_grpo,
    train_il, train_il_cached, train_il_on,
};
