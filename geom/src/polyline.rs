//! Polylines with arc-length parametrisation: lane centerlines, boundaries, trajectories.

use crate::{P2, V2};

/// Result of projecting a point onto a polyline.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Projection {
    /// Arc length of the foot point from the start.
    pub s: f64,
    /// Signed lateral offset: positive when the point lies left of the direction of travel.
    pub lateral: f64,
    /// Unsigned distance to the foot point.
    pub distance: f64,
    /// The foot point.
    pub point: P2,
    /// Index of the segment holding the foot point.
    pub segment: usize,
}

/// An open polyline with cumulative arc lengths; consecutive duplicate points are dropped.
#[derive(Debug, Clone, PartialEq)]
pub struct Polyline {
    pts: Vec<P2>,
    cum: Vec<f64>,
}

impl Polyline {
    /// Builds a polyline; returns `None` for fewer than two distinct points.
    pub fn new(points: impl IntoIterator<Item = P2>) -> Option<Self> {
        let mut pts: Vec<P2> = Vec::new();
        for p in points {
            if pts.last().is_none_or(|q: &P2| (p - q).norm() > 1e-9) {
                pts.push(p);
            }
        }
        if pts.len() < 2 {
            return None;
        }
        let mut cum = Vec::with_capacity(pts.len());
        cum.push(0.0);
        for w in pts.windows(2) {
            let last = *cum.last().unwrap_or(&0.0);
            cum.push(last + (w[1] - w[0]).norm());
        }
        Some(Self { pts, cum })
    }

    pub fn points(&self) -> &[P2] {
        &self.pts
    }

    pub fn length(&self) -> f64 {
        *self.cum.last().unwrap_or(&0.0)
    }

    /// Segment index holding arc length `s` (clamped to the polyline).
    fn segment_at(&self, s: f64) -> usize {
        let i = self.cum.partition_point(|&c| c <= s);
        i.saturating_sub(1).min(self.pts.len() - 2)
    }

    /// Point at arc length `s`; beyond the ends the first/last segment is extrapolated so that
    /// look-ahead past a lane's end stays well defined.
    pub fn point_at(&self, s: f64) -> P2 {
        let i = self.segment_at(s);
        let seg = self.pts[i + 1] - self.pts[i];
        let len = self.cum[i + 1] - self.cum[i];
        self.pts[i] + seg * ((s - self.cum[i]) / len)
    }

    /// Heading of the segment at arc length `s`.
    pub fn heading_at(&self, s: f64) -> f64 {
        let i = self.segment_at(s);
        let d = self.pts[i + 1] - self.pts[i];
        d.y.atan2(d.x)
    }

    /// Unit left normal at arc length `s`.
    pub fn normal_at(&self, s: f64) -> V2 {
        let h = self.heading_at(s);
        V2::new(-h.sin(), h.cos())
    }

    /// Curvature estimate at `s` from the heading change over ±`ds` (the scenario builder's
    /// check that a route is drivable by a car).
    pub fn curvature_at(&self, s: f64, ds: f64) -> f64 {
        let h0 = self.heading_at(s - ds);
        let h1 = self.heading_at(s + ds);
        crate::wrap_angle(h1 - h0) / (2.0 * ds)
    }

    /// Nearest point on the polyline (segments clamped to the ends).
    pub fn project(&self, p: P2) -> Projection {
        let mut best = Projection {
            s: 0.0,
            lateral: 0.0,
            distance: f64::MAX,
            point: self.pts[0],
            segment: 0,
        };
        for i in 0..self.pts.len() - 1 {
            let a = self.pts[i];
            let d = self.pts[i + 1] - a;
            let len2 = d.norm_squared();
            let t = ((p - a).dot(&d) / len2).clamp(0.0, 1.0);
            let foot = a + d * t;
            let dist = (p - foot).norm();
            if dist < best.distance {
                let cross = d.x * (p.y - a.y) - d.y * (p.x - a.x);
                let sign = if cross >= 0.0 { 1.0 } else { -1.0 };
                best = Projection {
                    s: self.cum[i] + t * len2.sqrt(),
                    lateral: sign * dist,
                    distance: dist,
                    point: foot,
                    segment: i,
                };
            }
        }
        best
    }

    pub fn distance_to(&self, p: P2) -> f64 {
        self.project(p).distance
    }

    /// `n` points equally spaced in arc length from start to end (n ≥ 2).
    pub fn resample(&self, n: usize) -> Vec<P2> {
        let n = n.max(2);
        let l = self.length();
        (0..n)
            .map(|k| self.point_at(l * k as f64 / (n - 1) as f64))
            .collect()
    }

    /// The sub-polyline over arc lengths [s0, s1].
    pub fn slice(&self, s0: f64, s1: f64) -> Option<Polyline> {
        let (s0, s1) = (s0.max(0.0), s1.min(self.length()));
        if s1 <= s0 {
            return None;
        }
        let mut pts = vec![self.point_at(s0)];
        pts.extend(
            self.pts
                .iter()
                .zip(&self.cum)
                .filter(|(_, c)| **c > s0 && **c < s1)
                .map(|(p, _)| *p),
        );
        pts.push(self.point_at(s1));
        Polyline::new(pts)
    }

    /// Appends another polyline (e.g. a successor lane), skipping a shared joint point.
    pub fn concat(&self, next: &Polyline) -> Polyline {
        let pts = self.pts.iter().chain(next.pts.iter()).copied();
        Polyline::new(pts).unwrap_or_else(|| self.clone())
    }

    /// Crossings with another polyline as (s on self, s on other), in order along self.
    pub fn intersections(&self, other: &Polyline) -> Vec<(f64, f64)> {
        let mut out = Vec::new();
        for i in 0..self.pts.len() - 1 {
            let (p, r) = (self.pts[i], self.pts[i + 1] - self.pts[i]);
            for j in 0..other.pts.len() - 1 {
                let (q, w) = (other.pts[j], other.pts[j + 1] - other.pts[j]);
                let denom = r.x * w.y - r.y * w.x;
                if denom.abs() < 1e-12 {
                    continue;
                }
                let qp = q - p;
                let t = (qp.x * w.y - qp.y * w.x) / denom;
                let u = (qp.x * r.y - qp.y * r.x) / denom;
                if (0.0..1.0).contains(&t) && (0.0..1.0).contains(&u) {
                    out.push((self.cum[i] + t * r.norm(), other.cum[j] + u * w.norm()));
                }
            }
        }
        out
    }

    /// Offsets every vertex along its (averaged) left normal by `d` metres.
    pub fn offset(&self, d: f64) -> Polyline {
        let n = self.pts.len();
        let pts = (0..n).map(|i| {
            let a = self.pts[i.saturating_sub(1)];
            let b = self.pts[(i + 1).min(n - 1)];
            let t = (b - a).normalize();
            self.pts[i] + V2::new(-t.y, t.x) * d
        });
        Polyline::new(pts).unwrap_or_else(|| self.clone())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn l_shape() -> Polyline {
        Polyline::new([P2::new(0.0, 0.0), P2::new(10.0, 0.0), P2::new(10.0, 10.0)])
            .unwrap_or_else(|| unreachable!())
    }

    #[test]
    fn length_and_arc_length() {
        let pl = l_shape();
        assert!((pl.length() - 20.0).abs() < 1e-12);
        assert!((pl.point_at(15.0) - P2::new(10.0, 5.0)).norm() < 1e-12);
        assert!((pl.heading_at(15.0) - std::f64::consts::FRAC_PI_2).abs() < 1e-12);
        assert!((pl.point_at(-2.0) - P2::new(-2.0, 0.0)).norm() < 1e-12);
        assert!(Polyline::new([P2::new(1.0, 1.0), P2::new(1.0, 1.0)]).is_none());
    }

    #[test]
    fn projection_is_signed() {
        let pl = l_shape();
        let left = pl.project(P2::new(5.0, 2.0));
        assert!((left.s - 5.0).abs() < 1e-12 && (left.lateral - 2.0).abs() < 1e-12);
        let right = pl.project(P2::new(5.0, -3.0));
        assert!((right.lateral + 3.0).abs() < 1e-12);
        // Outside of the turn, right of travel on the second leg.
        let second = pl.project(P2::new(12.0, 6.0));
        assert!((second.s - 16.0).abs() < 1e-12 && (second.lateral + 2.0).abs() < 1e-12);
        assert!((pl.distance_to(P2::new(12.0, 6.0)) - 2.0).abs() < 1e-12);
    }

    #[test]
    fn resample_is_uniform() {
        let pl = l_shape();
        let r = pl.resample(5);
        assert_eq!(r.len(), 5);
        assert!((r[2] - P2::new(10.0, 0.0)).norm() < 1e-12);
        assert!((r[4] - P2::new(10.0, 10.0)).norm() < 1e-12);
        let sl = pl.slice(5.0, 15.0).unwrap_or_else(|| unreachable!());
        assert!((sl.length() - 10.0).abs() < 1e-12);
        let off = Polyline::new([P2::new(0.0, 0.0), P2::new(10.0, 0.0)])
            .unwrap_or_else(|| unreachable!())
            .offset(1.5);
        assert!((off.points()[1] - P2::new(10.0, 1.5)).norm() < 1e-12);
        let cross = Polyline::new([P2::new(5.0, -5.0), P2::new(5.0, 5.0)])
            .unwrap_or_else(|| unreachable!());
        assert_eq!(pl.intersections(&cross), vec![(5.0, 5.0)]);
    }
}
