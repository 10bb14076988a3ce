//! Post-processing selection of one mode (SparseDrive / DiffusionDrive style, PADG §"Reference
//! GTs-Guided Multi-Mode Trajectories"): each mode is scored by the model's score, a collision
//! check against the agents' constant-velocity predicted boxes, drivable-area / lane compliance,
//! and comfort; the best total wins. The components are published per mode (`selection`).

use diver_geom::{OrientedBox, P2, Polyline};
use diver_padg::SceneInputs;
use serde::{Deserialize, Serialize};

/// Weights of the selection terms. Collision outweighs all others together (each other term
/// lies in [0, 1]), so a colliding mode is never chosen while a free one exists. Compliance
/// outweighs the model's softmax score: with equal weights the IL planner's confident mode kept
/// driving straight where the road curved (it chose a less compliant mode than its best in 38 %
/// of its val steps, and 66 % of its val episodes ended off the road). Chosen on `val` (350
/// episodes, issue #12): compliance 1 / 2 / 3 / 4 gave the IL checkpoint driving score
/// 0.449 / 0.509 / 0.510 / 0.518 and the DIVER checkpoint 0.564 / 0.563 / 0.576 / 0.578.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SelectionWeights {
    pub model: f32,
    pub collision: f32,
    pub compliance: f32,
    pub comfort: f32,
}

impl Default for SelectionWeights {
    fn default() -> Self {
        Self {
            model: 1.0,
            collision: 10.0,
            compliance: 4.0,
            comfort: 0.5,
        }
    }
}

/// Thresholds of the geometric checks.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SelectionLimits {
    /// Ego box centre sits this far ahead of the trajectory point (SparseDrive: 0.5 m).
    pub ego_box_offset: f32,
    /// A waypoint is "in lane" within this distance of a lane centreline (m).
    pub lane_half_width: f32,
    /// Comfortable longitudinal and lateral acceleration (m/s²) and jerk (m/s³).
    pub max_accel: f32,
    pub max_lat_accel: f32,
    pub max_jerk: f32,
    /// Decelerations (m/s²) of the braking fallback: when the chosen mode collides, each mode's
    /// path is also tried at these constant decelerations from the current speed (0 = unused).
    pub brake_decels: [f32; 2],
    /// Predict each agent's along-track motion with the deceleration its `agent_hist` shows
    /// (down to a stop), not only at constant velocity: a lead that brakes hard is seen braking.
    /// On by default (`diver planner --agent-prediction`, chosen on `val`, issue #12).
    pub predict_braking: bool,
    /// Seconds between `agent_hist` samples (perception's world step, 0.1 s).
    pub agent_hist_dt: f32,
    /// Largest time step (s) of the collision check between waypoints (see
    /// [`SelectionScene::collision`]); 0 checks at the waypoints only.
    pub collision_check_dt: f32,
    /// Clearance (m) the check keeps from every agent: each predicted agent box grows by this
    /// much on every side (0 = touching boxes only).
    pub collision_margin: f32,
    /// The margin applies only while the ego is slower than this (m/s; ∞ = at every speed):
    /// see [`Self::at_speed`].
    pub collision_margin_below: f32,
    /// Skip the road-edge clearance of compliance at waypoints whose ego body lies within a
    /// lane: closer to a centreline than `lane_half_width` less half the ego width (see
    /// [`SelectionScene::compliance`]). The map's edges are lane bounds without a same-direction
    /// neighbour, so inside a junction the bounds of the crossing connector lanes run through
    /// the drivable area: the expert's own plan at give-way lines passes within half an ego
    /// width of one at 69 % of the `val` frames where the IL stands, and scored 0.66
    /// compliance against a standing plan's 0.95 (issue #12). Off by default: on `val` it
    /// raised the shipped IL's driving score by 0.013 (± 0.004 paired over 1 400 episodes, but
    /// ± 0.008 with the 20 maps as clusters) and on `test` it did not (−0.006 ± 0.005).
    #[serde(default)]
    pub edges_off_centre_only: bool,
}

impl Default for SelectionLimits {
    fn default() -> Self {
        Self {
            ego_box_offset: 0.5,
            lane_half_width: 2.0,
            max_accel: 4.0,
            max_lat_accel: 4.0,
            max_jerk: 8.0,
            brake_decels: [8.0, 0.0],
            predict_braking: true,
            agent_hist_dt: 0.1,
            collision_check_dt: 0.1,
            collision_margin: 0.0,
            collision_margin_below: f32::INFINITY,
            edges_off_centre_only: false,
        }
    }
}

impl SelectionLimits {
    /// The limits one frame's selection uses at ego speed `v` (m/s): the margin where `v` is
    /// below [`Self::collision_margin_below`], none above; the result applies its margin at
    /// every speed, so that what a plan records (`recorded_check`) is what its selection used.
    pub fn at_speed(&self, v: f32) -> Self {
        Self {
            collision_margin: if v < self.collision_margin_below {
                self.collision_margin
            } else {
                0.0
            },
            collision_margin_below: f32::INFINITY,
            ..*self
        }
    }

    /// The collision-check part a plan records (`plan_selection_check`).
    pub fn recorded_check(&self) -> diver_bus::schema::plan::SelectionCheck {
        diver_bus::schema::plan::SelectionCheck {
            collision_check_dt: self.collision_check_dt,
            predict_braking: self.predict_braking,
            collision_margin: self.collision_margin,
        }
    }
}

/// Shares of a trajectory's waypoints that meet each condition of lane compliance.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Compliance {
    /// Near a lane centreline.
    pub in_lane: f32,
    /// Clear of every road edge by half the ego width (or, with `edges_off_centre_only`, with
    /// the ego body inside a lane).
    pub clear_of_edges: f32,
    /// Both: the compliance selection scores.
    pub both: f32,
}

/// Per-mode components, as in the `selection` tensor `[M, 5]`.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ModeScore {
    /// softmax of the model scores over the modes
    pub model: f32,
    /// 1 if the ego box overlaps a predicted agent box at any waypoint
    pub collision: f32,
    /// fraction of waypoints on the drivable area and near a lane
    pub compliance: f32,
    /// 1 = within all comfort limits, → 0 as they are exceeded
    pub comfort: f32,
    pub total: f32,
}

impl ModeScore {
    /// The selection total of these components under `weights`.
    pub fn weighted(&self, w: &SelectionWeights) -> f32 {
        w.model * self.model - w.collision * self.collision
            + w.compliance * self.compliance
            + w.comfort * self.comfort
    }

    pub fn as_row(&self) -> [f32; 5] {
        [
            self.model,
            self.collision,
            self.compliance,
            self.comfort,
            self.total,
        ]
    }
}

/// A scene's agents and map as geometry, built once per frame.
pub struct SelectionScene {
    /// (box at t = 0, velocity, along-track speed change per history step: last step's
    /// displacement minus the first's, divided by the steps between them) of each valid agent
    agents: Vec<(OrientedBox, [f64; 2], f64)>,
    lanes: Vec<Polyline>,
    edges: Vec<Polyline>,
    ego_length: f64,
    ego_width: f64,
    ego_speed: f64,
    /// seconds between waypoints
    dt: f64,
}

fn polylines(data: &[f32], points: usize) -> Vec<Polyline> {
    data.chunks_exact(points.max(1) * 3)
        .filter_map(|line| {
            Polyline::new(
                line.chunks_exact(3)
                    .filter(|q| q[2] > 0.5 && q[0].is_finite() && q[1].is_finite())
                    .map(|q| P2::new(f64::from(q[0]), f64::from(q[1]))),
            )
        })
        .collect()
}

impl SelectionScene {
    pub fn new(scene: &SceneInputs, dt: f32) -> Self {
        let hist = scene.agent_hist.shape.get(1).copied().unwrap_or(0);
        let agents = scene
            .agents
            .data
            .chunks_exact(10)
            .enumerate()
            .filter(|(_, a)| a[8] > 0.5 && a.iter().all(|v| v.is_finite()))
            .map(|(i, a)| {
                let b = OrientedBox::new(
                    P2::new(f64::from(a[0]), f64::from(a[1])),
                    f64::from(a[2]),
                    f64::from(a[5]),
                    f64::from(a[6]),
                );
                let dv = scene
                    .agent_hist
                    .data
                    .get(i * hist * 3..(i + 1) * hist * 3)
                    .map_or(0.0, history_speed_change);
                (b, [f64::from(a[3]), f64::from(a[4])], dv)
            })
            .collect();
        let points = scene.map_lanes.shape.get(1).copied().unwrap_or(1);
        let edge_points = scene.map_edges.shape.get(1).copied().unwrap_or(1);
        Self {
            agents,
            lanes: polylines(&scene.map_lanes.data, points),
            edges: polylines(&scene.map_edges.data, edge_points),
            ego_length: f64::from(scene.ego[6]).max(0.1),
            ego_width: f64::from(scene.ego[7]).max(0.1),
            ego_speed: f64::from(scene.ego[3]),
            dt: f64::from(dt),
        }
    }

    /// Heading at each waypoint from the displacement into it (the origin precedes waypoint 0).
    fn headings(traj: &[[f64; 2]]) -> Vec<f64> {
        let mut prev = [0.0, 0.0];
        let mut last = 0.0;
        traj.iter()
            .map(|p| {
                let (dx, dy) = (p[0] - prev[0], p[1] - prev[1]);
                if dx.hypot(dy) > 1e-3 {
                    last = dy.atan2(dx);
                }
                prev = *p;
                last
            })
            .collect()
    }

    /// 1 if the ego box meets a predicted agent box anywhere along the trajectory, else 0.
    /// The boxes are checked at every waypoint and at points linearly between waypoints (and
    /// between the origin and the first one), at most `limits.collision_check_dt` apart: at
    /// 12 m/s waypoints 0.5 s apart are 6 m apart, further than an ego box and a stopped car's
    /// box reach along the lane together, so a check at waypoints only let a mode jump
    /// over a stopped car and selection drove into it (issue #12).
    pub fn collision(&self, traj: &[[f64; 2]], limits: &SelectionLimits) -> f32 {
        let headings = Self::headings(traj);
        let check_dt = f64::from(limits.collision_check_dt);
        let sub = if check_dt > 0.0 && check_dt.is_finite() {
            ((self.dt / check_dt).ceil() as usize).clamp(1, 50)
        } else {
            1
        };
        let off = f64::from(limits.ego_box_offset);
        let grow = 2.0 * f64::from(limits.collision_margin).max(0.0);
        let mut prev = [0.0, 0.0];
        for (k, (p, &yaw)) in traj.iter().zip(&headings).enumerate() {
            for j in 1..=sub {
                let f = j as f64 / sub as f64;
                let q = [
                    prev[0] + f * (p[0] - prev[0]),
                    prev[1] + f * (p[1] - prev[1]),
                ];
                let t = (k as f64 + f) * self.dt;
                let ego = OrientedBox::new(
                    P2::new(q[0] + off * yaw.cos(), q[1] + off * yaw.sin()),
                    yaw,
                    self.ego_length,
                    self.ego_width,
                );
                for (b, v, dv) in &self.agents {
                    let fa = along_track_factor(*v, *dv, t, limits);
                    let moved = OrientedBox::new(
                        P2::new(b.center.x + v[0] * fa, b.center.y + v[1] * fa),
                        b.yaw,
                        b.length + grow,
                        b.width + grow,
                    );
                    if ego.overlaps(&moved) {
                        return 1.0;
                    }
                }
            }
            prev = *p;
        }
        0.0
    }

    /// Fraction of waypoints near a lane centreline (within `lane_half_width`) and clear of
    /// every road edge by half the ego width; with `edges_off_centre_only`, a waypoint whose
    /// ego body lies inside a lane (centreline within `lane_half_width` less half the ego width)
    /// needs no edge clearance. Without map information every waypoint counts as compliant.
    pub fn compliance(&self, traj: &[[f64; 2]], limits: &SelectionLimits) -> f32 {
        self.compliance_parts(traj, limits).both
    }

    /// [`Self::compliance`] with its two conditions apart, so that a report can say which one
    /// a plan fails (`diver eval stalls`: the expert's plan at give-way lines fails the edges).
    pub fn compliance_parts(&self, traj: &[[f64; 2]], limits: &SelectionLimits) -> Compliance {
        if self.lanes.is_empty() && self.edges.is_empty() || traj.is_empty() {
            return Compliance {
                in_lane: 1.0,
                clear_of_edges: 1.0,
                both: 1.0,
            };
        }
        let half_lane = f64::from(limits.lane_half_width);
        let body_inside = if limits.edges_off_centre_only {
            half_lane - 0.5 * self.ego_width
        } else {
            f64::NEG_INFINITY
        };
        let (mut in_lanes, mut clears, mut boths) = (0usize, 0usize, 0usize);
        for p in traj {
            let q = P2::new(p[0], p[1]);
            let centre = self
                .lanes
                .iter()
                .map(|l| l.distance_to(q))
                .fold(f64::INFINITY, f64::min);
            let in_lane = self.lanes.is_empty() || centre <= half_lane;
            let clear = centre <= body_inside
                || self
                    .edges
                    .iter()
                    .all(|e| e.distance_to(q) > 0.5 * self.ego_width);
            in_lanes += usize::from(in_lane);
            clears += usize::from(clear);
            boths += usize::from(in_lane && clear);
        }
        let share = |k: usize| k as f32 / traj.len() as f32;
        Compliance {
            in_lane: share(in_lanes),
            clear_of_edges: share(clears),
            both: share(boths),
        }
    }

    /// `1 / (1 + Σ relative excess)` over longitudinal acceleration, lateral acceleration and
    /// jerk, from finite differences of the waypoints (starting at the current speed).
    pub fn comfort(&self, traj: &[[f64; 2]], limits: &SelectionLimits) -> f32 {
        let dt = self.dt.max(1e-3);
        let mut pts = vec![[0.0, 0.0]];
        pts.extend_from_slice(traj);
        let vel: Vec<[f64; 2]> = pts
            .windows(2)
            .map(|w| [(w[1][0] - w[0][0]) / dt, (w[1][1] - w[0][1]) / dt])
            .collect();
        let mut speeds = vec![self.ego_speed];
        speeds.extend(vel.iter().map(|v| v[0].hypot(v[1])));
        let headings = Self::headings(traj);
        let accel: Vec<f64> = speeds.windows(2).map(|w| (w[1] - w[0]) / dt).collect();
        let mut excess = 0.0;
        for a in &accel {
            excess += (a.abs() / f64::from(limits.max_accel) - 1.0).max(0.0);
        }
        for (w, s) in headings.windows(2).zip(&speeds[2..]) {
            let mut dyaw = w[1] - w[0];
            dyaw = (dyaw + std::f64::consts::PI).rem_euclid(2.0 * std::f64::consts::PI)
                - std::f64::consts::PI;
            let lat = s * dyaw / dt;
            excess += (lat.abs() / f64::from(limits.max_lat_accel) - 1.0).max(0.0);
        }
        for j in accel.windows(2) {
            let jerk = (j[1] - j[0]) / dt;
            excess += (jerk.abs() / f64::from(limits.max_jerk) - 1.0).max(0.0);
        }
        (1.0 / (1.0 + excess)) as f32
    }
}

/// Along-track speed change (m per history step, per step) over an agent's `[H, 3]` history:
/// the last step's displacement minus the first's, over the steps between them; 0 with fewer
/// than three samples or non-finite values. The history is exact (detections add noise only to
/// the current box and velocity), so two differences are enough.
fn history_speed_change(h: &[f32]) -> f64 {
    let n = h.len() / 3;
    if n < 3 || h.iter().any(|v| !v.is_finite()) {
        return 0.0;
    }
    let step = |k: usize| {
        let (a, b) = (&h[3 * k..3 * k + 2], &h[3 * (k + 1)..3 * (k + 1) + 2]);
        f64::from(b[0] - a[0]).hypot(f64::from(b[1] - a[1]))
    };
    (step(n - 2) - step(0)) / (n - 2) as f64
}

/// How far along its velocity an agent is after `t` seconds, in units of `t` (`v · factor` is
/// its displacement): `t` at constant velocity; with `predict_braking` and a decelerating history,
/// `t + a·t²/(2v)` up to its stop.
fn along_track_factor(v: [f64; 2], dv: f64, t: f64, limits: &SelectionLimits) -> f64 {
    let speed = v[0].hypot(v[1]);
    let dt = f64::from(limits.agent_hist_dt);
    if !limits.predict_braking || speed < 0.1 || dv >= 0.0 || dt <= 0.0 {
        return t;
    }
    // m/s² from m per step per step; a braking car stays above −10 m/s².
    let a = (dv / (dt * dt)).max(-10.0);
    let stop = speed / -a;
    let tt = t.min(stop);
    (speed * tt + 0.5 * a * tt * tt) / speed
}

/// Mode `i` of `[M, T, 2]` `modes` as points.
fn mode_points(modes: &[f32], i: usize, horizon: usize) -> Vec<[f64; 2]> {
    modes[i * horizon * 2..(i + 1) * horizon * 2]
        .chunks_exact(2)
        .map(|p| [f64::from(p[0]), f64::from(p[1])])
        .collect()
}

/// `traj`'s path driven from `v0` (m/s) at constant deceleration `decel` (m/s²) down to a stop,
/// never further along at a waypoint than `traj` itself: the path-speed split of classical
/// planners (a learned path, a safe speed profile) applied to one mode.
pub fn braked(traj: &[[f64; 2]], v0: f64, decel: f64, dt: f64) -> Vec<[f64; 2]> {
    let points = std::iter::once(P2::new(0.0, 0.0)).chain(traj.iter().map(|p| P2::new(p[0], p[1])));
    let Some(path) = Polyline::new(points) else {
        // A mode that does not move: already stopped.
        return traj.to_vec();
    };
    let v0 = v0.max(0.0);
    let stop_t = if decel > 0.0 {
        v0 / decel
    } else {
        f64::INFINITY
    };
    let mut own = 0.0;
    let mut prev = [0.0, 0.0];
    traj.iter()
        .enumerate()
        .map(|(k, p)| {
            own += (p[0] - prev[0]).hypot(p[1] - prev[1]);
            prev = *p;
            let t = (k + 1) as f64 * dt;
            let tb = t.min(stop_t);
            let s = (v0 * tb - 0.5 * decel * tb * tb).min(own);
            let q = path.point_at(s);
            [q.x, q.y]
        })
        .collect()
}

/// A braked copy of a mode, executed instead of the chosen mode (see [`select_with_fallback`]).
#[derive(Debug, Clone, PartialEq)]
pub struct BrakeFallback {
    /// The mode whose path it follows.
    pub mode: usize,
    pub decel: f32,
    /// `[T, 2]` ego frame, metres
    pub trajectory: Vec<f32>,
    pub score: ModeScore,
}

/// [`select`], then, when the chosen mode collides, the braked copies of every mode
/// ([`braked`] at `limits.brake_decels`) scored with the same weights: the best of them is
/// executed if it beats the chosen mode. Why: k-means modes are spread over speeds, but after
/// imitation with the reference branch on the inference path they bunch around the expert's
/// speed, and a scene where every mode runs into a braking lead left selection only colliding
/// choices (rear-end collisions were most of the IL planner's val collisions).
pub fn select_with_fallback(
    scene: &SelectionScene,
    modes: &[f32],
    scores: &[f32],
    weights: &SelectionWeights,
    limits: &SelectionLimits,
) -> (usize, Vec<ModeScore>, Option<BrakeFallback>) {
    let (chosen, rows) = select(scene, modes, scores, weights, limits);
    let decels: Vec<f32> = limits
        .brake_decels
        .iter()
        .copied()
        .filter(|d| d.is_finite() && *d > 0.0)
        .collect();
    if rows.get(chosen).is_none_or(|r| r.collision == 0.0) || decels.is_empty() {
        return (chosen, rows, None);
    }
    let m = rows.len();
    let horizon = modes.len() / (2 * m.max(1));
    let mut best: Option<BrakeFallback> = None;
    for (i, row) in rows.iter().enumerate() {
        let traj = mode_points(modes, i, horizon);
        if !traj.iter().all(|p| p[0].is_finite() && p[1].is_finite()) {
            continue;
        }
        for &d in &decels {
            let b = braked(&traj, scene.ego_speed, f64::from(d), scene.dt);
            let mut s = ModeScore {
                model: row.model,
                collision: scene.collision(&b, limits),
                compliance: scene.compliance(&b, limits),
                comfort: scene.comfort(&b, limits),
                total: 0.0,
            };
            s.total = s.weighted(weights);
            if best.as_ref().is_none_or(|f| s.total > f.score.total) {
                best = Some(BrakeFallback {
                    mode: i,
                    decel: d,
                    trajectory: b.iter().flat_map(|p| [p[0] as f32, p[1] as f32]).collect(),
                    score: s,
                });
            }
        }
    }
    let best = best.filter(|f| f.score.total > rows[chosen].total);
    (chosen, rows, best)
}

/// Scores every mode (`modes`: `[M, T, 2]` metres, `scores`: `[M]` model logits) and returns the
/// index of the best total with all components.
pub fn select(
    scene: &SelectionScene,
    modes: &[f32],
    scores: &[f32],
    weights: &SelectionWeights,
    limits: &SelectionLimits,
) -> (usize, Vec<ModeScore>) {
    let m = scores.len().max(1);
    let horizon = modes.len() / (2 * m);
    let max = scores.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let exp: Vec<f32> = scores.iter().map(|s| (s - max).exp()).collect();
    let z: f32 = exp.iter().sum::<f32>().max(f32::MIN_POSITIVE);
    let rows: Vec<ModeScore> = (0..scores.len())
        .map(|i| {
            let traj = mode_points(modes, i, horizon);
            let finite = traj.iter().all(|p| p[0].is_finite() && p[1].is_finite());
            let mut s = ModeScore {
                model: if exp[i].is_finite() { exp[i] / z } else { 0.0 },
                collision: if finite {
                    scene.collision(&traj, limits)
                } else {
                    1.0
                },
                compliance: if finite {
                    scene.compliance(&traj, limits)
                } else {
                    0.0
                },
                comfort: if finite {
                    scene.comfort(&traj, limits)
                } else {
                    0.0
                },
                total: 0.0,
            };
            s.total = s.weighted(weights);
            s
        })
        .collect();
    let chosen = rows
        .iter()
        .enumerate()
        .max_by(|a, b| a.1.total.total_cmp(&b.1.total).then(b.0.cmp(&a.0)))
        .map_or(0, |(i, _)| i);
    (chosen, rows)
}
