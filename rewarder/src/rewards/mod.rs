//! The composite per-mode reward of paper §"Planning Loss for Diverse and Consistent
//! Trajectories": r(τ̂ₘ) = λ_div·r_div + λ_safe·r_safe + λ_TC·r_TC + λ_LK·r_LK (+ λ_PDMS·r_PDMS).
//!
//! Every term is on a unit scale before it is weighted (issue #12): r_div ∈ [0, 1] and
//! r_TC ∈ [−1, 0] are the metre-valued terms normalised by trajectory magnitude as the paper's
//! Div^(t) is (see `diversity`), r_safe ∈ [−1, 0], r_LK ∈ {0, 1}, r_PDMS ∈ [0, 1], and the
//! optional drivable-area term r_DAC ∈ {0, 1} (PDMS's DAC alone: every ego box inside the road,
//! which is what `diver eval`'s mode feasibility asks of a mode; r_LK only asks the waypoints to
//! stay within τ_LK of a centerline, so a mode that changes lanes is punished like one that
//! leaves the road, and PDMS multiplies DAC with progress, which pulls every mode to the
//! fastest). Likewise the optional r_NC ∈ {0, 1} (PDMS's NC alone: no ego box overlaps an
//! agent box, agents at constant velocity): r_safe measures from the waypoint, the ego's
//! centre, so with d_thresh = 1 m a 4.5 m long ego box already overlaps the car it is scored
//! safe against, and `diver eval`'s collision checks boxes. And r_TTC ∈ {0, 1} (PDMS's TTC
//! alone): the time headway to the agent ahead along the mode, which r_NC does not see until
//! the boxes touch. And r_EP ∈ [0, 1] (`progress`): progress as a share of the expert plan's,
//! capped at 1: it tells a creeping mode, which every other term scores like the expert's.
//! None is a column of the `rewards` tensor (the PDMS components are not either); they enter
//! `total`. We normalise instead of standardising each term within its group: GRPO already
//! standardises the total, and a per-term z-score would blow a near-constant term (one mode of
//! six leaving its lane) up to the same weight as a term that really varies, so λ would stop
//! meaning anything.

pub mod consistency;
pub mod diversity;
pub mod lane_keeping;
pub mod pdms;
pub mod progress;
pub mod safety;

use serde::{Deserialize, Serialize};

use crate::geometry::{Agent, Point};
pub use pdms::{PdmsComponents, PdmsConfig};

/// Number of columns of the published `rewards` tensor: r_div, r_safe, r_tc, r_lk, r_pdms, total.
pub const REWARD_COLUMNS: usize = 6;

/// Reward weights and thresholds (paper defaults; λ_PDMS is the optional PDM-score term).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default)]
pub struct RewardConfig {
    pub lambda_div: f32,
    pub lambda_safe: f32,
    pub lambda_tc: f32,
    pub lambda_lk: f32,
    pub lambda_pdms: f32,
    /// Weight of r_DAC, the drivable-area compliance of the ego boxes (0: off, the paper's).
    pub lambda_dac: f32,
    /// Weight of r_NC, no ego-box collision with a (constant-velocity) agent box (0: off).
    pub lambda_nc: f32,
    /// Weight of r_TTC, PDMS's time-to-collision alone: at every waypoint the ego box, carried
    /// on at the mode's own velocity for `pdms.ttc_horizon` (1 s), meets no agent ahead of it,
    /// i.e. the mode keeps a time headway to the car in front (0: off). r_NC only sees boxes
    /// that already overlap, so a mode that closes up to a bumper's length of the leader
    /// scores like one that keeps its distance.
    pub lambda_ttc: f32,
    /// Count r_div only for a mode that passes PDMS's NC and DAC (no ego box on an agent's, all
    /// inside the road): diversity bought with a mode that runs into the car ahead or leaves the
    /// road earns nothing (issue #12's target is diverse modes that stay drivable). With
    /// additive λ_NC / λ_DAC terms GRPO still trades a collision for spread whenever λ_div·r_div
    /// outweighs them; the gate removes that trade. Off by default (the paper's r_div). The
    /// r_div column of the published `rewards` tensor is then the gated value.
    pub feasible_div: bool,
    /// Weight of r_EP, progress as a share of the expert plan's (see `progress`; 0: off, the
    /// paper's).
    pub lambda_ep: f32,
    /// Weight of r_CL, the episode's outcome credited to the executed mode of its last plans
    /// (`crate::outcome`; 0: off, the paper's). It is added to the executed mode's total when
    /// the learner trains, not at ingest, so the published `rewards` rows never include it.
    pub lambda_cl: f32,
    /// Which plans r_CL credits and what it measures the outcome against.
    pub outcome: crate::outcome::OutcomeConfig,
    /// Expert progress (m) below which r_EP asks for none (the expert waits).
    pub ep_min_m: f32,
    /// Safety margin `d_thresh` (m) of r_safe.
    pub d_thresh: f32,
    /// Lane-keeping distance threshold τ_LK (m).
    pub tau_lk: f32,
    /// Lane-keeping run-length threshold δ_LK (waypoints).
    pub delta_lk: usize,
    /// Move agents to each waypoint's time in `D_safe` (false freezes them where they are now).
    pub predict_agents: bool,
    /// How r_safe, r_NC and PDMS's collision terms see the agents ahead.
    pub agent_forecast: AgentForecastKind,
    /// ε (m per waypoint) of the r_div and r_TC normalisations: lengths below it count as
    /// noise, so a stopped ego's jitter is not full diversity.
    pub norm_eps_m: f32,
    pub pdms: PdmsConfig,
}

impl Default for RewardConfig {
    fn default() -> Self {
        Self {
            lambda_div: 0.5,
            lambda_safe: 0.3,
            lambda_tc: 0.1,
            lambda_lk: 0.1,
            lambda_pdms: 0.0,
            lambda_dac: 0.0,
            lambda_nc: 0.0,
            lambda_ttc: 0.0,
            feasible_div: false,
            lambda_ep: 0.0,
            lambda_cl: 0.0,
            outcome: crate::outcome::OutcomeConfig::default(),
            ep_min_m: 1.0,
            d_thresh: 1.0,
            tau_lk: 0.5,
            delta_lk: 4,
            predict_agents: true,
            agent_forecast: AgentForecastKind::default(),
            norm_eps_m: 1.0,
            pdms: PdmsConfig::default(),
        }
    }
}

impl RewardConfig {
    /// Whether r_CL is on: the learner then holds rollouts for their episodes' outcomes.
    pub fn credits_outcomes(&self) -> bool {
        self.lambda_cl != 0.0
    }
}

/// Where the rewards' agents come from.
#[derive(Debug, Clone, Copy, Default, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum AgentForecastKind {
    /// The world's own forecast (`agent_future` of the scene frame): every agent near the
    /// ego, replayed ones along their log, reactive ones by their own rules. Scenes without
    /// it (recordings from before it existed, the learner's own sampling) fall back to
    /// `constant_velocity`.
    #[default]
    World,
    /// The detections, extrapolated at constant velocity (the paper's r_safe as first built).
    ConstantVelocity,
}

/// What the rewards need to know about one scene, in the ego frame at planning time.
#[derive(Debug, Clone, Default)]
pub struct RewardScene {
    /// Valid detections only, extrapolated at constant velocity.
    pub agents: Vec<Agent>,
    /// The world's forecast of the agents, when the scene frame carries one
    /// ([`AgentForecastKind::World`] scores against these instead of `agents`).
    pub forecast: Option<Vec<Agent>>,
    /// Lane centerlines (valid points only).
    pub lanes: Vec<Vec<Point>>,
    /// Road boundaries (valid points only).
    pub edges: Vec<Vec<Point>>,
    /// The previously executed plan, time-aligned to the current waypoints, when there is one.
    pub prev_plan: Option<Vec<Point>>,
    /// The expert's plan for this scene (the GT), the reference of r_EP.
    pub expert_plan: Option<Vec<Point>>,
    /// Ego speed (m/s), length and width (m).
    pub ego_speed: f32,
    pub ego_length: f32,
    pub ego_width: f32,
    /// Route target point (ego frame); zero when unknown.
    pub target: Point,
    /// Waypoint spacing (s); waypoint k lies at (k + 1)·dt.
    pub dt: f32,
}

/// Every reward term of one mode, weighted total included (one row of the `rewards` tensor).
#[derive(Debug, Clone, Copy, Default, Serialize, PartialEq)]
pub struct ModeReward {
    pub div: f32,
    pub safe: f32,
    pub tc: f32,
    pub lk: f32,
    pub pdms: f32,
    pub total: f32,
    /// Longest run of waypoints farther than τ_LK from a lane centerline (input of r_LK).
    pub lk_run: usize,
    pub pdms_components: PdmsComponents,
    /// r_EP, progress as a share of the expert's (not a column of the `rewards` tensor).
    pub ep: f32,
    /// r_CL, the episode-outcome credit (the executed mode of a credited rollout only; 0
    /// otherwise; not a column of the `rewards` tensor).
    pub cl: f32,
}

impl ModeReward {
    /// The row `[r_div, r_safe, r_tc, r_lk, r_pdms, total]`.
    pub fn row(&self) -> [f32; REWARD_COLUMNS] {
        [self.div, self.safe, self.tc, self.lk, self.pdms, self.total]
    }
}

/// Rewards of all M modes of one scene (`modes[m]` has T waypoints).
pub fn score_modes(
    cfg: &RewardConfig,
    scene: &RewardScene,
    modes: &[Vec<Point>],
) -> Vec<ModeReward> {
    let with_forecast;
    let scene = match (&scene.forecast, cfg.agent_forecast) {
        (Some(agents), AgentForecastKind::World) => {
            with_forecast = RewardScene {
                agents: agents.clone(),
                forecast: None,
                ..scene.clone()
            };
            &with_forecast
        }
        _ => scene,
    };
    let div = diversity::per_mode_normalised(modes, cfg.norm_eps_m);
    let progress_ref = pdms::max_progress(scene, modes);
    modes
        .iter()
        .zip(div)
        .map(|(mode, div)| {
            let safe = safety::reward(scene, mode, cfg.d_thresh, cfg.predict_agents);
            let tc = scene.prev_plan.as_deref().map_or(0.0, |prev| {
                consistency::normalised(mode, prev, cfg.norm_eps_m)
            });
            let lk_run = lane_keeping::off_lane_run(mode, &scene.lanes, cfg.tau_lk);
            let lk = lane_keeping::reward_from_run(lk_run, cfg.delta_lk, scene.lanes.is_empty());
            let pdms_components = pdms::components(&cfg.pdms, scene, mode, progress_ref);
            let pdms = pdms_components.score();
            let div = if cfg.feasible_div {
                div * pdms_components.nc * pdms_components.dac
            } else {
                div
            };
            let ep = progress::reward(scene, mode, cfg.ep_min_m);
            let total = cfg.lambda_div * div
                + cfg.lambda_safe * safe
                + cfg.lambda_tc * tc
                + cfg.lambda_lk * lk
                + cfg.lambda_pdms * pdms
                + cfg.lambda_dac * pdms_components.dac
                + cfg.lambda_nc * pdms_components.nc
                + cfg.lambda_ttc * pdms_components.ttc
                + cfg.lambda_ep * ep;
            ModeReward {
                div,
                safe,
                tc,
                lk,
                pdms,
                total,
                lk_run,
                pdms_components,
                ep,
                cl: 0.0,
            }
        })
        .collect()
}

/// Adds r_CL to the executed mode of a credited rollout: `rows[chosen].cl = credit` and its
/// total grows by λ_CL·credit. The other modes were not executed, so the episode says nothing
/// about them; GRPO's group normalisation turns the one shifted total into an advantage of the
/// executed mode against its siblings.
pub fn credit_outcome(cfg: &RewardConfig, rows: &mut [ModeReward], chosen: usize, credit: f32) {
    if let Some(r) = rows.get_mut(chosen) {
        r.cl = credit;
        r.total += cfg.lambda_cl * credit;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn outcome_credit_moves_only_the_executed_mode() {
        let cfg = RewardConfig {
            lambda_cl: 0.5,
            ..RewardConfig::default()
        };
        let modes = [vec![[1.0, 0.0], [2.0, 0.0]], vec![[1.0, 0.5], [2.0, 1.0]]];
        let before = score_modes(&cfg, &RewardScene::default(), &modes);
        let mut rows = before.clone();
        credit_outcome(&cfg, &mut rows, 1, -0.4);
        assert_eq!(rows[0], before[0]);
        assert!((rows[1].total - (before[1].total - 0.2)).abs() < 1e-6);
        assert_eq!(rows[1].cl, -0.4);
        // A chosen index past the modes changes nothing.
        let mut same = before.clone();
        credit_outcome(&cfg, &mut same, 7, -0.4);
        assert_eq!(same, before);
    }

    #[test]
    fn total_is_the_weighted_sum() {
        let cfg = RewardConfig {
            lambda_pdms: 0.2,
            lambda_dac: 0.4,
            lambda_nc: 0.3,
            lambda_ttc: 0.7,
            lambda_ep: 0.6,
            ..RewardConfig::default()
        };
        let scene = RewardScene {
            expert_plan: Some((1..=6).map(|k| [2.0 * k as f32, 0.0]).collect()),
            target: [40.0, 0.0],
            lanes: vec![vec![[-10.0, 0.0], [50.0, 0.0]]],
            edges: vec![vec![[-10.0, -1.5], [50.0, -1.5]]],
            prev_plan: Some((1..=6).map(|k| [k as f32, 0.0]).collect()),
            ego_speed: 2.0,
            ego_length: 4.0,
            ego_width: 1.8,
            dt: 0.5,
            ..RewardScene::default()
        };
        let modes: Vec<Vec<Point>> = (0..3)
            .map(|m| (1..=6).map(|k| [k as f32, m as f32]).collect())
            .collect();
        for r in score_modes(&cfg, &scene, &modes) {
            let want = 0.5 * r.div
                + 0.3 * r.safe
                + 0.1 * r.tc
                + 0.1 * r.lk
                + 0.2 * r.pdms
                + 0.4 * r.pdms_components.dac
                + 0.3 * r.pdms_components.nc
                + 0.7 * r.pdms_components.ttc
                + 0.6 * r.ep;
            assert!((r.total - want).abs() < 1e-6);
            // Every mode goes 6 m against the expert's 12 m.
            assert!((r.ep - 0.5).abs() < 1e-6, "{}", r.ep);
            assert_eq!(r.row()[5], r.total);
        }
    }

    /// Straight lanes and edges along x (at the given y), a 4.5 × 1.9 m ego, waypoints 0.5 s apart.
    fn straight_road(lane_ys: &[f32], edge_ys: &[f32], ego_speed: f32) -> RewardScene {
        let line = |y: &f32| vec![[-10.0, *y], [80.0, *y]];
        RewardScene {
            lanes: lane_ys.iter().map(line).collect(),
            edges: edge_ys.iter().map(line).collect(),
            ego_speed,
            ego_length: 4.5,
            ego_width: 1.9,
            dt: 0.5,
            ..RewardScene::default()
        }
    }

    /// A parked car, 4.5 × 1.9 m, centred 12 m ahead on the ego's line.
    fn parked_at_12m() -> Agent {
        Agent {
            pose: crate::geometry::OrientedBox {
                center: [12.0, 0.0],
                yaw: 0.0,
                length: 4.5,
                width: 1.9,
            },
            velocity: [0.0, 0.0],
            future: None,
        }
    }

    /// r_DAC tells a lane change (still on the road) from a drift across the road edge, which
    /// r_LK does not: both leave their lane for more than δ_LK waypoints.
    #[test]
    fn drivable_area_term_separates_lane_change_from_leaving_the_road() {
        let scene = RewardScene {
            target: [40.0, 0.0],
            ..straight_road(&[0.0, 3.5], &[-1.75, 5.25], 8.0)
        };
        let path = |y_end: f32| -> Vec<Point> {
            (1..=6)
                .map(|k| [4.0 * k as f32, y_end * (k as f32 / 6.0).min(1.0)])
                .collect()
        };
        let modes = vec![path(3.5), path(-3.5)];
        let off = score_modes(&RewardConfig::default(), &scene, &modes);
        let cfg = RewardConfig {
            lambda_dac: 0.5,
            ..RewardConfig::default()
        };
        let on = score_modes(&cfg, &scene, &modes);
        let (change, drift) = (&on[0], &on[1]);
        assert_eq!(
            (change.pdms_components.dac, drift.pdms_components.dac),
            (1.0, 0.0)
        );
        assert_eq!((change.lk, drift.lk), (0.0, 0.0), "r_LK punishes both");
        assert!((change.total - off[0].total - 0.5).abs() < 1e-6);
        assert!((drift.total - off[1].total).abs() < 1e-6);
    }

    /// r_NC sees the ego box reach a parked car that r_safe, measured from the ego's centre,
    /// scores as safe.
    #[test]
    fn no_collision_term_checks_the_ego_box() {
        let scene = RewardScene {
            agents: vec![parked_at_12m()],
            ..straight_road(&[0.0], &[-5.0, 5.0], 4.0)
        };
        // Stopping with the centre 1.15 m short of the car's rear (its front 1.1 m into it),
        // and stopping well short.
        let stop = |xs: [f32; 6]| xs.iter().map(|x| [*x, 0.0]).collect::<Vec<Point>>();
        let modes = vec![
            stop([2.0, 4.0, 6.0, 8.0, 8.6, 8.6]),
            stop([1.5, 3.0, 4.0, 4.0, 4.0, 4.0]),
        ];
        let cfg = RewardConfig {
            lambda_nc: 0.5,
            ..RewardConfig::default()
        };
        let off = score_modes(&RewardConfig::default(), &scene, &modes);
        let on = score_modes(&cfg, &scene, &modes);
        assert_eq!(
            (on[0].safe, on[1].safe),
            (0.0, 0.0),
            "r_safe sees no danger"
        );
        assert_eq!(
            (on[0].pdms_components.nc, on[1].pdms_components.nc),
            (0.0, 1.0)
        );
        assert!((on[0].total - off[0].total).abs() < 1e-6);
        assert!((on[1].total - off[1].total - 0.5).abs() < 1e-6);
    }

    /// r_TTC tells a mode that closes up to the car ahead (boxes 0.5 m apart, never touching)
    /// from one that stops a second's travel short: r_NC scores both collision-free.
    #[test]
    fn time_to_collision_term_sees_the_gap_to_the_leader() {
        let scene = RewardScene {
            agents: vec![parked_at_12m()],
            ..straight_road(&[0.0], &[-5.0, 5.0], 8.0)
        };
        // The parked car's rear is at 9.75 m; a 4.5 m ego centred at x has its front at x + 2.25.
        let stop = |xs: [f32; 6]| xs.iter().map(|x| [*x, 0.0]).collect::<Vec<Point>>();
        // Braking from 8 m/s to a stop at 7 m (front 0.5 m short): at 5.5 m it still moves at
        // 5 m/s, and carried on for 1 s at that velocity its box reaches the car.
        let close = stop([3.0, 5.5, 6.5, 7.0, 7.0, 7.0]);
        // Braking to a stop at 2 m (front 5.5 m short).
        let short = stop([1.5, 2.0, 2.0, 2.0, 2.0, 2.0]);
        let cfg = RewardConfig {
            lambda_ttc: 0.5,
            ..RewardConfig::default()
        };
        let off = score_modes(
            &RewardConfig::default(),
            &scene,
            &[close.clone(), short.clone()],
        );
        let on = score_modes(&cfg, &scene, &[close, short]);
        assert_eq!(
            (on[0].pdms_components.nc, on[1].pdms_components.nc),
            (1.0, 1.0),
            "no box overlaps"
        );
        assert_eq!(
            (on[0].pdms_components.ttc, on[1].pdms_components.ttc),
            (0.0, 1.0)
        );
        assert!((on[0].total - off[0].total).abs() < 1e-6);
        assert!((on[1].total - off[1].total - 0.5).abs() < 1e-6);
    }

    /// With `feasible_div`, a mode that spreads into the parked car ahead (or off the road)
    /// earns no diversity; the feasible ones keep theirs.
    #[test]
    fn feasible_div_gives_no_diversity_to_an_infeasible_mode() {
        let scene = RewardScene {
            agents: vec![parked_at_12m()],
            ..straight_road(&[0.0], &[-5.0, 5.0], 4.0)
        };
        let line = |v: f32| {
            (1..=6)
                .map(|k| [v * k as f32 * 0.5, 0.0])
                .collect::<Vec<Point>>()
        };
        // Standing, creeping to 3 m, and driving into the car (12 m at 3 s).
        let modes = vec![line(0.0), line(1.0), line(4.0)];
        let plain = score_modes(&RewardConfig::default(), &scene, &modes);
        let cfg = RewardConfig {
            feasible_div: true,
            ..RewardConfig::default()
        };
        let gated = score_modes(&cfg, &scene, &modes);
        assert!(plain.iter().all(|r| r.div > 0.0));
        assert_eq!(gated[2].pdms_components.nc, 0.0);
        assert_eq!(gated[2].div, 0.0);
        assert_eq!((gated[0].div, gated[1].div), (plain[0].div, plain[1].div));
        assert!(gated[2].total < plain[2].total);
    }

    /// With the world's forecast, r_NC and r_safe score against where the agents will be: a
    /// car in the next lane that cuts in (straight on at constant velocity) and a stopped car
    /// ahead that pulls away (a wall at constant velocity). `constant_velocity` ignores the
    /// forecast.
    #[test]
    fn world_forecast_replaces_constant_velocity() {
        use crate::geometry::{Forecast, OrientedBox};
        let b = |x: f32, y: f32| OrientedBox {
            center: [x, y],
            yaw: 0.0,
            length: 4.5,
            width: 1.9,
        };
        let samples = |f: &dyn Fn(f32) -> [f32; 2]| -> Vec<Option<OrientedBox>> {
            (0..=6)
                .map(|k| {
                    let [x, y] = f(k as f32 * 0.5);
                    Some(b(x, y))
                })
                .collect()
        };
        // Ego straight on at 8 m/s along y = 0.
        let mode: Vec<Point> = (1..=6).map(|k| [4.0 * k as f32, 0.0]).collect();
        // Beside the ego at 8 m/s in the left lane, cutting in over 1.5 s.
        let cut_in = Agent {
            pose: b(2.0, 3.5),
            velocity: [8.0, 0.0],
            future: Some(Forecast {
                dt: 0.5,
                boxes: samples(&|t| [2.0 + 8.0 * t, 3.5 * (1.0 - t / 1.5).max(0.0)]),
            }),
        };
        // Stopped 12 m ahead, then pulling away at 4 m/s².
        let pull_away = Agent {
            pose: b(12.0, 0.0),
            velocity: [0.0, 0.0],
            future: Some(Forecast {
                dt: 0.5,
                boxes: samples(&|t| [12.0 + 2.0 * t * t + 8.0 * t, 0.0]),
            }),
        };
        let world = RewardConfig {
            lambda_nc: 0.5,
            agent_forecast: AgentForecastKind::World,
            ..RewardConfig::default()
        };
        let cv = RewardConfig {
            agent_forecast: AgentForecastKind::ConstantVelocity,
            ..world.clone()
        };
        for (agent, nc_world, nc_cv) in [(cut_in, 0.0, 1.0), (pull_away, 1.0, 0.0)] {
            let detected = Agent {
                future: None,
                ..agent.clone()
            };
            let scene = RewardScene {
                agents: vec![detected],
                forecast: Some(vec![agent]),
                ..straight_road(&[0.0, 3.5], &[-1.75, 5.25], 8.0)
            };
            let w = &score_modes(&world, &scene, std::slice::from_ref(&mode))[0];
            let c = &score_modes(&cv, &scene, std::slice::from_ref(&mode))[0];
            assert_eq!(
                (w.pdms_components.nc, c.pdms_components.nc),
                (nc_world, nc_cv)
            );
            // r_safe agrees in direction: closer than d_thresh somewhere only where it collides.
            assert_eq!(w.safe < 0.0, nc_world == 0.0, "world r_safe {}", w.safe);
            assert_eq!(c.safe < 0.0, nc_cv == 0.0, "cv r_safe {}", c.safe);
            // Without a forecast in the scene, both kinds score the detections.
            let bare = RewardScene {
                forecast: None,
                ..scene.clone()
            };
            let wb = &score_modes(&world, &bare, std::slice::from_ref(&mode))[0];
            assert_eq!(wb.row(), c.row());
        }
    }

    /// Every term of every mode lies in its unit range on constructed scenes: a wide fan of
    /// modes (raw r_div ≈ 30 m), a parked car in the way, a previous plan far off, modes that
    /// leave the lane, and a stopped ego.
    #[test]
    fn every_term_is_in_its_unit_range() {
        let parked = parked_at_12m();
        let scene = |agents: Vec<Agent>, prev: Option<Vec<Point>>, speed: f32| RewardScene {
            agents,
            lanes: vec![vec![[-10.0, 0.0], [80.0, 0.0]]],
            edges: vec![
                vec![[-10.0, -1.8], [80.0, -1.8]],
                vec![[-10.0, 5.2], [80.0, 5.2]],
            ],
            prev_plan: prev,
            ego_speed: speed,
            ego_length: 4.5,
            ego_width: 1.9,
            target: [40.0, 0.0],
            dt: 0.5,
            forecast: None,
            // The expert goes 20 m in 3 s: the reversing and the stopped modes lag it.
            expert_plan: Some((1..=6).map(|k| [20.0 * k as f32 / 6.0, 0.0]).collect()),
        };
        let fan = |speed: f32, spread: f32| -> Vec<Vec<Point>> {
            (0..6)
                .map(|m| {
                    (1..=6)
                        .map(|k| {
                            let t = k as f32 * 0.5;
                            [speed * t, (m as f32 - 2.5) * spread * t]
                        })
                        .collect()
                })
                .collect()
        };
        let cfg = RewardConfig {
            lambda_pdms: 0.1,
            lambda_ep: 0.2,
            ..RewardConfig::default()
        };
        let far_prev: Vec<Point> = (1..=6).map(|k| [k as f32, 60.0]).collect();
        // Three modes ahead, three reversing: farther apart than they reach.
        let mut opposite = fan(8.0, 0.0)[..3].to_vec();
        opposite.extend(fan(-8.0, 0.0)[..3].iter().cloned());
        assert!(
            diversity::scene_level(&fan(10.0, 6.0)) > 10.0,
            "raw r_div is metres"
        );
        let cases = [
            (
                scene(vec![parked.clone()], Some(far_prev.clone()), 10.0),
                fan(10.0, 6.0),
            ),
            (scene(vec![], None, 10.0), fan(10.0, 0.0)),
            (scene(vec![], None, 8.0), opposite),
            (scene(vec![parked], Some(far_prev), 0.0), fan(0.0, 0.3)),
            (
                scene(vec![], Some(fan(8.0, 0.0)[0].clone()), 8.0),
                fan(8.0, 1.0),
            ),
        ];
        let mut saw_full_div = false;
        let mut saw_unsafe = false;
        let mut saw_off_lane = false;
        let mut saw_inconsistent = false;
        let mut saw_lagging = false;
        for (scene, modes) in &cases {
            for r in score_modes(&cfg, scene, modes) {
                assert!((0.0..=1.0).contains(&r.div), "r_div {}", r.div);
                assert!((-1.0..=0.0).contains(&r.safe), "r_safe {}", r.safe);
                assert!((-1.0..=0.0).contains(&r.tc), "r_tc {}", r.tc);
                assert!(r.lk == 0.0 || r.lk == 1.0, "r_lk {}", r.lk);
                assert!((0.0..=1.0).contains(&r.pdms), "r_pdms {}", r.pdms);
                assert!((0.0..=1.0).contains(&r.ep), "r_ep {}", r.ep);
                let bound = cfg.lambda_div + cfg.lambda_lk + cfg.lambda_pdms + cfg.lambda_ep;
                assert!(r.total.abs() <= bound + cfg.lambda_safe + cfg.lambda_tc);
                saw_full_div |= r.div == 1.0;
                saw_unsafe |= r.safe < 0.0;
                saw_off_lane |= r.lk == 0.0;
                saw_inconsistent |= r.tc == -1.0;
                saw_lagging |= r.ep == 0.0;
            }
        }
        // The cases reach the ends of the ranges (the test is not vacuous).
        assert!(saw_full_div && saw_unsafe && saw_off_lane && saw_inconsistent && saw_lagging);
    }
}
