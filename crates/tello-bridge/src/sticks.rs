//! From the bus's m/s to the SDK's `rc` sticks, and where the drone has got to.
//!
//! The flight envelope itself (speed cap, height floor and ceiling, geofence) is
//! [`skyhook_bus::Envelope`], the same one the simulated drone applies; what is the bridge's
//! own is the mapping to stick values and the position the geofence is judged on: a Tello
//! reports no position, so the bridge integrates the velocities of its state string from the
//! take-off point (odometry: it drifts with the Tello's velocity error, cm/s integers, and
//! knows nothing of a push the drone did not measure). It starts at a take-off the bridge sent:
//! a bridge started while the drone is already in the air has no geofence until it lands and
//! takes off again (the speed cap, floor and ceiling still hold).

use std::time::Instant;

use skyhook_msgs::Velocity3;

/// Stick values for `velocity` (already through the envelope) at `rc_per_mps` units per m/s
/// (the authors' lab convention: 100), rounded to the SDK's −100..=100; yaw stays 0.
pub fn rc(velocity: Velocity3, rc_per_mps: f64) -> [i32; 4] {
    let to_rc = |v: f64| {
        if v.is_finite() {
            (v * rc_per_mps).round().clamp(-100.0, 100.0) as i32
        } else {
            0
        }
    };
    [
        to_rc(velocity.x_mps),
        to_rc(velocity.y_mps),
        to_rc(velocity.z_mps),
        0,
    ]
}

/// The drone's world-frame horizontal position, integrated from its reported velocity since
/// take-off.
#[derive(Debug, Clone)]
pub struct Odometry {
    takeoff_m: [f64; 2],
    position_m: Option<[f64; 2]>,
    last: Option<Instant>,
}

impl Odometry {
    pub fn new(takeoff_m: [f64; 2]) -> Self {
        Self {
            takeoff_m,
            position_m: None,
            last: None,
        }
    }

    /// Where the drone is, if it has taken off since the bridge started.
    pub fn position_m(&self) -> Option<[f64; 2]> {
        self.position_m
    }

    /// The drone left the ground at the take-off point.
    pub fn took_off(&mut self, now: Instant) {
        self.position_m = Some(self.takeoff_m);
        self.last = Some(now);
    }

    /// The drone is on the ground: its position is no longer followed.
    pub fn landed(&mut self) {
        self.position_m = None;
        self.last = None;
    }

    /// A state string reported `velocity` (world axes) at `now`. A gap in the reports (a lost
    /// link) is integrated at the velocity reported after it: the best guess there is.
    pub fn report(&mut self, velocity: Velocity3, now: Instant) {
        if let (Some(p), Some(last)) = (&mut self.position_m, self.last) {
            let dt = now.duration_since(last).as_secs_f64();
            p[0] += velocity.x_mps * dt;
            p[1] += velocity.y_mps * dt;
        }
        if self.position_m.is_some() {
            self.last = Some(now);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Duration;

    fn v(x: f64, y: f64, z: f64) -> Velocity3 {
        Velocity3::from_array([x, y, z])
    }

    #[test]
    fn rc_is_mapped_and_bounded() {
        assert_eq!(rc(v(0.3, -0.25, 0.1), 100.0), [30, -25, 10, 0]);
        assert_eq!(rc(v(5.0, -5.0, f64::NAN), 100.0), [100, -100, 0, 0]);
    }

    #[test]
    fn odometry_integrates_from_the_takeoff_point() {
        let mut odometry = Odometry::new([0.0, 0.9]);
        let t0 = Instant::now();
        odometry.report(v(1.0, 0.0, 0.0), t0);
        assert_eq!(odometry.position_m(), None, "not flying yet");
        odometry.took_off(t0);
        for k in 1..=10 {
            odometry.report(v(0.5, -0.2, 0.0), t0 + Duration::from_millis(100 * k));
        }
        let [x, y] = odometry.position_m().unwrap();
        assert!(
            (x - 0.5).abs() < 1e-9 && (y - 0.7).abs() < 1e-9,
            "({x}, {y})"
        );
        odometry.landed();
        assert_eq!(odometry.position_m(), None);
    }
}
