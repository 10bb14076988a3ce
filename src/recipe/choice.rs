//! Choosing a checkpoint on `val`: one `diver eval --split val` of every candidate
//! (deterministic planner, the same episodes for each). Among imitation rounds the highest
//! closed-loop driving score wins; among GRPO snapshots the most of the learning issue's DIVER
//! targets met against their IL (`eval::targets`), then the driving score. `test` is never
//! looked at.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use serde_json::Value;

use super::{Stage, Stages};

/// One candidate's val numbers, as the recipe's JSON records them.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Scored {
    pub checkpoint: PathBuf,
    pub driving_score: f64,
    pub success_rate: f64,
    pub collision_rate: f64,
    pub offroad_rate: f64,
    /// DIVER targets met against the IL evaluated first in the same run (a choice by targets).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub targets_met: Option<usize>,
}

/// The size of a `val` evaluation (the recipe's and the ablation's choices).
#[derive(Debug, Clone, Copy)]
pub struct ValSizes {
    /// Closed-loop episodes per scenario family.
    pub episodes: u64,
    /// Open-loop samples (0: closed loop only, all a choice by driving score needs).
    pub open_loop: u64,
    pub episode_timeout: u64,
    /// The scenes' road edges (`diver eval --map-edges`).
    pub map_edges: diver_perception::map::EdgeSet,
}

/// What a choice stage decided.
#[derive(Debug, serde::Serialize)]
pub struct Choice {
    pub stage: String,
    pub rule: &'static str,
    pub candidates: Vec<Scored>,
    pub chosen: PathBuf,
    /// The IL a choice by targets measured the candidates against (its row of the same eval).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub against: Option<Scored>,
}

impl Choice {
    /// What a user must be told about a choice by targets whose winner drives worse than the IL
    /// it was measured against: the targets rule can crown a snapshot that spreads its modes
    /// and loses the driving (issue #12: from a strong IL every snapshot of the recipe's GRPO
    /// did), and a `padg-diver` that drives worse than `padg-il` is not what its name promises.
    /// `None` when the chosen one drives at least as well, or without an IL row.
    pub fn worse_than_il(&self) -> Option<String> {
        let il = self.against.as_ref()?;
        let chosen = self
            .candidates
            .iter()
            .find(|c| c.checkpoint == self.chosen)?;
        if chosen.driving_score >= il.driving_score {
            return None;
        }
        let best = best(&self.candidates)?;
        let better = self
            .candidates
            .iter()
            .filter(|c| c.driving_score >= il.driving_score)
            .count();
        Some(format!(
            "{}: the chosen GRPO snapshot {} drives worse than its IL on val (driving score {:.3} \
             against {:.3}); {better} of {} snapshots drove as well as the IL, the best {} \
             ({:.3})",
            self.stage,
            self.chosen.display(),
            chosen.driving_score,
            il.driving_score,
            self.candidates.len(),
            best.checkpoint.display(),
            best.driving_score,
        ))
    }
}

/// `diver eval --split val --checkpoint C1 --checkpoint C2 ...` into `OUT/<name>.{json,md}`.
pub(crate) fn eval_command(
    out: &Path,
    name: &str,
    sizes: &ValSizes,
    checkpoints: &[&Path],
) -> (Vec<String>, PathBuf) {
    let json = out.join(format!("{name}.json"));
    let mut cmd: Vec<String> = vec!["eval".into(), "--split".into(), "val".into()];
    for c in checkpoints {
        cmd.extend(["--checkpoint".into(), c.display().to_string()]);
    }
    cmd.extend([
        "--episodes".into(),
        sizes.episodes.to_string(),
        "--open-loop".into(),
        sizes.open_loop.to_string(),
        "--episode-timeout".into(),
        sizes.episode_timeout.to_string(),
        "--json".into(),
        json.display().to_string(),
        "--md".into(),
        out.join(format!("{name}.md")).display().to_string(),
    ]);
    cmd.extend(sizes.map_edges.flag());
    (cmd, json)
}

/// Runs [`eval_command`] as the recipe stage `name`.
pub fn eval_val<R: Stages + ?Sized>(
    run: &R,
    name: &str,
    sizes: &ValSizes,
    checkpoints: &[&Path],
) -> Result<(Stage, PathBuf)> {
    let (cmd, json) = eval_command(run.out(), name, sizes, checkpoints);
    Ok((run.stage(name, &cmd)?, json))
}

/// Evaluates `checkpoints` on val (one `diver eval`) and returns the stage and each one's
/// numbers, in the order given.
pub fn scored_on_val<R: Stages + ?Sized>(
    run: &R,
    name: &str,
    sizes: &ValSizes,
    checkpoints: &[PathBuf],
) -> Result<(Stage, Vec<Scored>)> {
    let refs: Vec<&Path> = checkpoints.iter().map(PathBuf::as_path).collect();
    let (st, json) = eval_val(run, name, sizes, &refs)?;
    let text =
        std::fs::read_to_string(&json).with_context(|| format!("reading {}", json.display()))?;
    let v: Value =
        serde_json::from_str(&text).with_context(|| format!("parsing {}", json.display()))?;
    let scored = scores(&v, checkpoints).with_context(|| format!("in {}", json.display()))?;
    Ok((st, scored))
}

/// Evaluates `candidates` on val and returns the stage and the choice: the highest driving
/// score; a tie goes to the higher success rate, then to the later candidate (more training
/// for the same val result).
pub fn choose_on_val<R: Stages + ?Sized>(
    run: &R,
    name: &str,
    sizes: &ValSizes,
    candidates: &[PathBuf],
) -> Result<(Stage, Choice)> {
    let (st, scored) = scored_on_val(run, name, sizes, candidates)?;
    let chosen = decide(
        name,
        "highest val closed-loop driving score (then success rate, then the later)",
        scored,
        best,
    )?;
    Ok((st, chosen))
}

/// The [`Choice`] of `rule` (`pick`) among `scored`.
fn decide(
    name: &str,
    rule: &'static str,
    scored: Vec<Scored>,
    pick: fn(&[Scored]) -> Option<&Scored>,
) -> Result<Choice> {
    let chosen = pick(&scored)
        .map(|s| s.checkpoint.clone())
        .context("no candidate to choose from")?;
    tracing::info!(stage = name, rule, chosen = %chosen.display(), "chosen on val");
    Ok(Choice {
        stage: name.to_string(),
        rule,
        candidates: scored,
        chosen,
        against: None,
    })
}

/// Evaluates `il` and then `candidates` on val in one run and returns the stage and the choice
/// among the candidates: the most DIVER targets met against `il` (Div avg ≥ 1.6×, mode
/// feasibility, collision, off-road, driving score and success no worse), then as [`best`].
/// The IL's row is in the stage's eval JSON, not among the returned candidates.
pub fn choose_on_val_by_targets<R: Stages + ?Sized>(
    run: &R,
    name: &str,
    sizes: &ValSizes,
    il: &Path,
    candidates: &[PathBuf],
) -> Result<(Stage, Choice)> {
    let all: Vec<PathBuf> = std::iter::once(il.to_path_buf())
        .chain(candidates.iter().cloned())
        .collect();
    let (st, mut scored) = scored_on_val(run, name, sizes, &all)?;
    let il_row = scored.remove(0);
    let mut chosen = decide(
        name,
        "most DIVER targets met against the IL on val (Div avg ≥ 1.6×, mode feasibility ≥, collision ≤, off-road ≤, driving score ≥, success ≥), then the highest driving score (then success rate, then the later)",
        scored,
        best_by_targets,
    )?;
    chosen.against = Some(il_row);
    Ok((st, chosen))
}

/// The targets rule: the most targets met, then [`best`]'s order.
pub fn best_by_targets(scored: &[Scored]) -> Option<&Scored> {
    scored
        .iter()
        .enumerate()
        .max_by(|(i, a), (j, b)| {
            a.targets_met
                .cmp(&b.targets_met)
                .then(a.driving_score.total_cmp(&b.driving_score))
                .then(a.success_rate.total_cmp(&b.success_rate))
                .then(i.cmp(j))
        })
        .map(|(_, s)| s)
}

/// The choice rule: the highest driving score; a tie goes to the higher success rate, then to
/// the later candidate (more training for the same val result). `None` for no candidate.
pub fn best(scored: &[Scored]) -> Option<&Scored> {
    scored
        .iter()
        .enumerate()
        .max_by(|(i, a), (j, b)| {
            a.driving_score
                .total_cmp(&b.driving_score)
                .then(a.success_rate.total_cmp(&b.success_rate))
                .then(i.cmp(j))
        })
        .map(|(_, s)| s)
}

/// Each candidate's row of an eval JSON (an array for several checkpoints, an object for one),
/// found by its checkpoint path.
fn scores(v: &Value, candidates: &[PathBuf]) -> Result<Vec<Scored>> {
    let rows: Vec<&Value> = match v {
        Value::Array(a) => a.iter().collect(),
        one => vec![one],
    };
    candidates
        .iter()
        .map(|c| {
            let want = c.display().to_string();
            let row = rows
                .iter()
                .find(|r| r["checkpoint"].as_str() == Some(want.as_str()))
                .with_context(|| format!("no row for {want}"))?;
            let num = |k: &str| {
                row["closed_loop"][k]
                    .as_f64()
                    .with_context(|| format!("row for {want} has no closed_loop.{k}"))
            };
            if row["closed_loop"]["episodes"].as_u64() == Some(0) {
                bail!("{want} ran no val episode");
            }
            Ok(Scored {
                checkpoint: c.clone(),
                driving_score: num("driving_score")?,
                success_rate: num("success_rate")?,
                collision_rate: num("collision_rate")?,
                offroad_rate: num("offroad_rate")?,
                targets_met: row["targets"]["met"]
                    .as_u64()
                    .and_then(|m| usize::try_from(m).ok()),
            })
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn finds_each_candidates_row_by_path() {
        let v = serde_json::json!([
            {"checkpoint": "a", "closed_loop": {"episodes": 7, "driving_score": 0.5,
             "success_rate": 0.4, "collision_rate": 0.1, "offroad_rate": 0.2}},
            {"checkpoint": "b", "closed_loop": {"episodes": 7, "driving_score": 0.6,
             "success_rate": 0.3, "collision_rate": 0.0, "offroad_rate": 0.1}},
        ]);
        let s = scores(&v, &["b".into(), "a".into()]).unwrap();
        assert_eq!(s[0].driving_score, 0.6);
        assert_eq!(s[1].success_rate, 0.4);
        let err = scores(&v, &["c".into()]).unwrap_err();
        assert!(err.to_string().contains("no row for c"), "{err}");
        assert_eq!(s[0].targets_met, None);
    }

    /// More targets met beats a higher driving score; equal counts fall back to the score.
    #[test]
    fn targets_come_before_the_driving_score() {
        let v = serde_json::json!([
            {"checkpoint": "il", "closed_loop": {"episodes": 7, "driving_score": 0.5,
             "success_rate": 0.4, "collision_rate": 0.2, "offroad_rate": 0.2}},
            {"checkpoint": "a", "closed_loop": {"episodes": 7, "driving_score": 0.7,
             "success_rate": 0.6, "collision_rate": 0.1, "offroad_rate": 0.1},
             "targets": {"met": 4}},
            {"checkpoint": "b", "closed_loop": {"episodes": 7, "driving_score": 0.6,
             "success_rate": 0.5, "collision_rate": 0.1, "offroad_rate": 0.1},
             "targets": {"met": 5}},
            {"checkpoint": "c", "closed_loop": {"episodes": 7, "driving_score": 0.65,
             "success_rate": 0.5, "collision_rate": 0.1, "offroad_rate": 0.1},
             "targets": {"met": 5}},
        ]);
        let s = scores(&v, &["a".into(), "b".into(), "c".into()]).unwrap();
        assert_eq!(s[1].targets_met, Some(5));
        assert_eq!(best(&s).unwrap().checkpoint, PathBuf::from("a"));
        assert_eq!(best_by_targets(&s).unwrap().checkpoint, PathBuf::from("c"));
    }

    /// A choice by targets whose winner drives worse than the IL is said, with how many
    /// snapshots did drive as well; one that drives as well is not.
    #[test]
    fn a_diver_that_drives_worse_than_its_il_is_said() {
        let row = |c: &str, d: f64, t: u64| {
            serde_json::json!({"checkpoint": c, "closed_loop": {"episodes": 7,
                "driving_score": d, "success_rate": 0.5, "collision_rate": 0.1,
                "offroad_rate": 0.1}, "targets": {"met": t}})
        };
        let v = serde_json::json!([row("il", 0.8, 0), row("a", 0.7, 3), row("b", 0.82, 1)]);
        let mut s = scores(&v, &["il".into(), "a".into(), "b".into()]).unwrap();
        let il = s.remove(0);
        let mut choice = decide("val-grpo", "targets", s, best_by_targets).unwrap();
        assert_eq!(choice.chosen, PathBuf::from("a"));
        assert_eq!(choice.worse_than_il(), None, "no IL row, nothing to say");
        choice.against = Some(il);
        let said = choice.worse_than_il().unwrap();
        assert!(said.contains("0.700 against 0.800"), "{said}");
        assert!(said.contains("1 of 2 snapshots"), "{said}");
        assert!(said.contains("the best b (0.820)"), "{said}");
        choice.chosen = PathBuf::from("b");
        assert_eq!(choice.worse_than_il(), None);
    }
}
