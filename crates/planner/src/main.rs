//! `skyhook-planner`: the control node.

use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use anyhow::Context;
use clap::Parser;
use skyhook_bus::{init_tracing, shutdown_signal, Bus, BusArgs, ClockRole};
use skyhook_model::{DynamicsModel, Posterior, Variant};
use skyhook_physics::scenario::Scenario;
use skyhook_planner::audit::AuditSettings;
use skyhook_planner::controller::{Controller, LatentSource, ModelControl};
use skyhook_planner::mission::Mission;
use skyhook_planner::mpc::CemConfig;
use skyhook_planner::node::{Failsafe, FailsafeAction, PlannerOptions, ReferenceSpec};
use skyhook_planner::pid::PidConfig;
use skyhook_planner::random_pilot::PilotBounds;
use skyhook_planner::reference::{PathShape, WaypointFile};

/// Flies the payload along a reference path: reads skyhook/<drone>/state, publishes velocity
/// commands on skyhook/<drone>/cmd/vel at the control rate (hovering whenever the state is
/// stale or invalid), the reference on skyhook/<drone>/reference and (s, a, s') transitions on
/// skyhook/<drone>/transition. A Reference published on skyhook/<drone>/reference/set
/// replaces the path while flying.
#[derive(Parser, Debug)]
#[command(version)]
struct Args {
    #[command(flatten)]
    bus: BusArgs,
    /// What flies: `latent`, `known`, `mbrl` and `history` plan with CEM over a learned model
    /// (--model, of that variant); `pid` follows the path with three PID loops; `oracle` plans
    /// with CEM over the simulator's own physics from its exact state (experiments only: give
    /// it the sim's scenario, seed and cable); `random` is the data-collection pilot (the
    /// authors' step noise, kept in view), which ignores the path.
    #[arg(long, value_enum, default_value_t = ControllerKind::Pid)]
    controller: ControllerKind,
    /// Checkpoint of the learned model (`skyhook train --out`), for the model controllers.
    #[arg(long, required_if_eq_any = [("controller", "latent"), ("controller", "known"), ("controller", "mbrl"), ("controller", "history")])]
    model: Option<PathBuf>,
    /// Where z comes from for `latent` and `known`: the adapter's posterior on the bus, or
    /// the prior N(0, I) held fixed (to measure what adaptation brings).
    #[arg(long, value_enum, default_value_t = PosteriorSource::Adapter)]
    posterior: PosteriorSource,
    /// `known` only: plan with the true cable length (metres) instead of an inferred z.
    #[arg(long, conflicts_with = "posterior")]
    known_cable_m: Option<f64>,
    /// `oracle` and --audit-out: the scenario file the sim flies (its built-in one when
    /// absent).
    #[arg(long)]
    oracle_scenario: Option<PathBuf>,
    /// `oracle` and --audit-out: the sim's --seed.
    #[arg(long)]
    oracle_seed: Option<u64>,
    /// `oracle` and --audit-out: the sim's --cable-length-m.
    #[arg(long)]
    oracle_cable_length_m: Option<f64>,
    /// Experiments only: audit every plan of a model (or oracle) controller on the
    /// simulator's physics from its exact state (`sim/truth`), beside the oracle's plans at
    /// the same CEM budget and at 4 times it, one JSON line per tick to this file (the gap
    /// to the oracle, `skyhook experiment gap`). Needs the sim's --oracle-seed and
    /// --oracle-cable-length-m (and --oracle-scenario for a scenario file); changes nothing
    /// the controller does.
    #[arg(long, requires_all = ["oracle_seed", "oracle_cable_length_m"])]
    audit_out: Option<PathBuf>,
    /// CEM settings (TOML: horizon, samples, elites, iterations, particles, action_bound_mps,
    /// initial_std_mps, cost = { kind = "weighted_l1" | "pixels", ... }, sample_next_state,
    /// keep_elites, solution = "elite_mean" | "best_candidate"); keys left out keep the
    /// defaults (the paper's budget with kept elites).
    #[arg(long)]
    cem: Option<PathBuf>,
    /// Seed of the random pilot and of CEM's sampling (with the node's name and the tick).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Reference path.
    #[arg(long, value_enum, default_value_t = PathShape::Circle, conflicts_with = "waypoints")]
    path: PathShape,
    /// Reference from a waypoint file (TOML: name, repeat, waypoints = [[u, v, area], ...]).
    #[arg(long)]
    waypoints: Option<PathBuf>,
    /// Fly a mission instead of one reference (TOML: name, [[legs]] with name, waypoints,
    /// until = "flown" | "reached" | "attached" | "detached", then = "release", timeout_s).
    #[arg(long, conflicts_with_all = ["waypoints", "path"])]
    mission: Option<PathBuf>,
    /// Fly the path once instead of lap after lap.
    #[arg(long)]
    once: bool,
    /// PID gains (TOML with lateral/vertical/depth = { kp, ki, kd }, max_speed_mps, max_integral_mps);
    /// default: the gains tuned in the realistic lab.
    #[arg(long)]
    pid: Option<PathBuf>,
    /// `random` only: the data-collection pilot's bounds (TOML: edge_margin_frac,
    /// low_limit_frac, high_limit_frac, area_ratio, recovery_mps, centring_mps_per_frac,
    /// max_speed_mps, noise_scale); default: the pilot for the realistic lab.
    #[arg(long)]
    pilot: Option<PathBuf>,
    /// Control rate.
    #[arg(long, default_value_t = 4.0)]
    rate_hz: f64,
    /// Time-to-live of each command, milliseconds.
    #[arg(long, default_value_t = 500)]
    ttl_ms: u32,
    /// Hover when the newest observation is older than this, milliseconds.
    #[arg(long, default_value_t = 500)]
    stale_after_ms: u64,
    /// Hover at once, between ticks, when no observation has arrived for this long
    /// (milliseconds; wall clock): vision or its camera has gone silent.
    #[arg(long, default_value_t = 300)]
    silence_after_ms: u64,
    /// Failsafe: once the payload has been seen, act when it has then been out of view (no
    /// fresh valid observation) for this long, seconds; 0 turns the failsafe off.
    #[arg(long, default_value_t = 3.0)]
    failsafe_after_s: f64,
    /// The failsafe's action: land where it is, or fly back to where the payload was last well
    /// in view (by the drone's telemetry) and hover there, landing if it is not back in view
    /// within 10 s.
    #[arg(long, value_enum, default_value_t = FailsafeAction::Land)]
    failsafe: FailsafeAction,
}

#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
enum ControllerKind {
    Latent,
    Known,
    Mbrl,
    History,
    Pid,
    Oracle,
    Random,
}

#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
enum PosteriorSource {
    Adapter,
    Prior,
}

fn read_toml<T: serde::de::DeserializeOwned>(
    path: &std::path::Path,
    what: &str,
) -> anyhow::Result<T> {
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("reading {what} {}", path.display()))?;
    toml::from_str(&text).with_context(|| format!("parsing {what} {}", path.display()))
}

fn read_cem(args: &Args) -> anyhow::Result<CemConfig> {
    match &args.cem {
        Some(p) => read_toml(p, "CEM settings"),
        None => Ok(CemConfig::default()),
    }
}

fn model_controller(args: &Args, variant: Variant) -> anyhow::Result<Controller> {
    let path = args
        .model
        .as_ref()
        .context("--model is required for this controller")?;
    let model = DynamicsModel::load_expecting(path, variant)
        .with_context(|| format!("loading the {variant} model"))?;
    let cem = read_cem(args)?;
    let dz = model.dynamics_variable_dim();
    let latent = match (args.known_cable_m, args.posterior) {
        (Some(cable), _) => {
            let z = model.known_z_for_cable(cable).with_context(|| {
                format!("--known-cable-m needs a known-variable model; this one is {variant}")
            })?;
            // Known exactly: a point mass, as in training.
            LatentSource::Fixed(Posterior {
                mean: vec![z],
                std: vec![1e-6],
            })
        }
        (None, PosteriorSource::Prior) => LatentSource::Fixed(Posterior::prior(dz)),
        (None, PosteriorSource::Adapter) => LatentSource::Adapter,
    };
    Ok(Controller::Model(ModelControl {
        model: Arc::new(model),
        cem,
        latent,
        seed: args.seed,
    }))
}

/// The controller `--controller` names, with its files read and checked.
fn controller(args: &Args) -> anyhow::Result<Controller> {
    Ok(match args.controller {
        ControllerKind::Pid => Controller::Pid(match &args.pid {
            Some(path) => {
                let gains: PidConfig = read_toml(path, "PID gains")?;
                gains
                    .check()
                    .map_err(anyhow::Error::msg)
                    .with_context(|| format!("PID gains {}", path.display()))?;
                gains
            }
            None => PidConfig::default(),
        }),
        ControllerKind::Random => Controller::Random {
            bounds: match &args.pilot {
                Some(path) => {
                    let bounds: PilotBounds = read_toml(path, "pilot bounds")?;
                    bounds
                        .check()
                        .map_err(anyhow::Error::msg)
                        .with_context(|| format!("pilot bounds {}", path.display()))?;
                    bounds
                }
                None => PilotBounds::default(),
            },
            seed: args.seed,
        },
        ControllerKind::Oracle => Controller::Oracle {
            scenario: oracle_episode(args)?,
            cem: read_cem(args)?,
            seed: args.seed,
        },
        ControllerKind::Latent => model_controller(args, Variant::Latent)?,
        ControllerKind::Known => model_controller(args, Variant::Known)?,
        ControllerKind::Mbrl => model_controller(args, Variant::Mbrl)?,
        ControllerKind::History => model_controller(args, Variant::History)?,
    })
}

/// The sim's episode the oracle (and the plan audit's oracles) copy: --oracle-scenario,
/// --oracle-seed, --oracle-cable-length-m.
fn oracle_episode(args: &Args) -> anyhow::Result<Box<Scenario>> {
    Ok(Box::new(Scenario::for_episode(
        args.oracle_scenario.as_deref(),
        args.oracle_seed,
        args.oracle_cable_length_m,
    )?))
}

/// The plan audit `--audit-out` asks for.
fn audit(args: &Args) -> anyhow::Result<Option<AuditSettings>> {
    let Some(out) = &args.audit_out else {
        return Ok(None);
    };
    anyhow::ensure!(
        !matches!(
            args.controller,
            ControllerKind::Pid | ControllerKind::Random
        ),
        "--audit-out audits plans: the {:?} controller makes none",
        args.controller
    );
    Ok(Some(AuditSettings {
        scenario: oracle_episode(args)?,
        cem: read_cem(args)?,
        seed: args.seed,
        out: out.clone(),
    }))
}

/// The failsafe `--failsafe` and `--failsafe-after-s` ask for (none for 0 s).
fn failsafe(args: &Args) -> anyhow::Result<Option<Failsafe>> {
    if args.failsafe_after_s == 0.0 {
        return Ok(None);
    }
    anyhow::ensure!(
        args.failsafe_after_s.is_finite() && args.failsafe_after_s > 0.0,
        "--failsafe-after-s must be a positive number of seconds, or 0 for none"
    );
    Ok(Some(Failsafe {
        after: Duration::from_secs_f64(args.failsafe_after_s),
        action: args.failsafe,
    }))
}

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    init_tracing();
    let args = Args::parse();
    anyhow::ensure!(
        args.rate_hz.is_finite() && (0.5..=100.0).contains(&args.rate_hz),
        "--rate-hz must be within 0.5..=100"
    );
    anyhow::ensure!(
        (1..=skyhook_msgs::MAX_COMMAND_TTL_MS).contains(&args.ttl_ms),
        "--ttl-ms must be within 1..={}",
        skyhook_msgs::MAX_COMMAND_TTL_MS
    );
    let controller = controller(&args)?;
    let reference = match &args.waypoints {
        Some(path) => {
            let file = WaypointFile::load(path)?;
            ReferenceSpec {
                name: file.name,
                waypoints: file.waypoints,
                repeat: file.repeat && !args.once,
            }
        }
        None => ReferenceSpec::path(args.path, !args.once),
    };
    let mission = args
        .mission
        .as_deref()
        .map(|path| Mission::load(path, 1.0 / args.rate_hz))
        .transpose()?;
    let options = PlannerOptions {
        controller,
        reference,
        mission,
        control_period: Duration::from_secs_f64(1.0 / args.rate_hz),
        command_ttl_ms: args.ttl_ms,
        stale_after: Duration::from_millis(args.stale_after_ms),
        silence_after: Duration::from_millis(args.silence_after_ms),
        failsafe: failsafe(&args)?,
        audit: audit(&args)?,
        ..PlannerOptions::default()
    };
    let bus = Bus::open(&args.bus, "planner", ClockRole::Follower)
        .await
        .context("joining the bus")?;
    skyhook_planner::node::run(bus, options, shutdown_signal()).await
}
