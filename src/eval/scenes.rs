//! `diver eval --scenarios`: any CommonRoad files a user brings. Each readable file becomes jobs
//! (a pseudo-ego episode and open-loop sample where it has recorded traffic, the scenario
//! families where it is a bare map); what cannot be used is said in one line per file and the
//! run goes on.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::{Context, bail};
use diver_perception::commonroad::scenario_files;
use diver_perception::scenarios::{Catalog, Family, pseudo_ego_world};
use diver_perception::splits::SplitSet;
use diver_perception::world::WorldConfig;

use super::EvalArgs;
use super::episode::Job;

/// Files named on the command line, folders expanded to their `*.xml`, in the order given.
fn expand(paths: &[PathBuf]) -> anyhow::Result<Vec<PathBuf>> {
    let mut out = Vec::new();
    for p in paths {
        if p.is_dir() {
            out.extend(scenario_files(p).with_context(|| format!("listing {}", p.display()))?);
        } else if p.is_file() {
            out.push(p.clone());
        } else {
            return Err(std::io::Error::new(
                std::io::ErrorKind::NotFound,
                format!("--scenarios {}: no such file or folder", p.display()),
            ))
            .context("scenario input");
        }
    }
    Ok(out)
}

/// The catalog of the user's files, the jobs, and the lines to print (choices and skips).
pub fn user_jobs(
    args: &EvalArgs,
    data: &Path,
    splits: &SplitSet,
    trained_on: &[String],
    families: &[Family],
) -> anyhow::Result<(Arc<Catalog>, Vec<Job>, Vec<String>)> {
    let files = expand(&args.scenarios)?;
    // A file the checkpoint trained on is refused like an overlapping split.
    for name in trained_on {
        let split = splits.get(name)?;
        for f in &files {
            let Ok(canon) = f.canonicalize() else {
                continue;
            };
            let hit = split.files.iter().any(|rel| {
                data.join("commonroad")
                    .join(rel)
                    .canonicalize()
                    .is_ok_and(|c| c == canon)
            });
            if hit {
                bail!(
                    "{} is in split {name:?}, which a checkpoint under evaluation trained on: refusing",
                    f.display()
                );
            }
        }
    }
    let catalog = Arc::new(Catalog::from_files(PathBuf::new(), files)?);
    let cfg = WorldConfig::default();
    let mut jobs = Vec::new();
    let mut notes = Vec::new();
    for index in 0..catalog.files.len() {
        let name = catalog.name(index);
        let loaded = match catalog.load(index) {
            Ok(l) => l,
            Err(e) => {
                notes.push(format!("{name}: not evaluated: {e}"));
                continue;
            }
        };
        for line in &loaded.scenario.ignored {
            notes.push(format!("warning: {line}"));
        }
        let has_traffic = loaded
            .scenario
            .dynamic_obstacles
            .iter()
            .any(|o| !o.trajectory.is_empty());
        if has_traffic {
            match pseudo_ego_world(&loaded, index, &cfg) {
                Ok(p) => {
                    for n in p.notes {
                        notes.push(format!("{name}: {n}"));
                    }
                    jobs.push(Job::FileClosed { index });
                    jobs.push(Job::FileOpen { index });
                }
                Err(e) => notes.push(format!("{name}: not evaluated: {e}")),
            }
        } else {
            notes.push(format!(
                "{name}: no recorded traffic: scenario families on its map, {} episode(s) each",
                args.episodes
            ));
            for &family in families.iter().filter(|f| **f != Family::Recorded) {
                for seed in 0..args.episodes {
                    jobs.push(Job::MapFamily {
                        index,
                        family,
                        seed,
                    });
                }
            }
        }
    }
    if jobs.is_empty() {
        bail!(
            "none of the --scenarios files can be evaluated:\n{}",
            notes.join("\n")
        );
    }
    Ok((catalog, jobs, notes))
}
