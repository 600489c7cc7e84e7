//! The Tello's onboard velocity loop, as the drone's motors see it.
//!
//! A command reaches the loop after a transport delay; the loop then drives the drone's
//! velocity toward it as a first-order lag of time constant `tau` (proportional control,
//! acceleration-limited), plus integral action on the vertical axis, which is how the real
//! drone holds altitude against the payload's weight. The horizontal set-point wanders by a
//! slow Ornstein–Uhlenbeck drift, like the Tello's optical-flow position hold.

use std::collections::VecDeque;

use rand::Rng;
use rand_distr::StandardNormal;

use crate::Vec3;

/// Parameters of the loop, drawn from the scenario for one episode.
#[derive(Debug, Clone, PartialEq)]
pub struct InnerLoopParams {
    pub time_constant_s: f64,
    pub transport_delay_s: f64,
    pub max_horizontal_accel_mps2: f64,
    pub max_vertical_accel_mps2: f64,
    pub vertical_integral_gain_per_s2: f64,
    /// Speed per unit of the SDK's rc stick value (the bus's m/s commands are rc = 100 v).
    pub speed_per_rc_unit_mps: f64,
    pub drift_std_mps: f64,
    pub drift_correlation_s: f64,
    pub velocity_noise_std_mps: f64,
}

/// Largest integral correction, as a fraction of g: enough to carry a payload as heavy as
/// half the drone, not so much that a wound-up integrator can fling it.
const MAX_INTEGRAL_FRACTION_OF_G: f64 = 0.5;

/// Correlation time of the velocity noise.
const VELOCITY_NOISE_CORRELATION_S: f64 = 0.05;

#[derive(Debug, Clone)]
pub struct InnerLoop {
    pub params: InnerLoopParams,
    /// Commands in flight through the transport delay: (time they take effect, set-point).
    pending: VecDeque<(f64, Vec3)>,
    /// The set-point the loop is tracking now, m/s.
    setpoint_mps: Vec3,
    drift_mps: Vec3,
    noise_mps: Vec3,
    /// Vertical integral term, m/s^2.
    integral_z_mps2: f64,
}

impl InnerLoop {
    pub fn new(params: InnerLoopParams) -> Self {
        Self {
            params,
            pending: VecDeque::new(),
            setpoint_mps: Vec3::zeros(),
            drift_mps: Vec3::zeros(),
            noise_mps: Vec3::zeros(),
            integral_z_mps2: 0.0,
        }
    }

    /// Gain from the bus's m/s command to the speed actually flown: the bus convention is
    /// rc = 100 v, and the drone flies `speed_per_rc_unit_mps` per rc unit.
    pub fn command_gain(&self) -> f64 {
        100.0 * self.params.speed_per_rc_unit_mps
    }

    /// Queues a velocity command (m/s in the bus's convention) received at `now_s`.
    pub fn command(&mut self, now_s: f64, velocity_mps: Vec3) {
        let effective = velocity_mps * self.command_gain();
        self.pending
            .push_back((now_s + self.params.transport_delay_s, effective));
    }

    /// Queues an SDK `rc a b c` stick command received at `now_s`.
    pub fn command_rc(&mut self, now_s: f64, rc: [i32; 3]) {
        let v =
            Vec3::new(rc[0] as f64, rc[1] as f64, rc[2] as f64) * self.params.speed_per_rc_unit_mps;
        self.pending
            .push_back((now_s + self.params.transport_delay_s, v));
    }

    /// Sets the altitude integrator as if the drone had been hovering with `carried_kg`
    /// hanging from a drone of `drone_kg`: a trimmed start instead of a sag.
    pub fn trim_for_load(&mut self, drone_kg: f64, carried_kg: f64, gravity_mps2: f64) {
        let limit = MAX_INTEGRAL_FRACTION_OF_G * gravity_mps2;
        self.integral_z_mps2 = (carried_kg / drone_kg * gravity_mps2).clamp(-limit, limit);
    }

    pub fn setpoint_mps(&self) -> Vec3 {
        self.setpoint_mps
    }

    /// Advances the delay line and the drift by `dt_s`, ending at `now_s`.
    pub fn advance(&mut self, now_s: f64, dt_s: f64, rng: &mut impl Rng) {
        while let Some(&(at, v)) = self.pending.front() {
            if at > now_s {
                break;
            }
            self.setpoint_mps = v;
            self.pending.pop_front();
        }
        let p = &self.params;
        if p.drift_std_mps > 0.0 {
            let decay = (-dt_s / p.drift_correlation_s).exp();
            let kick = p.drift_std_mps * (1.0 - decay * decay).sqrt();
            for axis in 0..2 {
                let n: f64 = rng.sample(StandardNormal);
                self.drift_mps[axis] = self.drift_mps[axis] * decay + kick * n;
            }
        }
        if p.velocity_noise_std_mps > 0.0 {
            // Fast noise, coloured so that its effect does not depend on the physics rate.
            let decay = (-dt_s / VELOCITY_NOISE_CORRELATION_S).exp();
            let kick = p.velocity_noise_std_mps * (1.0 - decay * decay).sqrt();
            for axis in 0..3 {
                let n: f64 = rng.sample(StandardNormal);
                self.noise_mps[axis] = self.noise_mps[axis] * decay + kick * n;
            }
        }
    }

    /// The acceleration the loop asks of the airframe (excluding gravity compensation).
    pub fn desired_acceleration(&self, velocity_mps: Vec3) -> Vec3 {
        let p = &self.params;
        let target = self.setpoint_mps + self.drift_mps + self.noise_mps;
        let error = target - velocity_mps;
        let mut horizontal = Vec3::new(error.x, error.y, 0.0) / p.time_constant_s;
        let norm = horizontal.norm();
        if norm > p.max_horizontal_accel_mps2 {
            horizontal *= p.max_horizontal_accel_mps2 / norm;
        }
        let vertical = (error.z / p.time_constant_s)
            .clamp(-p.max_vertical_accel_mps2, p.max_vertical_accel_mps2);
        Vec3::new(horizontal.x, horizontal.y, vertical + self.integral_z_mps2)
    }

    /// Integrates the vertical integrator over `dt_s`.
    pub fn integrate(&mut self, velocity_mps: Vec3, dt_s: f64, gravity_mps2: f64) {
        let target_z = self.setpoint_mps.z + self.drift_mps.z + self.noise_mps.z;
        let limit = MAX_INTEGRAL_FRACTION_OF_G * gravity_mps2;
        self.integral_z_mps2 = (self.integral_z_mps2
            + self.params.vertical_integral_gain_per_s2 * (target_z - velocity_mps.z) * dt_s)
            .clamp(-limit, limit);
    }

    /// Tracks `velocity_mps` from now on, dropping any pending command: the drone's own
    /// take-off and landing manoeuvres, which do not pass through the radio link.
    pub fn hold(&mut self, velocity_mps: Vec3) {
        self.pending.clear();
        self.setpoint_mps = velocity_mps;
    }

    /// Forgets every pending and current command: the drone hovers.
    pub fn clear(&mut self) {
        self.pending.clear();
        self.setpoint_mps = Vec3::zeros();
    }
}
