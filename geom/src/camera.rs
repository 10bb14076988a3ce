//! Pinhole cameras exactly as the planner's TrajPooler uses them:
//! `pixel = K · (T_cam_from_ego · [x y z 1])[0..3] / z`, camera axes x right, y down, z forward,
//! ego axes x forward, y left, z up.

use nalgebra::{Isometry3, Matrix3, Matrix4, Rotation3, Translation3, UnitQuaternion, Vector3};

/// A calibrated camera rigidly mounted on the ego.
#[derive(Debug, Clone, PartialEq)]
pub struct Camera {
    /// Intrinsics (pixels).
    pub k: Matrix3<f64>,
    /// Extrinsics: maps ego-frame points into the camera frame.
    pub t_cam_from_ego: Isometry3<f64>,
    pub width: usize,
    pub height: usize,
}

/// Points closer than this in front of the camera are not projected.
pub const NEAR_PLANE: f64 = 0.05;

impl Camera {
    /// A square-pixel pinhole with horizontal field of view `hfov` (rad), mounted at `mount`
    /// (ego frame), looking along ego heading rotated by `yaw` (left positive) and pitched down
    /// by `pitch`.
    pub fn pinhole(
        width: usize,
        height: usize,
        hfov: f64,
        mount: Vector3<f64>,
        yaw: f64,
        pitch: f64,
    ) -> Self {
        let fx = 0.5 * width as f64 / (0.5 * hfov).tan();
        let k = Matrix3::new(
            fx,
            0.0,
            0.5 * width as f64,
            0.0,
            fx,
            0.5 * height as f64,
            0.0,
            0.0,
            1.0,
        );
        let (sy, cy) = yaw.sin_cos();
        let (sp, cp) = pitch.sin_cos();
        // Camera axes expressed in the ego frame.
        let forward = Vector3::new(cp * cy, cp * sy, -sp);
        let right = Vector3::new(sy, -cy, 0.0);
        let down = Vector3::new(-sp * cy, -sp * sy, -cp);
        let r_ego_from_cam =
            Rotation3::from_matrix_unchecked(Matrix3::from_columns(&[right, down, forward]));
        let ego_from_cam = Isometry3::from_parts(
            Translation3::from(mount),
            UnitQuaternion::from_rotation_matrix(&r_ego_from_cam),
        );
        Self {
            k,
            t_cam_from_ego: ego_from_cam.inverse(),
            width,
            height,
        }
    }

    /// Projects an ego-frame point; `Some((u, v, depth))` when it lies in front of the camera
    /// and inside the image (u ∈ [0, width), v ∈ [0, height)).
    pub fn project(&self, p_ego: Vector3<f64>) -> Option<(f64, f64, f64)> {
        let (u, v, z) = self.project_unclipped(p_ego)?;
        let inside = u >= 0.0 && v >= 0.0 && u < self.width as f64 && v < self.height as f64;
        inside.then_some((u, v, z))
    }

    /// Projection without the image-bounds check (still `None` behind the near plane).
    pub fn project_unclipped(&self, p_ego: Vector3<f64>) -> Option<(f64, f64, f64)> {
        let pc = self.t_cam_from_ego.transform_point(&p_ego.into());
        if pc.z < NEAR_PLANE {
            return None;
        }
        let uvw = self.k * pc.coords;
        Some((uvw.x / uvw.z, uvw.y / uvw.z, pc.z))
    }

    /// Camera centre in the ego frame.
    pub fn origin_ego(&self) -> Vector3<f64> {
        self.t_cam_from_ego.inverse().translation.vector
    }

    /// Unit ray direction (ego frame) through the continuous pixel coordinate (u, v); a ray
    /// point at depth z (camera z) is `origin + dir · z / dir_cam_z`, which `ray_depth_scale` gives.
    pub fn ray_ego(&self, u: f64, v: f64) -> (Vector3<f64>, f64) {
        let k_inv = self.k.try_inverse().unwrap_or_else(Matrix3::identity);
        let d_cam = k_inv * Vector3::new(u, v, 1.0);
        let n = d_cam.norm();
        let d_ego = self.t_cam_from_ego.inverse().rotation * (d_cam / n);
        // Camera-z per unit of ray length, to turn ray distance into depth.
        (d_ego, 1.0 / n)
    }

    /// Intrinsics row-major, as the `cam_k` tensor stores them.
    pub fn k_row_major(&self) -> [f32; 9] {
        let mut out = [0f32; 9];
        for r in 0..3 {
            for c in 0..3 {
                out[r * 3 + c] = self.k[(r, c)] as f32;
            }
        }
        out
    }

    /// Camera-from-ego transform row-major 4×4, as the `cam_t` tensor stores it.
    pub fn t_row_major(&self) -> [f32; 16] {
        let m: Matrix4<f64> = self.t_cam_from_ego.to_homogeneous();
        let mut out = [0f32; 16];
        for r in 0..4 {
            for c in 0..4 {
                out[r * 4 + c] = m[(r, c)] as f32;
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::FRAC_PI_2;

    #[test]
    fn known_point_lands_on_expected_pixel() {
        // 90° hfov, 96×48: fx = 48, principal point (48, 24); mounted 1.5 m up at the origin.
        let cam = Camera::pinhole(96, 48, FRAC_PI_2, Vector3::new(0.0, 0.0, 1.5), 0.0, 0.0);
        assert!((cam.k[(0, 0)] - 48.0).abs() < 1e-12);
        // 10 m ahead at camera height: image centre.
        let (u, v, z) = cam
            .project(Vector3::new(10.0, 0.0, 1.5))
            .unwrap_or_default();
        assert!((u - 48.0).abs() < 1e-9 && (v - 24.0).abs() < 1e-9 && (z - 10.0).abs() < 1e-9);
        // 2 m to the left, 1 m below the camera, 10 m ahead: u = 48 - 48·0.2, v = 24 + 48·0.1.
        let (u, v, _) = cam
            .project(Vector3::new(10.0, 2.0, 0.5))
            .unwrap_or_default();
        assert!((u - 38.4).abs() < 1e-9 && (v - 28.8).abs() < 1e-9);
        // Behind the camera: nothing.
        assert!(cam.project(Vector3::new(-5.0, 0.0, 1.5)).is_none());
        // Same via the row-major tensors.
        let k = cam.k_row_major();
        let t = cam.t_row_major();
        let p = [10.0f32, 2.0, 0.5, 1.0];
        let pc: Vec<f32> = (0..3)
            .map(|r| (0..4).map(|c| t[r * 4 + c] * p[c]).sum())
            .collect();
        let uvw: Vec<f32> = (0..3)
            .map(|r| (0..3).map(|c| k[r * 3 + c] * pc[c]).sum())
            .collect();
        assert!((uvw[0] / uvw[2] - 38.4).abs() < 1e-4 && (uvw[1] / uvw[2] - 28.8).abs() < 1e-4);
    }

    #[test]
    fn yawed_camera_and_rays() {
        // A camera yawed 90° left sees a point on the ego's left at its image centre.
        let cam = Camera::pinhole(
            64,
            32,
            FRAC_PI_2,
            Vector3::new(1.0, 0.0, 1.5),
            FRAC_PI_2,
            0.0,
        );
        let (u, v, z) = cam.project(Vector3::new(1.0, 7.0, 1.5)).unwrap_or_default();
        assert!((u - 32.0).abs() < 1e-9 && (v - 16.0).abs() < 1e-9 && (z - 7.0).abs() < 1e-9);
        // The ray through the pixel of a point passes through it.
        let p = Vector3::new(3.0, 6.0, 0.0);
        let (u, v, depth) = cam.project(p).unwrap_or_default();
        let (dir, z_per_len) = cam.ray_ego(u, v);
        let hit = cam.origin_ego() + dir * (depth / z_per_len);
        assert!((hit - p).norm() < 1e-9);
    }
}
