//! The route near the ego: its centreline from a little behind to a few seconds ahead, in the
//! ego frame, resampled to the map polylines' P points. The command and the one target point
//! 30 m along the route ([`super::command`]) say where the route goes, not how it gets there:
//! at a slow junction turn (≈ 10 m in the 3 s horizon) that point is already past the corner,
//! and the map lanes carry no route flag, so the model could not tell which of the lanes it
//! sees is the one to follow.

use diver_geom::Se2;

use crate::world::World;

/// Route kept behind the ego's foot point (m): enough to place the ego on it.
pub const ROUTE_BEHIND: f64 = 5.0;
/// Route kept ahead (m): the 3 s horizon at up to 15 m/s.
pub const ROUTE_AHEAD: f64 = 45.0;

/// `[P, 3]` x, y, valid (ego frame) of the route around `s`, the ego's arc length on it
/// ([`World::route_s`]); all zeros (valid 0) when the window of route around the ego is shorter
/// than 0.5 m (nothing to follow).
pub fn route_tokens(world: &World, s: f64, p: usize) -> Vec<f32> {
    route_window(&world.route.path, &world.ego.pose, s, p)
}

fn route_window(path: &diver_geom::Polyline, pose: &Se2, s: f64, p: usize) -> Vec<f32> {
    let mut out = vec![0.0f32; p * 3];
    let Some(window) = path.slice(s - ROUTE_BEHIND, s + ROUTE_AHEAD) else {
        return out;
    };
    if window.length() < 0.5 {
        return out;
    }
    for (k, q) in window.resample(p).iter().enumerate() {
        let l = pose.to_local(*q);
        out[k * 3..k * 3 + 3].copy_from_slice(&[l.x as f32, l.y as f32, 1.0]);
    }
    out
}

#[cfg(test)]
mod tests {
    use diver_geom::{P2, Polyline, Se2};

    use super::*;

    #[test]
    fn the_route_window_is_in_the_ego_frame_from_behind_to_ahead() {
        // A route east then north (a left turn 20 m ahead), the ego on it at x = 10 facing east.
        let path = Polyline::new(vec![
            P2::new(0.0, 0.0),
            P2::new(30.0, 0.0),
            P2::new(30.0, 60.0),
        ])
        .unwrap();
        let pose = Se2::new(10.0, 0.0, 0.0);
        let r = route_window(&path, &pose, path.project(pose.position()).s, 11);
        // First point 5 m behind, last 45 m along the route: 20 m east, then 25 m north.
        assert!((r[0] + 5.0).abs() < 1e-4 && r[1].abs() < 1e-4 && r[2] == 1.0);
        let last = &r[30..33];
        assert!((last[0] - 20.0).abs() < 1e-3, "{last:?}");
        assert!((last[1] - 25.0).abs() < 1e-3, "{last:?}");
        // Evenly spaced: 50 m over 10 gaps.
        let d = (r[3] - r[0]).hypot(r[4] - r[1]);
        assert!((d - 5.0).abs() < 1e-3, "{d}");
    }

    #[test]
    fn the_route_window_in_a_rotated_ego_frame() {
        let path = Polyline::new(vec![P2::new(0.0, 0.0), P2::new(0.0, 100.0)]).unwrap();
        let pose = Se2::new(0.0, 50.0, std::f64::consts::FRAC_PI_2);
        let r = route_window(&path, &pose, path.project(pose.position()).s, 6);
        for k in 0..6 {
            assert!(
                r[k * 3 + 1].abs() < 1e-4,
                "the route is straight ahead: {r:?}"
            );
            assert!((r[k * 3] - (-5.0 + 10.0 * k as f32)).abs() < 1e-3, "{r:?}");
        }
    }

    #[test]
    fn a_route_at_its_end_has_no_valid_point() {
        let path = Polyline::new(vec![P2::new(0.0, 0.0), P2::new(10.0, 0.0)]).unwrap();
        // Past the end by far: the window [s − 5, s + 45] clamps to [5, 10], still valid.
        let r = route_window(&path, &Se2::new(10.0, 0.0, 0.0), 10.0, 4);
        assert_eq!(r[2], 1.0);
        // A degenerate one-point window is left invalid.
        let short = Polyline::new(vec![P2::new(0.0, 0.0), P2::new(0.2, 0.0)]).unwrap();
        let r = route_window(&short, &Se2::new(0.2, 0.0, 0.0), 0.2, 4);
        assert!(r.iter().all(|v| *v == 0.0), "{r:?}");
    }
}
