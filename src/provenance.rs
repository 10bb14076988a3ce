//! The provenance every weights file diver writes for a user carries (safetensors metadata
//! `diver.split`, `diver.split_file`, `diver.data_sha256`, `diver.command`), built here because
//! only the binary sees both the splits (perception) and the learner (rewarder).
//!
//! `diver.data_sha256` hashes the training data's identity, not its bytes:
//! - training on a split's worlds (online RL, `train il --expert-frames`): the split file's
//!   name, the sorted `relative path<TAB>size` of the split's CommonRoad files and its seed
//!   range; without `--split`, every file under `commonroad/` and the base seed (split `all`);
//! - training on recorded sessions (`train il --session`, `train grpo`): the sorted
//!   `file name<TAB>size` of the session's MCAP files; the split is the one the recorded launch
//!   file's perception node names, else `unknown`.

use std::path::{Path, PathBuf};

use anyhow::Context;
use clap::Parser;
use diver_perception::splits::{BUILTIN_NAME, SplitSet};
use diver_rewarder::Provenance;
use diver_rewarder::provenance::{UNKNOWN, command_line};
use sha2::{Digest, Sha256};

/// The split name written when the worlds used every file (no `--split`): it overlaps every
/// split, and `diver eval` refuses it.
pub const ALL: &str = "all";

/// The git commit this binary was built from (`build.rs`; `unknown` outside a git checkout):
/// written into weights (`diver.build`), evaluation rows and recipe stage records.
pub const BUILD: &str = env!("DIVER_GIT_HEAD");

#[derive(Parser)]
struct PerceptionCli {
    #[command(flatten)]
    args: diver_perception::PerceptionArgs,
}

fn hex(lines: &[String]) -> String {
    let mut h = Sha256::new();
    for l in lines {
        h.update(l.as_bytes());
        h.update(b"\n");
    }
    h.finalize().iter().map(|b| format!("{b:02x}")).collect()
}

fn size(p: &Path) -> anyhow::Result<u64> {
    Ok(std::fs::metadata(p)
        .with_context(|| format!("reading {}", p.display()))?
        .len())
}

/// Provenance of worlds run on `split` of `splits` (or on every file when `split` is `None`).
pub fn for_worlds(
    data: &Path,
    split: Option<&str>,
    splits: Option<&Path>,
    seed: u64,
) -> anyhow::Result<Provenance> {
    let root = data.join("commonroad");
    let (name, file, mut lines) = match split {
        Some(name) => {
            let set = SplitSet::load(splits)?;
            let s = set.get(name)?;
            let mut lines = Vec::with_capacity(s.files.len() + 2);
            for f in &s.files {
                lines.push(format!("{f}\t{}", size(&root.join(f))?));
            }
            lines.sort();
            lines.push(format!("seeds {}..{}", s.seeds.0, s.seeds.1));
            (name.to_string(), set.source.clone(), lines)
        }
        None => {
            let catalog = diver_perception::scenarios::Catalog::open(data)
                .with_context(|| format!("data root {}", data.display()))?;
            let mut lines = Vec::with_capacity(catalog.files.len() + 1);
            for f in &catalog.files {
                let rel = f.strip_prefix(&root).unwrap_or(f);
                lines.push(format!("{}\t{}", rel.display(), size(f)?));
            }
            lines.sort();
            lines.push(format!("seed {seed}"));
            (ALL.to_string(), BUILTIN_NAME.to_string(), lines)
        }
    };
    lines.insert(0, format!("split file {file}"));
    Ok(Provenance {
        split: name,
        split_file: file,
        data_sha256: hex(&lines),
        command: command_line(),
        map_edges: None,
        build: Some(BUILD.to_string()),
    })
}

/// Provenance of worlds a perception command line describes (its `--data`, `--split`,
/// `--splits`, `--seed`); `default_data` when it names no data root.
pub fn for_perception_argv(argv: &[String]) -> anyhow::Result<Provenance> {
    let cli = PerceptionCli::try_parse_from(
        std::iter::once("perception".to_string()).chain(argv.iter().cloned()),
    )
    .context("perception flags")?;
    let a = cli.args;
    let data = diver_perception::data_root(a.data.as_deref());
    Ok(Provenance {
        map_edges: Some(a.map_edges.name().to_string()),
        ..for_worlds(&data, a.split.as_deref(), a.splits.as_deref(), a.seed)?
    })
}

/// The perception node's flags of a launch file's text.
fn perception_argv_of_launch(path: &Path, text: String) -> anyhow::Result<Vec<String>> {
    let launch =
        crate::launch::config::LaunchFile::parse(path, text).map_err(|e| anyhow::anyhow!("{e}"))?;
    launch
        .nodes
        .iter()
        .find(|n| n.cmd == "perception")
        .map(|n| n.args.clone())
        .context("the launch file has no perception node")
}

/// Provenance of the online learner under `diver launch`: the worlds of the launch file's
/// perception node (`$DIVER_LAUNCH_FILE`); `unknown` when run on its own.
pub fn for_rewarder() -> Provenance {
    let from_launch = || -> anyhow::Result<Provenance> {
        let path =
            PathBuf::from(std::env::var_os("DIVER_LAUNCH_FILE").context("not under diver launch")?);
        let text = std::fs::read_to_string(&path)
            .with_context(|| format!("reading {}", path.display()))?;
        for_perception_argv(&perception_argv_of_launch(&path, text)?)
    };
    from_launch().unwrap_or_else(|e| {
        tracing::warn!("training split unknown ({e:#}): checkpoints record diver.split = unknown");
        Provenance {
            split: UNKNOWN.to_string(),
            split_file: BUILTIN_NAME.to_string(),
            data_sha256: UNKNOWN.to_string(),
            command: command_line(),
            map_edges: None,
            build: Some(BUILD.to_string()),
        }
    })
}

/// The MCAP files of `--session` paths (a folder: its `*.mcap`).
fn session_files(paths: &[PathBuf]) -> Vec<PathBuf> {
    let mut out = Vec::new();
    for p in paths {
        if p.is_dir() {
            if let Ok(rd) = std::fs::read_dir(p) {
                let mut v: Vec<PathBuf> = rd
                    .filter_map(|e| e.ok().map(|e| e.path()))
                    .filter(|f| f.extension().is_some_and(|x| x == "mcap"))
                    .collect();
                v.sort();
                out.extend(v);
            }
        } else {
            out.push(p.clone());
        }
    }
    out
}

/// Provenance of training on recorded sessions.
pub fn for_sessions(paths: &[PathBuf]) -> anyhow::Result<Provenance> {
    let files = session_files(paths);
    let mut lines = Vec::with_capacity(files.len());
    for f in &files {
        let name = f.file_name().map_or_else(
            || f.display().to_string(),
            |n| n.to_string_lossy().into_owned(),
        );
        lines.push(format!("{name}\t{}", size(f)?));
    }
    lines.sort();
    // The split the recording's perception used, if its launch file is in the metadata.
    let recorded = files.iter().find_map(|f| {
        let info = diver_recorder::info(f).ok()?;
        let text = info
            .metadata
            .iter()
            .find(|(n, _)| n == "diver.launch")
            .and_then(|(_, m)| m.get("toml"))?
            .clone();
        let argv = perception_argv_of_launch(Path::new("recorded launch.toml"), text).ok()?;
        let cli =
            PerceptionCli::try_parse_from(std::iter::once("perception".to_string()).chain(argv))
                .ok()?;
        Some((cli.args.split, cli.args.splits, cli.args.map_edges))
    });
    let map_edges = recorded.as_ref().map(|r| r.2.name().to_string());
    let (split, split_file) = match recorded {
        Some((Some(s), file, _)) => (
            s,
            file.map_or_else(|| BUILTIN_NAME.to_string(), |p| p.display().to_string()),
        ),
        Some((None, _, _)) => (ALL.to_string(), BUILTIN_NAME.to_string()),
        None => (UNKNOWN.to_string(), BUILTIN_NAME.to_string()),
    };
    Ok(Provenance {
        split,
        split_file,
        data_sha256: hex(&lines),
        command: command_line(),
        map_edges,
        build: Some(BUILD.to_string()),
    })
}
