//! Learning-rate schedule: linear warm-up, then cosine decay to a floor (constant after it).

use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default)]
pub struct LrSchedule {
    pub base_lr: f64,
    pub warmup_steps: u64,
    /// Steps of cosine decay after warm-up; 0 keeps the rate constant (online learning).
    pub decay_steps: u64,
    /// Floor as a fraction of `base_lr`.
    pub min_ratio: f64,
}

impl Default for LrSchedule {
    fn default() -> Self {
        Self {
            // Online GRPO from imitation weights: 5e-5 rises steadily for minutes; 1e-4 (with
            // β = 0.04) jumps in ~100 updates and then stalls (measured, rewarder/README.md).
            // `diver train il` uses its own default, `IL_DEFAULT_LR`.
            base_lr: 5e-5,
            warmup_steps: 20,
            decay_steps: 0,
            min_ratio: 0.1,
        }
    }
}

impl LrSchedule {
    /// Rate for the update with 0-based index `step`.
    pub fn lr(&self, step: u64) -> f64 {
        if step < self.warmup_steps {
            return self.base_lr * (step + 1) as f64 / self.warmup_steps as f64;
        }
        if self.decay_steps == 0 {
            return self.base_lr;
        }
        let p = ((step - self.warmup_steps) as f64 / self.decay_steps as f64).min(1.0);
        let floor = self.base_lr * self.min_ratio;
        floor + (self.base_lr - floor) * 0.5 * (1.0 + (std::f64::consts::PI * p).cos())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn warmup_then_cosine() {
        let s = LrSchedule {
            base_lr: 1.0,
            warmup_steps: 4,
            decay_steps: 10,
            min_ratio: 0.1,
        };
        assert_eq!(s.lr(0), 0.25);
        assert_eq!(s.lr(3), 1.0);
        assert!((s.lr(4) - 1.0).abs() < 1e-12);
        assert!((s.lr(9) - (0.1 + 0.9 * 0.5)).abs() < 1e-12);
        assert!((s.lr(14) - 0.1).abs() < 1e-12);
        assert!((s.lr(1000) - 0.1).abs() < 1e-12);
        let constant = LrSchedule {
            decay_steps: 0,
            ..s
        };
        assert_eq!(constant.lr(500), 1.0);
    }
}
