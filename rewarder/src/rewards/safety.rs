//! Safety reward r_safe (paper §"Safety Reward"):
//! r_safe(τ̂) = −(1/T) Σₜ 𝟙[D_safe(x̂ₜ) < d_thresh], with D_safe the distance to the nearest agent
//! box (forecast to the waypoint's time) or road edge.

use super::RewardScene;
use crate::geometry::{DistanceField, Point};

/// Fraction of waypoints closer than `d_thresh` to an obstacle, negated.
pub fn reward(scene: &RewardScene, traj: &[Point], d_thresh: f32, predict_agents: bool) -> f32 {
    if traj.is_empty() {
        return 0.0;
    }
    let field = DistanceField {
        agents: &scene.agents,
        edges: &scene.edges,
        predict_agents,
    };
    let close = traj
        .iter()
        .enumerate()
        .filter(|(k, p)| field.distance(**p, (*k + 1) as f32 * scene.dt) < d_thresh)
        .count();
    -(close as f32) / traj.len() as f32
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::{Agent, OrientedBox};

    #[test]
    fn hand_computed() {
        // A parked car whose box spans x ∈ [8, 12], y ∈ [-1, 1]; a curb at y = -3.
        let scene = RewardScene {
            agents: vec![Agent {
                pose: OrientedBox {
                    center: [10.0, 0.0],
                    yaw: 0.0,
                    length: 4.0,
                    width: 2.0,
                },
                velocity: [0.0, 0.0],
                future: None,
            }],
            edges: vec![vec![[-5.0, -3.0], [30.0, -3.0]]],
            dt: 0.5,
            ..RewardScene::default()
        };
        // Distances: (2,0) → 6; (7.5,0) → 0.5 (close); (9,2.5) → 1.5; (13,0) → 1.0 (not < 1);
        // (16,-2.2) → 0.8 to the curb (close); (20,0) → 3.
        let traj = [
            [2.0, 0.0],
            [7.5, 0.0],
            [9.0, 2.5],
            [13.0, 0.0],
            [16.0, -2.2],
            [20.0, 0.0],
        ];
        let r = reward(&scene, &traj, 1.0, true);
        assert!((r - (-2.0 / 6.0)).abs() < 1e-6, "{r}");
        assert_eq!(reward(&RewardScene::default(), &traj, 1.0, true), 0.0);
    }

    #[test]
    fn moving_agent_is_forecast() {
        // An oncoming car at x = 20 driving at −10 m/s reaches x = 10 after 1 s.
        let scene = RewardScene {
            agents: vec![Agent {
                pose: OrientedBox {
                    center: [20.0, 0.0],
                    yaw: 0.0,
                    length: 4.0,
                    width: 2.0,
                },
                velocity: [-10.0, 0.0],
                future: None,
            }],
            dt: 0.5,
            ..RewardScene::default()
        };
        let traj = [[5.0, 0.0], [10.0, 0.0]];
        assert_eq!(reward(&scene, &traj, 1.0, true), -0.5);
        assert_eq!(reward(&scene, &traj, 1.0, false), 0.0);
    }
}
