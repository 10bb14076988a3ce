//! Other traffic: agents that replay recorded NGSIM tracks (non-reactive) or drive reactively
//! along the lane graph with IDM (longitudinal) and MOBIL (lane changes).

use std::collections::VecDeque;

use diver_geom::{OrientedBox, P2, Polyline, Se2};

use crate::commonroad::DynamicObstacle;
use crate::map::RoadMap;

/// Intelligent Driver Model parameters (Treiber et al., 2000).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Idm {
    pub v0: f64,
    pub time_headway: f64,
    pub s0: f64,
    pub a_max: f64,
    pub b_comf: f64,
}

impl Default for Idm {
    fn default() -> Self {
        Self {
            v0: 12.0,
            time_headway: 1.5,
            s0: 2.0,
            a_max: 1.5,
            b_comf: 2.0,
        }
    }
}

impl Idm {
    /// Acceleration given own speed `v`, gap to the leader and the leader's speed (`None` = free road).
    pub fn accel(&self, v: f64, lead: Option<(f64, f64)>) -> f64 {
        let free = 1.0 - (v / self.v0.max(0.1)).powi(4);
        let inter = lead.map_or(0.0, |(gap, vl)| {
            let s_star = self.s0
                + (v * self.time_headway
                    + v * (v - vl) / (2.0 * (self.a_max * self.b_comf).sqrt()))
                .max(0.0);
            (s_star / gap.max(0.1)).powi(2)
        });
        self.a_max * (free - inter)
    }
}

/// MOBIL lane-change parameters (Kesting et al., 2007).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Mobil {
    pub politeness: f64,
    pub threshold: f64,
    /// Largest deceleration imposed on the new follower.
    pub b_safe: f64,
    /// Seconds for the lateral move.
    pub duration: f64,
}

impl Default for Mobil {
    fn default() -> Self {
        Self {
            politeness: 0.3,
            threshold: 0.2,
            b_safe: 3.0,
            duration: 3.0,
        }
    }
}

/// A scripted longitudinal event (emergency-brake scenarios): from `at` seconds on, the agent
/// brakes at `decel` down to `to_speed`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BrakeEvent {
    pub at: f64,
    pub decel: f64,
    pub to_speed: f64,
}

/// Reactive state is inline: a world holds a few dozen agents, boxing would buy nothing.
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Clone)]
pub enum Behaviour {
    /// Plays back a recorded track; `None` outside its recorded interval.
    Replay {
        track: std::sync::Arc<DynamicObstacle>,
    },
    /// Follows `path` (a lane sequence) at arc length `s` and lateral offset `d`.
    Reactive {
        lanes: Vec<usize>,
        path: Polyline,
        s: f64,
        d: f64,
        /// Lateral offset decays from `d_start` to 0 over the lane change.
        d_start: f64,
        change_t: f64,
        idm: Idm,
        mobil: Option<Mobil>,
        brake: Option<BrakeEvent>,
        next_decision: f64,
    },
}

/// Ego-frame class ids (`agents[.., 7]`).
pub fn class_id(kind: &str) -> f32 {
    match kind {
        "car" | "priorityVehicle" | "taxi" => 0.0,
        "truck" => 1.0,
        "bus" => 2.0,
        "motorcycle" => 3.0,
        "bicycle" => 4.0,
        "pedestrian" => 5.0,
        _ => 6.0,
    }
}

#[derive(Debug, Clone)]
pub struct Agent {
    pub id: i64,
    pub kind: String,
    pub length: f64,
    pub width: f64,
    pub pose: Se2,
    pub speed: f64,
    pub accel: f64,
    /// Present in the world at this time (replayed tracks appear and disappear).
    pub active: bool,
    pub behaviour: Behaviour,
    /// Past poses, newest last (one per world step).
    pub history: VecDeque<Se2>,
}

/// History length kept per agent (world steps).
pub const HISTORY_STEPS: usize = 12;

impl Agent {
    pub fn bbox(&self) -> OrientedBox {
        OrientedBox::from_pose(&self.pose, self.length, self.width, 0.0)
    }

    pub fn velocity(&self) -> diver_geom::V2 {
        self.pose.forward() * self.speed
    }

    pub fn replay(track: std::sync::Arc<DynamicObstacle>, step: i64) -> Agent {
        let mut a = Agent {
            id: track.id,
            kind: track.kind.clone(),
            length: track.length,
            width: track.width,
            pose: Se2::default(),
            speed: 0.0,
            accel: 0.0,
            active: false,
            behaviour: Behaviour::Replay { track },
            history: VecDeque::new(),
        };
        a.set_replay_step(step);
        a
    }

    /// A reactive agent on a lane sequence at arc length `s`.
    pub fn reactive(
        id: i64,
        map: &RoadMap,
        lanes: Vec<usize>,
        s: f64,
        speed: f64,
        idm: Idm,
        mobil: Option<Mobil>,
    ) -> Option<Agent> {
        let path = map.path_centerline(&lanes)?;
        let mut a = Agent {
            id,
            kind: "car".into(),
            length: 4.5,
            width: 1.85,
            pose: Se2::default(),
            speed,
            accel: 0.0,
            active: true,
            behaviour: Behaviour::Reactive {
                lanes,
                path,
                s,
                d: 0.0,
                d_start: 0.0,
                change_t: f64::INFINITY,
                idm,
                mobil,
                brake: None,
                next_decision: 1.0,
            },
            history: VecDeque::new(),
        };
        a.sync_pose();
        Some(a)
    }

    fn set_replay_step(&mut self, step: i64) {
        if let Behaviour::Replay { track } = &self.behaviour {
            match track.state_at(step) {
                Some(st) => {
                    self.pose = Se2::new(st.position.x, st.position.y, st.orientation);
                    self.speed = st.velocity;
                    self.accel = st.acceleration.unwrap_or(0.0);
                    self.active = true;
                }
                None => self.active = false,
            }
        }
    }

    fn sync_pose(&mut self) {
        if let Behaviour::Reactive { path, s, d, .. } = &self.behaviour {
            let c = path.point_at(*s) + path.normal_at(*s) * *d;
            self.pose = Se2::new(c.x, c.y, path.heading_at(*s));
        }
    }

    /// Remaining path length ahead (reactive agents leave the world at the end of their path).
    pub fn path_left(&self) -> f64 {
        match &self.behaviour {
            Behaviour::Reactive { path, s, .. } => path.length() - s,
            Behaviour::Replay { .. } => f64::INFINITY,
        }
    }

    /// Predicted centre positions at `dt`, 2dt, …: the recorded future for replayed tracks,
    /// constant speed along the path for reactive agents.
    pub fn predict(&self, step: i64, world_dt: f64, dt: f64, n: usize) -> Vec<Se2> {
        match &self.behaviour {
            Behaviour::Replay { track } => (1..=n)
                .map(|k| {
                    let st = track.state_at(step + (k as f64 * dt / world_dt).round() as i64);
                    st.map_or_else(
                        || {
                            let p = self.pose.position() + self.velocity() * (k as f64 * dt);
                            Se2::new(p.x, p.y, self.pose.yaw)
                        },
                        |st| Se2::new(st.position.x, st.position.y, st.orientation),
                    )
                })
                .collect(),
            Behaviour::Reactive { path, s, d, .. } => (1..=n)
                .map(|k| {
                    let sk = s + self.speed * k as f64 * dt;
                    let c = path.point_at(sk) + path.normal_at(sk) * *d;
                    Se2::new(c.x, c.y, path.heading_at(sk))
                })
                .collect(),
        }
    }

    pub fn push_history(&mut self) {
        self.history.push_back(self.pose);
        while self.history.len() > HISTORY_STEPS {
            self.history.pop_front();
        }
    }
}

/// (bumper-to-bumper gap, speed) of a neighbour vehicle.
pub type Gap = Option<(f64, f64)>;

/// A vehicle as seen by IDM/MOBIL: box and speed.
#[derive(Debug, Clone, Copy)]
pub struct Obstacle {
    pub center: P2,
    pub speed: f64,
    pub length: f64,
    pub width: f64,
}

/// Nearest obstacle ahead on `path` from arc length `s` within a corridor of `half_width`:
/// (bumper gap, speed). Also returns the nearest one behind for MOBIL: (gap, speed).
pub fn leader_follower(
    path: &Polyline,
    s: f64,
    own_len: f64,
    half_width: f64,
    others: &[Obstacle],
) -> (Gap, Gap) {
    let mut ahead: Option<(f64, f64)> = None;
    let mut behind: Option<(f64, f64)> = None;
    for o in others {
        let pr = path.project(o.center);
        if pr.distance > half_width + 0.5 * o.width {
            continue;
        }
        let ds = pr.s - s;
        let gap = ds.abs() - 0.5 * (own_len + o.length);
        if ds > 0.0 && ds < 120.0 {
            if ahead.is_none_or(|a| gap < a.0) {
                ahead = Some((gap, o.speed));
            }
        } else if ds <= 0.0 && ds > -80.0 && behind.is_none_or(|b| gap < b.0) {
            behind = Some((gap, o.speed));
        }
    }
    (ahead, behind)
}

impl Agent {
    /// Advances one world step. `others` are all other vehicles (ego included); a reactive
    /// agent also gives way to `ego` where their paths meet ([`super::give_way`]).
    pub fn step(
        &mut self,
        map: &RoadMap,
        t: f64,
        step: i64,
        dt: f64,
        others: &[Obstacle],
        ego: Option<&super::give_way::Mover>,
    ) {
        if let Behaviour::Replay { .. } = self.behaviour {
            self.set_replay_step(step);
            return;
        }
        let len = self.length;
        let width = self.width;
        let speed = self.speed;
        let Behaviour::Reactive {
            lanes,
            path,
            s,
            d,
            d_start,
            change_t,
            idm,
            mobil,
            brake,
            next_decision,
        } = &mut self.behaviour
        else {
            return;
        };
        let half_width = 0.5 * width + 0.3;
        let (lead, _) = leader_follower(path, *s, len, half_width, others);
        let mut a = idm.accel(speed, lead);
        if let Some(g) =
            ego.and_then(|e| super::give_way::yield_gap(path, *s, len, speed, half_width, e))
        {
            a = a.min(idm.accel(speed, Some(g)));
        }
        if let Some(b) = brake.filter(|b| t >= b.at) {
            a = a.min(if speed > b.to_speed { -b.decel } else { 0.0 });
        }
        // MOBIL: consider changing to a same-direction neighbour once per second.
        if let Some(m) = *mobil
            && t >= *next_decision
            && *change_t == f64::INFINITY
        {
            *next_decision = t + 1.0;
            let cur = map
                .locate(path.point_at(*s), path.heading_at(*s))
                .map(|lp| lp.lane);
            for side in [map.graph.left.as_slice(), map.graph.right.as_slice()] {
                let Some(target) = cur.and_then(|c| side[c]) else {
                    continue;
                };
                let seq = map.graph.follow(target, 150.0, |_| 0);
                let Some(np) = map.path_centerline(&seq) else {
                    continue;
                };
                let pr = np.project(path.point_at(*s));
                let (nl, nf) = leader_follower(&np, pr.s, len, half_width, others);
                let a_new = idm.accel(speed, nl);
                // The new follower's deceleration if we cut in front of it.
                let follower_after = nf.map_or(0.0, |(gap, vf)| idm.accel(vf, Some((gap, speed))));
                let follower_before = nf.map_or(0.0, |(_, vf)| idm.accel(vf, None));
                let safe = follower_after >= -m.b_safe
                    && nf.is_none_or(|(g, _)| g > 2.0)
                    && nl.is_none_or(|(g, _)| g > 2.0);
                let gain = a_new - a + m.politeness * (follower_after - follower_before);
                if safe && gain > m.threshold && np.length() - pr.s > 40.0 {
                    *lanes = seq;
                    *path = np;
                    *d_start = pr.lateral;
                    *d = pr.lateral;
                    *s = pr.s;
                    *change_t = t;
                    a = a_new;
                    break;
                }
            }
        }
        let v_next = (speed + a * dt).max(0.0);
        *s += 0.5 * (speed + v_next) * dt;
        if change_t.is_finite() {
            let f = ((t + dt - *change_t) / mobil.map_or(3.0, |m| m.duration)).clamp(0.0, 1.0);
            // Smooth (cubic) lateral blend.
            *d = *d_start * (1.0 - f * f * (3.0 - 2.0 * f));
            if f >= 1.0 {
                *change_t = f64::INFINITY;
                *d = 0.0;
            }
        }
        self.accel = (v_next - speed) / dt;
        self.speed = v_next;
        self.sync_pose();
        if self.path_left() < 0.0 {
            self.active = false;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn idm_free_road_and_following() {
        let idm = Idm::default();
        assert!(idm.accel(0.0, None) > 1.4);
        assert!(idm.accel(idm.v0, None).abs() < 1e-9);
        // Closing fast on a stopped car brakes hard.
        assert!(idm.accel(10.0, Some((10.0, 0.0))) < -4.0);
        // Equilibrium gap for equal speeds: accel near zero at s* ≈ s0 + vT (beyond free-road term).
        let v = 8.0;
        let gap = (idm.s0 + v * idm.time_headway) / (1.0 - (v / idm.v0).powi(4)).sqrt();
        assert!(idm.accel(v, Some((gap, v))).abs() < 1e-9);
    }

    #[test]
    fn leader_is_nearest_ahead_in_corridor() {
        let path = Polyline::new([P2::new(0.0, 0.0), P2::new(200.0, 0.0)])
            .unwrap_or_else(|| unreachable!());
        let o = |x: f64, y: f64| Obstacle {
            center: P2::new(x, y),
            speed: 3.0,
            length: 4.0,
            width: 2.0,
        };
        let (lead, follow) = leader_follower(
            &path,
            50.0,
            4.0,
            1.2,
            &[o(80.0, 0.0), o(70.0, 4.0), o(65.0, 0.3), o(30.0, 0.0)],
        );
        assert_eq!(lead, Some((11.0, 3.0)));
        assert_eq!(follow, Some((16.0, 3.0)));
    }
}
