//! A checkpoint under evaluation: its bytes' sha256 (so a table names exactly what it measured)
//! and the training split its metadata records, checked against the split being evaluated.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use anyhow::{Context, bail};
use diver_perception::splits::SplitSet;
use sha2::{Digest, Sha256};

/// Metadata keys naming the split a checkpoint was trained on (`train`, …) and the split file
/// it came from (default: the built-in one); written by `diver train` and the learner.
pub use diver_rewarder::provenance::{SPLIT_FILE_KEY, SPLIT_KEY};

#[derive(Debug, Clone)]
pub struct Checkpoint {
    pub path: PathBuf,
    pub sha256: String,
    pub metadata: HashMap<String, String>,
}

/// The road-edge set a weights file's metadata says it trained on (`diver.map_edges`;
/// `lane-bounds` for every file from before the option): the one reading that `diver eval`,
/// `diver launch` and `train recipe --from-il` share.
pub fn trained_map_edges(metadata: &HashMap<String, String>) -> &str {
    metadata
        .get(diver_rewarder::provenance::MAP_EDGES_KEY)
        .map_or(diver_bus::schema::scene::EDGE_SETS[0], String::as_str)
}

impl Checkpoint {
    /// Reads and validates the file as safetensors; a missing or malformed file is an error that
    /// names it.
    pub fn open(path: &Path) -> anyhow::Result<Checkpoint> {
        let bytes =
            std::fs::read(path).with_context(|| format!("checkpoint {}", path.display()))?;
        let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes).map_err(|e| {
            anyhow::anyhow!(
                "checkpoint {} is not a safetensors file: {e}",
                path.display()
            )
        })?;
        let sha256 = Sha256::digest(&bytes)
            .iter()
            .map(|b| format!("{b:02x}"))
            .collect();
        Ok(Checkpoint {
            path: path.to_path_buf(),
            sha256,
            metadata: meta.metadata().clone().unwrap_or_default(),
        })
    }

    /// The training split named in the metadata, if any (`unknown` counts as none).
    pub fn training_split(&self) -> Option<&str> {
        self.metadata
            .get(SPLIT_KEY)
            .map(String::as_str)
            .filter(|s| *s != diver_rewarder::provenance::UNKNOWN)
    }

    /// One line for the report header: what the metadata says about how it was made.
    pub fn provenance_line(&self) -> String {
        let get = |k: &str| self.metadata.get(k).map_or("-", String::as_str);
        format!(
            "checkpoint {} (sha256 {}): split {} of {}, data sha256 {}, made by `{}`",
            self.path.display(),
            &self.sha256[..12.min(self.sha256.len())],
            get(SPLIT_KEY),
            get(SPLIT_FILE_KEY),
            get(diver_rewarder::provenance::DATA_SHA256_KEY),
            get(diver_rewarder::provenance::COMMAND_KEY),
        )
    }

    /// The road-edge set the weights trained on (`diver.map_edges`; `lane-bounds` for every
    /// file from before the option).
    pub fn map_edges(&self) -> &str {
        trained_map_edges(&self.metadata)
    }

    /// Refuses evaluation on a split that shares files or seeds with the checkpoint's training
    /// split; without split metadata, says that the overlap cannot be checked.
    pub fn check_split(&self, splits: &SplitSet, eval: &str) -> anyhow::Result<()> {
        let Some(trained) = self.training_split() else {
            tracing::warn!(
                checkpoint = %self.path.display(),
                "the checkpoint's training split is unknown (no `{SPLIT_KEY}` metadata): \
                 cannot check that it never saw the {eval} split"
            );
            return Ok(());
        };
        if trained == crate::provenance::ALL {
            bail!(
                "checkpoint {} was trained on every CommonRoad file and seed (made without \
                 --split): it overlaps the {eval} split, refusing",
                self.path.display()
            );
        }
        let file = self
            .metadata
            .get(SPLIT_FILE_KEY)
            .map_or(diver_perception::splits::BUILTIN_NAME, String::as_str);
        if file != splits.source {
            bail!(
                "checkpoint {} was trained on split {trained:?} of {file}, but evaluation uses \
                 {}: cannot check the splits for overlap",
                self.path.display(),
                splits.source
            );
        }
        let eval_split = splits.get(eval)?;
        let train_split = splits.get(trained).with_context(|| {
            format!(
                "checkpoint {} names training split {trained:?}",
                self.path.display()
            )
        })?;
        if trained == eval {
            bail!(
                "checkpoint {} was trained on split {trained:?}: refusing to evaluate it on the \
                 same split",
                self.path.display()
            );
        }
        if let Some(what) = train_split.overlap(eval_split) {
            bail!(
                "checkpoint {} was trained on split {trained:?}, which overlaps the evaluation \
                 split {eval:?} ({what}): refusing",
                self.path.display()
            );
        }
        Ok(())
    }
}
