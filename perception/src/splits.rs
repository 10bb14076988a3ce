//! Named, versioned data splits (`train`, `val`, `test`): which CommonRoad files and which
//! scenario-family seeds each may use. Split by file and by seed range, never by frame, so no
//! scene a model trained on can reappear in its evaluation. The checked-in `splits/v1.toml` is
//! built in; another file can be given with `--splits`.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::Deserialize;

use crate::scenarios::{Catalog, CatalogError};

/// The built-in split file (`splits/v1.toml` of the repository).
pub const BUILTIN: &str = include_str!("../../splits/v1.toml");
/// How the built-in file is named in messages and checkpoint metadata.
pub const BUILTIN_NAME: &str = "splits/v1.toml";

#[derive(Debug, thiserror::Error)]
pub enum SplitError {
    #[error("cannot read split file {path}: {source}")]
    Read {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("split file {path}: {msg}")]
    Parse { path: String, msg: String },
    #[error("split file {path} has no split {name:?} (it has: {known})")]
    Unknown {
        path: String,
        name: String,
        known: String,
    },
    #[error("split file {path}: splits {a} and {b} overlap: {what}")]
    Overlap {
        path: String,
        a: String,
        b: String,
        what: String,
    },
    #[error("split {split}: file {file} is not under {root}")]
    Missing {
        split: String,
        file: String,
        root: PathBuf,
    },
    #[error(transparent)]
    Catalog(#[from] CatalogError),
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawSplit {
    seeds: [u64; 2],
    files: Vec<String>,
}

#[derive(Debug, Deserialize)]
struct RawFile {
    version: u32,
    #[serde(flatten)]
    splits: BTreeMap<String, RawSplit>,
}

/// One split: files relative to `<data>/commonroad`, seeds `[seeds.0, seeds.1)`.
#[derive(Debug, Clone, PartialEq)]
pub struct Split {
    pub name: String,
    pub files: Vec<String>,
    pub seeds: (u64, u64),
}

/// A split file: every split it names, checked pairwise disjoint on load.
#[derive(Debug, Clone)]
pub struct SplitSet {
    /// Where it came from (a path, or [`BUILTIN_NAME`]).
    pub source: String,
    pub version: u32,
    pub splits: BTreeMap<String, Split>,
}

impl Split {
    /// Why two splits share data (a file, or seeds), if they do.
    pub fn overlap(&self, other: &Split) -> Option<String> {
        let shared: Vec<&String> = self
            .files
            .iter()
            .filter(|f| other.files.contains(f))
            .collect();
        if let Some(first) = shared.first() {
            return Some(format!("{} shared file(s), e.g. {first}", shared.len()));
        }
        let (a, b) = (self.seeds, other.seeds);
        (a.0 < b.1 && b.0 < a.1).then(|| {
            format!(
                "seed ranges [{}, {}) and [{}, {}) intersect",
                a.0, a.1, b.0, b.1
            )
        })
    }

    /// Whether a file (path relative to `commonroad/`) belongs to this split.
    pub fn contains_file(&self, rel: &str) -> bool {
        self.files.iter().any(|f| f == rel)
    }

    /// Whether a seed lies in this split's range.
    pub fn contains_seed(&self, seed: u64) -> bool {
        self.seeds.0 <= seed && seed < self.seeds.1
    }

    /// A catalog of exactly this split's files under `<data>/commonroad`; a listed file that is
    /// missing is an error (a silently smaller split would change every number).
    pub fn catalog(&self, data: &Path) -> Result<Catalog, SplitError> {
        let root = data.join("commonroad");
        let mut files = Vec::with_capacity(self.files.len());
        for f in &self.files {
            let p = root.join(f);
            if !p.is_file() {
                return Err(SplitError::Missing {
                    split: self.name.clone(),
                    file: f.clone(),
                    root,
                });
            }
            files.push(p);
        }
        files.sort();
        Ok(Catalog::from_files(root, files)?)
    }
}

impl SplitSet {
    /// The built-in `splits/v1.toml`.
    pub fn builtin() -> Result<SplitSet, SplitError> {
        SplitSet::parse(BUILTIN, BUILTIN_NAME)
    }

    /// A split file from disk, or the built-in one when `path` is `None`.
    pub fn load(path: Option<&Path>) -> Result<SplitSet, SplitError> {
        let Some(path) = path else {
            return SplitSet::builtin();
        };
        let text = std::fs::read_to_string(path).map_err(|source| SplitError::Read {
            path: path.to_path_buf(),
            source,
        })?;
        SplitSet::parse(&text, &path.display().to_string())
    }

    pub fn parse(text: &str, source: &str) -> Result<SplitSet, SplitError> {
        let raw: RawFile = toml::from_str(text).map_err(|e| SplitError::Parse {
            path: source.to_string(),
            msg: e.to_string(),
        })?;
        let mut splits = BTreeMap::new();
        for (name, r) in raw.splits {
            if r.seeds[0] >= r.seeds[1] {
                return Err(SplitError::Parse {
                    path: source.to_string(),
                    msg: format!("split {name}: empty seed range {:?}", r.seeds),
                });
            }
            if r.files.is_empty() {
                return Err(SplitError::Parse {
                    path: source.to_string(),
                    msg: format!("split {name} lists no files"),
                });
            }
            splits.insert(
                name.clone(),
                Split {
                    name,
                    files: r.files,
                    seeds: (r.seeds[0], r.seeds[1]),
                },
            );
        }
        let set = SplitSet {
            source: source.to_string(),
            version: raw.version,
            splits,
        };
        set.check_disjoint()?;
        Ok(set)
    }

    /// Every pair of splits is disjoint in files and seeds.
    pub fn check_disjoint(&self) -> Result<(), SplitError> {
        let all: Vec<&Split> = self.splits.values().collect();
        for (i, a) in all.iter().enumerate() {
            for b in &all[i + 1..] {
                if let Some(what) = a.overlap(b) {
                    return Err(SplitError::Overlap {
                        path: self.source.clone(),
                        a: a.name.clone(),
                        b: b.name.clone(),
                        what,
                    });
                }
            }
        }
        Ok(())
    }

    pub fn get(&self, name: &str) -> Result<&Split, SplitError> {
        self.splits.get(name).ok_or_else(|| SplitError::Unknown {
            path: self.source.clone(),
            name: name.to_string(),
            known: self.splits.keys().cloned().collect::<Vec<_>>().join(", "),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn builtin_splits_are_disjoint_and_cover_both_ngsim_locations_in_test() {
        let set = SplitSet::builtin().unwrap_or_else(|e| panic!("{e}"));
        for name in ["train", "val", "test"] {
            assert!(set.get(name).is_ok(), "{name}");
        }
        let test = set.get("test").unwrap_or_else(|e| panic!("{e}"));
        for loc in ["ngsim/US101/", "ngsim/Lankershim/"] {
            assert!(test.files.iter().any(|f| f.starts_with(loc)), "{loc}");
        }
        // Every family draws from at least one test file.
        for fam in crate::scenarios::Family::ALL {
            assert!(
                fam.sources()
                    .iter()
                    .any(|d| test.files.iter().any(|f| f.starts_with(&format!("{d}/")))),
                "{}",
                fam.name()
            );
        }
    }

    #[test]
    fn overlapping_split_file_is_refused() {
        let text = r#"version = 1
[train]
seeds = [0, 10]
files = ["maps/a.xml", "maps/b.xml"]
[test]
seeds = [10, 20]
files = ["maps/b.xml"]
"#;
        let e = SplitSet::parse(text, "t.toml")
            .err()
            .map(|e| e.to_string())
            .unwrap_or_default();
        assert!(e.contains("overlap") && e.contains("maps/b.xml"), "{e}");
        let seeds = text
            .replace("[10, 20]", "[5, 20]")
            .replace("files = [\"maps/b.xml\"]", "files = [\"maps/c.xml\"]");
        let e = SplitSet::parse(&seeds, "t.toml")
            .err()
            .map(|e| e.to_string())
            .unwrap_or_default();
        assert!(e.contains("seed ranges"), "{e}");
        let unknown = SplitSet::parse(
            &text.replace("files = [\"maps/b.xml\"]", "files = [\"maps/c.xml\"]"),
            "t.toml",
        )
        .and_then(|s| s.get("val").map(|_| ()))
        .err()
        .map(|e| e.to_string())
        .unwrap_or_default();
        assert!(unknown.contains("no split \"val\""), "{unknown}");
    }
}
