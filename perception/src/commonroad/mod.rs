//! CommonRoad scenarios: the XML model, its reader and file discovery.

pub mod export;
pub mod model;
pub mod reader;

pub use model::*;
pub use reader::{CommonRoadError, parse_scenario, read_scenario};

use std::path::{Path, PathBuf};

/// All `*.xml` files below `dir`, sorted so that scene indices are stable across runs.
pub fn scenario_files(dir: &Path) -> std::io::Result<Vec<PathBuf>> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d)? {
            let p = e?.path();
            if p.is_dir() {
                stack.push(p);
            } else if p.extension().is_some_and(|x| x == "xml") {
                out.push(p);
            }
        }
    }
    out.sort();
    Ok(out)
}
