//! The ablation's figures (plotters, bitmap backend, the rewarder's compiled-in font):
//!
//! - `bev_il_vs_diver.png`: the paper's qualitative figure — the M modes of the IL (+ matching)
//!   and the DIVER weights on the same recorded frames of the evaluated split, side by side, over
//!   lanes, road edges, agents and the expert's GT, each panel with its Div^(t) avg. The frames
//!   are built exactly as `diver eval` builds its open-loop samples (same worlds, same
//!   detection streams, deterministic planner): a panel is the open-loop sample of its seed.
//! - `training_curves.png`: the imitation loss of both IL rows (each relative to its first step,
//!   L1 and matching losses differ in scale) and r_div, r_safe and the mean
//!   reward of both GRPO rows against the update step (raw and as a trailing mean), each row's
//!   evaluated checkpoint marked at the step it was taken with its evaluation (driving score,
//!   Div avg).

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use diver_bus::schema;
use diver_geom::P2;
use diver_geom::metrics::div_report;
use diver_perception::expert::plan as expert_plan;
use diver_perception::scenarios::Family;
use diver_perception::scene::{SceneConfig, SceneFrame};
use diver_perception::sensors::{CameraRig, DetectionModel, RigConfig};
use diver_perception::splits::SplitSet;
use diver_perception::world::WorldConfig;
use diver_rewarder::curves::{FAMILY, font_ready};
use plotters::coord::Shift;
use plotters::prelude::*;

use super::episode::{Job, Setup, Streams, planner_frame, scene_inputs, start_world};

/// One row's training curves and its evaluation, for `training_curves.png`.
pub struct RowCurves {
    pub name: String,
    /// `il_curves.csv` of an imitation row, the learner's `metrics.csv` of a GRPO row.
    pub csv: PathBuf,
    pub imitation: bool,
    pub driving_score: f64,
    pub div_avg: f64,
    /// The update step of the evaluated weights (a GRPO row's snapshot chosen on `val`); none:
    /// the last step.
    pub eval_step: Option<u64>,
}

/// `(x, y)` of two columns of a curves CSV, rows where either is not a finite number left out.
fn csv_series(path: &Path, x: &str, y: &str) -> Result<Vec<(f64, f64)>> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap_or_default().split(',').collect();
    let col = |name: &str| {
        header
            .iter()
            .position(|c| *c == name)
            .with_context(|| format!("{} has no column `{name}`", path.display()))
    };
    let (xi, yi) = (col(x)?, col(y)?);
    Ok(lines
        .filter_map(|l| {
            let v: Vec<&str> = l.split(',').collect();
            let a = v.get(xi)?.parse::<f64>().ok()?;
            let b = v.get(yi)?.parse::<f64>().ok()?;
            (a.is_finite() && b.is_finite()).then_some((a, b))
        })
        .collect())
}

/// The range of `v` with a margin (a flat or empty series gets a unit range).
fn padded(v: impl Iterator<Item = f64>) -> (f64, f64) {
    let (lo, hi) = v.fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), x| {
        (a.min(x), b.max(x))
    });
    if !lo.is_finite() {
        return (0.0, 1.0);
    }
    let pad = ((hi - lo) * 0.08).max(1e-3);
    (lo - pad, hi + pad)
}

/// A curve: its legend name, its points, and an eval mark (the label, and the step it is at;
/// none: the curve's last point).
type Series = (String, Vec<(f64, f64)>, Option<(String, Option<f64>)>);

/// Updates averaged per point of a curve's bold line: a GRPO group mean of one update is as
/// noisy as the figure is tall, so the trend is drawn over a trailing window of a fiftieth of
/// the run (the raw values stay, faint, behind it).
const SMOOTH_FRACTION: usize = 50;

/// The trailing mean of `pts` over `window` points (fewer at the start), at each point's x.
fn trailing_mean(pts: &[(f64, f64)], window: usize) -> Vec<(f64, f64)> {
    let window = window.max(1);
    let mut sum = 0.0;
    pts.iter()
        .enumerate()
        .map(|(i, &(x, y))| {
            sum += y;
            if i >= window {
                sum -= pts[i - window].1;
            }
            (x, sum / (i + 1).min(window) as f64)
        })
        .collect()
}

/// One panel of line series, each drawn raw (faint) and as its trailing mean (bold); a series
/// with an eval label gets a marker on its mean at the evaluated step and the label in its
/// legend entry.
fn line_panel(
    area: &DrawingArea<BitMapBackend, Shift>,
    title: &str,
    series: &[Series],
    legend_at: SeriesLabelPosition,
) -> Result<()> {
    let text = font_ready();
    let (x0, x1) = padded(series.iter().flat_map(|s| s.1.iter().map(|p| p.0)));
    let (y0, y1) = padded(series.iter().flat_map(|s| s.1.iter().map(|p| p.1)));
    let mut builder = ChartBuilder::on(area);
    builder.margin(14);
    if text {
        builder
            .caption(title, (FAMILY, 20))
            .x_label_area_size(36)
            .y_label_area_size(60);
    }
    let mut chart = builder.build_cartesian_2d(x0..x1, y0..y1)?;
    let mut mesh = chart.configure_mesh();
    mesh.light_line_style(RGBColor(235, 235, 235))
        .bold_line_style(RGBColor(200, 200, 200));
    if text {
        mesh.x_desc("update step")
            .label_style((FAMILY, 13))
            .axis_desc_style((FAMILY, 14));
    } else {
        mesh.x_labels(0).y_labels(0);
    }
    mesh.draw()?;
    for (i, (name, pts, eval)) in series.iter().enumerate() {
        let color = Palette99::pick(i).to_rgba();
        chart.draw_series(LineSeries::new(
            pts.iter().copied(),
            color.mix(0.18).stroke_width(1),
        ))?;
        let pts = trailing_mean(pts, pts.len() / SMOOTH_FRACTION);
        let drawn =
            chart.draw_series(LineSeries::new(pts.iter().copied(), color.stroke_width(2)))?;
        if text {
            // The eval label goes into the legend entry: on the plot, two rows' marks are
            // often at the same height and their labels would overlap.
            let legend = match eval {
                Some((label, _)) => format!("{name} · {label}"),
                None => name.clone(),
            };
            drawn.label(legend).legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(3))
            });
        }
        let at = eval.as_ref().and_then(|(_, step)| match step {
            Some(x) => pts
                .iter()
                .min_by(|a, b| (a.0 - x).abs().total_cmp(&(b.0 - x).abs()))
                .copied(),
            None => pts.last().copied(),
        });
        if let Some(mark) = at {
            chart.draw_series(std::iter::once(Circle::new(mark, 6, color.filled())))?;
            chart.draw_series(std::iter::once(Circle::new(mark, 9, BLACK.stroke_width(1))))?;
        }
    }
    if text {
        chart
            .configure_series_labels()
            .label_font((FAMILY, 13))
            .background_style(WHITE.mix(0.85))
            .border_style(RGBColor(180, 180, 180))
            .position(legend_at)
            .draw()?;
    }
    Ok(())
}

/// `training_curves.png`: imitation losses (left), GRPO rewards (right), eval points marked.
pub fn training_curves(rows: &[RowCurves], png: &Path) -> Result<PathBuf> {
    let mut il = Vec::new();
    let mut grpo = Vec::new();
    for r in rows {
        let label = match r.eval_step {
            Some(step) => format!(
                "eval (step {step}): score {:.2}, Div {:.2}",
                r.driving_score, r.div_avg
            ),
            None => format!("eval: score {:.2}, Div {:.2}", r.driving_score, r.div_avg),
        };
        let eval = (label, r.eval_step.map(|s| s as f64));
        if r.imitation {
            // L1 (metres) and the matching loss differ by orders of magnitude: each curve is
            // shown relative to its first step so both shapes are readable on one axis.
            let raw = csv_series(&r.csv, "step", "loss_imitation")?;
            let first = raw.first().map_or(1.0, |p| p.1);
            let scale = if first.abs() > 1e-12 { first } else { 1.0 };
            il.push((
                format!("{}: loss / loss at step 0", r.name),
                raw.into_iter().map(|(x, y)| (x, y / scale)).collect(),
                Some(eval),
            ));
        } else {
            for (col, label) in [("r_div", "r_div"), ("r_safe", "r_safe")] {
                grpo.push((
                    format!("{}: {label}", r.name),
                    csv_series(&r.csv, "step", col)?,
                    None,
                ));
            }
            grpo.push((
                format!("{}: reward", r.name),
                csv_series(&r.csv, "step", "reward_total")?,
                Some(eval),
            ));
        }
    }
    let root = BitMapBackend::new(png, (1600, 600)).into_drawing_area();
    root.fill(&WHITE)?;
    let panels = root.split_evenly((1, 2));
    line_panel(
        &panels[0],
        "imitation loss, relative to step 0 (IL rows)",
        &il,
        SeriesLabelPosition::UpperRight,
    )?;
    line_panel(
        &panels[1],
        "GRPO: mean reward per term",
        &grpo,
        SeriesLabelPosition::LowerLeft,
    )?;
    root.present()
        .with_context(|| format!("writing {}", png.display()))?;
    Ok(png.to_path_buf())
}

/// One BEV frame: the scene and both checkpoints' modes on it.
struct View {
    seed: u64,
    frame: SceneFrame,
    /// Per checkpoint: the M modes (ego frame), the chosen mode, Div^(t) avg.
    plans: Vec<(Vec<Vec<P2>>, usize, f64)>,
}

/// The recorded open-loop sample `seed` of the split, planned by each planner as `diver eval`
/// plans it.
fn view(setup: &Setup, planners: &[diver_planner::Planner], seed: u64) -> Result<View> {
    let (world, family, seed) = start_world(setup, Job::Open { seed })?;
    debug_assert_eq!(family, Family::Recorded);
    let mut streams = Streams::new(family, seed);
    let expert = expert_plan(&world, &setup.expert);
    let frame = planner_frame(setup, &world, &expert, &mut streams);
    let inputs = scene_inputs(&frame)?;
    let mut plans = Vec::new();
    for p in planners {
        let out = p.plan(
            &inputs,
            p.frame_seed(streams.key.wrapping_add(world.planning_steps)),
        )?;
        let t = out.horizon();
        let modes: Vec<Vec<P2>> = out
            .modes
            .chunks_exact(t * 2)
            .map(|m| {
                m.chunks_exact(2)
                    .map(|c| P2::new(f64::from(c[0]), f64::from(c[1])))
                    .collect()
            })
            .collect();
        let div = div_report(&modes, world.cfg.plan_dt).mean;
        plans.push((modes, out.chosen, div));
    }
    Ok(View { seed, frame, plans })
}

/// Valid points of a `[N, P, 3]` (x, y, valid) polyline tensor, one vector per polyline.
fn polylines(frame: &SceneFrame, name: &str) -> Result<Vec<Vec<(f64, f64)>>> {
    let t = frame
        .tensor(name)
        .with_context(|| format!("scene frame has no {name}"))?;
    let (n, p) = (t.shape[0], t.shape[1]);
    let d = frame
        .f32(name)
        .with_context(|| format!("scene tensor {name} is not f32"))?;
    Ok((0..n)
        .map(|i| {
            (0..p)
                .filter(|j| d[(i * p + j) * 3 + 2] > 0.5)
                .map(|j| {
                    bev(
                        f64::from(d[(i * p + j) * 3]),
                        f64::from(d[(i * p + j) * 3 + 1]),
                    )
                })
                .collect::<Vec<_>>()
        })
        .filter(|v| v.len() > 1)
        .collect())
}

/// Ego frame (x forward, y left) to the plot: forward is up, left is left.
fn bev(x: f64, y: f64) -> (f64, f64) {
    (-y, x)
}

fn box_outline(x: f64, y: f64, yaw: f64, l: f64, w: f64) -> Vec<(f64, f64)> {
    let (s, c) = yaw.sin_cos();
    [(0.5, 0.5), (-0.5, 0.5), (-0.5, -0.5), (0.5, -0.5)]
        .iter()
        .map(|(a, b)| bev(x + c * a * l - s * b * w, y + s * a * l + c * b * w))
        .collect()
}

/// One BEV panel: map, agents, ego, the expert's GT (black, dashed by dots) and the modes
/// (the chosen one thicker).
fn bev_panel(
    area: &DrawingArea<BitMapBackend, Shift>,
    title: &str,
    frame: &SceneFrame,
    modes: &[Vec<P2>],
    chosen: usize,
) -> Result<()> {
    let text = font_ready();
    let mut builder = ChartBuilder::on(area);
    builder.margin(8);
    if text {
        builder.caption(title, (FAMILY, 15));
    }
    let mut chart = builder.build_cartesian_2d(-25f64..25f64, -12f64..58f64)?;
    for l in polylines(frame, schema::scene::MAP_LANES.name)? {
        chart.draw_series(std::iter::once(PathElement::new(
            l,
            RGBColor(185, 185, 185).stroke_width(1),
        )))?;
    }
    for e in polylines(frame, schema::scene::MAP_EDGES.name)? {
        chart.draw_series(std::iter::once(PathElement::new(e, BLACK.stroke_width(2))))?;
    }
    let agents = frame
        .f32(schema::scene::AGENTS.name)
        .context("scene frame has no agents")?;
    for a in agents.chunks_exact(10).filter(|a| a[8] > 0.5) {
        let a: Vec<f64> = a.iter().map(|v| f64::from(*v)).collect();
        chart.draw_series(std::iter::once(Polygon::new(
            box_outline(a[0], a[1], a[2], a[5], a[6]),
            BLUE.mix(0.45).filled(),
        )))?;
    }
    let ego = frame
        .f32(schema::scene::EGO.name)
        .context("scene frame has no ego")?;
    chart.draw_series(std::iter::once(Polygon::new(
        box_outline(0.0, 0.0, 0.0, f64::from(ego[6]), f64::from(ego[7])),
        RED.mix(0.75).filled(),
    )))?;
    let gt = frame
        .f32(schema::scene::GT.name)
        .context("scene frame has no gt")?;
    let gt: Vec<(f64, f64)> = std::iter::once((0.0, 0.0))
        .chain(
            gt.chunks_exact(2)
                .map(|c| bev(f64::from(c[0]), f64::from(c[1]))),
        )
        .collect();
    chart.draw_series(LineSeries::new(gt.iter().copied(), BLACK.stroke_width(3)))?;
    for (k, m) in modes.iter().enumerate() {
        let colour = Palette99::pick(k + 1).to_rgba();
        let pts: Vec<(f64, f64)> = std::iter::once((0.0, 0.0))
            .chain(m.iter().map(|p| bev(p.x, p.y)))
            .collect();
        let width = if k == chosen { 4 } else { 2 };
        chart.draw_series(LineSeries::new(
            pts.iter().copied(),
            colour.stroke_width(width),
        ))?;
        chart.draw_series(
            pts.iter()
                .skip(1)
                .map(|p| Circle::new(*p, 2, colour.filled())),
        )?;
    }
    Ok(())
}

/// `bev_il_vs_diver.png`: `frames` recorded frames of `split` (its first open-loop seeds that
/// build), one row each, the two checkpoints' modes side by side.
pub fn bev_comparison(
    split: &str,
    checkpoints: [(&str, &Path); 2],
    frames: usize,
    png: &Path,
) -> Result<PathBuf> {
    let data = diver_perception::data_root(None);
    let splits = SplitSet::load(None)?;
    let split = splits.get(split)?.clone();
    let catalog = split
        .catalog(&data)
        .with_context(|| format!("data root {}", data.display()))?;
    let rig = CameraRig::new(&RigConfig::default());
    let setup = Setup {
        catalog: &catalog,
        world: WorldConfig::default(),
        // The planner reads no `agent_future`; building it would only cost eval time.
        scene: SceneConfig {
            agent_future: false,
            ..SceneConfig::default()
        },
        expert: Default::default(),
        rig: &rig,
        detector: DetectionModel::default(),
        export: false,
    };
    let planners = checkpoints
        .iter()
        .map(|(_, p)| super::planner_for(p))
        .collect::<Result<Vec<_>>>()?;
    let frames = frames.max(1);
    let mut views = Vec::new();
    let (first, end) = split.seeds;
    // A recorded seed whose pseudo-ego log is too short does not build; try a few more.
    for seed in first..end.min(first.saturating_add(4 * frames as u64 + 8)) {
        if views.len() == frames {
            break;
        }
        match view(&setup, &planners, seed) {
            Ok(v) => views.push(v),
            Err(e) => tracing::debug!(seed, error = %format!("{e:#}"), "BEV frame skipped"),
        }
    }
    anyhow::ensure!(
        !views.is_empty(),
        "no recorded frame of split {} could be planned for the BEV figure",
        split.name
    );
    let (w, h) = (520u32, 700u32);
    let root = BitMapBackend::new(png, (2 * w, h * views.len() as u32)).into_drawing_area();
    root.fill(&WHITE)?;
    let panels = root.split_evenly((views.len(), 2));
    for (i, v) in views.iter().enumerate() {
        for (j, (name, _)) in checkpoints.iter().enumerate() {
            let (modes, chosen, div) = &v.plans[j];
            let title = format!("{name} | {} seed {} | Div {:.2}", split.name, v.seed, div);
            bev_panel(&panels[2 * i + j], &title, &v.frame, modes, *chosen)?;
        }
    }
    root.present()
        .with_context(|| format!("writing {}", png.display()))?;
    Ok(png.to_path_buf())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn trailing_mean_averages_the_last_window_points() {
        let pts: Vec<(f64, f64)> = [4.0, 0.0, 2.0, 6.0, 1.0]
            .iter()
            .enumerate()
            .map(|(i, &y)| (i as f64, y))
            .collect();
        let m = trailing_mean(&pts, 2);
        assert_eq!(
            m,
            [(0.0, 4.0), (1.0, 2.0), (2.0, 1.0), (3.0, 4.0), (4.0, 3.5)]
        );
        // A window of 0 (a short run) is the raw series.
        assert_eq!(trailing_mean(&pts, 0), pts);
        assert!(trailing_mean(&[], 3).is_empty());
    }
}
