//! Aggregates job results into the numbers `diver eval` reports: closed-loop metrics per
//! family and overall (overall = mean over all episodes), open-loop metrics over all samples.
//! Field order is fixed and nothing time-dependent goes in, so the JSON is byte-identical for
//! the same command.

use std::collections::BTreeMap;

use diver_perception::map::EdgeSet;
use diver_perception::world::{EndReason, EpisodeSummary};
use serde::Serialize;

use super::episode::OpenResult;

#[derive(Debug, Clone, Default, Serialize)]
pub struct ClosedLoop {
    pub episodes: usize,
    pub driving_score: f64,
    /// Standard error of `driving_score` (sample standard deviation over the episodes / √n):
    /// how far the mean would move on another draw of as many episodes.
    pub driving_score_se: f64,
    pub success_rate: f64,
    /// Episodes labelled impossible (rear-ended, held up by traffic at the time-out) and the
    /// success rate over the others.
    pub impossible: usize,
    pub success_rate_possible: f64,
    pub collision_rate: f64,
    pub offroad_rate: f64,
    pub route_completion: f64,
    pub progress_m: f64,
    pub comfort: f64,
    pub mean_episode_s: f64,
    /// Episodes that ended in a collision the ego caused (nuPlan's at-fault rule), and every
    /// collision ending by how it came about (shares of all episodes).
    pub collision_rate_at_fault: f64,
    pub collision_contacts: ContactShares,
}

/// Shares by nuPlan's collision class ([`diver_geom::contact::Contact`]).
#[derive(Debug, Clone, Default, Serialize)]
pub struct ContactShares {
    pub stopped_ego: f64,
    pub stopped_agent: f64,
    pub rear: f64,
    pub front: f64,
    pub lateral: f64,
}

impl ContactShares {
    /// From counts in [`diver_geom::contact::Contact::ALL`]'s order over `total` items.
    fn from_counts(counts: [usize; 5], total: usize) -> Self {
        let f = |i: usize| {
            if total == 0 {
                0.0
            } else {
                counts[i] as f64 / total as f64
            }
        };
        ContactShares {
            stopped_ego: f(0),
            stopped_agent: f(1),
            rear: f(2),
            front: f(3),
            lateral: f(4),
        }
    }

    fn cells(&self) -> String {
        format!(
            "{:.3} / {:.3} / {:.3} / {:.3} / {:.3}",
            self.stopped_ego, self.stopped_agent, self.rear, self.front, self.lateral
        )
    }
}

#[derive(Debug, Clone, Serialize)]
pub struct ClosedLoopReport {
    #[serde(flatten)]
    pub overall: ClosedLoop,
    pub per_family: BTreeMap<String, ClosedLoop>,
}

/// Values at 1 s, 2 s, 3 s (and, for Div, their mean).
#[derive(Debug, Clone, Default, Serialize)]
pub struct AtTimes {
    #[serde(rename = "1s")]
    pub s1: f64,
    #[serde(rename = "2s")]
    pub s2: f64,
    #[serde(rename = "3s")]
    pub s3: f64,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub avg: Option<f64>,
}

#[derive(Debug, Clone, Default, Serialize)]
pub struct OpenLoopReport {
    pub samples: usize,
    pub div: AtTimes,
    pub collision_pct: AtTimes,
    pub l2_m: AtTimes,
    /// Standard error of `div.avg` over the samples.
    pub div_avg_se: f64,
    /// Share of all modes (over all samples) on the drivable area and collision-free over the
    /// whole horizon.
    pub mode_feasibility: f64,
    /// Its standard error, from the per-sample shares (a sample's modes are not independent
    /// draws: they fail together where the scene is hard).
    pub mode_feasibility_se: f64,
    /// Its two parts: the share of modes whose ego boxes all stay on the drivable area, and the
    /// share that hit no recorded agent.
    pub mode_on_road: f64,
    pub mode_collision_free: f64,
    /// Feasibility and the collision-free share with only the contacts the ego causes counted
    /// (nuPlan's and NAVSIM's at-fault rule: not run into from behind, not while standing).
    pub mode_feasibility_at_fault: f64,
    pub mode_collision_free_at_fault: f64,
    /// Modes by the class of their earliest contact (shares of all modes).
    pub mode_first_contact: ContactShares,
    /// The same per mode index (the planner's anchor order; shares of samples), so a report can
    /// say which anchor's modes meet which vehicles.
    pub mode_first_contact_by_mode: Vec<ContactShares>,
}

/// One row of the table: one checkpoint (or the expert) on one split.
#[derive(Debug, Clone, Serialize)]
pub struct Row {
    pub driver: String,
    pub checkpoint: Option<String>,
    pub checkpoint_sha256: Option<String>,
    /// `--planner-args` of a planner row (empty: the planner's defaults).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub planner_args: Option<String>,
    pub split: String,
    /// `--coast-frames` of the run (every row of a table shares it): how many planning frames
    /// a missed detection is reported at its track. It changes the scores (on `val` the IL's
    /// collisions 0.137 → 0.080 at 3), so a row must say which detections it drove on.
    pub coast_frames: usize,
    /// `--map-edges` of the run: which road edges the scenes carried (every row shares it).
    pub road_edges: EdgeSet,
    /// The git commit of the `diver` build that measured the row
    /// ([`crate::provenance::BUILD`]): the same weights score differently across builds
    /// (planner, world and scoring changes), so a number says which build it is from.
    pub diver_build: String,
    pub episodes: usize,
    pub closed_loop: ClosedLoopReport,
    pub open_loop: OpenLoopReport,
    /// This row against the table's first row on the jobs both finished (none on the first row).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub paired: Option<Paired>,
    /// The learning issue's DIVER targets against the table's first row, when both are planner
    /// rows ([`super::targets`]).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub targets: Option<super::targets::DiverTargets>,
    /// A planner row's driving score over the expert row's, when the table has one.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub of_expert: Option<f64>,
    /// Success over the closed-loop episodes that no row of the table labelled impossible
    /// (tables of two rows or more): `success_rate_possible` leaves out each row's own
    /// impossible episodes, and those depend on the driver (an ego that brakes harder is
    /// rear-ended more), so its rows count different episodes.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub success_possible_every_row: Option<CommonPossible>,
    /// Jobs that could not run (one line each: what and why).
    pub failed: Vec<String>,
}

/// A row against another on the same jobs (every row runs the same jobs: closed-loop episodes
/// of the same family, scene and seed, open-loop samples of the same recorded frame): the mean
/// per-job difference and its standard error, which say whether one checkpoint beats another
/// on these jobs; two means with their own errors side by side say it only roughly. How much
/// the pairing buys depends on how much of a job's outcome is the job itself. Measured on
/// `val`: in the closed loop little (row SE 0.020, paired 0.020–0.022: two checkpoints fail in
/// different episodes), in the open loop much for Div (row 0.016–0.020, paired 0.004–0.012) and
/// some for mode feasibility (row 0.017–0.019, paired 0.013–0.015), where a frame that is hard
/// is hard for both.
#[derive(Debug, Clone, Serialize)]
pub struct Paired {
    /// The first row's name (its checkpoint path, or `expert`).
    pub against: String,
    /// Closed-loop episodes both rows finished.
    pub episodes: usize,
    /// Mean of this row's driving score − the first row's, and its standard error.
    pub driving_score_diff: f64,
    pub driving_score_diff_se: f64,
    /// The same for success (1 / 0 per episode).
    pub success_diff: f64,
    pub success_diff_se: f64,
    /// The same standard errors with the episodes of one map (scene file) as one cluster:
    /// episodes on a map share its junctions and lanes, so a change that helps on one map
    /// helps in all of its episodes, and the per-episode SE understates what another set of
    /// maps would show (issue #12: a selection change at +0.013 ± 0.004 on `val` was ± 0.008
    /// by map, and −0.006 on `test`'s other maps). Cluster-robust (CR1) SE of the mean.
    pub maps: usize,
    pub driving_score_diff_se_by_map: f64,
    pub success_diff_se_by_map: f64,
    /// Open-loop samples both rows finished (with at least one mode each).
    pub samples: usize,
    /// Mean per-sample difference of Div avg and of the share of feasible modes.
    pub div_avg_diff: f64,
    pub div_avg_diff_se: f64,
    pub mode_feasibility_diff: f64,
    pub mode_feasibility_diff_se: f64,
}

/// Success over a set of closed-loop episodes shared by every row (see
/// [`Row::success_possible_every_row`]).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct CommonPossible {
    pub episodes: usize,
    pub success_rate: f64,
}

/// Each row's success over the closed-loop jobs every row finished and none labelled
/// impossible; `None` for every row of a table with fewer than two rows, or when no such job
/// exists.
pub fn common_possible(views: &[ByJob]) -> Vec<Option<CommonPossible>> {
    let jobs = views.iter().map(|v| v.closed.len()).min().unwrap_or(0);
    let shared: Vec<usize> = (0..jobs)
        .filter(|&i| {
            views
                .iter()
                .all(|v| v.closed[i].is_some_and(|e| e.impossible.is_none()))
        })
        .collect();
    views
        .iter()
        .map(|v| {
            (views.len() >= 2 && !shared.is_empty()).then(|| CommonPossible {
                episodes: shared.len(),
                success_rate: shared
                    .iter()
                    .filter(|&&i| v.closed[i].is_some_and(|e| e.success))
                    .count() as f64
                    / shared.len() as f64,
            })
        })
        .collect()
}

/// One row's results by job (`None`: the job is of the other kind, or it failed).
#[derive(Debug, Clone, Default)]
pub struct ByJob<'a> {
    pub closed: Vec<Option<&'a EpisodeSummary>>,
    pub open: Vec<Option<&'a OpenResult>>,
}

/// Share of a sample's modes that are feasible (`None` without modes).
fn feasible_share(o: &OpenResult) -> Option<f64> {
    (o.modes > 0).then(|| o.feasible_modes as f64 / o.modes as f64)
}

/// `row` against `base`; `None` when no job finished in both.
pub fn paired(against: String, base: &ByJob, row: &ByJob) -> Option<Paired> {
    let closed: Vec<(&EpisodeSummary, &EpisodeSummary)> = base
        .closed
        .iter()
        .zip(&row.closed)
        .filter_map(|(b, r)| Some(((*b)?, (*r)?)))
        .collect();
    let open: Vec<(&OpenResult, &OpenResult)> = base
        .open
        .iter()
        .zip(&row.open)
        .filter_map(|(b, r)| Some(((*b)?, (*r)?)))
        .filter(|(b, r)| feasible_share(b).is_some() && feasible_share(r).is_some())
        .collect();
    if closed.is_empty() && open.is_empty() {
        return None;
    }
    let diff =
        |pairs: &[(f64, f64)]| mean_se(&pairs.iter().map(|(b, r)| r - b).collect::<Vec<_>>());
    let success = |e: &EpisodeSummary| f64::from(u8::from(e.success));
    let of_closed = |f: &dyn Fn(&EpisodeSummary) -> f64| {
        diff(&closed.iter().map(|(b, r)| (f(b), f(r))).collect::<Vec<_>>())
    };
    let of_open = |f: &dyn Fn(&OpenResult) -> f64| {
        diff(&open.iter().map(|(b, r)| (f(b), f(r))).collect::<Vec<_>>())
    };
    let (driving_score_diff, driving_score_diff_se) = of_closed(&|e| e.driving_score);
    let (success_diff, success_diff_se) = of_closed(&success);
    let by_map = |f: &dyn Fn(&EpisodeSummary) -> f64| {
        clustered_se(
            &closed
                .iter()
                .map(|(b, r)| (b.scene.as_str(), f(r) - f(b)))
                .collect::<Vec<_>>(),
        )
    };
    let (driving_score_diff_se_by_map, maps) = by_map(&|e| e.driving_score);
    let (div_avg_diff, div_avg_diff_se) = of_open(&|o| o.div.mean);
    let (mode_feasibility_diff, mode_feasibility_diff_se) =
        of_open(&|o| feasible_share(o).unwrap_or(0.0));
    Some(Paired {
        against,
        episodes: closed.len(),
        driving_score_diff,
        driving_score_diff_se,
        success_diff,
        success_diff_se,
        maps,
        driving_score_diff_se_by_map,
        success_diff_se_by_map: by_map(&success).0,
        samples: open.len(),
        div_avg_diff,
        div_avg_diff_se,
        mode_feasibility_diff,
        mode_feasibility_diff_se,
    })
}

/// Cluster-robust (CR1) standard error of the mean of `xs` (cluster key, value): √(G/(G−1) ·
/// Σ_g (Σ_{i∈g} (x_i − x̄))²) / n over G clusters, 0 below two; and G.
pub fn clustered_se(xs: &[(&str, f64)]) -> (f64, usize) {
    let n = xs.len();
    let mean = mean_se(&xs.iter().map(|x| x.1).collect::<Vec<_>>()).0;
    let mut sums: BTreeMap<&str, f64> = BTreeMap::new();
    for (k, x) in xs {
        *sums.entry(k).or_default() += x - mean;
    }
    let g = sums.len();
    if g < 2 {
        return (0.0, g);
    }
    let ss: f64 = sums.values().map(|s| s * s).sum();
    ((g as f64 / (g - 1) as f64 * ss).sqrt() / n as f64, g)
}

/// Mean and standard error of the mean (sample standard deviation / √n; 0 below two values).
pub fn mean_se(xs: &[f64]) -> (f64, f64) {
    let n = xs.len();
    if n == 0 {
        return (0.0, 0.0);
    }
    let mean = xs.iter().sum::<f64>() / n as f64;
    if n < 2 {
        return (mean, 0.0);
    }
    let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1) as f64;
    (mean, (var / n as f64).sqrt())
}

fn closed(eps: &[&EpisodeSummary]) -> ClosedLoop {
    let n = eps.len();
    if n == 0 {
        return ClosedLoop::default();
    }
    let mean =
        |f: &dyn Fn(&EpisodeSummary) -> f64| eps.iter().map(|e| f(e)).sum::<f64>() / n as f64;
    let rate = |end: EndReason| mean(&|e| f64::from(u8::from(e.end == end)));
    let scores: Vec<f64> = eps.iter().map(|e| e.driving_score).collect();
    ClosedLoop {
        episodes: n,
        driving_score: mean(&|e| e.driving_score),
        driving_score_se: mean_se(&scores).1,
        success_rate: mean(&|e| f64::from(u8::from(e.success))),
        impossible: eps.iter().filter(|e| e.impossible.is_some()).count(),
        success_rate_possible: {
            let possible: Vec<_> = eps.iter().filter(|e| e.impossible.is_none()).collect();
            if possible.is_empty() {
                0.0
            } else {
                possible.iter().filter(|e| e.success).count() as f64 / possible.len() as f64
            }
        },
        collision_rate: rate(EndReason::Collision),
        offroad_rate: rate(EndReason::OffRoad),
        route_completion: mean(&|e| e.route_completion),
        progress_m: mean(&|e| e.progress_m),
        comfort: mean(&|e| e.comfort),
        mean_episode_s: mean(&|e| e.duration_s),
        collision_rate_at_fault: mean(&|e| {
            f64::from(u8::from(e.collision.is_some_and(|c| c.at_fault)))
        }),
        collision_contacts: {
            let mut counts = [0usize; 5];
            for c in eps.iter().filter_map(|e| e.collision) {
                counts[c.contact.index()] += 1;
            }
            ContactShares::from_counts(counts, n)
        },
    }
}

pub fn closed_loop(eps: &[&EpisodeSummary]) -> ClosedLoopReport {
    let mut fams: BTreeMap<String, Vec<&EpisodeSummary>> = BTreeMap::new();
    for e in eps {
        fams.entry(e.family.clone()).or_default().push(e);
    }
    ClosedLoopReport {
        overall: closed(eps),
        per_family: fams.into_iter().map(|(k, v)| (k, closed(&v))).collect(),
    }
}

pub fn open_loop(samples: &[&OpenResult]) -> OpenLoopReport {
    let n = samples.len();
    if n == 0 {
        return OpenLoopReport::default();
    }
    let mean =
        |f: &dyn Fn(&OpenResult) -> f64| samples.iter().map(|s| f(s)).sum::<f64>() / n as f64;
    let at = |f: &dyn Fn(&OpenResult, usize) -> f64, scale: f64| AtTimes {
        s1: scale * mean(&|s| f(s, 0)),
        s2: scale * mean(&|s| f(s, 1)),
        s3: scale * mean(&|s| f(s, 2)),
        avg: None,
    };
    let mut div = AtTimes {
        s1: mean(&|s| s.div.at_1s),
        s2: mean(&|s| s.div.at_2s),
        s3: mean(&|s| s.div.at_3s),
        avg: None,
    };
    div.avg = Some(mean(&|s| s.div.mean));
    let modes: usize = samples.iter().map(|s| s.modes).sum();
    let share = |f: fn(&OpenResult) -> usize| {
        let k: usize = samples.iter().map(|s| f(s)).sum();
        if modes == 0 {
            0.0
        } else {
            k as f64 / modes as f64
        }
    };
    let per_sample = |f: &dyn Fn(&OpenResult) -> Option<f64>| {
        mean_se(&samples.iter().filter_map(|s| f(s)).collect::<Vec<_>>()).1
    };
    OpenLoopReport {
        samples: n,
        div,
        div_avg_se: per_sample(&|s| Some(s.div.mean)),
        mode_feasibility_se: per_sample(&feasible_share),
        collision_pct: at(&|s, i| s.collision[i], 100.0),
        l2_m: at(&|s, i| s.l2[i], 1.0),
        mode_feasibility: share(|s| s.feasible_modes),
        mode_on_road: share(|s| s.on_road_modes),
        mode_collision_free: share(|s| s.collision_free_modes),
        mode_feasibility_at_fault: share(|s| s.feasible_at_fault_modes),
        mode_collision_free_at_fault: share(|s| s.at_fault_free_modes),
        mode_first_contact: {
            let mut counts = [0usize; 5];
            for kind in samples
                .iter()
                .flat_map(|s| s.first_contact_by_mode.iter().flatten())
            {
                counts[kind.index()] += 1;
            }
            ContactShares::from_counts(counts, modes)
        },
        mode_first_contact_by_mode: {
            let m = samples.iter().map(|s| s.first_contact_by_mode.len()).max();
            (0..m.unwrap_or(0))
                .map(|i| {
                    let mut counts = [0usize; 5];
                    let mut seen = 0;
                    for smp in samples {
                        if let Some(c) = smp.first_contact_by_mode.get(i) {
                            seen += 1;
                            if let Some(k) = c {
                                counts[k.index()] += 1;
                            }
                        }
                    }
                    ContactShares::from_counts(counts, seen)
                })
                .collect()
        },
    }
}

/// The Markdown tables: one closed-loop row per driver, per-family driving score / success, and
/// the open-loop metrics.
pub fn markdown(rows: &[Row]) -> String {
    let name = |r: &Row| match (&r.checkpoint, &r.checkpoint_sha256) {
        (Some(c), Some(h)) => {
            let flags = r.planner_args.as_deref().unwrap_or("").trim();
            let flags = if flags.is_empty() {
                String::new()
            } else {
                format!(" `{flags}`")
            };
            format!("{c} (`{}`){flags}", &h[..h.len().min(12)])
        }
        _ => r.driver.clone(),
    };
    let mut s = String::new();
    if let Some(r) = rows.first() {
        s.push_str(&match r.coast_frames {
            0 => "Detections: a missed agent is absent from its frame (`--coast-frames 0`).\n\n"
                .to_string(),
            n => format!(
                "Detections: a missed agent is reported at its track for up to {n} planning \
                 frames (`--coast-frames {n}`).\n\n"
            ),
        });
        if r.road_edges != EdgeSet::default() {
            s.push_str(&format!(
                "Road edges of the scenes: `--map-edges {}`.\n\n",
                r.road_edges.name()
            ));
        }
    }
    s.push_str("| driver | episodes | driving score | success | collision | off-road | route compl. | progress (m) | comfort | mean length (s) |\n");
    s.push_str("|---|---|---|---|---|---|---|---|---|---|\n");
    for r in rows {
        let c = &r.closed_loop.overall;
        s.push_str(&format!(
            "| {} | {} | {:.3} | {:.3} | {:.3} | {:.3} | {:.3} | {:.1} | {:.3} | {:.1} |\n",
            name(r),
            c.episodes,
            c.driving_score,
            c.success_rate,
            c.collision_rate,
            c.offroad_rate,
            c.route_completion,
            c.progress_m,
            c.comfort,
            c.mean_episode_s
        ));
    }
    if let Some(n) = rows
        .iter()
        .find_map(|r| r.success_possible_every_row.map(|c| c.episodes))
    {
        s.push_str(&format!(
            "\nSuccess over the {n} episodes no row labelled impossible: "
        ));
        let cells: Vec<String> = rows
            .iter()
            .filter_map(|r| {
                r.success_possible_every_row
                    .map(|c| format!("{} {:.3}", name(r), c.success_rate))
            })
            .collect();
        s.push_str(&cells.join("; "));
        s.push('\n');
    }
    let families: Vec<String> = rows
        .iter()
        .flat_map(|r| r.closed_loop.per_family.keys().cloned())
        .collect::<std::collections::BTreeSet<_>>()
        .into_iter()
        .collect();
    s.push_str("\nDriving score / success rate per family:\n\n| driver |");
    for f in &families {
        s.push_str(&format!(" {f} |"));
    }
    s.push_str("\n|---|");
    s.push_str(&"---|".repeat(families.len()));
    s.push('\n');
    for r in rows {
        s.push_str(&format!("| {} |", name(r)));
        for f in &families {
            match r.closed_loop.per_family.get(f) {
                Some(c) => s.push_str(&format!(
                    " {:.3} / {:.3} |",
                    c.driving_score, c.success_rate
                )),
                None => s.push_str(" – |"),
            }
        }
        s.push('\n');
    }
    s.push_str("\nOpen loop (recorded scenes at t0, the pseudo-ego's log as GT):\n\n");
    s.push_str("| driver | samples | L2 1s/2s/3s (m) | collision 1s/2s/3s (%) | Div 1s/2s/3s | Div avg | mode feasibility (on road / collision-free) |\n");
    s.push_str("|---|---|---|---|---|---|---|\n");
    for r in rows {
        let o = &r.open_loop;
        s.push_str(&format!(
            "| {} | {} | {:.2} / {:.2} / {:.2} | {:.2} / {:.2} / {:.2} | {:.3} / {:.3} / {:.3} | {:.3} | {:.3} ({:.3} / {:.3}) |\n",
            name(r),
            o.samples,
            o.l2_m.s1,
            o.l2_m.s2,
            o.l2_m.s3,
            o.collision_pct.s1,
            o.collision_pct.s2,
            o.collision_pct.s3,
            o.div.s1,
            o.div.s2,
            o.div.s3,
            o.div.avg.unwrap_or(0.0),
            o.mode_feasibility,
            o.mode_on_road,
            o.mode_collision_free
        ));
    }
    s.push_str("\nContacts in nuPlan's classes (stopped ego / stopped agent / rear / front / lateral; only stopped agent, front and lateral across lanes or off the road are the ego's fault). Closed loop: the collision an episode ended in, shares of episodes; open loop: each mode's earliest contact, shares of modes:\n\n");
    s.push_str("| driver | collision (at fault) | closed-loop contacts | modes collision-free (at fault) | feasibility (at fault) | open-loop first contacts |\n");
    s.push_str("|---|---|---|---|---|---|\n");
    for r in rows {
        let (c, o) = (&r.closed_loop.overall, &r.open_loop);
        s.push_str(&format!(
            "| {} | {:.3} ({:.3}) | {} | {:.3} ({:.3}) | {:.3} ({:.3}) | {} |\n",
            name(r),
            c.collision_rate,
            c.collision_rate_at_fault,
            c.collision_contacts.cells(),
            o.mode_collision_free,
            o.mode_collision_free_at_fault,
            o.mode_feasibility,
            o.mode_feasibility_at_fault,
            o.mode_first_contact.cells()
        ));
    }
    let paired: Vec<(&Row, &Paired)> = rows
        .iter()
        .filter_map(|r| r.paired.as_ref().map(|p| (r, p)))
        .collect();
    if let Some((_, first)) = paired.first() {
        s.push_str(&format!(
            "\nPaired against the first row ({}) on the jobs both finished: mean per-episode (closed loop) and per-sample (open loop) difference ± its standard error (a difference inside ±2 SE is within the noise of these jobs); in brackets the closed-loop SE with each map's episodes as one cluster (what another set of maps could show):\n\n",
            first.against
        ));
        s.push_str("| driver | episodes (maps) | Δ driving score | Δ success | samples | Δ Div avg | Δ mode feasibility |\n|---|---|---|---|---|---|---|\n");
        for (r, p) in paired {
            s.push_str(&format!(
                "| {} | {} ({}) | {:+.3} ± {:.3} (± {:.3}) | {:+.3} ± {:.3} (± {:.3}) | {} | {:+.3} ± {:.3} | {:+.3} ± {:.3} |\n",
                name(r),
                p.episodes,
                p.maps,
                p.driving_score_diff,
                p.driving_score_diff_se,
                p.driving_score_diff_se_by_map,
                p.success_diff,
                p.success_diff_se,
                p.success_diff_se_by_map,
                p.samples,
                p.div_avg_diff,
                p.div_avg_diff_se,
                p.mode_feasibility_diff,
                p.mode_feasibility_diff_se
            ));
        }
    }
    s.push_str(&super::targets::markdown(rows, &name));
    let failed: Vec<&String> = rows.iter().flat_map(|r| &r.failed).collect();
    if !failed.is_empty() {
        s.push_str("\nNot evaluated:\n\n");
        for f in failed {
            s.push_str(&format!("- {f}\n"));
        }
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    fn episode(seed: u64, driving_score: f64, success: bool) -> EpisodeSummary {
        EpisodeSummary {
            episode_id: seed,
            world: 0,
            family: "car_following".into(),
            scene: "DEU_Test-1".into(),
            seed,
            driver: "planner".into(),
            end: if success {
                EndReason::GoalReached
            } else {
                EndReason::Timeout
            },
            duration_s: 10.0,
            route_completion: driving_score,
            progress_m: 50.0,
            collisions: 0,
            offroad: 0,
            comfort: 1.0,
            driving_score,
            success,
            impossible: None,
            collision: None,
        }
    }

    /// A change that helps on one map and hurts on another in all of their episodes: the
    /// per-episode SE is small, the map-clustered one is not; the clustered SE matches the CR1
    /// formula by hand.
    #[test]
    fn the_map_clustered_se_sees_maps_not_episodes() {
        let on = |scene: &str, seed: u64, s: f64| EpisodeSummary {
            scene: scene.into(),
            ..episode(seed, s, false)
        };
        let mut base = Vec::new();
        let mut row = Vec::new();
        for seed in 0..20 {
            let (scene, d) = if seed < 12 { ("A", 0.1) } else { ("B", -0.05) };
            base.push(on(scene, seed, 0.5));
            row.push(on(scene, seed, 0.5 + d + 0.001 * (seed % 3) as f64));
        }
        fn v(e: &[EpisodeSummary]) -> ByJob<'_> {
            ByJob {
                closed: e.iter().map(Some).collect(),
                open: vec![],
            }
        }
        let p = paired("a".into(), &v(&base), &v(&row)).unwrap();
        assert_eq!(p.maps, 2);
        assert!(
            p.driving_score_diff_se_by_map > 3.0 * p.driving_score_diff_se,
            "{p:?}"
        );
        let diffs: Vec<(&str, f64)> = base
            .iter()
            .zip(&row)
            .map(|(b, r)| (b.scene.as_str(), r.driving_score - b.driving_score))
            .collect();
        let mean = diffs.iter().map(|d| d.1).sum::<f64>() / 20.0;
        let sum = |k: &str| {
            diffs
                .iter()
                .filter(|d| d.0 == k)
                .map(|d| d.1 - mean)
                .sum::<f64>()
        };
        let by_hand = (2.0 * (sum("A").powi(2) + sum("B").powi(2))).sqrt() / 20.0;
        assert!(
            (p.driving_score_diff_se_by_map - by_hand).abs() < 1e-12,
            "{p:?}"
        );
    }

    /// Episodes one row found impossible leave every row's common rate; a job one row did
    /// not finish too.
    #[test]
    fn common_possible_counts_the_episodes_no_row_labelled_impossible() {
        let mut rear_ended = episode(1, 0.2, false);
        rear_ended.impossible = Some(diver_perception::world::no_fault::Impossible::RearEnded);
        let a = [
            episode(0, 1.0, true),
            rear_ended,
            episode(2, 1.0, true),
            episode(3, 1.0, true),
        ];
        let b = [
            episode(0, 0.3, false),
            episode(1, 1.0, true),
            episode(2, 1.0, true),
            episode(3, 1.0, true),
        ];
        fn view(eps: &[EpisodeSummary], skip: Option<usize>) -> ByJob<'_> {
            ByJob {
                closed: eps
                    .iter()
                    .enumerate()
                    .map(|(i, e)| (Some(i) != skip).then_some(e))
                    .collect(),
                open: Vec::new(),
            }
        }
        let got = common_possible(&[view(&a, None), view(&b, Some(3))]);
        // Shared: jobs 0 and 2 (1 impossible for a, 3 not finished by b); a succeeds in
        // both, b in one, so each row is counted over its own outcomes.
        assert_eq!(
            got[0],
            Some(CommonPossible {
                episodes: 2,
                success_rate: 1.0
            })
        );
        assert_eq!(
            got[1],
            Some(CommonPossible {
                episodes: 2,
                success_rate: 0.5
            })
        );
        let one = common_possible(&[view(&a, None)]);
        assert_eq!(
            one,
            vec![None],
            "a single row has its own success_rate_possible"
        );
    }

    #[test]
    fn mean_se_is_the_sample_standard_error() {
        assert_eq!(mean_se(&[]), (0.0, 0.0));
        assert_eq!(mean_se(&[0.4]), (0.4, 0.0));
        // 1, 2, 3, 4: mean 2.5, sample variance 5/3, SE √(5/12).
        let (m, se) = mean_se(&[1.0, 2.0, 3.0, 4.0]);
        assert!((m - 2.5).abs() < 1e-12);
        assert!((se - (5.0f64 / 12.0).sqrt()).abs() < 1e-12);
    }

    fn sample(div: f64, feasible_modes: usize) -> OpenResult {
        OpenResult {
            l2: [0.0; 3],
            collision: [0.0; 3],
            div: diver_geom::metrics::DivReport {
                at_1s: div,
                at_2s: div,
                at_3s: div,
                mean: div,
            },
            feasible_modes,
            on_road_modes: feasible_modes,
            collision_free_modes: feasible_modes,
            feasible_at_fault_modes: feasible_modes,
            at_fault_free_modes: feasible_modes,
            first_contact_by_mode: vec![None; 6],
            modes: 6,
        }
    }

    /// Scores that swing with the scene but move together: the paired difference is exact and
    /// its SE far below either row's; a job one row did not finish is left out of both; open-loop
    /// samples pair the same way.
    #[test]
    fn paired_difference_follows_the_jobs_not_the_means() {
        let scene_scores = [0.1, 0.9, 0.3, 1.0, 0.5];
        let base: Vec<EpisodeSummary> = scene_scores
            .iter()
            .enumerate()
            .map(|(i, s)| episode(i as u64, *s, *s > 0.4))
            .collect();
        let better: Vec<EpisodeSummary> = scene_scores
            .iter()
            .enumerate()
            .map(|(i, s)| episode(i as u64, s + 0.05 + 0.01 * (i % 2) as f64, *s > 0.2))
            .collect();
        // Jobs 0–4 closed loop, 5–7 open loop: Div +0.1 on each, feasibility 6→3, 3→3, 0→6.
        let (ob, or) = (
            [sample(0.2, 6), sample(0.5, 3), sample(0.1, 0)],
            [sample(0.3, 3), sample(0.6, 3), sample(0.2, 6)],
        );
        fn view<'a>(c: &[Option<&'a EpisodeSummary>], o: &[Option<&'a OpenResult>]) -> ByJob<'a> {
            ByJob {
                closed: c.iter().copied().chain([None; 3]).collect(),
                open: [None; 5].into_iter().chain(o.iter().copied()).collect(),
            }
        }
        let b = view(
            &base.iter().map(Some).collect::<Vec<_>>(),
            &ob.iter().map(Some).collect::<Vec<_>>(),
        );
        let mut rc: Vec<Option<&EpisodeSummary>> = better.iter().map(Some).collect();
        rc[4] = None;
        let r = view(&rc, &or.iter().map(Some).collect::<Vec<_>>());
        let p = paired("models/a.safetensors".into(), &b, &r).unwrap();
        assert_eq!((p.episodes, p.samples), (4, 3));
        // Differences 0.05, 0.06, 0.05, 0.06.
        assert!((p.driving_score_diff - 0.055).abs() < 1e-12);
        let row_se = closed(&base.iter().collect::<Vec<_>>()).driving_score_se;
        assert!(
            p.driving_score_diff_se < 0.01 && row_se > 0.1,
            "{p:?} {row_se}"
        );
        // Success: seed 2 (0.3) succeeds only in `better`.
        assert!((p.success_diff - 0.25).abs() < 1e-12);
        assert!(
            (p.div_avg_diff - 0.1).abs() < 1e-12 && p.div_avg_diff_se < 1e-9,
            "{p:?}"
        );
        // Feasible shares −0.5, 0, +1: mean 1/6.
        assert!((p.mode_feasibility_diff - 1.0 / 6.0).abs() < 1e-12, "{p:?}");
        // One map: no clustered SE to give.
        assert_eq!((p.maps, p.driving_score_diff_se_by_map), (1, 0.0));
        let none = ByJob {
            closed: vec![None; 8],
            open: vec![None; 8],
        };
        assert!(paired("a".into(), &b, &none).is_none());
        let report = open_loop(&ob.iter().collect::<Vec<_>>());
        assert!((report.mode_feasibility - 0.5).abs() < 1e-12);
        assert!(
            (report.mode_feasibility_se - 0.5 / 3f64.sqrt()).abs() < 1e-12,
            "{report:?}"
        );
        let row = |ck: &str, eps: &[EpisodeSummary], paired: Option<Paired>| Row {
            driver: "planner".into(),
            checkpoint: Some(format!("models/{ck}.safetensors")),
            checkpoint_sha256: Some(format!("{ck}0123456789abcdef")),
            planner_args: None,
            split: "val".into(),
            coast_frames: 0,
            road_edges: EdgeSet::default(),
            diver_build: "0123456789ab".into(),
            episodes: eps.len(),
            closed_loop: closed_loop(&eps.iter().collect::<Vec<_>>()),
            open_loop: OpenLoopReport::default(),
            paired,
            targets: None,
            of_expert: None,
            success_possible_every_row: None,
            failed: vec![],
        };
        let md = markdown(&[row("a", &base, None), row("b", &better[..4], Some(p))]);
        assert!(
            md.starts_with("Detections: a missed agent is absent"),
            "{md}"
        );
        assert!(
            md.contains(
                "| 4 (1) | +0.055 ± 0.003 (± 0.000) | +0.250 ± 0.250 (± 0.000) | 3 | +0.100 ± 0.000 | +0.167 ± 0.441 |"
            ),
            "{md}"
        );
    }
}
