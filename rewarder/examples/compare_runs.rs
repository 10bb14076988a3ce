//! Plots one column of several learner runs (`<session>/learner/metrics.csv`) against the update
//! step in one labelled PNG, e.g. GRPO against a λ_RL = 0 control on the same seeds:
//!
//! ```sh
//! cargo run --release -p diver-rewarder --example compare_runs -- \
//!     reward_total docs/online_reward_vs_control.png grpo=sessions/a control=sessions/b
//! ```

#![allow(clippy::unwrap_used, clippy::expect_used)] // a short example: a failure panics with its cause

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{Context, bail};
use diver_rewarder::curves::Curves;

/// (step, value) of `column` in a metrics CSV.
fn read_column(csv: &Path, column: &str) -> anyhow::Result<Vec<(u64, f64)>> {
    let text =
        std::fs::read_to_string(csv).with_context(|| format!("reading {}", csv.display()))?;
    let mut lines = text.lines();
    let header: Vec<&str> = lines
        .next()
        .with_context(|| format!("{} is empty", csv.display()))?
        .split(',')
        .collect();
    let find = |name: &str| {
        header
            .iter()
            .position(|h| *h == name)
            .with_context(|| format!("{} has no column {name}", csv.display()))
    };
    let (si, ci) = (find("step")?, find(column)?);
    lines
        .enumerate()
        .map(|(i, line)| {
            let cells: Vec<&str> = line.split(',').collect();
            let get = |j: usize| -> anyhow::Result<f64> {
                cells
                    .get(j)
                    .with_context(|| format!("{}:{}: short row", csv.display(), i + 2))?
                    .parse::<f64>()
                    .with_context(|| format!("{}:{}: not a number", csv.display(), i + 2))
            };
            Ok((get(si)? as u64, get(ci)?))
        })
        .collect()
}

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    if args.len() < 3 {
        bail!("usage: compare_runs COLUMN OUT.png NAME=SESSION_DIR [NAME=SESSION_DIR ...]");
    }
    let (column, out) = (&args[0], PathBuf::from(&args[1]));
    let mut names = Vec::new();
    let mut by_step: BTreeMap<u64, Vec<f64>> = BTreeMap::new();
    let runs = &args[2..];
    for (k, run) in runs.iter().enumerate() {
        let (name, dir) = run
            .split_once('=')
            .with_context(|| format!("{run}: expected NAME=SESSION_DIR"))?;
        names.push(format!("{column} {name}"));
        for (step, v) in read_column(&Path::new(dir).join("learner/metrics.csv"), column)? {
            by_step
                .entry(step)
                .or_insert_with(|| vec![f64::NAN; runs.len()])[k] = v;
        }
    }
    let mut columns = vec!["step".to_string()];
    columns.extend(names.iter().cloned());
    let cols: Vec<&str> = columns.iter().map(String::as_str).collect();
    let mut curves = Curves::new(&cols);
    for (step, vals) in &by_step {
        let mut row = vec![*step as f64];
        row.extend(vals);
        curves.push(&row)?;
    }
    let ys: Vec<&str> = names.iter().map(String::as_str).collect();
    let smooth = (curves.len() / 20).max(1);
    let labels: Vec<&str> = runs
        .iter()
        .filter_map(|r| r.split_once('=').map(|(n, _)| n))
        .collect();
    let title = format!("{column}: {}", labels.join(" vs "));
    curves.write_png(&out, &title, "step", &ys, smooth)?;
    println!("{}", out.display());
    Ok(())
}
