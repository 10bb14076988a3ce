//! Lanes derived from lanelets: centerline, bounds, width profile and polygon.

use diver_geom::{P2, Polyline, polygon};

use crate::commonroad::Lanelet;

/// Samples per lane used to derive the centerline from the two bounds.
const CENTER_SAMPLES: usize = 32;

/// One lanelet with its derived geometry.
#[derive(Debug, Clone)]
pub struct Lane {
    pub id: i64,
    pub centerline: Polyline,
    pub left: Polyline,
    pub right: Polyline,
    /// Lane width at the centerline samples (`CENTER_SAMPLES` equally spaced).
    pub widths: Vec<f64>,
    /// Closed ring: left bound forward, right bound backward.
    pub polygon: Vec<P2>,
    pub bbox: (P2, P2),
    pub left_marking: Option<String>,
    pub right_marking: Option<String>,
}

/// The largest extent, per axis, of a lanelet's bounding box that is taken as a lane (real
/// lanelets are at most a few kilometres long).
pub const MAX_LANE_EXTENT_M: f64 = 20_000.0;

impl Lane {
    /// Derives a lane; `None` if a bound degenerates to a point or spans an implausible extent.
    pub fn from_lanelet(l: &Lanelet) -> Option<Lane> {
        let left = Polyline::new(l.left.points.iter().copied())?;
        let right = Polyline::new(l.right.points.iter().copied())?;
        // Centerline: midpoints of both bounds sampled at equal arc-length fractions.
        let lp = left.resample(CENTER_SAMPLES);
        let rp = right.resample(CENTER_SAMPLES);
        let mids: Vec<P2> = lp
            .iter()
            .zip(&rp)
            .map(|(a, b)| P2::from((a.coords + b.coords) * 0.5))
            .collect();
        let widths = lp.iter().zip(&rp).map(|(a, b)| (a - b).norm()).collect();
        let centerline = Polyline::new(mids)?;
        let mut ring: Vec<P2> = left.points().to_vec();
        ring.extend(right.points().iter().rev());
        let bbox = polygon::bounds(&ring)?;
        let extent = bbox.1 - bbox.0;
        if !(extent.x.is_finite() && extent.y.is_finite())
            || extent.x > MAX_LANE_EXTENT_M
            || extent.y > MAX_LANE_EXTENT_M
        {
            // A coordinate typo (1e20 m, inf) would make the drivable-area grid allocate
            // gigabytes; no real lanelet spans this far.
            tracing::warn!(
                lanelet = l.id,
                "lanelet spans {:.3e} × {:.3e} m (more than {MAX_LANE_EXTENT_M} m): not used",
                extent.x,
                extent.y
            );
            return None;
        }
        Some(Lane {
            id: l.id,
            centerline,
            left,
            right,
            widths,
            polygon: ring,
            bbox,
            left_marking: l.left.marking.clone(),
            right_marking: l.right.marking.clone(),
        })
    }

    pub fn mean_width(&self) -> f64 {
        self.widths.iter().sum::<f64>() / self.widths.len() as f64
    }

    pub fn length(&self) -> f64 {
        self.centerline.length()
    }
}
