//! Limits that hold whatever the planner sends: a speed cap per axis, a height floor and
//! ceiling from the time-of-flight sensor, and the m/s → rc mapping.

use skyhook_msgs::Velocity3;

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Envelope {
    /// Largest speed per axis, m/s.
    pub max_speed_mps: f64,
    /// Below this height (time-of-flight) the drone may not descend further.
    pub height_floor_m: f64,
    /// Above this height it may not climb further.
    pub height_ceiling_m: f64,
    /// rc units per m/s (the authors' lab convention: 100).
    pub rc_per_mps: f64,
}

impl Default for Envelope {
    fn default() -> Self {
        Self {
            max_speed_mps: 0.8,
            height_floor_m: 0.2,
            height_ceiling_m: 1.8,
            rc_per_mps: 100.0,
        }
    }
}

impl Envelope {
    /// The stick values for `velocity` at `height_m`: clamped per axis, vertical motion
    /// stopped at the floor and ceiling, rounded to the SDK's −100..=100.
    pub fn rc(&self, velocity: Velocity3, height_m: Option<f64>) -> [i32; 4] {
        let m = self.max_speed_mps;
        let mut z = velocity.z_mps.clamp(-m, m);
        if let Some(h) = height_m {
            if (h <= self.height_floor_m && z < 0.0) || (h >= self.height_ceiling_m && z > 0.0) {
                z = 0.0;
            }
        }
        let to_rc = |v: f64| (v * self.rc_per_mps).round().clamp(-100.0, 100.0) as i32;
        [
            to_rc(velocity.x_mps.clamp(-m, m)),
            to_rc(velocity.y_mps.clamp(-m, m)),
            to_rc(z),
            0,
        ]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn v(x: f64, y: f64, z: f64) -> Velocity3 {
        Velocity3 {
            x_mps: x,
            y_mps: y,
            z_mps: z,
        }
    }

    #[test]
    fn rc_is_clamped_and_mapped() {
        let e = Envelope::default();
        assert_eq!(e.rc(v(0.3, -0.25, 0.1), Some(1.0)), [30, -25, 10, 0]);
        assert_eq!(e.rc(v(5.0, -5.0, 0.0), Some(1.0)), [80, -80, 0, 0]);
    }

    #[test]
    fn no_descent_below_the_floor_no_climb_above_the_ceiling() {
        let e = Envelope::default();
        assert_eq!(e.rc(v(0.0, 0.0, -0.5), Some(0.15))[2], 0);
        assert_eq!(
            e.rc(v(0.0, 0.0, 0.5), Some(0.15))[2],
            50,
            "climbing away from the floor is fine"
        );
        assert_eq!(e.rc(v(0.0, 0.0, 0.5), Some(1.9))[2], 0);
    }
}
