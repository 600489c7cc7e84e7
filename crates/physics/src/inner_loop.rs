//! The Tello's onboard velocity loop, as the drone's motors see it.
//!
//! A command reaches the loop after a transport delay (the dead time between sending `rc` and
//! the drone starting to move); the loop then drives the drone's velocity toward it as a
//! first-order lag of time constant `tau` (proportional control, acceleration-limited), plus
//! integral action on the vertical axis, which is how the real drone holds altitude against the
//! payload's weight. The horizontal axes and the vertical one have their own delay, lag and
//! speed per rc unit: the measured Tello responds to vertical sticks faster and less strongly
//! than to horizontal ones (`deploy/scenarios/realistic.toml` cites the measurements). The
//! horizontal set-point wanders by a slow Ornstein–Uhlenbeck drift, like the Tello's
//! optical-flow position hold.

use std::collections::VecDeque;

use rand::Rng;
use rand_distr::StandardNormal;

use crate::Vec3;

/// How one group of axes (horizontal x–y, or vertical z) answers a command.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AxisResponse {
    /// Time constant of the first-order velocity loop.
    pub time_constant_s: f64,
    /// Dead time between a command arriving and the loop acting on it.
    pub transport_delay_s: f64,
    /// Speed per unit of the SDK's rc stick value (the bus's m/s commands are rc = 100 v).
    pub speed_per_rc_unit_mps: f64,
}

impl AxisResponse {
    /// Gain from the bus's m/s command to the speed actually flown: the bus convention is
    /// rc = 100 v, and the drone flies `speed_per_rc_unit_mps` per rc unit.
    pub fn command_gain(&self) -> f64 {
        100.0 * self.speed_per_rc_unit_mps
    }
}

/// Parameters of the loop, drawn from the scenario for one episode.
#[derive(Debug, Clone, PartialEq)]
pub struct InnerLoopParams {
    pub horizontal: AxisResponse,
    pub vertical: AxisResponse,
    pub max_horizontal_accel_mps2: f64,
    pub max_vertical_accel_mps2: f64,
    pub vertical_integral_gain_per_s2: f64,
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
    /// Horizontal set-points in flight through the transport delay: (time they take effect,
    /// x, y in m/s actually flown).
    pending_horizontal: VecDeque<(f64, [f64; 2])>,
    /// Vertical set-points in flight: (time they take effect, z in m/s).
    pending_vertical: VecDeque<(f64, f64)>,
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
            pending_horizontal: VecDeque::new(),
            pending_vertical: VecDeque::new(),
            setpoint_mps: Vec3::zeros(),
            drift_mps: Vec3::zeros(),
            noise_mps: Vec3::zeros(),
            integral_z_mps2: 0.0,
        }
    }

    /// Queues a set-point in m/s actually flown, received at `now_s`.
    fn queue(&mut self, now_s: f64, flown_mps: Vec3) {
        let (h, v) = (self.params.horizontal, self.params.vertical);
        self.pending_horizontal
            .push_back((now_s + h.transport_delay_s, [flown_mps.x, flown_mps.y]));
        self.pending_vertical
            .push_back((now_s + v.transport_delay_s, flown_mps.z));
    }

    /// Queues a velocity command (m/s in the bus's convention) received at `now_s`.
    pub fn command(&mut self, now_s: f64, velocity_mps: Vec3) {
        let (h, v) = (
            self.params.horizontal.command_gain(),
            self.params.vertical.command_gain(),
        );
        let flown = Vec3::new(velocity_mps.x * h, velocity_mps.y * h, velocity_mps.z * v);
        self.queue(now_s, flown);
    }

    /// Queues an SDK `rc a b c` stick command received at `now_s`.
    pub fn command_rc(&mut self, now_s: f64, rc: [i32; 3]) {
        let (h, v) = (
            self.params.horizontal.speed_per_rc_unit_mps,
            self.params.vertical.speed_per_rc_unit_mps,
        );
        let flown = Vec3::new(rc[0] as f64 * h, rc[1] as f64 * h, rc[2] as f64 * v);
        self.queue(now_s, flown);
    }

    /// Rebuilds the delay line from commands sent before `now_s` (each `(sent at, m/s in the
    /// bus's convention)`, oldest first), as if the loop had received them then: what a copy of
    /// the loop needs to continue from a known command history (the oracle's rollouts).
    pub fn replay(&mut self, now_s: f64, commands: &[(f64, Vec3)]) {
        self.pending_horizontal.clear();
        self.pending_vertical.clear();
        for &(sent_s, velocity) in commands {
            self.command(sent_s, velocity);
        }
        self.apply_due(now_s);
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

    /// Makes every queued set-point due by `now_s` the current one.
    fn apply_due(&mut self, now_s: f64) {
        while let Some(&(at, [x, y])) = self.pending_horizontal.front() {
            if at > now_s {
                break;
            }
            self.setpoint_mps.x = x;
            self.setpoint_mps.y = y;
            self.pending_horizontal.pop_front();
        }
        while let Some(&(at, z)) = self.pending_vertical.front() {
            if at > now_s {
                break;
            }
            self.setpoint_mps.z = z;
            self.pending_vertical.pop_front();
        }
    }

    /// Advances the delay line and the drift by `dt_s`, ending at `now_s`.
    pub fn advance(&mut self, now_s: f64, dt_s: f64, rng: &mut impl Rng) {
        self.apply_due(now_s);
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
        let mut horizontal = Vec3::new(error.x, error.y, 0.0) / p.horizontal.time_constant_s;
        let norm = horizontal.norm();
        if norm > p.max_horizontal_accel_mps2 {
            horizontal *= p.max_horizontal_accel_mps2 / norm;
        }
        let vertical = (error.z / p.vertical.time_constant_s)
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

    /// Tracks `velocity_mps` (as flown) from now on, dropping any pending command: the drone's
    /// own take-off and landing manoeuvres, which do not pass through the radio link.
    pub fn hold(&mut self, velocity_mps: Vec3) {
        self.pending_horizontal.clear();
        self.pending_vertical.clear();
        self.setpoint_mps = velocity_mps;
    }

    /// Forgets every pending and current command: the drone hovers.
    pub fn clear(&mut self) {
        self.hold(Vec3::zeros());
    }
}
