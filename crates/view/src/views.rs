//! Skyhook's own channels as Foxglove plots them: flat JSON records with units in the field
//! names, each with a JSON schema (draft 7, from `schemars`) advertised beside it.
//!
//! Timestamps: `stamp_ns` is the sender's wall-clock stamp (ns since the UNIX epoch),
//! `sim_time_s` its simulation-time stamp where the deployment runs one.

use schemars::JsonSchema;
use serde::{Deserialize, Serialize};
use skyhook_msgs::{
    FrameLatency, LatentPosterior, PayloadObservation, PayloadState, PlanPreview, SimGroundTruth,
    Stamp, Telemetry, VelocityCommand,
};

fn sim_time_s(stamp: &Stamp) -> f64 {
    stamp.sim_time_ns as f64 * 1e-9
}

/// What vision saw on one frame (`state`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct PayloadView {
    pub seq: u64,
    pub tick: u64,
    pub frame_seq: u64,
    pub stamp_ns: u64,
    pub sim_time_s: f64,
    /// False when no payload was found on the frame (the other fields are then 0).
    pub valid: bool,
    pub u_frac: f64,
    pub v_frac: f64,
    pub area_frac: f64,
    pub u_px: f64,
    pub v_px: f64,
    pub area_px2: f64,
    /// Frame capture to this observation's publication, ms (wall clock).
    pub frame_age_ms: f64,
}

impl PayloadView {
    pub fn of(o: &PayloadObservation) -> Self {
        Self {
            seq: o.header.seq,
            tick: o.tick,
            frame_seq: o.frame_seq,
            stamp_ns: o.header.stamp.wall_time_ns,
            sim_time_s: sim_time_s(&o.header.stamp),
            valid: o.valid,
            u_frac: o.state.u_frac,
            v_frac: o.state.v_frac,
            area_frac: o.state.area_frac,
            u_px: o.u_px,
            v_px: o.v_px,
            area_px2: o.area_px2,
            frame_age_ms: (o.header.stamp.wall_time_ns as f64 - o.frame_stamp.wall_time_ns as f64)
                * 1e-6,
        }
    }
}

/// A point of the image in pixels, from normalised coordinates.
pub fn pixels(s: &PayloadState, (width, height): (u32, u32)) -> (f64, f64) {
    (s.u_frac * f64::from(width), s.v_frac * f64::from(height))
}

/// The distance between two states in the image, pixels (area ignored).
pub fn distance_px(a: &PayloadState, b: &PayloadState, size: (u32, u32)) -> f64 {
    let ((au, av), (bu, bv)) = (pixels(a, size), pixels(b, size));
    (au - bu).hypot(av - bv)
}

/// The planner's tick (`plan`): where the payload is, where it should be, and how far off.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct PlanView {
    pub seq: u64,
    pub tick: u64,
    pub stamp_ns: u64,
    pub sim_time_s: f64,
    /// The observed payload the tick planned from, pixels.
    pub payload_u_px: f64,
    pub payload_v_px: f64,
    /// This tick's goal (the next state is scored against it), pixels.
    pub goal_u_px: f64,
    pub goal_v_px: f64,
    /// The tracking error as the experiments score it: this tick's observed payload against
    /// the goal the previous tick aimed at, pixels; absent when the previous tick did not plan
    /// (no fresh observation) or its plan was not seen (the experiments score such a tick at
    /// the last position seen).
    pub tracking_error_px: Option<f64>,
    /// How far the payload is from this tick's goal, pixels.
    pub to_goal_px: f64,
    /// Steps the controller predicted (0 for PID and random) and the horizon's length.
    pub predicted_steps: u32,
    pub horizon_steps: u32,
    /// The predicted state one step ahead against this tick's goal, pixels (absent without a
    /// prediction): what the controller expects the next tracking error to be.
    pub predicted_error_px: Option<f64>,
}

impl PlanView {
    /// The view of `plan` in an image of `size` (width, height) px; `previous` is the last
    /// plan seen before it.
    pub fn of(plan: &PlanPreview, previous: Option<&PlanPreview>, size: (u32, u32)) -> Self {
        let (payload_u_px, payload_v_px) = pixels(&plan.state, size);
        let goal = &plan.goals[0];
        let (goal_u_px, goal_v_px) = pixels(goal, size);
        let tracking_error_px = previous
            .filter(|p| p.tick + 1 == plan.tick)
            .map(|p| distance_px(&plan.state, &p.goals[0], size));
        Self {
            seq: plan.header.seq,
            tick: plan.tick,
            stamp_ns: plan.header.stamp.wall_time_ns,
            sim_time_s: sim_time_s(&plan.header.stamp),
            payload_u_px,
            payload_v_px,
            goal_u_px,
            goal_v_px,
            tracking_error_px,
            to_goal_px: distance_px(&plan.state, goal, size),
            predicted_steps: plan.predicted.len() as u32,
            horizon_steps: plan.goals.len() as u32,
            predicted_error_px: plan.predicted.first().map(|p| distance_px(p, goal, size)),
        }
    }
}

/// One dimension of the latent posterior, for a plot of μ ± σ.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct LatentDimension {
    pub mean: f64,
    pub std: f64,
    pub lower: f64,
    pub upper: f64,
}

/// The adapter's posterior over the dynamics variable (`posterior`), as sent.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct PosteriorView {
    pub seq: u64,
    pub tick: u64,
    pub stamp_ns: u64,
    pub sim_time_s: f64,
    /// μ and Σ's diagonal exactly as on the bus.
    pub mean: Vec<f64>,
    pub variance: Vec<f64>,
    /// μ ± σ per dimension.
    pub dims: Vec<LatentDimension>,
    pub transitions_used: u32,
    pub steps: u64,
    pub elbo: f64,
}

impl PosteriorView {
    pub fn of(p: &LatentPosterior) -> Self {
        Self {
            seq: p.header.seq,
            tick: p.tick,
            stamp_ns: p.header.stamp.wall_time_ns,
            sim_time_s: sim_time_s(&p.header.stamp),
            mean: p.mean.clone(),
            variance: p.variance.clone(),
            dims: p
                .mean
                .iter()
                .zip(&p.variance)
                .map(|(&mean, &var)| {
                    let std = var.sqrt();
                    LatentDimension {
                        mean,
                        std,
                        lower: mean - std,
                        upper: mean + std,
                    }
                })
                .collect(),
            transitions_used: p.transitions_used,
            steps: p.steps,
            elbo: p.elbo,
        }
    }
}

/// A velocity command (`cmd/vel`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct CommandView {
    pub seq: u64,
    pub tick: u64,
    pub stamp_ns: u64,
    pub sim_time_s: f64,
    pub sender: String,
    pub x_mps: f64,
    pub y_mps: f64,
    pub z_mps: f64,
    pub yaw_rate_radps: f64,
    pub ttl_ms: u32,
}

impl CommandView {
    pub fn of(c: &VelocityCommand) -> Self {
        Self {
            seq: c.header.seq,
            tick: c.tick,
            stamp_ns: c.header.stamp.wall_time_ns,
            sim_time_s: sim_time_s(&c.header.stamp),
            sender: c.sender.clone(),
            x_mps: c.velocity.x_mps,
            y_mps: c.velocity.y_mps,
            z_mps: c.velocity.z_mps,
            yaw_rate_radps: c.yaw_rate_radps,
            ttl_ms: c.ttl_ms,
        }
    }
}

/// The drone's own report (`telemetry`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct TelemetryView {
    pub seq: u64,
    pub stamp_ns: u64,
    /// `Simulated`, `Connected` or `Lost`.
    pub link: String,
    pub flying: bool,
    pub pitch_deg: f64,
    pub roll_deg: f64,
    pub yaw_deg: f64,
    pub vx_mps: f64,
    pub vy_mps: f64,
    pub vz_mps: f64,
    pub height_m: f64,
    pub tof_m: f64,
    pub flight_time_s: f64,
    pub battery_pct: u8,
    pub temperature_c: f64,
}

impl TelemetryView {
    pub fn of(t: &Telemetry) -> Self {
        Self {
            seq: t.header.seq,
            stamp_ns: t.header.stamp.wall_time_ns,
            link: format!("{:?}", t.link),
            flying: t.flying,
            pitch_deg: t.pitch_deg,
            roll_deg: t.roll_deg,
            yaw_deg: t.yaw_deg,
            vx_mps: t.velocity.x_mps,
            vy_mps: t.velocity.y_mps,
            vz_mps: t.velocity.z_mps,
            height_m: t.height_m,
            tof_m: t.tof_m,
            flight_time_s: t.flight_time_s,
            battery_pct: t.battery_pct,
            temperature_c: t.temperature_c,
        }
    }
}

/// The camera's capture latency as vision measures it (`camera/latency`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct LatencyView {
    pub frame: u64,
    pub latency_ms: f64,
    pub resynchronised: u64,
}

impl LatencyView {
    pub fn of(l: &FrameLatency) -> Self {
        Self {
            frame: l.frame,
            latency_ms: l.latency_ms,
            resynchronised: l.resynchronised,
        }
    }
}

/// The simulator's truth (`sim/truth`): only where a simulator runs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct TruthView {
    pub tick: u64,
    pub sim_time_s: f64,
    pub drone_position_m: [f64; 3],
    pub drone_velocity_mps: [f64; 3],
    pub payload_position_m: [f64; 3],
    pub payload_velocity_mps: [f64; 3],
    pub cable_length_m: f64,
    pub cable_taut: bool,
    pub payload_attached: bool,
    pub in_view: bool,
    /// The payload's exact projection, px: what a perfect tracker would report.
    pub u_px: f64,
    pub v_px: f64,
}

impl TruthView {
    pub fn of(g: &SimGroundTruth) -> Self {
        Self {
            tick: g.tick,
            sim_time_s: sim_time_s(&g.header.stamp),
            drone_position_m: g.drone_position_m,
            drone_velocity_mps: g.drone_velocity_mps,
            payload_position_m: g.payload_position_m,
            payload_velocity_mps: g.payload_velocity_mps,
            cable_length_m: g.cable_length_m,
            cable_taut: g.cable_taut,
            payload_attached: g.payload_attached,
            in_view: g.projection.in_view,
            u_px: g.projection.u_px,
            v_px: g.projection.v_px,
        }
    }
}

/// One key's traffic over the last rate window.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct KeyRate {
    /// The key's suffix (`state`, `cmd/vel`, ...).
    pub key: String,
    pub rate_hz: f64,
    pub messages: u64,
    /// Messages that did not decode or validate (never republished).
    pub rejected: u64,
}

/// What `skyhook monitor` shows: the nodes alive and each key's rate.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct BusView {
    pub drone: String,
    pub nodes_alive: Vec<String>,
    pub keys: Vec<KeyRate>,
}
