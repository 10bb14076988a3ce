//! Training curves: a CSV of every logged value and PNG line plots of chosen columns.
//!
//! plotters is built lean (bitmap backend, line series and the pure-Rust `ab_glyph` text
//! renderer, no system font lookup): the one font it draws with, DejaVu Sans Mono, is compiled
//! in, so every PNG has its title, axis labels and a legend on any machine. A `<png>.json`
//! sidecar repeats the title, series colours and axis ranges for scripts.

use std::io::Write;
use std::path::Path;

use plotters::prelude::*;

use crate::{Error, Result};

/// The plots' font (DejaVu Sans Mono, free licence in `assets/DejaVuSansMono.LICENSE`).
static FONT: &[u8] = include_bytes!("../assets/DejaVuSansMono.ttf");
pub const FAMILY: &str = "diver-mono";

/// Registers the font with plotters once per process (other plots of the binary draw their
/// text with it too); false when plotters refused it, and then plots go without text.
pub fn font_ready() -> bool {
    static REGISTERED: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *REGISTERED
        .get_or_init(|| plotters::style::register_font(FAMILY, FontStyle::Normal, FONT).is_ok())
}

/// Rows of named values, one row per logged step.
#[derive(Debug, Clone, Default)]
pub struct Curves {
    columns: Vec<String>,
    rows: Vec<Vec<f64>>,
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> Error + '_ {
    move |e| Error::Io {
        path: path.to_path_buf(),
        source: e,
    }
}

impl Curves {
    pub fn new(columns: &[&str]) -> Self {
        Self {
            columns: columns.iter().map(|c| c.to_string()).collect(),
            rows: Vec::new(),
        }
    }

    /// Appends a row (values in column order).
    pub fn push(&mut self, values: &[f64]) -> Result<()> {
        if values.len() != self.columns.len() {
            return Err(Error::Shape(format!(
                "{} values for {} curve columns",
                values.len(),
                self.columns.len()
            )));
        }
        self.rows.push(values.to_vec());
        Ok(())
    }

    pub fn len(&self) -> usize {
        self.rows.len()
    }

    pub fn is_empty(&self) -> bool {
        self.rows.is_empty()
    }

    fn column(&self, name: &str) -> Result<usize> {
        self.columns
            .iter()
            .position(|c| c == name)
            .ok_or_else(|| Error::Shape(format!("no curve column {name}")))
    }

    /// The rows of a CSV written by [`Curves::write_csv`] with the same columns whose `key`
    /// column is at most `max_key` (a resumed learner keeps the curve up to its checkpoint's
    /// step). A file written before later columns were appended (its header a prefix of
    /// `columns`: a session resumed by a newer build) keeps its rows, the new columns NaN. A
    /// missing file, another header or an unparsable row gives no rows: the curves of a run are
    /// a convenience, never a reason not to train.
    pub fn resume_csv(columns: &[&str], path: &Path, key: &str, max_key: f64) -> Self {
        let mut out = Self::new(columns);
        let Ok(text) = std::fs::read_to_string(path) else {
            return out;
        };
        let mut lines = text.lines();
        let Some(header) = lines.next() else {
            return out;
        };
        let had: Vec<&str> = header.split(',').collect();
        if had.len() > columns.len() || had[..] != columns[..had.len()] {
            return out;
        }
        let Ok(ki) = out.column(key) else {
            return out;
        };
        if ki >= had.len() {
            return out;
        }
        for line in lines {
            let row: Option<Vec<f64>> = line.split(',').map(|v| v.parse().ok()).collect();
            match row {
                Some(mut r) if r.len() == had.len() && r[ki] <= max_key => {
                    r.resize(columns.len(), f64::NAN);
                    out.rows.push(r);
                }
                Some(_) => {}
                None => return Self::new(columns),
            }
        }
        out
    }

    /// The last value of column `name`, if any row has one.
    pub fn last(&self, name: &str) -> Option<f64> {
        let i = self.column(name).ok()?;
        self.rows.last().map(|r| r[i])
    }

    /// Writes all rows as CSV with a header line.
    pub fn write_csv(&self, path: &Path) -> Result<()> {
        let mut f = std::io::BufWriter::new(std::fs::File::create(path).map_err(io(path))?);
        writeln!(f, "{}", self.columns.join(",")).map_err(io(path))?;
        for r in &self.rows {
            let line: Vec<String> = r.iter().map(|v| format!("{v}")).collect();
            writeln!(f, "{}", line.join(",")).map_err(io(path))?;
        }
        f.flush().map_err(io(path))
    }

    /// Plots `ys` against `x` (a moving average over `smooth` rows, 1 = raw) into a PNG.
    pub fn write_png(
        &self,
        path: &Path,
        title: &str,
        x: &str,
        ys: &[&str],
        smooth: usize,
    ) -> Result<()> {
        let xi = self.column(x)?;
        let series: Vec<(String, Vec<(f64, f64)>)> = ys
            .iter()
            .map(|y| {
                let yi = self.column(y)?;
                let raw: Vec<(f64, f64)> = self
                    .rows
                    .iter()
                    .map(|r| (r[xi], r[yi]))
                    .filter(|(a, b)| a.is_finite() && b.is_finite())
                    .collect();
                Ok((y.to_string(), moving_average(&raw, smooth.max(1))))
            })
            .collect::<Result<_>>()?;
        let pts = series.iter().flat_map(|(_, s)| s.iter());
        let (mut x0, mut x1, mut y0, mut y1) = (
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::INFINITY,
            f64::NEG_INFINITY,
        );
        for (a, b) in pts {
            x0 = x0.min(*a);
            x1 = x1.max(*a);
            y0 = y0.min(*b);
            y1 = y1.max(*b);
        }
        if !x0.is_finite() {
            (x0, x1, y0, y1) = (0.0, 1.0, 0.0, 1.0);
        }
        if x1 <= x0 {
            x1 = x0 + 1.0;
        }
        let pad = ((y1 - y0) * 0.05).max(1e-3);
        let plot = |e: String| Error::Checkpoint(format!("plot {}: {e}", path.display()));
        let root = BitMapBackend::new(path, (900, 540)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| plot(e.to_string()))?;
        let text = font_ready();
        let mut builder = ChartBuilder::on(&root);
        builder.margin(16);
        if text {
            builder
                .caption(title, (FAMILY, 22))
                .x_label_area_size(40)
                .y_label_area_size(70);
        }
        let mut chart = builder
            .build_cartesian_2d(x0..x1, (y0 - pad)..(y1 + pad))
            .map_err(|e| plot(e.to_string()))?;
        let smoothing = if smooth > 1 {
            format!("{x} (moving average over {smooth})")
        } else {
            x.to_string()
        };
        let mut mesh = chart.configure_mesh();
        mesh.light_line_style(RGBColor(235, 235, 235))
            .bold_line_style(RGBColor(200, 200, 200));
        if text {
            mesh.x_desc(smoothing)
                .label_style((FAMILY, 14))
                .axis_desc_style((FAMILY, 15));
        } else {
            mesh.x_labels(0).y_labels(0);
        }
        mesh.draw().map_err(|e| plot(e.to_string()))?;
        let mut legend = Vec::with_capacity(series.len());
        for (i, (name, s)) in series.into_iter().enumerate() {
            let color = Palette99::pick(i).to_rgba();
            let drawn = chart
                .draw_series(LineSeries::new(s, color.stroke_width(2)))
                .map_err(|e| plot(e.to_string()))?;
            if text {
                drawn.label(name.clone()).legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(3))
                });
            }
            legend.push(serde_json::json!({ "name": name, "rgb": [color.0, color.1, color.2] }));
        }
        if text {
            chart
                .configure_series_labels()
                .label_font((FAMILY, 14))
                .background_style(WHITE.mix(0.85))
                .border_style(RGBColor(180, 180, 180))
                .position(SeriesLabelPosition::UpperLeft)
                .draw()
                .map_err(|e| plot(e.to_string()))?;
        }
        root.present().map_err(|e| plot(e.to_string()))?;
        let side = serde_json::json!({
            "title": title,
            "x": x,
            "series": legend,
            "x_range": [x0, x1],
            "y_range": [y0 - pad, y1 + pad],
            "smoothing": smooth,
        });
        let side_path = path.with_extension("png.json");
        std::fs::write(&side_path, side.to_string()).map_err(io(&side_path))
    }
}

/// Trailing moving average of y over `w` points.
fn moving_average(pts: &[(f64, f64)], w: usize) -> Vec<(f64, f64)> {
    let mut sum = 0.0;
    pts.iter()
        .enumerate()
        .map(|(i, (x, y))| {
            sum += y;
            if i >= w {
                sum -= pts[i - w].1;
            }
            (*x, sum / (i + 1).min(w) as f64)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn csv_and_png_are_written() {
        let dir = std::env::temp_dir().join(format!("diver-curves-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let mut c = Curves::new(&["step", "loss"]);
        for i in 0..20 {
            c.push(&[i as f64, 1.0 / (1.0 + i as f64)]).unwrap();
        }
        assert!(c.push(&[1.0]).is_err());
        c.write_csv(&dir.join("c.csv")).unwrap();
        c.write_png(&dir.join("c.png"), "loss", "step", &["loss"], 3)
            .unwrap();
        let csv = std::fs::read_to_string(dir.join("c.csv")).unwrap();
        assert!(csv.starts_with("step,loss\n0,1\n"));
        let png = std::fs::read(dir.join("c.png")).unwrap();
        assert_eq!(&png[1..4], b"PNG");
        assert_eq!(
            moving_average(&[(0.0, 1.0), (1.0, 3.0), (2.0, 5.0)], 2),
            vec![(0.0, 1.0), (1.0, 2.0), (2.0, 4.0)]
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }

    /// A resumed run keeps the rows up to its step; a CSV from before a column was appended
    /// keeps its rows with the new column NaN; another header starts afresh.
    #[test]
    fn resumed_curves_keep_their_rows_across_an_appended_column() {
        let dir = std::env::temp_dir().join(format!("diver-curves-resume-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let csv = dir.join("m.csv");
        std::fs::write(&csv, "step,loss\n1,0.5\n2,0.25\n3,0.125\n").unwrap();
        let same = Curves::resume_csv(&["step", "loss"], &csv, "step", 2.0);
        assert_eq!(same.rows, vec![vec![1.0, 0.5], vec![2.0, 0.25]]);
        let wider = Curves::resume_csv(&["step", "loss", "r_ep"], &csv, "step", 9.0);
        assert_eq!(wider.len(), 3);
        assert_eq!(wider.rows[2][..2], [3.0, 0.125]);
        assert!(wider.rows[2][2].is_nan());
        assert_eq!(wider.last("step"), Some(3.0));
        let other = Curves::resume_csv(&["loss", "step"], &csv, "step", 9.0);
        assert!(other.is_empty());
        let narrower = Curves::resume_csv(&["step"], &csv, "step", 9.0);
        assert!(narrower.is_empty());
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
