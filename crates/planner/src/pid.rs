//! The PID baseline: three independent loops from image error to velocity command.
//!
//! Image u follows the drone's lateral axis (x), image v its altitude (z, inverted), and the
//! blob's area its distance from the camera (y: a larger blob means closer, so fly away).
//! The area error is taken relative to the goal's area so one gain works at any size.

use serde::{Deserialize, Serialize};
use skyhook_msgs::{PayloadState, Velocity3};

#[derive(Debug, Clone, Copy, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct PidGains {
    pub kp: f64,
    pub ki: f64,
    pub kd: f64,
}

#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct PidConfig {
    /// m/s per unit of u error (image widths).
    pub lateral: PidGains,
    /// m/s per unit of v error (image heights).
    pub vertical: PidGains,
    /// m/s per unit of relative area error.
    pub depth: PidGains,
    /// Largest command per axis, m/s (the authors' ±0.8).
    pub max_speed_mps: f64,
    /// Bound on each integrator's contribution, m/s.
    pub max_integral_mps: f64,
}

impl PidConfig {
    /// Every gain finite and not negative, the speed limit within (0, 5] m/s, the integral
    /// bound finite and not negative; errors name the field.
    pub fn check(&self) -> Result<(), String> {
        for (axis, g) in [
            ("lateral", &self.lateral),
            ("vertical", &self.vertical),
            ("depth", &self.depth),
        ] {
            for (name, v) in [("kp", g.kp), ("ki", g.ki), ("kd", g.kd)] {
                if !(v.is_finite() && v >= 0.0) {
                    return Err(format!("{axis}.{name} = {v} must be a finite gain >= 0"));
                }
            }
        }
        if !(self.max_speed_mps.is_finite()
            && self.max_speed_mps > 0.0
            && self.max_speed_mps <= 5.0)
        {
            return Err(format!(
                "max_speed_mps = {} must be within (0, 5] m/s",
                self.max_speed_mps
            ));
        }
        if !(self.max_integral_mps.is_finite() && self.max_integral_mps >= 0.0) {
            return Err(format!(
                "max_integral_mps = {} must be finite and >= 0",
                self.max_integral_mps
            ));
        }
        Ok(())
    }
}

/// The gains `skyhook experiment tune-pid` finds in the realistic lab (coordinate search on a
/// held-out path with a 24 cm cable, keeping a gain margin, [`crate::pid_tuning`]); a test
/// keeps them equal to what the search returns.
impl Default for PidConfig {
    fn default() -> Self {
        Self {
            lateral: PidGains {
                kp: 0.75,
                ki: 0.0375,
                kd: 0.4,
            },
            vertical: PidGains {
                kp: 3.0,
                ki: 0.0375,
                kd: 0.8,
            },
            depth: PidGains {
                kp: 0.25,
                ki: 0.0125,
                kd: 0.2,
            },
            max_speed_mps: 0.8,
            max_integral_mps: 0.2,
        }
    }
}

impl PidConfig {
    /// The gains `skyhook experiment tune-pid --scenario simple` finds in the simple lab
    /// (`deploy/scenarios/simple.toml`), which the first wave's experiments flew.
    pub fn simple_lab() -> Self {
        Self {
            lateral: PidGains {
                kp: 2.0,
                ki: 0.3,
                kd: 0.2,
            },
            vertical: PidGains {
                kp: 1.5,
                ki: 0.3,
                kd: 0.4,
            },
            depth: PidGains {
                kp: 1.0,
                ki: 0.1,
                kd: 0.0,
            },
            max_speed_mps: 0.8,
            max_integral_mps: 0.2,
        }
    }
}

#[derive(Debug, Clone, Default)]
struct Axis {
    integral: f64,
    previous_error: Option<f64>,
}

impl Axis {
    fn update(&mut self, gains: &PidGains, error: f64, dt_s: f64, max_integral: f64) -> f64 {
        if gains.ki > 0.0 {
            self.integral = (self.integral + error * dt_s)
                .clamp(-max_integral / gains.ki, max_integral / gains.ki);
        }
        let derivative = self
            .previous_error
            .map(|p| (error - p) / dt_s)
            .unwrap_or(0.0);
        self.previous_error = Some(error);
        gains.kp * error + gains.ki * self.integral + gains.kd * derivative
    }
}

#[derive(Debug, Clone, Default)]
pub struct PidController {
    pub config: PidConfig,
    lateral: Axis,
    vertical: Axis,
    depth: Axis,
}

impl PidController {
    pub fn new(config: PidConfig) -> Self {
        Self {
            config,
            ..Self::default()
        }
    }

    /// Forgets integrators and derivatives (after a gap in observations).
    pub fn reset(&mut self) {
        *self = Self::new(self.config.clone());
    }

    pub fn command(&mut self, state: &PayloadState, goal: &PayloadState, dt_s: f64) -> Velocity3 {
        let c = &self.config;
        let lateral = self.lateral.update(
            &c.lateral,
            goal.u_frac - state.u_frac,
            dt_s,
            c.max_integral_mps,
        );
        // Image v grows downward; up is +z.
        let vertical = self.vertical.update(
            &c.vertical,
            state.v_frac - goal.v_frac,
            dt_s,
            c.max_integral_mps,
        );
        // Too big a blob: too close, fly away (+y).
        let relative_area = (state.area_frac - goal.area_frac) / goal.area_frac.max(1e-9);
        let depth = self
            .depth
            .update(&c.depth, relative_area, dt_s, c.max_integral_mps);
        let m = c.max_speed_mps;
        Velocity3 {
            x_mps: lateral.clamp(-m, m),
            y_mps: depth.clamp(-m, m),
            z_mps: vertical.clamp(-m, m),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn commands_point_toward_the_goal_and_are_bounded() {
        let mut pid = PidController::new(PidConfig::default());
        let goal = PayloadState {
            u_frac: 0.5,
            v_frac: 0.5,
            area_frac: 0.001,
        };
        // Payload left of, below and farther than the goal.
        let state = PayloadState {
            u_frac: 0.3,
            v_frac: 0.7,
            area_frac: 0.0005,
        };
        let v = pid.command(&state, &goal, 0.25);
        assert!(v.x_mps > 0.0 && v.z_mps > 0.0 && v.y_mps < 0.0, "{v:?}");
        let far = PayloadState {
            u_frac: -5.0,
            v_frac: 5.0,
            area_frac: 0.0,
        };
        let v = pid.command(&far, &goal, 0.25);
        assert!(v.x_mps <= 0.8 && v.z_mps <= 0.8 && v.y_mps >= -0.8);
    }
}
