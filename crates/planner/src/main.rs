//! `skyhook-planner`: the control node.

use std::sync::Arc;
use std::time::Duration;

use anyhow::Context;
use clap::Parser;
use skyhook_bus::{init_tracing, shutdown_signal, Bus, BusArgs, ClockRole};
use skyhook_model::{DynamicsModel, Posterior, Variant};
use skyhook_physics::scenario::Scenario;
use skyhook_planner::audit::AuditSettings;
use skyhook_planner::command_line::{ControllerKind, PlannerArgs, PosteriorSource};
use skyhook_planner::controller::{Controller, LatentSource, ModelControl};
use skyhook_planner::mission::Mission;
use skyhook_planner::mpc::CemConfig;
use skyhook_planner::node::{Failsafe, PlannerOptions, ReferenceSpec};
use skyhook_planner::pid::PidConfig;
use skyhook_planner::random_pilot::PilotBounds;
use skyhook_planner::reference::WaypointFile;

/// Flies the payload along a reference path: reads skyhook/<drone>/state, publishes velocity
/// commands on skyhook/<drone>/cmd/vel at the control rate (hovering whenever the state is
/// stale or invalid), the reference on skyhook/<drone>/reference and (s, a, s') transitions on
/// skyhook/<drone>/transition. A Reference published on skyhook/<drone>/reference/set
/// replaces the path while flying.
#[derive(Parser, Debug)]
#[command(version)]
struct Cli {
    #[command(flatten)]
    bus: BusArgs,
    #[command(flatten)]
    planner: PlannerArgs,
}

fn read_toml<T: serde::de::DeserializeOwned>(
    path: &std::path::Path,
    what: &str,
) -> anyhow::Result<T> {
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("reading {what} {}", path.display()))?;
    toml::from_str(&text).with_context(|| format!("parsing {what} {}", path.display()))
}

fn read_cem(args: &PlannerArgs) -> anyhow::Result<CemConfig> {
    match &args.cem {
        Some(p) => read_toml(p, "CEM settings"),
        None => Ok(CemConfig::default()),
    }
}

fn model_controller(args: &PlannerArgs, variant: Variant) -> anyhow::Result<Controller> {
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
fn controller(args: &PlannerArgs) -> anyhow::Result<Controller> {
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
fn oracle_episode(args: &PlannerArgs) -> anyhow::Result<Box<Scenario>> {
    Ok(Box::new(Scenario::for_episode(
        args.oracle_scenario.as_deref(),
        args.oracle_seed,
        args.oracle_cable_length_m,
    )?))
}

/// The plan audit `--audit-out` asks for.
fn audit(args: &PlannerArgs) -> anyhow::Result<Option<AuditSettings>> {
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
fn failsafe(args: &PlannerArgs) -> anyhow::Result<Option<Failsafe>> {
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
    let Cli { bus, planner: args } = Cli::parse();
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
    let bus = Bus::open(&bus, "planner", ClockRole::Follower)
        .await
        .context("joining the bus")?;
    skyhook_planner::node::run(bus, options, shutdown_signal()).await
}
