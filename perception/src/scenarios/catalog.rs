//! The scenario catalog: every CommonRoad file under the data root, loaded on first use and
//! shared (read-only) by all worlds.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

use crate::commonroad::{CommonRoadError, Scenario, read_scenario, scenario_files};
use crate::map::{MapError, RoadMap};

#[derive(Debug, thiserror::Error)]
pub enum CatalogError {
    #[error("cannot list CommonRoad files under {dir}: {source}")]
    List {
        dir: PathBuf,
        source: std::io::Error,
    },
    #[error("no CommonRoad files under {0}")]
    Empty(PathBuf),
    #[error(transparent)]
    Read(#[from] CommonRoadError),
    #[error(transparent)]
    Map(#[from] MapError),
    #[error("scene index {0} out of range")]
    Index(usize),
}

/// A parsed file and its road map.
#[derive(Debug)]
pub struct Loaded {
    pub scenario: Arc<Scenario>,
    pub map: Arc<RoadMap>,
}

#[derive(Debug)]
pub struct Catalog {
    pub root: PathBuf,
    pub files: Vec<PathBuf>,
    cache: Mutex<HashMap<usize, Arc<Loaded>>>,
}

impl Catalog {
    /// Lists `<data>/commonroad/**.xml`.
    pub fn open(data: &Path) -> Result<Catalog, CatalogError> {
        let root = data.join("commonroad");
        let files = scenario_files(&root).map_err(|source| CatalogError::List {
            dir: root.clone(),
            source,
        })?;
        if files.is_empty() {
            return Err(CatalogError::Empty(root));
        }
        Ok(Catalog {
            root,
            files,
            cache: Mutex::new(HashMap::new()),
        })
    }

    /// A catalog of exactly these files (a split, or the files a user brings), in the given
    /// order; `root` is what names are made relative to and what `files_in` folders hang from.
    pub fn from_files(root: PathBuf, files: Vec<PathBuf>) -> Result<Catalog, CatalogError> {
        if files.is_empty() {
            return Err(CatalogError::Empty(root));
        }
        Ok(Catalog {
            root,
            files,
            cache: Mutex::new(HashMap::new()),
        })
    }

    /// Indices of the files in `sub` (a folder relative to `commonroad/`); NGSIM `_S-` files
    /// (initial states only) are skipped for recorded scenes.
    pub fn files_in(&self, sub: &str) -> Vec<usize> {
        let dir = self.root.join(sub);
        self.files
            .iter()
            .enumerate()
            .filter(|(_, f)| {
                f.starts_with(&dir)
                    && !(sub.starts_with("ngsim") && f.to_string_lossy().contains("_S-"))
            })
            .map(|(i, _)| i)
            .collect()
    }

    pub fn name(&self, idx: usize) -> String {
        let Some(f) = self.files.get(idx) else {
            return String::new();
        };
        // A file a user brings from outside the data root is named by its path as given.
        f.strip_prefix(&self.root)
            .unwrap_or(f)
            .display()
            .to_string()
    }

    /// Parses (once) and returns file `idx`.
    pub fn load(&self, idx: usize) -> Result<Arc<Loaded>, CatalogError> {
        if let Some(l) = self.cache.lock().ok().and_then(|c| c.get(&idx).cloned()) {
            return Ok(l);
        }
        let path = self.files.get(idx).ok_or(CatalogError::Index(idx))?;
        let scenario = read_scenario(path)?;
        for line in &scenario.ignored {
            tracing::debug!("{line}");
        }
        let mut map = RoadMap::from_scenario(&scenario)?;
        map.name = self.name(idx);
        let loaded = Arc::new(Loaded {
            scenario: Arc::new(scenario),
            map: Arc::new(map),
        });
        if let Ok(mut c) = self.cache.lock() {
            c.insert(idx, loaded.clone());
        }
        Ok(loaded)
    }
}
