//! Oriented boxes (vehicles) and their separating-axis overlap test.

use crate::{P2, Se2, V2};

/// A rectangle of `length` × `width` centred at `center`, its length axis along `yaw`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OrientedBox {
    pub center: P2,
    pub yaw: f64,
    pub length: f64,
    pub width: f64,
}

impl OrientedBox {
    pub fn new(center: P2, yaw: f64, length: f64, width: f64) -> Self {
        Self {
            center,
            yaw,
            length,
            width,
        }
    }

    /// A box whose reference point sits `offset` metres ahead of its centre along the heading
    /// (e.g. the evaluation ego box, shifted 0.5 m forward of the rear-axle trajectory point).
    pub fn from_pose(pose: &Se2, length: f64, width: f64, offset: f64) -> Self {
        let c = pose.to_world(P2::new(offset, 0.0));
        Self::new(c, pose.yaw, length, width)
    }

    fn axes(&self) -> (V2, V2) {
        let (s, c) = self.yaw.sin_cos();
        (V2::new(c, s), V2::new(-s, c))
    }

    /// Corners counter-clockwise starting front-left.
    pub fn corners(&self) -> [P2; 4] {
        let (ax, ay) = self.axes();
        let hl = ax * (0.5 * self.length);
        let hw = ay * (0.5 * self.width);
        let c = self.center;
        [c + hl + hw, c - hl + hw, c - hl - hw, c + hl - hw]
    }

    /// Half-extent of the box projected on unit axis `a`.
    fn radius_on(&self, a: &V2) -> f64 {
        let (ax, ay) = self.axes();
        0.5 * self.length * ax.dot(a).abs() + 0.5 * self.width * ay.dot(a).abs()
    }

    /// Separating-axis test: two rectangles overlap iff no edge normal of either separates them.
    /// Touching boxes count as overlapping.
    pub fn overlaps(&self, other: &OrientedBox) -> bool {
        let d = other.center - self.center;
        let (a0, a1) = self.axes();
        let (b0, b1) = other.axes();
        [a0, a1, b0, b1]
            .iter()
            .all(|a| d.dot(a).abs() <= self.radius_on(a) + other.radius_on(a))
    }

    pub fn contains(&self, p: P2) -> bool {
        let (ax, ay) = self.axes();
        let d = p - self.center;
        d.dot(&ax).abs() <= 0.5 * self.length && d.dot(&ay).abs() <= 0.5 * self.width
    }

    /// Whether the segment `a`–`b` touches the box (Liang–Barsky clipping in the box frame).
    pub fn intersects_segment(&self, a: P2, b: P2) -> bool {
        let (ax, ay) = self.axes();
        let (pa, pb) = (a - self.center, b - self.center);
        let start = [pa.dot(&ax), pa.dot(&ay)];
        let delta = [pb.dot(&ax) - start[0], pb.dot(&ay) - start[1]];
        let half = [0.5 * self.length, 0.5 * self.width];
        let (mut t0, mut t1) = (0.0_f64, 1.0_f64);
        for i in 0..2 {
            if delta[i].abs() < 1e-12 {
                if start[i].abs() > half[i] {
                    return false;
                }
                continue;
            }
            let (mut lo, mut hi) = (
                (-half[i] - start[i]) / delta[i],
                (half[i] - start[i]) / delta[i],
            );
            if lo > hi {
                std::mem::swap(&mut lo, &mut hi);
            }
            t0 = t0.max(lo);
            t1 = t1.min(hi);
            if t0 > t1 {
                return false;
            }
        }
        true
    }

    /// Euclidean distance from `p` to the box (0 inside).
    pub fn distance_to_point(&self, p: P2) -> f64 {
        let (ax, ay) = self.axes();
        let d = p - self.center;
        let dx = (d.dot(&ax).abs() - 0.5 * self.length).max(0.0);
        let dy = (d.dot(&ay).abs() - 0.5 * self.width).max(0.0);
        dx.hypot(dy)
    }

    /// Distance between two boxes (0 when they overlap): for disjoint convex polygons the
    /// minimum is attained at a vertex of one of them.
    pub fn distance_to_box(&self, other: &OrientedBox) -> f64 {
        if self.overlaps(other) {
            return 0.0;
        }
        let a = self
            .corners()
            .iter()
            .map(|c| other.distance_to_point(*c))
            .fold(f64::MAX, f64::min);
        let b = other
            .corners()
            .iter()
            .map(|c| self.distance_to_point(*c))
            .fold(f64::MAX, f64::min);
        a.min(b)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::FRAC_PI_4;

    #[test]
    fn segments_touch_the_box_where_they_cross_it() {
        let a = OrientedBox::new(P2::new(0.0, 0.0), FRAC_PI_4, 4.0, 2.0);
        // Through the centre, across, and one wholly inside.
        assert!(a.intersects_segment(P2::new(-5.0, 0.0), P2::new(5.0, 0.0)));
        assert!(a.intersects_segment(P2::new(0.1, 0.1), P2::new(0.2, 0.3)));
        // Beside the box's long axis but outside its width, and one that stops short of it.
        let off = P2::origin() + V2::new(-(FRAC_PI_4.sin()), FRAC_PI_4.cos()) * 1.2;
        let along = V2::new(FRAC_PI_4.cos(), FRAC_PI_4.sin());
        assert!(!a.intersects_segment(off - along * 3.0, off + along * 3.0));
        assert!(!a.intersects_segment(P2::new(5.0, 0.0), P2::new(3.0, -3.0)));
        // Degenerate: a point on the edge touches.
        let edge = P2::origin() + along * 2.0;
        assert!(a.intersects_segment(edge, edge));
    }

    #[test]
    fn sat_detects_overlap_and_separation() {
        let a = OrientedBox::new(P2::new(0.0, 0.0), 0.0, 4.0, 2.0);
        assert!(a.overlaps(&OrientedBox::new(P2::new(3.5, 0.0), 0.0, 4.0, 2.0)));
        assert!(!a.overlaps(&OrientedBox::new(P2::new(4.5, 0.0), 0.0, 4.0, 2.0)));
        // A box rotated 45° whose corner pokes into `a` along x.
        let diag = 0.5 * 2f64.sqrt();
        assert!(a.overlaps(&OrientedBox::new(
            P2::new(2.0 + diag - 0.05, 0.0),
            FRAC_PI_4,
            1.0,
            1.0
        )));
        assert!(!a.overlaps(&OrientedBox::new(
            P2::new(2.0 + diag + 0.05, 0.0),
            FRAC_PI_4,
            1.0,
            1.0
        )));
        // Axis-aligned bounding boxes overlap here but the rotated boxes do not: only the
        // rotated box's own axes separate them.
        let r = OrientedBox::new(P2::new(2.9, 1.9), FRAC_PI_4, 2.0, 0.4);
        assert!(!a.overlaps(&r));
    }

    #[test]
    fn corners_and_containment() {
        let b = OrientedBox::new(P2::new(1.0, 1.0), std::f64::consts::FRAC_PI_2, 4.0, 2.0);
        let c = b.corners();
        assert!((c[0] - P2::new(0.0, 3.0)).norm() < 1e-12);
        assert!(b.contains(P2::new(1.0, 2.9)));
        assert!(!b.contains(P2::new(2.1, 1.0)));
    }

    #[test]
    fn distances() {
        let a = OrientedBox::new(P2::new(0.0, 0.0), 0.0, 4.0, 2.0);
        assert_eq!(a.distance_to_point(P2::new(1.0, 0.5)), 0.0);
        assert!((a.distance_to_point(P2::new(5.0, 0.0)) - 3.0).abs() < 1e-12);
        assert!((a.distance_to_point(P2::new(5.0, 5.0)) - 5.0).abs() < 1e-12);
        let b = OrientedBox::new(P2::new(10.0, 0.0), 0.0, 4.0, 2.0);
        assert!((a.distance_to_box(&b) - 6.0).abs() < 1e-12);
        let shifted = OrientedBox::from_pose(&Se2::new(0.0, 0.0, 0.0), 4.0, 2.0, 0.5);
        assert!((shifted.center.x - 0.5).abs() < 1e-12);
    }
}
