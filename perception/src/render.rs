//! PNG renders of a scene frame: the camera images, their depth, and a bird's-eye view of the
//! map, agents, GT and reference GTs in the ego frame (plotters, bitmap backend only).

use std::path::Path;

use diver_bus::schema;

use anyhow::Context;
use plotters::prelude::*;

use crate::scene::SceneFrame;

/// Upscaling of the low-resolution camera images.
const SCALE: u32 = 4;

fn get<'a>(f: &'a SceneFrame, name: &str) -> anyhow::Result<&'a [f32]> {
    f.f32(name)
        .with_context(|| format!("frame has no f32 tensor {name}"))
}

/// Cameras side by side (top) and depth (bottom, near = bright).
pub fn cameras_png(frame: &SceneFrame, path: &Path) -> anyhow::Result<()> {
    let cams = frame
        .u8(schema::scene::CAMERAS.name)
        .context("frame has no cameras")?;
    let depth = get(frame, schema::scene::DEPTH.name)?;
    let shape = &frame
        .tensor(schema::scene::CAMERAS.name)
        .context("no cameras")?
        .shape;
    let (nc, h, w) = (shape[0], shape[1], shape[2]);
    let (wp, hp) = ((w * nc) as u32 * SCALE, (2 * h) as u32 * SCALE);
    let root = BitMapBackend::new(path, (wp + (nc as u32 - 1) * 4, hp + 4)).into_drawing_area();
    root.fill(&WHITE)?;
    for c in 0..nc {
        let x0 = (c * w) as i32 * SCALE as i32 + c as i32 * 4;
        for v in 0..h {
            for u in 0..w {
                let k = (c * h + v) * w + u;
                let rgb = RGBColor(cams[3 * k], cams[3 * k + 1], cams[3 * k + 2]);
                let g = (255.0 * (1.0 - (depth[k] / 60.0).clamp(0.0, 1.0))) as u8;
                let (x, y) = (x0 + (u as u32 * SCALE) as i32, (v as u32 * SCALE) as i32);
                let s = SCALE as i32;
                root.draw(&Rectangle::new([(x, y), (x + s, y + s)], rgb.filled()))?;
                let yd = y + (h as u32 * SCALE) as i32 + 4;
                root.draw(&Rectangle::new(
                    [(x, yd), (x + s, yd + s)],
                    RGBColor(g, g, g).filled(),
                ))?;
            }
        }
    }
    root.present()?;
    Ok(())
}

/// Bird's-eye view (ego frame, x forward = up): lanes, edges, agent boxes, ego, GT, references.
pub fn bev_png(frame: &SceneFrame, path: &Path) -> anyhow::Result<()> {
    let root = BitMapBackend::new(path, (600, 800)).into_drawing_area();
    root.fill(&WHITE)?;
    // No text: plotters' bitmap backend has no font without the `ttf` feature (kept lean).
    let mut chart = ChartBuilder::on(&root)
        .margin(10)
        .build_cartesian_2d(-30f32..30f32, -20f32..60f32)?;
    // A 10 m grid.
    for k in -3..=3 {
        let x = k as f32 * 10.0;
        chart.draw_series(std::iter::once(PathElement::new(
            vec![(x, -20.0), (x, 60.0)],
            RGBColor(235, 235, 235),
        )))?;
    }
    for k in -2..=6 {
        let y = k as f32 * 10.0;
        chart.draw_series(std::iter::once(PathElement::new(
            vec![(-30.0, y), (30.0, y)],
            RGBColor(235, 235, 235),
        )))?;
    }
    // Plot (−y, x) so that forward is up and left is left.
    let pt = |x: f32, y: f32| (-y, x);
    let polylines = |name: &str| -> anyhow::Result<Vec<Vec<(f32, f32)>>> {
        let t = frame.tensor(name).context("missing map tensor")?;
        let (n, p) = (t.shape[0], t.shape[1]);
        let d = get(frame, name)?;
        Ok((0..n)
            .map(|i| {
                (0..p)
                    .filter(|j| d[(i * p + j) * 3 + 2] > 0.5)
                    .map(|j| pt(d[(i * p + j) * 3], d[(i * p + j) * 3 + 1]))
                    .collect::<Vec<_>>()
            })
            .filter(|v| v.len() > 1)
            .collect())
    };
    for l in polylines(schema::scene::MAP_LANES.name)? {
        chart.draw_series(std::iter::once(PathElement::new(
            l,
            RGBColor(180, 180, 180).stroke_width(1),
        )))?;
    }
    for e in polylines(schema::scene::MAP_EDGES.name)? {
        chart.draw_series(std::iter::once(PathElement::new(e, BLACK.stroke_width(2))))?;
    }
    let boxes = |x: f32, y: f32, yaw: f32, l: f32, w: f32| -> Vec<(f32, f32)> {
        let (s, c) = yaw.sin_cos();
        [
            (0.5, 0.5),
            (-0.5, 0.5),
            (-0.5, -0.5),
            (0.5, -0.5),
            (0.5, 0.5),
        ]
        .iter()
        .map(|(a, b)| pt(x + c * a * l - s * b * w, y + s * a * l + c * b * w))
        .collect()
    };
    let agents = get(frame, schema::scene::AGENTS.name)?;
    for a in agents.chunks_exact(10).filter(|a| a[8] > 0.5) {
        chart.draw_series(std::iter::once(Polygon::new(
            boxes(a[0], a[1], a[2], a[5], a[6]),
            BLUE.mix(0.5).filled(),
        )))?;
    }
    let ego = get(frame, schema::scene::EGO.name)?;
    chart.draw_series(std::iter::once(Polygon::new(
        boxes(0.0, 0.0, 0.0, ego[6], ego[7]),
        RED.mix(0.7).filled(),
    )))?;
    let traj = |d: &[f32]| -> Vec<(f32, f32)> {
        std::iter::once(pt(0.0, 0.0))
            .chain(d.chunks_exact(2).map(|c| pt(c[0], c[1])))
            .collect()
    };
    let refs = get(frame, schema::scene::REF_GTS.name)?;
    let info = frame.i32(schema::scene::INFO.name).context("no info")?;
    let t = frame.tensor(schema::scene::GT.name).context("no gt")?.shape[0];
    let n_valid = info[crate::scene::frame::info::N_REF_VALID].max(0) as usize;
    for (k, r) in refs.chunks_exact(t * 2).take(n_valid).enumerate() {
        let colour = Palette99::pick(k).to_rgba();
        chart.draw_series(LineSeries::new(traj(r), colour.stroke_width(2)))?;
        chart.draw_series(
            r.chunks_exact(2)
                .map(|c| Circle::new(pt(c[0], c[1]), 3, colour.filled())),
        )?;
    }
    let gt = get(frame, schema::scene::GT.name)?;
    chart.draw_series(LineSeries::new(traj(gt), BLACK.stroke_width(3)))?;
    let tgt = get(frame, schema::scene::TARGET.name)?;
    chart.draw_series(std::iter::once(Cross::new(
        pt(tgt[0], tgt[1]),
        6,
        MAGENTA.stroke_width(2),
    )))?;
    root.present()?;
    Ok(())
}

/// Writes `<tag>_cameras.png` and `<tag>_bev.png` of `frame` into `dir`.
pub fn write_all(frame: &SceneFrame, dir: &Path, tag: &str) -> anyhow::Result<()> {
    cameras_png(frame, &dir.join(format!("{tag}_cameras.png")))?;
    bev_png(frame, &dir.join(format!("{tag}_bev.png")))?;
    Ok(())
}
