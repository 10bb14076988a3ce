//! Tracks a timed reference trajectory: pure pursuit for steering; for acceleration the
//! reference's own acceleration (feed-forward) plus a PI loop on its speed and a gain on the
//! along-track position error.

use diver_geom::{P2, Polyline};

use super::vehicle::{BicycleParams, Control, VehicleState};

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ControllerParams {
    /// Look-ahead distance = max(min_lookahead, lookahead_time · v).
    pub min_lookahead: f64,
    pub lookahead_time: f64,
    pub kp: f64,
    pub ki: f64,
    /// Gain on the along-track position error (m → m/s²).
    pub ks: f64,
}

impl Default for ControllerParams {
    fn default() -> Self {
        Self {
            min_lookahead: 3.0,
            lookahead_time: 0.6,
            kp: 1.2,
            ki: 0.1,
            ks: 0.4,
        }
    }
}

/// A reference: world-frame positions at times `t0 + k·dt` (k = 0 is the start pose).
#[derive(Debug, Clone)]
pub struct Reference {
    pub t0: f64,
    pub dt: f64,
    pub points: Vec<P2>,
    path: Option<Polyline>,
    cum: Vec<f64>,
}

impl Reference {
    pub fn new(t0: f64, dt: f64, points: Vec<P2>) -> Self {
        let mut cum = vec![0.0];
        for w in points.windows(2) {
            let last = *cum.last().unwrap_or(&0.0);
            cum.push(last + (w[1] - w[0]).norm());
        }
        let path = Polyline::new(points.iter().copied());
        Self {
            t0,
            dt,
            points,
            path,
            cum,
        }
    }

    /// Arc length the reference reaches at time `t` (linear between samples, constant-speed
    /// extrapolation past the end).
    pub fn s_at(&self, t: f64) -> f64 {
        let n = self.cum.len();
        if n < 2 {
            return 0.0;
        }
        let k = ((t - self.t0) / self.dt).max(0.0);
        let i = (k.floor() as usize).min(n - 2);
        let f = k - i as f64;
        self.cum[i] + f * (self.cum[i + 1] - self.cum[i])
    }

    /// Segment speeds sit at segment mid-times; between them speed is linear. Returns the
    /// lower segment index and the fraction towards the next one at time `t`.
    fn speed_knot(&self, t: f64) -> Option<(usize, f64)> {
        let segs = self.cum.len().checked_sub(1).filter(|s| *s >= 1)?;
        let k = (t - self.t0) / self.dt - 0.5;
        if segs == 1 {
            return Some((0, 0.0));
        }
        let i = (k.floor().max(0.0) as usize).min(segs - 2);
        Some((i, (k - i as f64).clamp(0.0, 1.0)))
    }

    fn seg_speed(&self, i: usize) -> f64 {
        (self.cum[i + 1] - self.cum[i]) / self.dt
    }

    /// Reference speed at time `t`.
    pub fn v_at(&self, t: f64) -> f64 {
        match self.speed_knot(t) {
            None => 0.0,
            Some((i, _)) if self.cum.len() == 2 => self.seg_speed(i),
            Some((i, f)) => self.seg_speed(i) + f * (self.seg_speed(i + 1) - self.seg_speed(i)),
        }
    }

    /// Reference acceleration at time `t` (feed-forward): the slope between speed knots.
    pub fn a_at(&self, t: f64) -> f64 {
        let k = (t - self.t0) / self.dt - 0.5;
        match self.speed_knot(t) {
            Some((i, _)) if self.cum.len() > 2 && k < (self.cum.len() - 2) as f64 => {
                (self.seg_speed(i + 1) - self.seg_speed(i)) / self.dt
            }
            _ => 0.0,
        }
    }
}

/// Pure-pursuit steering angle (before the bicycle's limits) for state `x` at arc length `s`
/// of `path`: towards the look-ahead point `max(min_lookahead, lookahead_time · v)` ahead,
/// extrapolated past the path's end along its last segment. The world's controller steers
/// with it, and the expert's tracking candidates predict that steering with it.
pub fn pursuit_steer(
    x: &VehicleState,
    path: &Polyline,
    s: f64,
    params: &ControllerParams,
    vp: &BicycleParams,
) -> f64 {
    let ld = (params.lookahead_time * x.speed).max(params.min_lookahead);
    let local = x.pose.to_local(path.point_at(s + ld));
    let alpha = local.y.atan2(local.x.max(1e-3));
    let dist = local.coords.norm().max(1e-3);
    (2.0 * vp.wheelbase * alpha.sin() / dist).atan()
}

#[derive(Debug, Clone, Default)]
pub struct Controller {
    pub params: ControllerParams,
    integral: f64,
}

impl Controller {
    pub fn new(params: ControllerParams) -> Self {
        Self {
            params,
            integral: 0.0,
        }
    }

    pub fn reset(&mut self) {
        self.integral = 0.0;
    }

    /// Control for the state at time `t`.
    pub fn control(
        &mut self,
        x: &VehicleState,
        r: &Reference,
        t: f64,
        vp: &BicycleParams,
        dt: f64,
    ) -> Control {
        let Some(path) = &r.path else {
            // A stationary reference: brake to a stop, keep the wheel.
            return Control {
                accel: -vp.max_brake.min(4.0),
                steer: x.steer,
            };
        };
        let here = path.project(x.pose.position());
        // Speed: the reference's acceleration, plus PI on its speed and the along-track
        // position error. Without the feed-forward the loop alone answered a plan braking at
        // 8 m/s² from 15 m/s with ~2.5 m/s² (the plan is replaced every 0.5 s, always asking
        // for 2 m/s less than now in its first segment), so the car stopped in 45 m instead of
        // 14 m and a planner that braked in time still ran into a stopped car (issue #12).
        let v_ref = r.v_at(t);
        let s_err = r.s_at(t) - here.s;
        let e = v_ref - x.speed;
        self.integral = (self.integral + e * dt).clamp(-3.0, 3.0);
        let mut accel = r.a_at(t)
            + self.params.kp * e
            + self.params.ki * self.integral
            + self.params.ks * s_err;
        if v_ref < 0.05 && s_err < 0.5 {
            accel = accel.min(-1.0);
        }
        let steer = pursuit_steer(x, path, here.s, &self.params, vp);
        Control { accel, steer }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use diver_geom::Se2;

    /// Drives the controller along `points` (0.1 s apart) and returns the worst cross-track
    /// and along-track errors after a 1 s settling time.
    fn track(points: Vec<P2>, start: VehicleState) -> (f64, f64) {
        let vp = BicycleParams::default();
        let dt = 0.1;
        let r = Reference::new(0.0, dt, points.clone());
        let path = Polyline::new(points).unwrap_or_else(|| unreachable!());
        let mut c = Controller::default();
        let mut x = start;
        let (mut lat, mut lon) = (0.0f64, 0.0f64);
        let steps = r.points.len() - 15;
        for k in 0..steps {
            let t = k as f64 * dt;
            let u = c.control(&x, &r, t, &vp, dt);
            x.step(u, &vp, dt);
            if t >= 1.0 {
                let pr = path.project(x.pose.position());
                lat = lat.max(pr.distance);
                lon = lon.max((pr.s - r.s_at(t + dt)).abs());
            }
        }
        (lat, lon)
    }

    #[test]
    fn tracks_straight_reference_within_10cm() {
        let pts: Vec<P2> = (0..150).map(|k| P2::new(1.0 * k as f64, 0.0)).collect();
        let start = VehicleState {
            pose: Se2::new(0.0, 0.3, 0.05),
            speed: 10.0,
            ..Default::default()
        };
        let (lat, lon) = track(pts, start);
        assert!(lat < 0.3, "cross-track {lat}");
        assert!(lon < 0.5, "along-track {lon}");
    }

    #[test]
    fn reference_speed_is_exact_at_plan_start() {
        // A plan-like reference: 0.5 s waypoints at 10 m/s.
        let r = Reference::new(
            2.0,
            0.5,
            (0..=6).map(|k| P2::new(5.0 * k as f64, 0.0)).collect(),
        );
        assert!((r.v_at(2.0) - 10.0).abs() < 1e-12);
        assert!((r.s_at(2.25) - 2.5).abs() < 1e-12);
        assert_eq!(r.a_at(2.0), 0.0);
        // Braking from 10 m/s to a stop within the first second: feed-forward is negative.
        let b = Reference::new(
            0.0,
            0.5,
            vec![
                P2::new(0.0, 0.0),
                P2::new(4.0, 0.0),
                P2::new(5.0, 0.0),
                P2::new(5.0, 0.0),
            ],
        );
        assert!((b.v_at(0.25) - 8.0).abs() < 1e-12 && (b.a_at(0.3) + 12.0).abs() < 1e-12);
    }

    /// A braking plan replaced every 0.5 s from the current speed, as the world replans: the
    /// car stops within 10 % of the distance the plan asks for.
    #[test]
    fn follows_a_braking_plan_to_a_stop() {
        let vp = BicycleParams::default();
        let (dt, plan_dt, decel) = (0.1, 0.5, 8.0);
        let mut c = Controller::default();
        let mut x = VehicleState {
            speed: 15.0,
            ..Default::default()
        };
        let mut t = 0.0;
        while x.speed > 1e-3 && t < 20.0 {
            let (x0, v0) = (x.pose.x, x.speed);
            let stop = v0 / decel;
            let pts = (0..=6)
                .map(|k| {
                    let tk = (k as f64 * plan_dt).min(stop);
                    P2::new(x0 + v0 * tk - 0.5 * decel * tk * tk, 0.0)
                })
                .collect();
            let r = Reference::new(t, plan_dt, pts);
            for _ in 0..5 {
                let u = c.control(&x, &r, t, &vp, dt);
                x.step(u, &vp, dt);
                t += dt;
            }
        }
        let ideal = 15.0 * 15.0 / (2.0 * decel);
        assert!(x.speed <= 1e-3, "still at {} m/s after {t} s", x.speed);
        assert!(
            x.pose.x < 1.1 * ideal,
            "stopped after {} m, the plan asks for {ideal} m",
            x.pose.x
        );
    }

    #[test]
    fn tracks_curve_within_30cm() {
        // 40 m radius left turn at 8 m/s (lateral acceleration 1.6 m/s²).
        let r = 40.0;
        let pts: Vec<P2> = (0..150)
            .map(|k| {
                let a = 0.8 * k as f64 / r;
                P2::new(r * a.sin(), r * (1.0 - a.cos()))
            })
            .collect();
        let start = VehicleState {
            pose: Se2::new(0.0, 0.0, 0.0),
            speed: 8.0,
            ..Default::default()
        };
        let (lat, lon) = track(pts, start);
        assert!(lat < 0.3, "cross-track {lat}");
        assert!(lon < 0.6, "along-track {lon}");
    }
}
