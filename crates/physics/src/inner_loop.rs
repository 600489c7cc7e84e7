//! The Tello's onboard flight controller, as the drone's motors see it.
//!
//! A command reaches the controller after a transport delay (the dead time between sending
//! `rc` and the drone starting to move). Horizontally the controller drives the drone's
//! velocity toward it as a first-order lag of time constant `tau` (proportional control,
//! acceleration-limited); the set-point wanders by a slow Ornstein–Uhlenbeck drift, like the
//! Tello's optical-flow position hold. The horizontal axes and the vertical one have their own
//! delay, lag and speed per rc unit: the measured Tello responds to vertical sticks faster and
//! less strongly than to horizontal ones (`deploy/scenarios/realistic.toml` cites the
//! measurements).
//!
//! Vertically the drone holds its height ([`VerticalHold::Height`], the realistic lab): the
//! commanded climb rate drives a reference model (the same first-order lag, which is what the
//! fitted stick response measures), whose integral is the height set-point, so a zero stick
//! holds the height reached. A cascade of a height P loop and a climb-rate PI loop, acting on
//! tracking errors seen `reaction_delay_s` late (sensing and motors), pushes the drone back
//! onto the reference: a load that attaches makes it dip, and the climb-rate integrator takes
//! the new weight up, so it comes back to the set-point instead of sinking for good. This is
//! the structure of every open flight stack's height hold (Crazyflie, PX4, ArduPilot; see
//! `docs/REALISM.md`). The first wave's loop ([`VerticalHold::VelocityIntegral`], the simple
//! lab) is a climb-rate P loop with an integrator on the climb-rate error: it holds the climb
//! rate, not the height, so a new load sinks the drone and nothing brings it back.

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

/// The gains of a height hold: a height P loop feeding a climb-rate PI loop.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HeightHoldGains {
    /// Climb rate asked per metre below the set-point, 1/s.
    pub position_gain_per_s: f64,
    /// Acceleration asked per m/s of climb-rate error, 1/s.
    pub velocity_gain_per_s: f64,
    /// Integral gain on the climb-rate error, 1/s²: what takes up a change of weight.
    pub velocity_integral_gain_per_s2: f64,
    /// How late the hold sees its tracking errors (height sensing, estimation, motor lag).
    pub reaction_delay_s: f64,
}

/// How the vertical axis holds the drone up.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum VerticalHold {
    /// The first wave's loop: climb-rate P (the axis's time constant) with an integrator on
    /// the climb-rate error, 1/s². A change of weight leaves a lasting height offset.
    VelocityIntegral { integral_gain_per_s2: f64 },
    /// A flight controller's height hold (the module's doc).
    Height(HeightHoldGains),
}

/// Parameters of the loop, drawn from the scenario for one episode.
#[derive(Debug, Clone, PartialEq)]
pub struct InnerLoopParams {
    pub horizontal: AxisResponse,
    pub vertical: AxisResponse,
    pub max_horizontal_accel_mps2: f64,
    pub max_vertical_accel_mps2: f64,
    pub vertical_hold: VerticalHold,
    pub drift_std_mps: f64,
    pub drift_correlation_s: f64,
    pub velocity_noise_std_mps: f64,
    /// The thrust the motors have beyond hover, as a fraction of g. With the height hold it
    /// bounds the sum of what the vertical axis asks at once (the hover trim, the commanded
    /// climb, the feedback and the integrator); the climb-rate loop
    /// ([`VerticalHold::VelocityIntegral`]) clamps its integrator (trim included) to it.
    pub thrust_margin_fraction_of_g: f64,
}

/// Correlation time of the velocity noise.
const VELOCITY_NOISE_CORRELATION_S: f64 = 0.05;

/// What the height hold senses of the drone at the start of a physics step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DroneVertical {
    pub height_m: f64,
    pub climb_mps: f64,
    pub gravity_mps2: f64,
}

/// The height hold's state ([`VerticalHold::Height`]).
#[derive(Debug, Clone, Default)]
struct HeightHoldState {
    /// The reference model's climb rate: the commanded climb as the drone is meant to fly it.
    model_velocity_mps: f64,
    /// The height set-point, metres in the world frame: the reference model's integral.
    setpoint_m: f64,
    /// The climb-rate integrator, m/s², on top of the trim.
    integral_mps2: f64,
    /// Tracking errors (height m, climb rate m/s) of the last `reaction_delay_s`, oldest
    /// first; the hold acts on the oldest.
    errors: VecDeque<(f64, f64)>,
    /// The vertical acceleration asked for during the current physics step.
    command_mps2: f64,
}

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
    /// The hover trim for the weight carried when the hold was set up, m/s² (the thrust a
    /// flight controller learns at take-off); the climb-rate velocity loop's integrator starts
    /// from it ([`VerticalHold::VelocityIntegral`], where it is the integrator itself).
    integral_z_mps2: f64,
    height: HeightHoldState,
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
            height: HeightHoldState::default(),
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

    /// Sets the hover trim as if the drone had been hovering with `carried_kg` hanging from
    /// a drone of `drone_kg`: a trimmed start instead of a sag.
    pub fn trim_for_load(&mut self, drone_kg: f64, carried_kg: f64, gravity_mps2: f64) {
        let limit = self.params.thrust_margin_fraction_of_g * gravity_mps2;
        self.integral_z_mps2 = (carried_kg / drone_kg * gravity_mps2).clamp(-limit, limit);
    }

    /// Sets the height hold up as settled at height `z_m`, climbing at `climb_mps`: the
    /// set-point where the drone is, the reference model at its climb rate, no correction
    /// under way (the hover trim is kept). What the drone does when its motors start, and what
    /// a copy of the loop starts from when all it knows is the drone's state (the oracle).
    pub fn engage_height_hold(&mut self, z_m: f64, climb_mps: f64) {
        if self.holds_height() {
            self.height = HeightHoldState {
                model_velocity_mps: climb_mps,
                setpoint_m: z_m,
                ..HeightHoldState::default()
            };
        }
    }

    /// Whether the vertical axis is a height hold ([`VerticalHold::Height`]).
    pub fn holds_height(&self) -> bool {
        matches!(self.params.vertical_hold, VerticalHold::Height(_))
    }

    pub fn setpoint_mps(&self) -> Vec3 {
        self.setpoint_mps
    }

    /// The height set-point of the height hold, metres (`None` with the first wave's loop).
    pub fn height_setpoint_m(&self) -> Option<f64> {
        self.holds_height().then_some(self.height.setpoint_m)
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

    /// Advances the delay line, the drift and the height hold by `dt_s`, ending at `now_s`,
    /// from the drone's state at the start of the step.
    pub fn advance(&mut self, now_s: f64, dt_s: f64, drone: DroneVertical, rng: &mut impl Rng) {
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
        if let VerticalHold::Height(gains) = self.params.vertical_hold {
            self.hold_height(gains, dt_s, drone);
        }
    }

    /// One step of the height hold: the acceleration it asks for over this step, then the
    /// reference model and the integrator moved on. A commanded climb is flown within the
    /// axis's acceleration limit (the stick response); that climb, the hold's corrections and
    /// the hover trim together within the thrust the motors have beyond hover.
    fn hold_height(&mut self, gains: HeightHoldGains, dt_s: f64, drone: DroneVertical) {
        let limit = self.params.max_vertical_accel_mps2;
        let thrust_margin = self.params.thrust_margin_fraction_of_g * drone.gravity_mps2;
        let tau = self.params.vertical.time_constant_s;
        let h = &mut self.height;
        h.errors.push_back((
            h.setpoint_m - drone.height_m,
            h.model_velocity_mps - drone.climb_mps,
        ));
        let delay_steps = (gains.reaction_delay_s / dt_s).round() as usize;
        while h.errors.len() > delay_steps + 1 {
            h.errors.pop_front();
        }
        // Until the delay has filled (just engaged), the errors it would have seen were none.
        let (height_error_m, climb_error_mps) = if h.errors.len() > delay_steps {
            h.errors[0]
        } else {
            (0.0, 0.0)
        };
        // The climb rate the height loop asks for beyond the reference model's, and the
        // climb-rate error the PI loop works on (the fast noise enters as a disturbance of it).
        let rate_error =
            climb_error_mps + gains.position_gain_per_s * height_error_m + self.noise_mps.z;
        // The motors give at most the thrust beyond hover, for everything the axis asks at
        // once: the hover trim, the stick's climb, the feedback and the integrator. The
        // integrator stops where trim and integrator together reach the margin (anti-windup),
        // and the step's command is what is left of it beside the trim.
        let trim = self.integral_z_mps2;
        // (The trim is within the margin, so the bounds straddle zero; `min`/`max` keep
        // `clamp` well-defined all the same.)
        let (lowest, highest) = (
            (-thrust_margin - trim).min(0.0),
            (thrust_margin - trim).max(0.0),
        );
        h.integral_mps2 = (h.integral_mps2
            + gains.velocity_integral_gain_per_s2 * rate_error * dt_s)
            .clamp(lowest, highest);
        let model_accel = ((self.setpoint_mps.z - h.model_velocity_mps) / tau).clamp(-limit, limit);
        h.command_mps2 = (model_accel + gains.velocity_gain_per_s * rate_error + h.integral_mps2)
            .clamp(lowest, highest);
        h.setpoint_m += (h.model_velocity_mps + 0.5 * model_accel * dt_s) * dt_s;
        h.model_velocity_mps += model_accel * dt_s;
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
        let vertical = match p.vertical_hold {
            VerticalHold::VelocityIntegral { .. } => (error.z / p.vertical.time_constant_s)
                .clamp(-p.max_vertical_accel_mps2, p.max_vertical_accel_mps2),
            VerticalHold::Height(_) => self.height.command_mps2,
        };
        Vec3::new(horizontal.x, horizontal.y, vertical + self.integral_z_mps2)
    }

    /// Integrates the first wave's climb-rate integrator over `dt_s` (the height hold moves
    /// its own in [`InnerLoop::advance`]).
    pub fn integrate(&mut self, velocity_mps: Vec3, dt_s: f64, gravity_mps2: f64) {
        let VerticalHold::VelocityIntegral {
            integral_gain_per_s2,
        } = self.params.vertical_hold
        else {
            return;
        };
        let target_z = self.setpoint_mps.z + self.drift_mps.z + self.noise_mps.z;
        let limit = self.params.thrust_margin_fraction_of_g * gravity_mps2;
        self.integral_z_mps2 = (self.integral_z_mps2
            + integral_gain_per_s2 * (target_z - velocity_mps.z) * dt_s)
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
