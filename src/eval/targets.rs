//! The learning issue's targets (#12) judged on one `diver eval` table: every planner row
//! after the first against the first (the IL it was trained from), and every planner row's
//! driving score against the expert's when the table has an expert row.
//!
//! They are what a DIVER checkpoint is accepted by, so a choice among candidates (the recipe's
//! GRPO snapshots, a ship decision) can count them on `val` instead of ranking by driving score
//! alone, which keeps a snapshot that drives well but has given up the IL's mode feasibility.
//! Point estimates against point estimates, as the issue states them; whether a lead is more
//! than the noise is the paired table's business ([`super::report::Paired`]).

use serde::Serialize;

use super::report::Row;

/// DIVER's open-loop Div avg must reach this multiple of the IL's.
pub const DIV_RATIO: f64 = 1.6;
/// The IL's closed-loop driving score must reach this share of the expert's.
pub const IL_OF_EXPERT: f64 = 0.85;

/// One row's DIVER targets against the first row. `None`: not measured in this table (no
/// open-loop samples, or no closed-loop episodes, in either row).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct DiverTargets {
    /// The first row's name (its checkpoint path).
    pub against: String,
    /// Div avg over the first row's.
    pub div_ratio: Option<f64>,
    /// Div avg ≥ [`DIV_RATIO`] × the first row's.
    pub div: Option<bool>,
    /// Mode feasibility ≥ the first row's.
    pub mode_feasibility: Option<bool>,
    /// Collision rate ≤ the first row's.
    pub collision: Option<bool>,
    /// Off-road rate ≤ the first row's.
    pub offroad: Option<bool>,
    /// Driving score ≥ the first row's.
    pub driving_score: Option<bool>,
    /// Success rate ≥ the first row's.
    pub success: Option<bool>,
    /// Targets met and targets judged (of six).
    pub met: usize,
    pub judged: usize,
}

impl DiverTargets {
    /// The six verdicts in the issue's order.
    fn verdicts(&self) -> [Option<bool>; 6] {
        [
            self.div,
            self.mode_feasibility,
            self.collision,
            self.offroad,
            self.driving_score,
            self.success,
        ]
    }
}

/// `row`'s DIVER targets against `il`; `None` unless both are planner rows.
pub fn diver(il: &Row, row: &Row) -> Option<DiverTargets> {
    if il.driver != "planner" || row.driver != "planner" {
        return None;
    }
    let (bc, rc) = (&il.closed_loop.overall, &row.closed_loop.overall);
    let (bo, ro) = (&il.open_loop, &row.open_loop);
    let closed = bc.episodes > 0 && rc.episodes > 0;
    let open = bo.samples > 0 && ro.samples > 0;
    let div_ratio = match (open, bo.div.avg, ro.div.avg) {
        (true, Some(b), Some(r)) if b > 0.0 => Some(r / b),
        _ => None,
    };
    let mut t = DiverTargets {
        against: il.checkpoint.clone().unwrap_or_else(|| il.driver.clone()),
        div_ratio,
        div: div_ratio.map(|x| x >= DIV_RATIO),
        mode_feasibility: open.then_some(ro.mode_feasibility >= bo.mode_feasibility),
        collision: closed.then_some(rc.collision_rate <= bc.collision_rate),
        offroad: closed.then_some(rc.offroad_rate <= bc.offroad_rate),
        driving_score: closed.then_some(rc.driving_score >= bc.driving_score),
        success: closed.then_some(rc.success_rate >= bc.success_rate),
        met: 0,
        judged: 0,
    };
    let v = t.verdicts();
    t.met = v.iter().filter(|x| **x == Some(true)).count();
    t.judged = v.iter().filter(|x| x.is_some()).count();
    Some(t)
}

/// Fills every row's `targets` (against the first row) and `of_expert` (against the expert
/// row, found once).
pub fn annotate(rows: &mut [Row]) {
    let expert = expert_score(rows);
    let (first, rest) = match rows.split_first_mut() {
        Some(split) => split,
        None => return,
    };
    first.of_expert = ratio(expert, first);
    for row in rest {
        row.targets = diver(first, row);
        row.of_expert = ratio(expert, row);
    }
}

/// The driving score of the table's expert row with episodes, if any.
fn expert_score(rows: &[Row]) -> Option<f64> {
    rows.iter()
        .find(|r| r.driver == "expert" && r.closed_loop.overall.episodes > 0)
        .map(|r| r.closed_loop.overall.driving_score)
}

/// A planner row's driving score over `expert`'s.
fn ratio(expert: Option<f64>, row: &Row) -> Option<f64> {
    let e = expert?;
    (row.driver == "planner" && row.closed_loop.overall.episodes > 0 && e > 0.0)
        .then(|| row.closed_loop.overall.driving_score / e)
}

/// The Markdown table of the targets (empty when no row has any).
pub fn markdown(rows: &[Row], name: &dyn Fn(&Row) -> String) -> String {
    let mut s = String::new();
    let mark = |v: Option<bool>| match v {
        Some(true) => "✓",
        Some(false) => "✗",
        None => "–",
    };
    let with: Vec<(&Row, &DiverTargets)> = rows
        .iter()
        .filter_map(|r| r.targets.as_ref().map(|t| (r, t)))
        .collect();
    if let Some((_, first)) = with.first() {
        s.push_str(&format!(
            "\nThe learning issue's DIVER targets against the first row ({}), point estimates (✓ met, ✗ missed, – not measured here):\n\n",
            first.against
        ));
        s.push_str("| driver | Div avg ≥ 1.6× | feasibility ≥ | collision ≤ | off-road ≤ | driving score ≥ | success ≥ | met |\n|---|---|---|---|---|---|---|---|\n");
        for (r, t) in with {
            let div = match t.div_ratio {
                Some(x) => format!("×{x:.2} {}", mark(t.div)),
                None => mark(None).to_string(),
            };
            s.push_str(&format!(
                "| {} | {div} | {} | {} | {} | {} | {} | {} / {} |\n",
                name(r),
                mark(t.mode_feasibility),
                mark(t.collision),
                mark(t.offroad),
                mark(t.driving_score),
                mark(t.success),
                t.met,
                t.judged
            ));
        }
    }
    let ratios: Vec<(&Row, f64)> = rows
        .iter()
        .filter_map(|r| r.of_expert.map(|x| (r, x)))
        .collect();
    if !ratios.is_empty() {
        s.push_str(&format!(
            "\nDriving score over the expert's (the IL target: ≥ {IL_OF_EXPERT}):\n\n| driver | of the expert's |\n|---|---|\n"
        ));
        for (r, x) in ratios {
            s.push_str(&format!(
                "| {} | {x:.3} {} |\n",
                name(r),
                mark(Some(x >= IL_OF_EXPERT))
            ));
        }
    }
    s
}

#[cfg(test)]
// The shipped DIVER's measured Div avg, 0.318, is not 1/π.
#[allow(clippy::approx_constant)]
mod tests {
    use std::collections::BTreeMap;

    use super::*;
    use crate::eval::report::{AtTimes, ClosedLoop, ClosedLoopReport, OpenLoopReport};

    /// A row with the numbers the targets read; `samples` 0 leaves the open loop unmeasured.
    fn row(driver: &str, ck: &str, closed: [f64; 4], div: f64, feas: f64, samples: usize) -> Row {
        let [driving_score, success_rate, collision_rate, offroad_rate] = closed;
        Row {
            driver: driver.into(),
            checkpoint: (driver == "planner").then(|| format!("models/{ck}.safetensors")),
            checkpoint_sha256: (driver == "planner").then(|| format!("{ck}0123456789ab")),
            planner_args: None,
            split: "val".into(),
            coast_frames: 0,
            road_edges: diver_perception::map::EdgeSet::default(),
            diver_build: "0123456789ab".into(),
            episodes: 350,
            closed_loop: ClosedLoopReport {
                overall: ClosedLoop {
                    episodes: 350,
                    driving_score,
                    success_rate,
                    collision_rate,
                    offroad_rate,
                    ..ClosedLoop::default()
                },
                per_family: BTreeMap::new(),
            },
            open_loop: OpenLoopReport {
                samples,
                div: AtTimes {
                    avg: Some(div),
                    ..AtTimes::default()
                },
                mode_feasibility: feas,
                ..OpenLoopReport::default()
            },
            paired: None,
            targets: None,
            of_expert: None,
            success_possible_every_row: None,
            failed: vec![],
        }
    }

    /// The shipped pair and the expert on `test` (README, Results).
    fn shipped_il() -> Row {
        row(
            "planner",
            "il",
            [0.546, 0.483, 0.237, 0.263],
            0.290,
            0.621,
            300,
        )
    }
    fn shipped_diver() -> Row {
        row(
            "planner",
            "diver",
            [0.634, 0.586, 0.197, 0.211],
            0.318,
            0.503,
            300,
        )
    }
    fn expert() -> Row {
        row(
            "expert",
            "",
            [0.928, 0.951, 0.014, 0.009],
            0.206,
            0.999,
            300,
        )
    }

    /// The shipped pair's `test` numbers (README, Results): four of six met, Div ×1.10 and
    /// feasibility 0.503 < 0.621 missed; a tie counts as met; without open-loop samples only the
    /// four closed-loop targets are judged.
    #[test]
    fn counts_the_issues_targets_against_the_first_row() {
        let il = shipped_il();
        let diver_row = shipped_diver();
        let t = diver(&il, &diver_row).unwrap();
        assert_eq!(t.against, "models/il.safetensors");
        assert!((t.div_ratio.unwrap() - 0.318 / 0.290).abs() < 1e-12);
        assert_eq!(
            t.verdicts(),
            [
                Some(false),
                Some(false),
                Some(true),
                Some(true),
                Some(true),
                Some(true)
            ]
        );
        assert_eq!((t.met, t.judged), (4, 6));

        let wide = row(
            "planner",
            "wide",
            [0.546, 0.4, 0.3, 0.263],
            0.464,
            0.621,
            300,
        );
        let t = diver(&il, &wide).unwrap();
        assert_eq!(t.div, Some(true), "×1.6 exactly is met");
        assert_eq!(
            (t.mode_feasibility, t.driving_score, t.offroad),
            (Some(true), Some(true), Some(true)),
            "ties are met"
        );
        assert_eq!((t.collision, t.success), (Some(false), Some(false)));
        assert_eq!((t.met, t.judged), (4, 6));

        let closed_only = row("planner", "c", [0.7, 0.6, 0.1, 0.1], 0.0, 0.0, 0);
        let t = diver(&il, &closed_only).unwrap();
        assert_eq!((t.div_ratio, t.div, t.mode_feasibility), (None, None, None));
        assert_eq!((t.met, t.judged), (4, 4));

        let expert = expert();
        assert!(
            diver(&expert, &diver_row).is_none(),
            "first row not a planner"
        );
        assert!(
            diver(&il, &expert).is_none(),
            "the expert has no DIVER targets"
        );
    }

    /// The IL target reads the expert row wherever it is; the expert itself gets no ratio, and
    /// `annotate` fills the targets of every planner row after the first.
    #[test]
    fn annotate_divides_by_the_expert_row() {
        let mut rows = vec![shipped_il(), shipped_diver(), expert()];
        annotate(&mut rows);
        assert!((rows[0].of_expert.unwrap() - 0.546 / 0.928).abs() < 1e-12);
        assert!((rows[1].of_expert.unwrap() - 0.634 / 0.928).abs() < 1e-12);
        assert!(rows[2].of_expert.is_none());
        assert!(rows[0].targets.is_none() && rows[2].targets.is_none());
        assert_eq!(rows[1].targets, diver(&shipped_il(), &shipped_diver()));
        let mut alone = vec![shipped_il()];
        annotate(&mut alone);
        assert!(alone[0].of_expert.is_none(), "no expert row");
        annotate(&mut []);

        let md = markdown(&rows, &|r: &Row| {
            r.checkpoint.clone().unwrap_or_else(|| r.driver.clone())
        });
        assert!(
            md.contains("| models/diver.safetensors | ×1.10 ✗ | ✗ | ✓ | ✓ | ✓ | ✓ | 4 / 6 |"),
            "{md}"
        );
        assert!(md.contains("| models/il.safetensors | 0.588 ✗ |"), "{md}");
    }
}
