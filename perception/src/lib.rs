//! Perception: scene sources (closed-loop world on CommonRoad maps + NGSIM traffic), expert, sensors.

pub mod bench;
pub mod commonroad;
pub mod expert;
pub mod learner_pace;
pub mod map;
pub mod process;
pub mod render;
pub mod scenarios;
pub mod scenarios_cli;
pub mod scene;
pub mod sensors;
pub mod splits;
pub mod world;

pub use process::{PerceptionArgs, run};
pub use scenarios_cli::{ScenariosArgs, run as scenarios};

/// Data root: `--data`, else `$DIVER_DATA`, else `../shared/data` relative to the working dir.
pub fn data_root(flag: Option<&std::path::Path>) -> std::path::PathBuf {
    if let Some(p) = flag {
        return p.to_path_buf();
    }
    std::env::var_os("DIVER_DATA")
        .map_or_else(|| std::path::PathBuf::from("../shared/data"), Into::into)
}
