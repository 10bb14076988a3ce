//! Frenet lattice. Each candidate follows a target lane's centerline `path`: the longitudinal
//! profile reaches its target speed with a bounded constant acceleration, the lateral offset
//! moves from the ego's current offset to the target offset along a quintic with zero end
//! velocity and acceleration. Candidates are sampled every world step, checked every
//! `check_dt` against the agents' predicted boxes, against the drivable area and against the
//! bicycle's curvature limit, and ranked by a cost on speed, offset, lane, comfort and clearance.
//! Beside them, one tracking candidate per lane and speed class drives the bicycle itself along
//! the lane (pure pursuit), for corners tighter than the car can follow exactly.

use diver_geom::{OrientedBox, P2, Polyline, Se2, metrics};

use crate::world::{Behaviour, World};

#[derive(Debug, Clone, PartialEq)]
pub struct ExpertConfig {
    /// Number of reference trajectories (K ≥ 6).
    pub k_refs: usize,
    /// Target speeds as fractions of the route's cruise speed; a negative entry is an
    /// emergency stop at `max_decel`.
    pub speed_fractions: Vec<f64>,
    /// Lateral offsets (m) from the target lane's centerline.
    pub offsets: Vec<f64>,
    /// Duration of the lateral move at the current speed (s); the move spans
    /// max(10 m, v·lateral_time) of arc length.
    pub lateral_time: f64,
    /// Largest acceleration / deceleration a profile uses (m/s²).
    pub max_accel: f64,
    pub max_decel: f64,
    /// Two references must be at least this far apart at some waypoint (m).
    pub min_distinct: f64,
    /// Extra clearance (m) added around the ego box in the collision check.
    pub margin: f64,
    /// Extra longitudinal clearance per m/s of ego speed (s) in the collision check.
    pub speed_margin: f64,
    /// Time between collision checks (s).
    pub check_dt: f64,
    /// How far ahead (s) candidates are checked against the agents, past the plan's own
    /// horizon (each candidate continues its speed profile). With only the 3 s of the plan a
    /// crossing vehicle 20 m out was invisible, the ego crept into the conflict zone, and once
    /// the vehicle came in range no plan could leave it in time.
    pub check_horizon: f64,
}

impl Default for ExpertConfig {
    fn default() -> Self {
        Self {
            k_refs: 6,
            speed_fractions: vec![-1.0, 0.0, 0.25, 0.45, 0.65, 0.85, 1.0, 1.2],
            offsets: vec![-0.6, 0.0, 0.6],
            lateral_time: 3.0,
            max_accel: 2.0,
            max_decel: 6.0,
            min_distinct: 1.0,
            margin: 0.25,
            speed_margin: 0.3,
            check_dt: 0.2,
            check_horizon: 6.0,
        }
    }
}

/// Which lane a candidate targets.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum TargetLane {
    Route,
    /// The lane the ego is in, where that is not the route's.
    Current,
    Left,
    Right,
}

/// A manoeuvre = target lane × speed class; lateral offsets are variants of one manoeuvre.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct Manoeuvre {
    pub lane: TargetLane,
    pub speed: usize,
}

#[derive(Debug, Clone)]
pub struct Candidate {
    pub manoeuvre: Manoeuvre,
    pub offset: f64,
    /// World poses every world step (dt) from dt to the check horizon (the plan's horizon
    /// is its first `horizon · substeps` entries).
    pub fine: Vec<Se2>,
    /// Ego-frame waypoints at plan_dt, 2·plan_dt, …
    pub waypoints: Vec<P2>,
    pub cost: f64,
    pub collision: bool,
    /// Time (s) of the first predicted overlap with an agent (infinite if none).
    pub collision_t: f64,
    pub off_road: bool,
    pub kinematic_ok: bool,
}

impl Candidate {
    pub fn feasible(&self) -> bool {
        !self.collision && !self.off_road && self.kinematic_ok
    }
}

#[derive(Debug, Clone)]
pub struct ExpertOutput {
    /// The ground-truth future (ego frame, T waypoints).
    pub gt: Vec<P2>,
    /// K reference trajectories; the first `n_valid` are feasible and pairwise distinct.
    pub refs: Vec<Vec<P2>>,
    pub n_valid: usize,
    /// Whether the GT came from the lattice (false: recorded log).
    pub gt_from_lattice: bool,
    pub gt_feasible: bool,
    pub candidates: Vec<Candidate>,
}

/// Lateral position of a quintic from (d0, v0, 0) to (d1, 0, 0) over `tl`, at time `t`.
fn quintic(d0: f64, v0: f64, d1: f64, tl: f64, t: f64) -> f64 {
    if t >= tl {
        return d1;
    }
    // d(t) = d0 + v0 t + c3 t³ + c4 t⁴ + c5 t⁵ with d(T)=d1, d'(T)=0, d''(T)=0.
    let (t2, t3, t4, t5) = (tl * tl, tl.powi(3), tl.powi(4), tl.powi(5));
    let a = d1 - d0 - v0 * tl;
    let b = -v0;
    let c = 0.0;
    let c3 = (10.0 * a - 4.0 * b * tl + 0.5 * c * t2) / t3;
    let c4 = (-15.0 * a + 7.0 * b * tl - c * t2) / t4;
    let c5 = (6.0 * a - 3.0 * b * tl + 0.5 * c * t2) / t5;
    d0 + v0 * t + c3 * t.powi(3) + c4 * t.powi(4) + c5 * t.powi(5)
}

/// Slope dd/dx of the same quintic at `t` (zero once the move is done).
fn quintic_slope(d0: f64, v0: f64, d1: f64, tl: f64, t: f64) -> f64 {
    if t >= tl {
        return 0.0;
    }
    let a = d1 - d0 - v0 * tl;
    let b = -v0;
    let c3 = (10.0 * a - 4.0 * b * tl) / tl.powi(3);
    let c4 = (-15.0 * a + 7.0 * b * tl) / tl.powi(4);
    let c5 = (6.0 * a - 3.0 * b * tl) / tl.powi(5);
    v0 + 3.0 * c3 * t * t + 4.0 * c4 * t.powi(3) + 5.0 * c5 * t.powi(4)
}

/// How far (m) a neighbour lane may be from the route 30 m ahead to serve as a target lane.
const MAX_NEIGHBOUR_DIVERGENCE: f64 = 6.0;

/// Candidate target lanes: the route path, the ego's own lane where that is not the route
/// (half-way through an overtake), and the same-direction neighbours of the ego's lane.
fn target_paths(world: &World) -> Vec<(TargetLane, Polyline)> {
    let mut out = vec![(TargetLane::Route, world.route.path.clone())];
    let map = &world.map;
    let ego = world.ego.pose.position();
    let Some(lp) = map.locate(ego, world.ego.pose.yaw) else {
        return out;
    };
    for (lane, id) in [
        (TargetLane::Current, Some(lp.lane)),
        (TargetLane::Left, map.graph.left[lp.lane]),
        (TargetLane::Right, map.graph.right[lp.lane]),
    ] {
        let Some(n) = id else { continue };
        let seq = map.graph.follow(n, lp.s + 120.0, |_| 0);
        let Some(p) = map.path_centerline(&seq) else {
            continue;
        };
        // A lane that leaves the route (another exit of a roundabout, a lane that turns off)
        // is no alternative: following it took the ego tens of metres off its route, where
        // no candidate could bring it back.
        let ahead = p.point_at((p.project(ego).s + 30.0).min(p.length()));
        let off_route = world.route.path.distance_to(ahead);
        let same_as_route = lane == TargetLane::Current && off_route < 1.0;
        if off_route <= MAX_NEIGHBOUR_DIVERGENCE && !same_as_route {
            out.push((lane, p));
        }
    }
    out
}

/// Runs the lattice for the world's current state.
pub fn plan(world: &World, cfg: &ExpertConfig) -> ExpertOutput {
    let wc = &world.cfg;
    let dt = wc.dt;
    let n_plan = wc.horizon * wc.substeps();
    let n_fine = n_plan.max((cfg.check_horizon / dt).round() as usize);
    let per_wp = wc.substeps();
    let v_des = world.route.speed;
    let ego = world.ego;
    let pose = ego.pose;
    let vp = &wc.vehicle;
    let check_every = ((cfg.check_dt / dt).round() as usize).max(1);
    let n_checks = n_fine / check_every;
    // Agents that can matter within the horizon.
    let reach = 20.0 + (ego.speed + 15.0) * n_fine as f64 * dt;
    let near: Vec<usize> = world
        .agents
        .iter()
        .enumerate()
        .filter(|(_, a)| a.active && (a.pose.position() - pose.position()).norm() < reach)
        .map(|(i, _)| i)
        .collect();
    let predictions: Vec<Vec<OrientedBox>> = near
        .iter()
        .map(|&i| {
            let a = &world.agents[i];
            predict_agent(a, world, cfg.check_dt, n_checks)
                .iter()
                .map(|p| OrientedBox::from_pose(p, a.length, a.width, 0.0))
                .collect()
        })
        .collect();
    // A candidate from its poses every `dt`: the plan's waypoints in the ego frame, then the
    // checks and the cost.
    let candidate = |manoeuvre: Manoeuvre, offset: f64, fine: Vec<Se2>, n_on_path: usize| {
        let waypoints = (1..=wc.horizon)
            .map(|j| pose.to_local(fine[j * per_wp - 1].position()))
            .collect();
        evaluate(
            world,
            cfg,
            manoeuvre,
            offset,
            fine,
            waypoints,
            &predictions,
            check_every,
            n_on_path,
            v_des,
            vp,
        )
    };
    let mut candidates = Vec::new();
    for (lane, path) in target_paths(world) {
        let pr = path.project(pose.position());
        let heading_err = diver_geom::wrap_angle(pose.yaw - path.heading_at(pr.s));
        let vs = ego.speed * heading_err.cos();
        // The lateral move is a quintic in arc length (not time), so a stopping candidate
        // does not keep swerving at walking pace.
        let slope = heading_err.tan().clamp(-1.0, 1.0);
        let base_len = (vs.max(3.0) * cfg.lateral_time).max(10.0);
        for (si, frac) in cfg.speed_fractions.iter().enumerate() {
            let v_target = frac.max(0.0) * v_des;
            let a = if *frac < 0.0 {
                -cfg.max_decel
            } else {
                ((v_target - vs) / 2.0).clamp(-cfg.max_decel, cfg.max_accel)
            };
            for &offset in &cfg.offsets {
                // Longer for a larger correction: a stopped ego 1 m off the path and 0.6 rad
                // askew cannot get back within 10 m under the curvature limit, and waited.
                let lateral_len = base_len
                    .max(4.0 * (pr.lateral - offset).abs())
                    .max(20.0 * slope.abs());
                let mut fine = Vec::with_capacity(n_fine);
                let mut n_on_path = 0;
                let (mut s, mut v) = (pr.s, vs.max(0.0));
                for _ in 0..n_fine {
                    let v_next = next_speed(v, a, v_target, dt);
                    s += 0.5 * (v + v_next) * dt;
                    v = v_next;
                    if s <= path.length() {
                        n_on_path += 1;
                    }
                    let x = s - pr.s;
                    let d = quintic(pr.lateral, slope, offset, lateral_len, x);
                    let p = path.point_at(s) + path.normal_at(s) * d;
                    // The heading is the path's plus the lateral move's slope, not the direction
                    // between consecutive samples: at walking pace those are millimetres apart
                    // and their direction is noise (a stopped ego then found every moving
                    // candidate over the curvature limit and waited until the time-out).
                    let yaw = smooth_heading(&path, s)
                        + quintic_slope(pr.lateral, slope, offset, lateral_len, x).atan();
                    fine.push(Se2::new(p.x, p.y, yaw));
                }
                candidates.push(candidate(
                    Manoeuvre { lane, speed: si },
                    offset,
                    fine,
                    n_on_path,
                ));
            }
            if *frac > 0.0 {
                let (fine, n_on_path) = track_lane(&path, pr.s, &ego, vp, a, v_target, n_fine, dt);
                let mut c = candidate(Manoeuvre { lane, speed: si }, 0.0, fine, n_on_path);
                c.cost += TRACKING_COST;
                candidates.push(c);
            }
        }
    }
    candidates.sort_by(|a, b| a.cost.total_cmp(&b.cost));
    let refs = select_references(&candidates, cfg);
    let n_valid = refs.len();
    let best = candidates
        .iter()
        .find(|c| c.feasible())
        .or_else(|| fallback(&candidates));
    let gt_feasible = best.is_some_and(Candidate::feasible);
    let lattice_gt = best
        .map(|c| c.waypoints.clone())
        .unwrap_or_else(|| vec![P2::origin(); wc.horizon]);
    let (gt, gt_from_lattice) = match recorded_future(world) {
        Some(g) => (g, false),
        None => (lattice_gt, true),
    };
    let mut ref_trajs: Vec<Vec<P2>> = refs
        .iter()
        .map(|&i| candidates[i].waypoints.clone())
        .collect();
    ref_trajs.resize(cfg.k_refs, vec![P2::origin(); wc.horizon]);
    ExpertOutput {
        gt,
        refs: ref_trajs,
        n_valid,
        gt_from_lattice,
        gt_feasible,
        candidates,
    }
}

/// One step of a candidate's speed profile: constant `accel` from `v` towards `v_target`,
/// never past it and never below zero.
fn next_speed(v: f64, accel: f64, v_target: f64, dt: f64) -> f64 {
    if accel >= 0.0 {
        (v + accel * dt).min(v_target.max(v))
    } else {
        (v + accel * dt).max(v_target.min(v)).max(0.0)
    }
}

/// Added to a tracking candidate's cost: where a Frenet candidate of the same manoeuvre is
/// feasible it is the plan (it stays on the lane's centerline), the tracking one is there for
/// when none is.
const TRACKING_COST: f64 = 0.1;

/// Lateral acceleration (m/s²) a tracking candidate's steering keeps under (the curvature
/// check refuses 6).
const TRACKING_LAT_ACCEL: f64 = 5.5;

/// A candidate that drives the bicycle itself along `path`: pure pursuit with the world
/// controller's look-ahead, steering clipped to the bicycle's angle and rate limits and to
/// `TRACKING_LAT_ACCEL`, the speed profile of the Frenet candidates (`accel` towards
/// `v_target`). A Frenet candidate follows the centerline exactly, so where the lane turns
/// tighter than the car can (a 2.6 m radius at inD's Aachen junction, against the bicycle's
/// 4.1 m) or the ego is askew after braking in a turn, every moving one failed the curvature
/// check and the expert stopped for good, up to 3 m beside its route. This one goes wide as a
/// driver would; it is feasible whenever the road and the traffic allow it. Returns the poses
/// every `dt` and how many of them lie before the path's end.
#[allow(clippy::too_many_arguments)]
fn track_lane(
    path: &Polyline,
    s0: f64,
    ego: &crate::world::VehicleState,
    vp: &crate::world::BicycleParams,
    accel: f64,
    v_target: f64,
    n: usize,
    dt: f64,
) -> (Vec<Se2>, usize) {
    let cp = crate::world::ControllerParams::default();
    let mut x = *ego;
    let mut s = s0;
    let mut n_on_path = 0;
    let mut fine = Vec::with_capacity(n);
    for _ in 0..n {
        let v = x.speed;
        let v_next = next_speed(v, accel, v_target, dt);
        let mut steer = crate::world::pursuit_steer(&x, path, s, &cp, vp);
        let v_mid = 0.5 * (v + v_next);
        if v_mid > 0.1 {
            let lat_limit = (vp.wheelbase * TRACKING_LAT_ACCEL / (v_mid * v_mid)).atan();
            steer = steer.clamp(-lat_limit, lat_limit);
        }
        let before = x.pose.position();
        x.step(
            crate::world::Control {
                accel: (v_next - v) / dt,
                steer,
            },
            vp,
            dt,
        );
        // Progress along the path: the step's length projected on the lane's direction.
        let step = x.pose.position() - before;
        let h = smooth_heading(path, s);
        s += step.x * h.cos() + step.y * h.sin();
        if s <= path.length() {
            n_on_path += 1;
        }
        fine.push(x.pose);
    }
    (fine, n_on_path)
}

/// Arc length (m) over which the curvature limit is checked.
const CURV_WINDOW: f64 = 1.5;

/// Half length (m) of the chord whose direction is a candidate's heading along its lane.
const HEADING_CHORD: f64 = 1.5;

/// The lane's heading at `s` as the direction of the chord over ±`HEADING_CHORD`, not of the
/// polyline segment. Lane centerlines from the maps zig-zag at some lanelet joins (on the
/// roundabouts of INTERACTION and TUMDOT the heading steps by 0.3–0.7 rad and back within
/// 2–3 m): segment headings then read as curvatures of 0.3–0.5 /m, over the bicycle's 0.24,
/// every moving candidate failed the curvature check, and the expert stopped before the
/// join until the time-out (11 of the 13 `test` merges it failed). A car rounds such a jog
/// by centimetres; on a true arc the chord's direction is the tangent's, so real curves are
/// checked as before.
fn smooth_heading(path: &Polyline, s: f64) -> f64 {
    // Past either end `point_at` extrapolates the end segment, so the chord keeps its heading.
    let a = path.point_at(s - HEADING_CHORD);
    let b = path.point_at(s + HEADING_CHORD);
    let d = b - a;
    if d.norm() < HEADING_CHORD {
        path.heading_at(s)
    } else {
        d.y.atan2(d.x)
    }
}

#[allow(clippy::too_many_arguments)]
fn evaluate(
    world: &World,
    cfg: &ExpertConfig,
    manoeuvre: Manoeuvre,
    offset: f64,
    fine: Vec<Se2>,
    waypoints: Vec<P2>,
    predictions: &[Vec<OrientedBox>],
    check_every: usize,
    n_on_path: usize,
    v_des: f64,
    vp: &crate::world::BicycleParams,
) -> Candidate {
    let dt = world.cfg.dt;
    let mut collision = false;
    let mut collision_t = f64::INFINITY;
    let mut clearance_cost = 0.0;
    let n_plan = world.cfg.horizon * world.cfg.substeps();
    let n_checks = (n_plan / check_every).max(1) as f64;
    for (c, pred_idx) in (check_every..=fine.len()).step_by(check_every).zip(0..) {
        let p = &fine[c - 1];
        let t = c as f64 * dt;
        let v = if c >= 2 {
            (fine[c - 1].position() - fine[c - 2].position()).norm() / dt
        } else {
            world.ego.speed
        };
        // Longitudinally the box grows with speed: a candidate that clears a vehicle merging
        // or crossing beside it by a quarter metre at speed is not a plan to commit to (the
        // next frame it was infeasible, and braking came too late).
        let inflated = OrientedBox::from_pose(
            p,
            vp.length + 2.0 * (cfg.margin + cfg.speed_margin * v),
            vp.width + 2.0 * cfg.margin,
            0.0,
        );
        // Desired clearance: a 1 s time gap to agents ahead in the candidate's own corridor,
        // 1 m to agents beside it (passing a slow car is fine, tailgating it is not).
        for pred in predictions {
            let Some(b) = pred.get(pred_idx) else {
                continue;
            };
            if inflated.overlaps(b) {
                collision = true;
                collision_t = collision_t.min(t);
            }
            if c > n_plan {
                continue;
            }
            let rel = p.to_local(b.center);
            let in_corridor = rel.x > 0.0 && rel.y.abs() < 0.5 * (vp.width + b.width) + 0.5;
            let want = if in_corridor { 2.0 + 1.0 * v } else { 1.0 };
            let gap = inflated.distance_to_box(b);
            if gap < want {
                clearance_cost += (want - gap) / want / (1.0 + 0.3 * t) / n_checks;
            }
        }
    }
    let per_wp = world.cfg.substeps();
    // Poses past the end of the target path are extrapolated off it (and the goal lies before
    // that end): checking them held the ego a few metres short of its goal until the time-out.
    let off_road = (1..=world.cfg.horizon)
        .filter(|j| j * per_wp <= n_on_path)
        .any(|j| {
            world.is_off_road(&OrientedBox::from_pose(
                &fine[j * per_wp - 1],
                vp.length,
                vp.width,
                0.0,
            ))
        });
    // Curvature and lateral acceleration along the candidate.
    let max_curv = vp.max_steer.tan() / vp.wheelbase;
    let mut kinematic_ok = true;
    let mut lat_cost = 0.0;
    // Measured over windows of at least `CURV_WINDOW` metres: the centerlines are polylines
    // whose heading turns at vertices, so a per-step heading change over a few centimetres
    // reads as an unbounded curvature.
    let (mut anchor_yaw, mut acc_s, mut acc_t) = (world.ego.pose.yaw, 0.0, 0.0);
    let mut prev = world.ego.pose.position();
    for p in &fine[..n_plan.min(fine.len())] {
        acc_s += (p.position() - prev).norm();
        acc_t += dt;
        prev = p.position();
        if acc_s < CURV_WINDOW {
            continue;
        }
        let k = diver_geom::wrap_angle(p.yaw - anchor_yaw).abs() / acc_s;
        let v = acc_s / acc_t;
        if k > max_curv * 1.05 || v * v * k > 6.0 {
            kinematic_ok = false;
        }
        lat_cost += (v * v * k).powi(2) * acc_t;
        (anchor_yaw, acc_s, acc_t) = (p.yaw, 0.0, 0.0);
    }
    let end_v = n_plan.min(fine.len()).checked_sub(2).map_or(0.0, |i| {
        (fine[i + 1].position() - fine[i].position()).norm() / dt
    });
    let speed_cost = ((end_v - v_des) / v_des.max(1.0)).powi(2) * 4.0;
    let lane_cost = if manoeuvre.lane == TargetLane::Route {
        0.0
    } else {
        0.6
    };
    let offset_cost = offset * offset * 0.8;
    let accel_cost =
        ((end_v - world.ego.speed) / (world.cfg.horizon as f64 * world.cfg.plan_dt)).powi(2) * 0.05;
    let cost =
        speed_cost + lane_cost + offset_cost + accel_cost + 0.02 * lat_cost + 8.0 * clearance_cost;
    Candidate {
        manoeuvre,
        offset,
        fine,
        waypoints,
        cost,
        collision,
        collision_t,
        off_road,
        kinematic_ok,
    }
}

/// When no candidate is feasible: among those that stay on the road and within the bicycle's
/// limits, the one whose predicted collision comes last (braking hardest on ties, then the
/// cheapest). Taking the cheapest overall, as before, drove at cruise speed into an agent the
/// lattice could no longer avoid, where braking would have hit later, softer, or not at all.
fn fallback(cands: &[Candidate]) -> Option<&Candidate> {
    let drivable: Vec<&Candidate> = cands
        .iter()
        .filter(|c| c.kinematic_ok && !c.off_road)
        .collect();
    let pool: Vec<&Candidate> = if drivable.is_empty() {
        cands.iter().collect()
    } else {
        drivable
    };
    pool.into_iter().min_by(|a, b| {
        b.collision_t
            .total_cmp(&a.collision_t)
            .then(a.manoeuvre.speed.cmp(&b.manoeuvre.speed))
            .then(a.cost.total_cmp(&b.cost))
    })
}

/// Predicted poses of agent `a` at `dt`, 2dt, … (n steps). Replayed tracks: their log. Reactive
/// agents: along their path with their current acceleration held (down to a stop, up to their
/// desired speed), so a lead that brakes hard is seen stopping rather than cruising on; a lane
/// change in progress continues its lateral blend. Constant speed, as before, hid every
/// emergency stop until the ego was too close to brake behind it.
fn predict_agent(a: &crate::world::Agent, world: &World, dt: f64, n: usize) -> Vec<Se2> {
    let Behaviour::Reactive {
        path,
        s,
        d,
        d_start,
        change_t,
        idm,
        mobil,
        ..
    } = &a.behaviour
    else {
        return a.predict(world.step, world.cfg.dt, dt, n);
    };
    let duration = mobil.map_or(3.0, |m| m.duration);
    let (mut sk, mut v) = (*s, a.speed);
    let acc = a.accel;
    (1..=n)
        .map(|k| {
            let v_next = (v + acc * dt).clamp(0.0, v.max(idm.v0));
            sk += 0.5 * (v + v_next) * dt;
            v = v_next;
            let t = world.t + k as f64 * dt;
            let dk = if change_t.is_finite() && world.t >= *change_t {
                let f = ((t - change_t) / duration).clamp(0.0, 1.0);
                d_start * (1.0 - f * f * (3.0 - 2.0 * f))
            } else {
                *d
            };
            let c = path.point_at(sk) + path.normal_at(sk) * dk;
            Se2::new(c.x, c.y, path.heading_at(sk))
        })
        .collect()
}

/// Greedy pick of up to K feasible candidates, cheapest first: one per manoeuvre first, then
/// any remaining; each must differ from all picked ones by `min_distinct` at some waypoint.
fn select_references(cands: &[Candidate], cfg: &ExpertConfig) -> Vec<usize> {
    let mut picked: Vec<usize> = Vec::new();
    let distinct = |i: usize, picked: &[usize]| {
        picked.iter().all(|&j| {
            metrics::max_pointwise_distance(&cands[i].waypoints, &cands[j].waypoints)
                >= cfg.min_distinct
        })
    };
    for pass in 0..2 {
        for (i, c) in cands.iter().enumerate() {
            if picked.len() >= cfg.k_refs {
                return picked;
            }
            if !c.feasible() || picked.contains(&i) {
                continue;
            }
            let new_manoeuvre = picked.iter().all(|&j| cands[j].manoeuvre != c.manoeuvre);
            if (pass == 1 || new_manoeuvre) && distinct(i, &picked) {
                picked.push(i);
            }
        }
    }
    picked
}

/// On recorded scenes the GT is the pseudo-ego's logged future in the current ego frame.
fn recorded_future(world: &World) -> Option<Vec<P2>> {
    let track = world.recorded_ego.as_ref()?;
    let per_wp = world.cfg.substeps() as i64;
    (1..=world.cfg.horizon as i64)
        .map(|k| {
            track
                .state_at(world.step + k * per_wp)
                .map(|s| world.ego.pose.to_local(s.position))
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::world::{BicycleParams, VehicleState};

    /// Largest windowed curvature of consecutive poses, as `evaluate` measures it.
    fn max_windowed_curvature(start: Se2, poses: &[Se2]) -> f64 {
        let (mut anchor, mut acc, mut worst) = (start.yaw, 0.0, 0.0f64);
        let mut prev = start.position();
        for p in poses {
            acc += (p.position() - prev).norm();
            prev = p.position();
            if acc >= CURV_WINDOW {
                worst = worst.max(diver_geom::wrap_angle(p.yaw - anchor).abs() / acc);
                (anchor, acc) = (p.yaw, 0.0);
            }
        }
        worst
    }

    #[test]
    fn a_zig_zag_join_reads_smooth_and_a_true_arc_keeps_its_tangent() {
        // A straight lane with a 0.6 rad jog out and back within 2.5 m (as at some lanelet
        // joins of the roundabout maps).
        let jog = Polyline::new([
            P2::new(0.0, 0.0),
            P2::new(10.0, 0.0),
            P2::new(10.0 + 2.5 * 0.6f64.cos(), 2.5 * 0.6f64.sin()),
            P2::new(25.0, 2.5 * 0.6f64.sin()),
        ])
        .unwrap();
        let limit = 0.6f64.tan() / 2.8;
        let seg_k = (0..60)
            .map(|i| jog.curvature_at(5.0 + 0.25 * i as f64, 0.75).abs())
            .fold(0.0, f64::max);
        assert!(seg_k > limit, "the jog reads {seg_k} per segment");
        let smooth_k = (0..60)
            .map(|i| {
                let s = 5.0 + 0.25 * i as f64;
                diver_geom::wrap_angle(
                    smooth_heading(&jog, s + CURV_WINDOW) - smooth_heading(&jog, s),
                )
                .abs()
                    / CURV_WINDOW
            })
            .fold(0.0, f64::max);
        assert!(
            smooth_k < limit,
            "smoothed {smooth_k} over the limit {limit}"
        );
        // On an arc of radius 20 m the chord's direction is the tangent's.
        let arc = Polyline::new((0..=100).map(|i| {
            let a = 1.5 * i as f64 / 100.0;
            P2::new(20.0 * a.sin(), 20.0 * (1.0 - a.cos()))
        }))
        .unwrap();
        for s in [5.0, 10.0, 20.0] {
            let tangent = s / 20.0;
            assert!((smooth_heading(&arc, s) - tangent).abs() < 0.01);
        }
    }

    #[test]
    fn tracking_goes_wide_round_a_corner_tighter_than_the_car() {
        // A 90° left corner of radius 2.6 m (tighter than the bicycle's 4.1 m), entered at
        // 4 m/s on the lane's centerline.
        let r = 2.6;
        let mut pts: Vec<P2> = (0..=20)
            .map(|i| P2::new(i as f64 * 0.5 - 10.0, 0.0))
            .collect();
        pts.extend((1..=20).map(|i| {
            let a = std::f64::consts::FRAC_PI_2 * i as f64 / 20.0;
            P2::new(r * a.sin(), r * (1.0 - a.cos()))
        }));
        pts.extend((1..=30).map(|i| P2::new(r, r + 0.5 * i as f64)));
        let path = Polyline::new(pts).unwrap();
        let vp = BicycleParams::default();
        let ego = VehicleState {
            pose: Se2::new(-6.0, 0.0, 0.0),
            speed: 4.0,
            ..VehicleState::default()
        };
        let (fine, n_on_path) = track_lane(&path, 4.0, &ego, &vp, -0.5, 3.0, 60, 0.1);
        assert_eq!(fine.len(), 60);
        let k = max_windowed_curvature(ego.pose, &fine);
        assert!(
            k <= vp.max_steer.tan() / vp.wheelbase * 1.05,
            "curvature {k}"
        );
        // It made the turn: heading north and back near the lane after the corner.
        let end = fine[59];
        assert!(
            (end.yaw - std::f64::consts::FRAC_PI_2).abs() < 0.2,
            "yaw {}",
            end.yaw
        );
        assert!(path.project(end.position()).distance < 1.0);
        assert_eq!(n_on_path, 60);
        // The Frenet-style heading of the centerline itself is over the limit there.
        let lane_k = max_windowed_curvature(
            Se2::new(-1.0, 0.0, 0.0),
            &(1..40)
                .map(|i| {
                    let s = 9.0 + 0.25 * i as f64;
                    let p = path.point_at(s);
                    Se2::new(p.x, p.y, smooth_heading(&path, s))
                })
                .collect::<Vec<_>>(),
        );
        assert!(
            lane_k > vp.max_steer.tan() / vp.wheelbase * 1.05,
            "{lane_k}"
        );
    }

    #[test]
    fn quintic_meets_boundary_conditions() {
        let (d0, v0, d1, tl) = (1.0, 0.5, -2.0, 3.0);
        assert!((quintic(d0, v0, d1, tl, 0.0) - d0).abs() < 1e-12);
        assert!((quintic(d0, v0, d1, tl, tl) - d1).abs() < 1e-9);
        let h = 1e-5;
        let vel0 = (quintic(d0, v0, d1, tl, h) - quintic(d0, v0, d1, tl, 0.0)) / h;
        assert!((vel0 - v0).abs() < 1e-3);
        let vel_t = (quintic(d0, v0, d1, tl, tl) - quintic(d0, v0, d1, tl, tl - h)) / h;
        assert!(vel_t.abs() < 1e-3);
    }
}
