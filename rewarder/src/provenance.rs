//! Where a weights file came from, written into its safetensors metadata so that `diver eval`
//! can refuse a checkpoint on data it trained on and a reader can tell how it was made. The
//! binary fills it in (it alone knows the splits and the data); this crate only carries it to
//! every weights file it writes.

use std::collections::HashMap;

/// Metadata key: the split the training data came from (`train`, …, or `unknown`).
pub const SPLIT_KEY: &str = "diver.split";
/// Metadata key: the split file that split is defined in (`splits/v1.toml` when built in).
pub const SPLIT_FILE_KEY: &str = "diver.split_file";
/// Metadata key: sha256 of the training data's identity (what exactly is hashed is said by
/// whoever builds the [`Provenance`]: a split's files and seeds, or the session files).
pub const DATA_SHA256_KEY: &str = "diver.data_sha256";
/// Metadata key: the command line that made the file.
pub const COMMAND_KEY: &str = "diver.command";
/// Metadata key: which road edges the training scenes' edge tokens carried (perception's
/// `--map-edges`: `lane-bounds` or `drivable`); absent where it cannot be known, and in every
/// file written before the option existed (which trained on `lane-bounds`).
pub const MAP_EDGES_KEY: &str = "diver.map_edges";
/// Metadata key: the git commit of the `diver` build that wrote the file (absent in files from
/// before it was recorded, and where the writer is not the `diver` binary).
pub const BUILD_KEY: &str = "diver.build";

/// The split name written when the training data's split cannot be known.
pub const UNKNOWN: &str = "unknown";

#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Provenance {
    pub split: String,
    pub split_file: String,
    pub data_sha256: String,
    pub command: String,
    /// The road-edge set of the training scenes, when known ([`MAP_EDGES_KEY`]).
    pub map_edges: Option<String>,
    /// The writing build's git commit ([`BUILD_KEY`]), when known.
    pub build: Option<String>,
}

impl Provenance {
    /// The safetensors metadata (`__metadata__`) entries.
    pub fn metadata(&self) -> HashMap<String, String> {
        let mut m = HashMap::from([
            (SPLIT_KEY.to_string(), self.split.clone()),
            (SPLIT_FILE_KEY.to_string(), self.split_file.clone()),
            (DATA_SHA256_KEY.to_string(), self.data_sha256.clone()),
            (COMMAND_KEY.to_string(), self.command.clone()),
        ]);
        if let Some(e) = &self.map_edges {
            m.insert(MAP_EDGES_KEY.to_string(), e.clone());
        }
        if let Some(b) = &self.build {
            m.insert(BUILD_KEY.to_string(), b.clone());
        }
        m
    }
}

/// This process's command line (`std::env::args` joined by spaces).
pub fn command_line() -> String {
    // A stage the recipe (or the launcher) started runs as `/proc/self/exe …`: say `diver`.
    std::env::args()
        .enumerate()
        .map(|(i, a)| match (i, a.as_str()) {
            (0, "/proc/self/exe") => "diver".to_string(),
            _ => a,
        })
        .collect::<Vec<_>>()
        .join(" ")
}
