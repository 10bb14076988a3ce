//! Shared geometry: poses, boxes, polylines, collision, distance fields, camera models, metrics.
//!
//! Conventions used everywhere in `diver`: world and ego frames are right-handed with x forward,
//! y left, metres and radians; the ego frame sits at the current ego pose. Geometry is `f64`;
//! tensors on the bus are `f32` and are converted at the edge.

pub mod camera;
pub mod contact;
pub mod metrics;
pub mod obb;
pub mod polygon;
pub mod polyline;
pub mod pose;

pub use camera::Camera;
pub use nalgebra;
pub use obb::OrientedBox;
pub use polygon::point_in_polygon;
pub use polyline::{Polyline, Projection};
pub use pose::Se2;

/// A 2-D point in metres.
pub type P2 = nalgebra::Point2<f64>;
/// A 2-D vector in metres.
pub type V2 = nalgebra::Vector2<f64>;

/// Wraps an angle to (-π, π].
pub fn wrap_angle(a: f64) -> f64 {
    let two_pi = std::f64::consts::TAU;
    let mut r = a.rem_euclid(two_pi);
    if r > std::f64::consts::PI {
        r -= two_pi;
    }
    r
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wrap_angle_stays_in_range() {
        for k in -20..20 {
            let a = k as f64 * 0.7;
            let w = wrap_angle(a);
            assert!(w > -std::f64::consts::PI - 1e-12 && w <= std::f64::consts::PI + 1e-12);
            assert!(
                ((a - w) / std::f64::consts::TAU).fract().abs() < 1e-9
                    || ((a - w) / std::f64::consts::TAU).fract().abs() > 1.0 - 1e-9
            );
        }
        assert!((wrap_angle(3.0 * std::f64::consts::PI) - std::f64::consts::PI).abs() < 1e-12);
    }
}
