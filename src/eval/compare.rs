//! `diver eval compare`: two `diver eval --export` folders of the same seeds, paired episode
//! by episode.
//!
//! Why (issue #12): `--planner-args` applies to every row of one run, so the same weights
//! under two selections cannot be paired inside one table; their exports can. Each difference
//! carries the per-episode SE and the SE with each map's episodes as one cluster
//! ([`report::clustered_se`]): `val` and `test` are split by map, and a selection change that
//! gained +0.013 ± 0.004 over 1 400 `val` episodes was ± 0.008 by map and −0.006 on `test`.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::Context;
use diver_perception::world::EndReason;
use serde::Serialize;

use super::IndexEntry;
use super::report::{clustered_se, mean_se};

#[derive(Debug, Clone, clap::Args)]
pub struct CompareArgs {
    /// The export the differences are taken against (`diver eval --export DIR`).
    #[arg(long)]
    pub base: PathBuf,
    /// The other export, of the same split and seeds.
    #[arg(long)]
    pub other: PathBuf,
    /// Pair one row of the base with another row of the other export, `BASE_ROW=OTHER_ROW`
    /// (row tags as `planner-<checkpoint hash>`, `expert`): two checkpoints, each run with its
    /// own world flags (`--map-edges`, say), on the same seeds. Without it rows pair by tag.
    #[arg(long, value_name = "BASE_ROW=OTHER_ROW", value_parser = parse_pair)]
    pub pair: Option<(String, String)>,
    /// Also write the rows as JSON.
    #[arg(long)]
    pub json: Option<PathBuf>,
}

fn parse_pair(s: &str) -> Result<(String, String), String> {
    match s.split_once('=') {
        Some((b, o)) if !b.trim().is_empty() && !o.trim().is_empty() => {
            Ok((b.trim().to_string(), o.trim().to_string()))
        }
        _ => Err(format!(
            "{s:?}: expected BASE_ROW=OTHER_ROW, e.g. planner-a51dd6dc7ca6=planner-305f6849e0a1"
        )),
    }
}

/// A mean difference (other − base) with its standard errors.
#[derive(Debug, Clone, Copy, Serialize, PartialEq)]
pub struct Diff {
    pub base: f64,
    pub diff: f64,
    pub se: f64,
    pub se_by_map: f64,
}

/// One row (driver and checkpoint) found in both exports.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct CompareRow {
    /// The export's row tag (`planner-<checkpoint hash>`, `expert`).
    pub row: String,
    pub episodes: usize,
    pub maps: usize,
    pub driving_score: Diff,
    pub success: Diff,
    pub collision: Diff,
    pub off_road: Diff,
    pub timeout: Diff,
    /// Driving-score difference per scenario family.
    pub per_family: BTreeMap<String, Diff>,
}

fn read(dir: &Path) -> anyhow::Result<Vec<IndexEntry>> {
    let path = dir.join("index.json");
    let bytes = std::fs::read(&path).with_context(|| format!("reading {}", path.display()))?;
    serde_json::from_slice(&bytes).with_context(|| {
        format!(
            "{}: not an export index with per-episode scores (exports older than 8c72470 lack them; export again)",
            path.display()
        )
    })
}

/// The row tag of an entry: its file name less `_<episode>.xml`.
fn row_of(e: &IndexEntry) -> &str {
    e.file.rsplit_once('_').map_or(e.file.as_str(), |(r, _)| r)
}

/// The mean difference of `f` over `pairs`, and the number of maps they span.
fn diff(pairs: &[(&IndexEntry, &IndexEntry)], f: &dyn Fn(&IndexEntry) -> f64) -> (Diff, usize) {
    let n = pairs.len().max(1) as f64;
    let d: Vec<f64> = pairs.iter().map(|(b, o)| f(o) - f(b)).collect();
    let keyed: Vec<(&str, f64)> = pairs
        .iter()
        .zip(&d)
        .map(|((b, _), x)| (b.scene.as_str(), *x))
        .collect();
    let (diff, se) = mean_se(&d);
    let (se_by_map, maps) = clustered_se(&keyed);
    let d = Diff {
        base: pairs.iter().map(|(b, _)| f(b)).sum::<f64>() / n,
        diff,
        se,
        se_by_map,
    };
    (d, maps)
}

/// Pairs `base` and `other` by row, family, scene and seed; rows found in only one are left out.
/// With `pair = (b, o)` only base row `b` and other row `o` are compared, with each other (the
/// row is named `b → o`).
pub fn compare(
    base: &[IndexEntry],
    other: &[IndexEntry],
    pair: Option<(&str, &str)>,
) -> Vec<CompareRow> {
    let row_name = |e: &IndexEntry| match pair {
        Some((b, o)) => (row_of(e) == b || row_of(e) == o).then(|| format!("{b} → {o}")),
        None => Some(row_of(e).to_string()),
    };
    let key = |e: &IndexEntry, row: String| (row, e.family.clone(), e.scene.clone(), e.seed);
    let in_other = |e: &&IndexEntry| pair.is_none_or(|(_, o)| row_of(e) == o);
    let in_base = |e: &&IndexEntry| pair.is_none_or(|(b, _)| row_of(e) == b);
    let others: BTreeMap<_, &IndexEntry> = other
        .iter()
        .filter(in_other)
        .filter_map(|e| Some((key(e, row_name(e)?), e)))
        .collect();
    let mut by_row: BTreeMap<String, Vec<(&IndexEntry, &IndexEntry)>> = BTreeMap::new();
    for b in base.iter().filter(in_base) {
        let Some(row) = row_name(b) else { continue };
        if let Some(o) = others.get(&key(b, row.clone())) {
            by_row.entry(row).or_default().push((b, o));
        }
    }
    let ended = |r: EndReason| move |e: &IndexEntry| f64::from(u8::from(e.end == r));
    by_row
        .into_iter()
        .map(|(row, pairs)| {
            let mut fams: BTreeMap<String, Vec<(&IndexEntry, &IndexEntry)>> = BTreeMap::new();
            for p in &pairs {
                fams.entry(p.0.family.clone()).or_default().push(*p);
            }
            let (driving_score, maps) = diff(&pairs, &|e| e.driving_score);
            CompareRow {
                row,
                episodes: pairs.len(),
                maps,
                driving_score,
                success: diff(&pairs, &|e| f64::from(u8::from(e.success))).0,
                collision: diff(&pairs, &ended(EndReason::Collision)).0,
                off_road: diff(&pairs, &ended(EndReason::OffRoad)).0,
                timeout: diff(&pairs, &ended(EndReason::Timeout)).0,
                per_family: fams
                    .into_iter()
                    .map(|(f, p)| (f, diff(&p, &|e| e.driving_score).0))
                    .collect(),
            }
        })
        .collect()
}

fn cell(d: &Diff) -> String {
    format!(
        "{:.3} {:+.3} ± {:.3} (± {:.3})",
        d.base, d.diff, d.se, d.se_by_map
    )
}

/// `diver eval compare`.
pub fn run(a: CompareArgs) -> anyhow::Result<()> {
    let pair = a.pair.as_ref().map(|(b, o)| (b.as_str(), o.as_str()));
    let rows = compare(&read(&a.base)?, &read(&a.other)?, pair);
    anyhow::ensure!(
        !rows.is_empty(),
        "{} and {} share no episode (same split, seeds and checkpoints{}?)",
        a.base.display(),
        a.other.display(),
        match pair {
            Some((b, o)) => format!("; rows {b} and {o}"),
            None => String::new(),
        }
    );
    println!(
        "{} against {}, paired by row, family, scene and seed: base value, then other − base ± SE over episodes (± SE with each map as a cluster)\n",
        a.other.display(),
        a.base.display()
    );
    println!(
        "| row | episodes (maps) | driving score | success | collision | off-road | time-out |"
    );
    println!("|---|---|---|---|---|---|---|");
    for r in &rows {
        println!(
            "| {} | {} ({}) | {} | {} | {} | {} | {} |",
            r.row,
            r.episodes,
            r.maps,
            cell(&r.driving_score),
            cell(&r.success),
            cell(&r.collision),
            cell(&r.off_road),
            cell(&r.timeout)
        );
    }
    println!("\nDriving score per family:\n");
    for r in &rows {
        let fams: Vec<String> = r
            .per_family
            .iter()
            .map(|(f, d)| format!("{f} {}", cell(d)))
            .collect();
        println!("- {}: {}", r.row, fams.join("; "));
    }
    if let Some(path) = &a.json {
        std::fs::write(path, serde_json::to_vec_pretty(&rows)?)
            .with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}
