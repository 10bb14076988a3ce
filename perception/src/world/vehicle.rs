//! The ego vehicle: a kinematic bicycle about the centre of gravity (Kong et al., 2015) with
//! steering, steering-rate and acceleration limits.

use diver_geom::{OrientedBox, Se2, wrap_angle};

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BicycleParams {
    pub wheelbase: f64,
    /// Distance from the centre of gravity to the rear axle.
    pub lr: f64,
    pub max_steer: f64,
    /// rad/s
    pub max_steer_rate: f64,
    pub max_accel: f64,
    /// Largest deceleration (positive number).
    pub max_brake: f64,
    pub max_speed: f64,
    pub length: f64,
    pub width: f64,
}

impl Default for BicycleParams {
    fn default() -> Self {
        Self {
            wheelbase: 2.8,
            lr: 1.4,
            max_steer: 0.6,
            max_steer_rate: 0.8,
            max_accel: 3.0,
            max_brake: 8.0,
            max_speed: 30.0,
            length: 4.6,
            width: 1.9,
        }
    }
}

/// Ego state; `pose` is the centre of the vehicle box.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct VehicleState {
    pub pose: Se2,
    pub speed: f64,
    pub accel: f64,
    pub steer: f64,
}

/// Commanded inputs.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Control {
    pub accel: f64,
    pub steer: f64,
}

impl VehicleState {
    pub fn bbox(&self, p: &BicycleParams) -> OrientedBox {
        OrientedBox::from_pose(&self.pose, p.length, p.width, 0.0)
    }

    /// One explicit step of `dt` seconds; inputs are clipped to the limits first.
    pub fn step(&mut self, u: Control, p: &BicycleParams, dt: f64) {
        let max_delta = p.max_steer_rate * dt;
        self.steer = (self.steer + (u.steer - self.steer).clamp(-max_delta, max_delta))
            .clamp(-p.max_steer, p.max_steer);
        self.accel = u.accel.clamp(-p.max_brake, p.max_accel);
        // No reversing: braking stops at zero speed.
        let v_next = (self.speed + self.accel * dt).clamp(0.0, p.max_speed);
        let v = 0.5 * (self.speed + v_next);
        let beta = (p.lr / p.wheelbase * self.steer.tan()).atan();
        let yaw = self.pose.yaw;
        self.pose.x += v * (yaw + beta).cos() * dt;
        self.pose.y += v * (yaw + beta).sin() * dt;
        self.pose.yaw = wrap_angle(yaw + v / p.lr * beta.sin() * dt);
        if dt > 0.0 {
            self.accel = (v_next - self.speed) / dt;
        }
        self.speed = v_next;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn straight_and_turning() {
        let p = BicycleParams::default();
        let mut s = VehicleState {
            speed: 10.0,
            ..Default::default()
        };
        for _ in 0..10 {
            s.step(
                Control {
                    accel: 0.0,
                    steer: 0.0,
                },
                &p,
                0.1,
            );
        }
        assert!((s.pose.x - 10.0).abs() < 1e-9 && s.pose.y.abs() < 1e-12);
        // Constant steer: yaw rate v/L·tanδ·cosβ… positive (left turn).
        let mut t = VehicleState {
            speed: 5.0,
            steer: 0.2,
            ..Default::default()
        };
        t.step(
            Control {
                accel: 0.0,
                steer: 0.2,
            },
            &p,
            0.1,
        );
        assert!(t.pose.yaw > 0.0 && t.pose.y > 0.0);
        // Braking never reverses and respects the limit.
        let mut b = VehicleState {
            speed: 1.0,
            ..Default::default()
        };
        b.step(
            Control {
                accel: -100.0,
                steer: 0.0,
            },
            &p,
            0.1,
        );
        assert!((b.speed - 0.2).abs() < 1e-12);
        b.step(
            Control {
                accel: -100.0,
                steer: 0.0,
            },
            &p,
            0.1,
        );
        assert_eq!(b.speed, 0.0);
    }
}
