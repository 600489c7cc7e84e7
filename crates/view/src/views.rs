//! Skyhook's own channels as Foxglove plots them: flat JSON records with units in the field
//! names, each with a JSON schema (draft 7, from `schemars`) advertised beside it.
//!
//! Timestamps: `stamp_ns` is the sender's wall-clock stamp (ns since the UNIX epoch),
//! `sim_time_s` its simulation-time stamp where the deployment runs one.

use schemars::JsonSchema;
use serde::{Deserialize, Serialize};
use skyhook_msgs::{
    FrameLatency, LatentPosterior, PayloadObservation, SimGroundTruth, Stamp, Telemetry,
    VelocityCommand,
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
