//! Planar geometry in the ego frame for the rewards: oriented boxes, polylines and the distance
//! field `D_safe` of the safety reward (paper §"Safety Reward").
//!
//! Kept in this crate because the rewards need exact point-to-box and box-to-segment tests with
//! time-indexed agent forecasts, which the shared geometry crate does not promise.

/// A point or vector in the ego frame (x forward, y left, metres).
pub type Point = [f32; 2];

fn sub(a: Point, b: Point) -> Point {
    [a[0] - b[0], a[1] - b[1]]
}

fn dot(a: Point, b: Point) -> f32 {
    a[0] * b[0] + a[1] * b[1]
}

fn cross(a: Point, b: Point) -> f32 {
    a[0] * b[1] - a[1] * b[0]
}

/// Euclidean norm of a vector.
pub fn norm(a: Point) -> f32 {
    dot(a, a).sqrt()
}

/// Distance from `p` to the segment `a`–`b`.
pub fn point_segment_distance(p: Point, a: Point, b: Point) -> f32 {
    let ab = sub(b, a);
    let len2 = dot(ab, ab);
    let t = if len2 > 0.0 {
        (dot(sub(p, a), ab) / len2).clamp(0.0, 1.0)
    } else {
        0.0
    };
    norm(sub(p, [a[0] + t * ab[0], a[1] + t * ab[1]]))
}

/// Distance from `p` to a polyline (infinite for an empty one, point distance for one vertex).
pub fn point_polyline_distance(p: Point, line: &[Point]) -> f32 {
    match line {
        [] => f32::INFINITY,
        [a] => norm(sub(p, *a)),
        _ => line
            .windows(2)
            .map(|w| point_segment_distance(p, w[0], w[1]))
            .fold(f32::INFINITY, f32::min),
    }
}

/// Whether the closed segments `a`–`b` and `c`–`d` intersect (touching counts).
pub fn segments_intersect(a: Point, b: Point, c: Point, d: Point) -> bool {
    let d1 = cross(sub(b, a), sub(c, a));
    let d2 = cross(sub(b, a), sub(d, a));
    let d3 = cross(sub(d, c), sub(a, c));
    let d4 = cross(sub(d, c), sub(b, c));
    if ((d1 > 0.0 && d2 < 0.0) || (d1 < 0.0 && d2 > 0.0))
        && ((d3 > 0.0 && d4 < 0.0) || (d3 < 0.0 && d4 > 0.0))
    {
        return true;
    }
    let on = |p: Point, q: Point, r: Point| point_segment_distance(r, p, q) <= 1e-6;
    on(a, b, c) || on(a, b, d) || on(c, d, a) || on(c, d, b)
}

/// An oriented rectangle: centre, heading and full length/width.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OrientedBox {
    pub center: Point,
    pub yaw: f32,
    pub length: f32,
    pub width: f32,
}

impl OrientedBox {
    /// Unit heading and left vectors.
    fn axes(&self) -> (Point, Point) {
        let (s, c) = self.yaw.sin_cos();
        ([c, s], [-s, c])
    }

    /// Corners counter-clockwise starting front-left.
    pub fn corners(&self) -> [Point; 4] {
        let (f, l) = self.axes();
        let (hl, hw) = (0.5 * self.length, 0.5 * self.width);
        let at = |a: f32, b: f32| {
            [
                self.center[0] + a * f[0] + b * l[0],
                self.center[1] + a * f[1] + b * l[1],
            ]
        };
        [at(hl, hw), at(-hl, hw), at(-hl, -hw), at(hl, -hw)]
    }

    /// Distance from `p` to the box (0 inside).
    pub fn distance_to_point(&self, p: Point) -> f32 {
        let (f, l) = self.axes();
        let d = sub(p, self.center);
        let dx = (dot(d, f).abs() - 0.5 * self.length).max(0.0);
        let dy = (dot(d, l).abs() - 0.5 * self.width).max(0.0);
        (dx * dx + dy * dy).sqrt()
    }

    /// Separating-axis overlap test of two boxes (touching counts as overlap).
    pub fn intersects(&self, other: &OrientedBox) -> bool {
        let (a_corners, b_corners) = (self.corners(), other.corners());
        let (af, al) = self.axes();
        let (bf, bl) = other.axes();
        [af, al, bf, bl].iter().all(|axis| {
            let project = |cs: &[Point; 4]| {
                cs.iter()
                    .fold((f32::INFINITY, f32::NEG_INFINITY), |(lo, hi), c| {
                        let v = dot(*c, *axis);
                        (lo.min(v), hi.max(v))
                    })
            };
            let (a_lo, a_hi) = project(&a_corners);
            let (b_lo, b_hi) = project(&b_corners);
            a_lo <= b_hi && b_lo <= a_hi
        })
    }

    /// Whether any edge of the box crosses or touches the polyline.
    pub fn crosses_polyline(&self, line: &[Point]) -> bool {
        let cs = self.corners();
        line.windows(2)
            .any(|w| (0..4).any(|i| segments_intersect(cs[i], cs[(i + 1) % 4], w[0], w[1])))
            || line.iter().any(|p| self.distance_to_point(*p) == 0.0)
    }
}

/// Another road user in the ego frame: its detection, and the world's own forecast of it
/// when the scene carries one (`agent_future`), else a constant-velocity extrapolation.
#[derive(Debug, Clone, PartialEq)]
pub struct Agent {
    pub pose: OrientedBox,
    pub velocity: Point,
    pub future: Option<Forecast>,
}

/// Boxes of one agent at 0, `dt`, 2·`dt`, … (`None` while it is not in the world).
#[derive(Debug, Clone, PartialEq)]
pub struct Forecast {
    pub dt: f32,
    pub boxes: Vec<Option<OrientedBox>>,
}

impl Forecast {
    /// The box `t` seconds ahead: linear between samples (the nearer sample's heading; across
    /// an appearance or a disappearance, the nearer sample decides), and past the last sample
    /// extrapolated with the last two samples' velocity.
    pub fn at(&self, t: f32) -> Option<OrientedBox> {
        let last = self.boxes.len().checked_sub(1)?;
        let s = (t / self.dt.max(1e-6)).max(0.0);
        if s >= last as f32 {
            let b = self.boxes[last]?;
            let over = s - last as f32;
            let prev = last.checked_sub(1).and_then(|k| self.boxes[k]);
            return Some(match prev {
                Some(a) => OrientedBox {
                    center: [
                        b.center[0] + (b.center[0] - a.center[0]) * over,
                        b.center[1] + (b.center[1] - a.center[1]) * over,
                    ],
                    ..b
                },
                None => b,
            });
        }
        let k0 = s.floor() as usize;
        let frac = s - k0 as f32;
        match (self.boxes[k0], self.boxes[k0 + 1]) {
            (Some(a), Some(b)) => {
                let lerp = |i: usize| a.center[i] + (b.center[i] - a.center[i]) * frac;
                Some(OrientedBox {
                    center: [lerp(0), lerp(1)],
                    yaw: if frac < 0.5 { a.yaw } else { b.yaw },
                    ..a
                })
            }
            (Some(a), None) => (frac < 0.5).then_some(a),
            (None, Some(b)) => (frac >= 0.5).then_some(b),
            (None, None) => None,
        }
    }
}

impl Agent {
    /// An agent forecast at constant velocity.
    pub fn constant_velocity(pose: OrientedBox, velocity: Point) -> Self {
        Agent {
            pose,
            velocity,
            future: None,
        }
    }

    /// The agent's box `t` seconds ahead (`None`: the forecast says it is not there then).
    pub fn at(&self, t: f32) -> Option<OrientedBox> {
        match &self.future {
            Some(f) => f.at(t),
            None => Some(self.at_constant_velocity(t)),
        }
    }

    /// The box `t` seconds ahead under constant velocity.
    pub fn at_constant_velocity(&self, t: f32) -> OrientedBox {
        OrientedBox {
            center: [
                self.pose.center[0] + self.velocity[0] * t,
                self.pose.center[1] + self.velocity[1] * t,
            ],
            ..self.pose
        }
    }
}

/// The safety map `D_safe(x)`: distance from a waypoint to the nearest obstacle (agent box at the
/// waypoint's time, or road edge). Evaluated exactly rather than on a raster so that the
/// indicator `D_safe < d_thresh` has no grid error.
#[derive(Debug, Clone, Copy)]
pub struct DistanceField<'a> {
    pub agents: &'a [Agent],
    pub edges: &'a [Vec<Point>],
    /// Move agents with their velocity to the waypoint time; false freezes them at t = 0.
    pub predict_agents: bool,
}

impl DistanceField<'_> {
    /// `D_safe(p)` at time `t` seconds ahead (infinite when there are no obstacles).
    pub fn distance(&self, p: Point, t: f32) -> f32 {
        let t = if self.predict_agents { t } else { 0.0 };
        let agents = self
            .agents
            .iter()
            .filter_map(|a| a.at(t))
            .map(|b| b.distance_to_point(p))
            .fold(f32::INFINITY, f32::min);
        let edges = self
            .edges
            .iter()
            .map(|e| point_polyline_distance(p, e))
            .fold(f32::INFINITY, f32::min);
        agents.min(edges)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn box_point_distance_and_overlap() {
        let b = OrientedBox {
            center: [10.0, 0.0],
            yaw: 0.0,
            length: 4.0,
            width: 2.0,
        };
        assert_eq!(b.distance_to_point([10.0, 0.5]), 0.0);
        assert!((b.distance_to_point([15.0, 0.0]) - 3.0).abs() < 1e-6);
        assert!((b.distance_to_point([15.0, 5.0]) - 5.0).abs() < 1e-6);
        let rotated = OrientedBox {
            yaw: std::f32::consts::FRAC_PI_2,
            ..b
        };
        assert!((rotated.distance_to_point([10.0, 4.0]) - 2.0).abs() < 1e-5);
        let other = OrientedBox {
            center: [13.5, 0.0],
            ..b
        };
        assert!(b.intersects(&other));
        let far = OrientedBox {
            center: [14.5, 0.0],
            ..b
        };
        assert!(!b.intersects(&far));
    }

    #[test]
    fn polylines() {
        let line = vec![[0.0, 2.0], [10.0, 2.0]];
        assert!((point_polyline_distance([5.0, 0.0], &line) - 2.0).abs() < 1e-6);
        assert!((point_polyline_distance([13.0, 6.0], &line) - 5.0).abs() < 1e-6);
        assert!(segments_intersect(
            [0.0, 0.0],
            [2.0, 2.0],
            [0.0, 2.0],
            [2.0, 0.0]
        ));
        assert!(!segments_intersect(
            [0.0, 0.0],
            [1.0, 0.0],
            [0.0, 1.0],
            [1.0, 1.0]
        ));
        let b = OrientedBox {
            center: [5.0, 1.5],
            yaw: 0.0,
            length: 4.0,
            width: 2.0,
        };
        assert!(b.crosses_polyline(&line));
        let clear = OrientedBox {
            center: [5.0, 0.0],
            ..b
        };
        assert!(!clear.crosses_polyline(&line));
    }

    #[test]
    fn distance_field_moves_agents() {
        let agents = [Agent {
            pose: OrientedBox {
                center: [10.0, 0.0],
                yaw: 0.0,
                length: 4.0,
                width: 2.0,
            },
            velocity: [2.0, 0.0],
            future: None,
        }];
        let edges = vec![vec![[-50.0, 5.0], [50.0, 5.0]]];
        let field = DistanceField {
            agents: &agents,
            edges: &edges,
            predict_agents: true,
        };
        // At t = 1 s the box spans x ∈ [10, 14]: the point (16, 0) is 2 m from it.
        assert!((field.distance([16.0, 0.0], 1.0) - 2.0).abs() < 1e-6);
        // The road edge is nearer than the agent for a point far behind it.
        assert!((field.distance([-20.0, 1.0], 0.0) - 4.0).abs() < 1e-6);
        let frozen = DistanceField {
            predict_agents: false,
            ..field
        };
        assert!((frozen.distance([16.0, 0.0], 1.0) - 4.0).abs() < 1e-6);
    }

    /// The world's forecast is followed sample by sample, interpolated between samples,
    /// extrapolated past its end, and absent where the agent is not in the world.
    #[test]
    fn forecast_boxes_in_time() {
        let b = |x: f32, y: f32| OrientedBox {
            center: [x, y],
            yaw: 0.0,
            length: 4.0,
            width: 2.0,
        };
        // Now at x = 10, then turning away: (12, 1), (13, 3); then gone.
        let f = Forecast {
            dt: 0.5,
            boxes: vec![
                Some(b(10.0, 0.0)),
                Some(b(12.0, 1.0)),
                Some(b(13.0, 3.0)),
                None,
            ],
        };
        let agent = Agent {
            pose: b(10.0, 0.0),
            velocity: [4.0, 0.0],
            future: Some(f.clone()),
        };
        assert_eq!(agent.at(0.0).map(|a| a.center), Some([10.0, 0.0]));
        assert_eq!(agent.at(0.5).map(|a| a.center), Some([12.0, 1.0]));
        assert_eq!(agent.at(0.75).map(|a| a.center), Some([12.5, 2.0]));
        assert_eq!(agent.at(1.4), None, "nearer to the sample where it is gone");
        assert_eq!(agent.at(1.6), None);
        // Constant velocity would have it straight ahead.
        assert_eq!(agent.at_constant_velocity(1.0).center, [14.0, 0.0]);
        // Past the last sample: the last two samples' velocity.
        let open = Forecast {
            boxes: f.boxes[..3].to_vec(),
            ..f
        };
        let c = open.at(1.5).map(|a| a.center);
        assert_eq!(c, Some([14.0, 5.0]));
        // An agent that only appears later is not there now.
        let late = Forecast {
            dt: 0.5,
            boxes: vec![None, Some(b(30.0, 0.0))],
        };
        assert_eq!(late.at(0.0), None);
        assert_eq!(late.at(0.5).map(|a| a.center), Some([30.0, 0.0]));
        assert_eq!(
            Forecast {
                dt: 0.5,
                boxes: vec![]
            }
            .at(0.0),
            None
        );
        // The distance field sees only the boxes that are there.
        let field = DistanceField {
            agents: std::slice::from_ref(&agent),
            edges: &[],
            predict_agents: true,
        };
        assert!(field.distance([14.0, 0.0], 1.0).is_finite());
        assert_eq!(field.distance([14.0, 0.0], 1.5), f32::INFINITY);
    }
}
