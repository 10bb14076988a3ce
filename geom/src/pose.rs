//! SE(2) poses: the one place where world ↔ ego transforms are written.

use nalgebra::{Isometry2, Vector2};

use crate::{P2, V2, wrap_angle};

/// A planar rigid pose (position + heading), e.g. the ego pose in the world frame.
///
/// `to_local` maps world coordinates into this pose's frame (x forward, y left);
/// `to_world` is its inverse.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Se2 {
    pub x: f64,
    pub y: f64,
    pub yaw: f64,
}

impl Se2 {
    pub fn new(x: f64, y: f64, yaw: f64) -> Self {
        Self { x, y, yaw }
    }

    pub fn position(&self) -> P2 {
        P2::new(self.x, self.y)
    }

    /// Unit vector along the heading.
    pub fn forward(&self) -> V2 {
        V2::new(self.yaw.cos(), self.yaw.sin())
    }

    pub fn isometry(&self) -> Isometry2<f64> {
        Isometry2::new(Vector2::new(self.x, self.y), self.yaw)
    }

    /// World point → this frame.
    pub fn to_local(&self, p: P2) -> P2 {
        let d = p - self.position();
        let (s, c) = self.yaw.sin_cos();
        P2::new(c * d.x + s * d.y, -s * d.x + c * d.y)
    }

    /// This frame → world point.
    pub fn to_world(&self, p: P2) -> P2 {
        let (s, c) = self.yaw.sin_cos();
        P2::new(self.x + c * p.x - s * p.y, self.y + s * p.x + c * p.y)
    }

    /// World heading → heading relative to this pose.
    pub fn yaw_to_local(&self, yaw: f64) -> f64 {
        wrap_angle(yaw - self.yaw)
    }

    /// World vector (e.g. a velocity) → this frame (rotation only).
    pub fn vec_to_local(&self, v: V2) -> V2 {
        let (s, c) = self.yaw.sin_cos();
        V2::new(c * v.x + s * v.y, -s * v.x + c * v.y)
    }

    /// Vector in this frame → world (rotation only).
    pub fn vec_to_world(&self, v: V2) -> V2 {
        let (s, c) = self.yaw.sin_cos();
        V2::new(c * v.x - s * v.y, s * v.x + c * v.y)
    }

    /// `self ∘ other`: `other` given in this frame, result in the world frame.
    pub fn compose(&self, other: &Se2) -> Se2 {
        let p = self.to_world(other.position());
        Se2::new(p.x, p.y, wrap_angle(self.yaw + other.yaw))
    }

    /// The pose of `other` (world) expressed in this frame.
    pub fn relative(&self, other: &Se2) -> Se2 {
        let p = self.to_local(other.position());
        Se2::new(p.x, p.y, self.yaw_to_local(other.yaw))
    }

    pub fn inverse(&self) -> Se2 {
        let p = self.to_local(P2::origin());
        Se2::new(p.x, p.y, wrap_angle(-self.yaw))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn local_world_round_trip() {
        let pose = Se2::new(10.0, -3.0, 0.8);
        let p = P2::new(4.0, 7.5);
        let back = pose.to_world(pose.to_local(p));
        assert!((back - p).norm() < 1e-12);
        // A point 2 m ahead of a pose facing +y lies at (x, y + 2).
        let up = Se2::new(1.0, 1.0, std::f64::consts::FRAC_PI_2);
        let ahead = up.to_world(P2::new(2.0, 0.0));
        assert!((ahead - P2::new(1.0, 3.0)).norm() < 1e-12);
        assert!((up.to_local(P2::new(0.0, 1.0)) - P2::new(0.0, 1.0)).norm() < 1e-12);
        // Vectors rotate only: forward of a pose facing +y is +y in the world.
        let v = V2::new(3.0, -1.0);
        assert!((pose.vec_to_world(pose.vec_to_local(v)) - v).norm() < 1e-12);
        assert!((up.vec_to_world(V2::new(1.0, 0.0)) - V2::new(0.0, 1.0)).norm() < 1e-12);
    }

    #[test]
    fn matches_nalgebra_isometry() {
        let pose = Se2::new(-2.0, 5.0, -2.3);
        let p = P2::new(0.3, -1.2);
        let via_iso = pose.isometry() * p;
        assert!((via_iso - pose.to_world(p)).norm() < 1e-12);
    }

    #[test]
    fn compose_inverse_and_relative() {
        let a = Se2::new(1.0, 2.0, 0.5);
        let b = Se2::new(-4.0, 0.5, -1.0);
        let rel = a.relative(&b);
        let back = a.compose(&rel);
        assert!((back.x - b.x).abs() < 1e-12 && (back.y - b.y).abs() < 1e-12);
        assert!(wrap_angle(back.yaw - b.yaw).abs() < 1e-12);
        let id = a.compose(&a.inverse());
        assert!(id.x.abs() < 1e-12 && id.y.abs() < 1e-12 && id.yaw.abs() < 1e-12);
    }
}
