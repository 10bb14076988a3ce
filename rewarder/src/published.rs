//! The highest weights version the learner of a session has published, in
//! `<session>/learner/published_version`.
//!
//! A checkpoint records the version of its weights, but a crash loses the versions published
//! after it (up to `--checkpoint-every-s` of them). The planner accepts only versions above its
//! live one, so a learner resumed from the checkpoint would have every weight it publishes
//! refused until it caught up. The version is therefore recorded here *before* each publish
//! (a crash between the two skips a number, never reuses one) and a resumed learner continues
//! above it.

use std::path::{Path, PathBuf};

use crate::{Error, Result};

/// The record file of one session.
#[derive(Debug, Clone)]
pub struct PublishedVersion {
    path: PathBuf,
}

impl PublishedVersion {
    /// The record under a learner output folder (`<session>/learner`).
    pub fn in_dir(dir: &Path) -> Self {
        Self {
            path: dir.join("published_version"),
        }
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The recorded version; `None` when nothing was published yet. A damaged record is
    /// reported and ignored (the checkpoint's own version is then the floor).
    pub fn read(&self) -> Option<u64> {
        let text = std::fs::read_to_string(&self.path).ok()?;
        match text.trim().parse() {
            Ok(v) => Some(v),
            Err(_) => {
                tracing::warn!(path = %self.path.display(), "unreadable published-version record ignored");
                None
            }
        }
    }

    /// Records `version` (temp file + rename: the record is never half-written).
    pub fn record(&self, version: u64) -> Result<()> {
        let tmp = self.path.with_extension("tmp");
        let io = |path: &Path| {
            let path = path.to_path_buf();
            move |source| Error::Io { path, source }
        };
        std::fs::write(&tmp, version.to_string()).map_err(io(&tmp))?;
        std::fs::rename(&tmp, &self.path).map_err(io(&self.path))
    }

    /// Moves the record aside (a `--fresh` start begins its versions at 1 again).
    pub fn clear(&self) -> Result<()> {
        match std::fs::remove_file(&self.path) {
            Ok(()) => Ok(()),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(()),
            Err(source) => Err(Error::Io {
                path: self.path.clone(),
                source,
            }),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn records_and_reads_back() {
        let scratch = tempfile::tempdir().unwrap();
        let p = PublishedVersion::in_dir(scratch.path());
        assert_eq!(p.read(), None);
        p.record(12).unwrap();
        assert_eq!(p.read(), Some(12));
        std::fs::write(p.path(), "garbage").unwrap();
        assert_eq!(p.read(), None);
        p.clear().unwrap();
        assert_eq!(p.read(), None);
        p.clear().unwrap();
    }
}
