//! A PDM-style score (NAVSIM / Hydra-MDP, used by the paper's PDMS-guided ablation) of one mode:
//! PDMS = NC · DAC · (5·TTC + 2·C + 5·EP) / 12, each sub-metric in [0, 1].
//!
//! The ego box (length × width from the scene) sits on each waypoint (or `ego_forward_offset`
//! ahead of it) with the heading of the path; agents move with constant velocity. Sub-metrics:
//! - NC: no ego box overlaps an agent box at the same time;
//! - DAC: the path and every ego box stay inside the road (no road-edge crossing, every waypoint
//!   within `drivable_radius` of a lane centerline);
//! - TTC: the ego, projected forward at its own velocity for `ttc_horizon`, hits no agent ahead;
//! - EP: progress toward the route target relative to the best mode of the group;
//! - C: longitudinal/lateral acceleration, jerk and yaw rate within NAVSIM's comfort bounds.

use serde::{Deserialize, Serialize};

use super::RewardScene;
use crate::geometry::{OrientedBox, Point, norm, point_polyline_distance, segments_intersect};

/// Thresholds of the PDM-style score.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default)]
pub struct PdmsConfig {
    /// Largest distance (m) of a waypoint from a lane centerline that is still drivable.
    pub drivable_radius: f32,
    /// Forward projection horizon (s) and step (s) of the time-to-collision check.
    pub ttc_horizon: f32,
    pub ttc_step: f32,
    /// Progress (m) below which every mode scores EP = 1 (NAVSIM: 5 m).
    pub min_progress: f32,
    /// How far (m) ahead of the waypoint, along the heading, the ego box's centre sits. 0 (the
    /// default) centres the scene's box (the world's car, 4.6 m) on the waypoint; its front is
    /// then 2.30 m ahead, while `diver eval`'s open-loop box (4.084 m, centred 0.5 m forward,
    /// SparseDrive's convention) reaches 2.54 m: a mode that stops 0.2 m into the leader by the
    /// eval's box scores NC = 1 here. 0.5 centres it where the eval's box is centred, and the
    /// eval's box then lies inside it (front 2.80 m ahead).
    pub ego_forward_offset: f32,
    /// Comfort bounds (NAVSIM): m/s², m/s³, rad/s.
    pub max_lon_accel: f32,
    pub min_lon_accel: f32,
    pub max_lat_accel: f32,
    pub max_jerk: f32,
    pub max_yaw_rate: f32,
}

impl Default for PdmsConfig {
    fn default() -> Self {
        Self {
            drivable_radius: 2.5,
            ttc_horizon: 1.0,
            ttc_step: 0.25,
            min_progress: 5.0,
            ego_forward_offset: 0.0,
            max_lon_accel: 4.89,
            min_lon_accel: -4.05,
            max_lat_accel: 4.89,
            max_jerk: 8.37,
            max_yaw_rate: 0.95,
        }
    }
}

/// The sub-metrics of one mode.
#[derive(Debug, Clone, Copy, Default, Serialize, PartialEq)]
pub struct PdmsComponents {
    pub nc: f32,
    pub dac: f32,
    pub ttc: f32,
    pub ep: f32,
    pub comfort: f32,
}

impl PdmsComponents {
    /// NC · DAC · (5·TTC + 2·C + 5·EP) / 12.
    pub fn score(&self) -> f32 {
        self.nc * self.dac * (5.0 * self.ttc + 2.0 * self.comfort + 5.0 * self.ep) / 12.0
    }
}

/// Progress of a path: the final waypoint projected on the target direction (x if unknown).
pub fn progress(scene: &RewardScene, traj: &[Point]) -> f32 {
    let Some(last) = traj.last() else { return 0.0 };
    let n = norm(scene.target);
    if n > 1e-3 {
        (last[0] * scene.target[0] + last[1] * scene.target[1]) / n
    } else {
        last[0]
    }
}

/// The group's best progress, the EP reference.
pub fn max_progress(scene: &RewardScene, modes: &[Vec<Point>]) -> f32 {
    modes.iter().map(|m| progress(scene, m)).fold(0.0, f32::max)
}

/// Heading of each waypoint from the path direction (start heading 0 = ego forward).
fn headings(traj: &[Point]) -> Vec<f32> {
    let mut prev = [0.0, 0.0];
    let mut yaw = 0.0f32;
    traj.iter()
        .map(|p| {
            let d = [p[0] - prev[0], p[1] - prev[1]];
            if norm(d) > 0.1 {
                yaw = d[1].atan2(d[0]);
            }
            prev = *p;
            yaw
        })
        .collect()
}

fn wrap(a: f32) -> f32 {
    let tau = std::f32::consts::TAU;
    (a + std::f32::consts::PI).rem_euclid(tau) - std::f32::consts::PI
}

/// All sub-metrics of one mode; `progress_ref` is [`max_progress`] of its group.
pub fn components(
    cfg: &PdmsConfig,
    scene: &RewardScene,
    traj: &[Point],
    progress_ref: f32,
) -> PdmsComponents {
    let yaws = headings(traj);
    let ego_at = |k: usize, at: Point| {
        let (s, c) = yaws[k].sin_cos();
        let f = cfg.ego_forward_offset;
        OrientedBox {
            center: [at[0] + f * c, at[1] + f * s],
            yaw: yaws[k],
            length: scene.ego_length,
            width: scene.ego_width,
        }
    };
    let time = |k: usize| (k + 1) as f32 * scene.dt;

    let collides = |b: &OrientedBox, t: f32| {
        scene
            .agents
            .iter()
            .any(|a| a.at(t).is_some_and(|ab| ab.intersects(b)))
    };
    let nc = !(0..traj.len()).any(|k| collides(&ego_at(k, traj[k]), time(k)));

    let mut path = vec![[0.0, 0.0]];
    path.extend_from_slice(traj);
    let crosses_edge = scene.edges.iter().any(|e| {
        path.windows(2).any(|s| {
            e.windows(2)
                .any(|w| segments_intersect(s[0], s[1], w[0], w[1]))
        }) || (0..traj.len()).any(|k| ego_at(k, traj[k]).crosses_polyline(e))
    });
    let off_lanes = !scene.lanes.is_empty()
        && traj.iter().any(|p| {
            scene
                .lanes
                .iter()
                .map(|l| point_polyline_distance(*p, l))
                .fold(f32::INFINITY, f32::min)
                > cfg.drivable_radius
        });
    let dac = !crosses_edge && !off_lanes;

    // Velocities by finite differences, the first from the origin; v₋₁ is the ego's own speed.
    let dt = scene.dt.max(1e-3);
    let vel: Vec<Point> = path
        .windows(2)
        .map(|s| [(s[1][0] - s[0][0]) / dt, (s[1][1] - s[0][1]) / dt])
        .collect();

    let steps = (cfg.ttc_horizon / cfg.ttc_step.max(1e-3)).round() as usize;
    let ttc = !(0..traj.len()).any(|k| {
        (1..=steps).any(|i| {
            let h = i as f32 * cfg.ttc_step;
            let c = [traj[k][0] + vel[k][0] * h, traj[k][1] + vel[k][1] * h];
            let ego = ego_at(k, c);
            let (s, co) = yaws[k].sin_cos();
            scene.agents.iter().any(|a| {
                let Some(agent) = a.at(time(k) + h) else {
                    return false;
                };
                let rel = [agent.center[0] - traj[k][0], agent.center[1] - traj[k][1]];
                rel[0] * co + rel[1] * s > 0.0 && agent.intersects(&ego)
            })
        })
    });

    let ep = if progress_ref < cfg.min_progress {
        1.0
    } else {
        (progress(scene, traj) / progress_ref).clamp(0.0, 1.0)
    };

    let mut v_prev = [scene.ego_speed, 0.0];
    let mut a_prev: Option<Point> = None;
    let mut yaw_prev = 0.0f32;
    let mut comfortable = true;
    for (k, v) in vel.iter().enumerate() {
        let a = [(v[0] - v_prev[0]) / dt, (v[1] - v_prev[1]) / dt];
        let (s, c) = yaws[k].sin_cos();
        let lon = a[0] * c + a[1] * s;
        let lat = -a[0] * s + a[1] * c;
        let yaw_rate = wrap(yaws[k] - yaw_prev) / dt;
        let jerk = a_prev.map_or(0.0, |p| norm([(a[0] - p[0]) / dt, (a[1] - p[1]) / dt]));
        comfortable &= lon <= cfg.max_lon_accel
            && lon >= cfg.min_lon_accel
            && lat.abs() <= cfg.max_lat_accel
            && jerk <= cfg.max_jerk
            && yaw_rate.abs() <= cfg.max_yaw_rate;
        v_prev = *v;
        a_prev = Some(a);
        yaw_prev = yaws[k];
    }

    let b = |x: bool| if x { 1.0 } else { 0.0 };
    PdmsComponents {
        nc: b(nc),
        dac: b(dac),
        ttc: b(ttc),
        ep,
        comfort: b(comfortable),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::Agent;

    fn road() -> RewardScene {
        RewardScene {
            lanes: vec![vec![[-10.0, 0.0], [100.0, 0.0]]],
            edges: vec![
                vec![[-10.0, -2.0], [100.0, -2.0]],
                vec![[-10.0, 5.0], [100.0, 5.0]],
            ],
            ego_speed: 10.0,
            ego_length: 4.0,
            ego_width: 1.8,
            target: [50.0, 0.0],
            dt: 0.5,
            ..RewardScene::default()
        }
    }

    /// A 4 × 1.8 m car standing in the ego's lane with its centre at `x`.
    fn parked_car(x: f32) -> Agent {
        Agent {
            pose: OrientedBox {
                center: [x, 0.0],
                yaw: 0.0,
                length: 4.0,
                width: 1.8,
            },
            velocity: [0.0, 0.0],
            future: None,
        }
    }

    /// Constant 10 m/s straight ahead: 5 m per waypoint.
    fn cruise() -> Vec<Point> {
        (1..=6).map(|k| [5.0 * k as f32, 0.0]).collect()
    }

    #[test]
    fn clean_cruise_scores_one() {
        let scene = road();
        let c = components(&PdmsConfig::default(), &scene, &cruise(), 30.0);
        assert_eq!(
            c,
            PdmsComponents {
                nc: 1.0,
                dac: 1.0,
                ttc: 1.0,
                ep: 1.0,
                comfort: 1.0
            }
        );
        assert_eq!(c.score(), 1.0);
        // Half the best progress: EP = 0.5 → (5 + 2 + 2.5)/12.
        let c = components(&PdmsConfig::default(), &scene, &cruise(), 60.0);
        assert!((c.ep - 0.5).abs() < 1e-6);
        assert!((c.score() - 9.5 / 12.0).abs() < 1e-6);
    }

    #[test]
    fn collision_offroad_ttc_and_comfort() {
        let cfg = PdmsConfig::default();
        let mut scene = road();
        // A stopped car at x = 20: ego boxes at x = 20 overlap it → NC = 0 (and TTC = 0).
        scene.agents.push(parked_car(20.0));
        let c = components(&cfg, &scene, &cruise(), 30.0);
        assert_eq!((c.nc, c.ttc), (0.0, 0.0));
        assert_eq!(c.score(), 0.0);
        // The same car at x = 35.5, stopping at x = 27.5 (boxes 4 m apart): no collision, but
        // projected at 10 m/s for 1 s the ego reaches it → TTC = 0 only.
        scene.agents[0].pose.center = [35.5, 0.0];
        let stop: Vec<Point> = [5.0, 10.0, 15.0, 20.0, 25.0, 27.5]
            .iter()
            .map(|x| [*x, 0.0])
            .collect();
        let c = components(&cfg, &scene, &stop, 30.0);
        assert_eq!((c.nc, c.ttc, c.dac), (1.0, 0.0, 1.0));
        // Swerving across the right road edge → DAC = 0; a 10 m/s² brake → comfort 0.
        let off: Vec<Point> = (1..=6).map(|k| [5.0 * k as f32, -0.6 * k as f32]).collect();
        assert_eq!(components(&cfg, &road(), &off, 30.0).dac, 0.0);
        let brake: Vec<Point> = [5.0, 7.5, 7.5, 7.5, 7.5, 7.5]
            .iter()
            .map(|x| [*x, 0.0])
            .collect();
        assert_eq!(components(&cfg, &road(), &brake, 30.0).comfort, 0.0);
        assert_eq!(components(&cfg, &road(), &cruise(), 30.0).comfort, 1.0);
    }

    /// With the box pushed 0.5 m forward (the eval's convention) a stop whose centred box ends
    /// 0.3 m short of the parked car's rear touches it; centred it does not.
    #[test]
    fn forward_offset_moves_the_box_onto_the_leader() {
        let mut scene = road();
        // 4 m ego: a stop at x = 27.5 puts its front at 29.5; the car's rear at 29.8.
        scene.agents.push(parked_car(31.8));
        let stop: Vec<Point> = [5.0, 10.0, 15.0, 20.0, 25.0, 27.5]
            .iter()
            .map(|x| [*x, 0.0])
            .collect();
        let centred = PdmsConfig::default();
        assert_eq!(components(&centred, &scene, &stop, 30.0).nc, 1.0);
        let forward = PdmsConfig {
            ego_forward_offset: 0.5,
            ..PdmsConfig::default()
        };
        assert_eq!(components(&forward, &scene, &stop, 30.0).nc, 0.0);
        // Nothing near: the offset changes nothing.
        assert_eq!(components(&forward, &road(), &cruise(), 30.0).score(), 1.0);
    }
}
