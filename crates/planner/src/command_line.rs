//! The planner node's options (`skyhook-planner --help`): the struct its binary parses and
//! whoever starts a planner fills in ([`NodeArgs::to_args`](skyhook_bus::command_line::NodeArgs::to_args) writes its
//! command line).

use std::path::PathBuf;

use crate::node::FailsafeAction;
use crate::reference::PathShape;

/// The planner's own options (the bus's, [`skyhook_bus::node::BusArgs`], come beside them).
#[derive(clap::Args, serde::Serialize, Debug, Clone, PartialEq)]
pub struct PlannerArgs {
    /// What flies: `latent`, `known`, `mbrl` and `history` plan with CEM over a learned model
    /// (--model, of that variant); `pid` follows the path with three PID loops; `oracle` plans
    /// with CEM over the simulator's own physics from its exact state (experiments only: give
    /// it the sim's scenario, seed and cable); `random` is the data-collection pilot (the
    /// authors' step noise, kept in view), which ignores the path.
    #[arg(long, value_enum, default_value_t = ControllerKind::Pid)]
    pub controller: ControllerKind,
    /// Checkpoint of the learned model (`skyhook train --out`), for the model controllers.
    #[arg(long, required_if_eq_any = [("controller", "latent"), ("controller", "known"), ("controller", "mbrl"), ("controller", "history")])]
    pub model: Option<PathBuf>,
    /// Where z comes from for `latent` and `known`: the adapter's posterior on the bus, or
    /// the prior N(0, I) held fixed (to measure what adaptation brings).
    #[arg(long, value_enum, default_value_t = PosteriorSource::Adapter)]
    pub posterior: PosteriorSource,
    /// `known` only: plan with the true cable length (metres) instead of an inferred z.
    #[arg(long, conflicts_with = "posterior")]
    pub known_cable_m: Option<f64>,
    /// `oracle` and --audit-out: the scenario file the sim flies (its built-in one when
    /// absent).
    #[arg(long)]
    pub oracle_scenario: Option<PathBuf>,
    /// `oracle` and --audit-out: the sim's --seed.
    #[arg(long)]
    pub oracle_seed: Option<u64>,
    /// `oracle` and --audit-out: the sim's --cable-length-m.
    #[arg(long)]
    pub oracle_cable_length_m: Option<f64>,
    /// Experiments only: audit every plan of a model (or oracle) controller on the
    /// simulator's physics from its exact state (`sim/truth`), beside the oracle's plans at
    /// the same CEM budget and at 4 times it, one JSON line per tick to this file (the gap
    /// to the oracle, `skyhook experiment gap`). Needs the sim's --oracle-seed and
    /// --oracle-cable-length-m (and --oracle-scenario for a scenario file); changes nothing
    /// the controller does.
    #[arg(long, requires_all = ["oracle_seed", "oracle_cable_length_m"])]
    pub audit_out: Option<PathBuf>,
    /// CEM settings (TOML: horizon, samples, elites, iterations, particles, action_bound_mps,
    /// initial_std_mps, cost = { kind = "weighted_l1" | "pixels", ... }, sample_next_state,
    /// keep_elites, solution = "elite_mean" | "best_candidate"); keys left out keep the
    /// defaults (the paper's budget with kept elites).
    #[arg(long)]
    pub cem: Option<PathBuf>,
    /// Seed of the random pilot and of CEM's sampling (with the node's name and the tick).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Reference path.
    #[arg(long, value_enum, default_value_t = PathShape::Circle, conflicts_with = "waypoints")]
    pub path: PathShape,
    /// Reference from a waypoint file (TOML: name, repeat, waypoints = [[u, v, area], ...]).
    #[arg(long)]
    pub waypoints: Option<PathBuf>,
    /// Fly a mission instead of one reference (TOML: name, [[legs]] with name, waypoints,
    /// until = "flown" | "reached" | "attached" | "detached", then = "release", timeout_s).
    #[arg(long, conflicts_with_all = ["waypoints", "path"])]
    pub mission: Option<PathBuf>,
    /// Fly the path once instead of lap after lap.
    #[arg(long)]
    pub once: bool,
    /// PID gains (TOML with lateral/vertical/depth = { kp, ki, kd }, max_speed_mps, max_integral_mps);
    /// default: the gains tuned in the realistic lab.
    #[arg(long)]
    pub pid: Option<PathBuf>,
    /// `random` only: the data-collection pilot's bounds (TOML: edge_margin_frac,
    /// low_limit_frac, high_limit_frac, area_ratio, recovery_mps, centring_mps_per_frac,
    /// max_speed_mps, noise_scale); default: the pilot for the realistic lab.
    #[arg(long)]
    pub pilot: Option<PathBuf>,
    /// Control rate.
    #[arg(long, default_value_t = 4.0)]
    pub rate_hz: f64,
    /// Time-to-live of each command, milliseconds.
    #[arg(long, default_value_t = 500)]
    pub ttl_ms: u32,
    /// Hover when the newest observation is older than this, milliseconds.
    #[arg(long, default_value_t = 500)]
    pub stale_after_ms: u64,
    /// Hover at once, between ticks, when no observation has arrived for this long
    /// (milliseconds; wall clock): vision or its camera has gone silent.
    #[arg(long, default_value_t = 300)]
    pub silence_after_ms: u64,
    /// Failsafe: once the payload has been seen, act when it has then been out of view (no
    /// fresh valid observation) for this long, seconds; 0 turns the failsafe off.
    #[arg(long, default_value_t = 3.0)]
    pub failsafe_after_s: f64,
    /// The failsafe's action: land where it is, or fly back to where the payload was last well
    /// in view (by the drone's telemetry) and hover there, landing if it is not back in view
    /// within 10 s.
    #[arg(long, value_enum, default_value_t = FailsafeAction::Land)]
    pub failsafe: FailsafeAction,
}

/// What flies (`--controller`).
#[derive(clap::ValueEnum, serde::Serialize, Clone, Copy, Debug, PartialEq, Eq)]
#[serde(rename_all = "kebab-case")]
pub enum ControllerKind {
    Latent,
    Known,
    Mbrl,
    History,
    Pid,
    Oracle,
    Random,
}

/// Where z comes from for `latent` and `known` (`--posterior`).
#[derive(clap::ValueEnum, serde::Serialize, Clone, Copy, Debug, PartialEq, Eq)]
#[serde(rename_all = "kebab-case")]
pub enum PosteriorSource {
    Adapter,
    Prior,
}

skyhook_bus::node_args!(PlannerArgs, "skyhook-planner");

#[cfg(test)]
mod tests {
    use super::*;

    /// Every option away from its default in one case or another (the options that conflict
    /// with one another in different cases).
    #[test]
    fn every_option_reads_back_as_written() {
        let adapting = PlannerArgs {
            controller: ControllerKind::Latent,
            model: Some("models/latent.skm".into()),
            posterior: PosteriorSource::Prior,
            oracle_scenario: Some("deploy/scenarios/realistic.toml".into()),
            oracle_seed: Some(7),
            oracle_cable_length_m: Some(0.27),
            audit_out: Some("flight.audit.jsonl".into()),
            cem: Some("cem.toml".into()),
            seed: 3,
            path: PathShape::Figure8,
            once: true,
            rate_hz: 5.0,
            ttl_ms: 400,
            stale_after_ms: 450,
            silence_after_ms: 250,
            failsafe_after_s: 2.5,
            failsafe: FailsafeAction::Return,
            ..PlannerArgs::default()
        };
        let known = PlannerArgs {
            controller: ControllerKind::Known,
            model: Some("models/known.skm".into()),
            known_cable_m: Some(0.18),
            waypoints: Some("waypoints.toml".into()),
            pid: Some("pid.toml".into()),
            pilot: Some("pilot.toml".into()),
            ..PlannerArgs::default()
        };
        let mission = PlannerArgs {
            mission: Some("pickup.toml".into()),
            ..PlannerArgs::default()
        };
        skyhook_bus::command_line::check_round_trip(&[adapting, known, mission]).unwrap();
    }
}
