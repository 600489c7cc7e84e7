//! `skyhook-planner`: the control node.

use std::time::Duration;

use anyhow::Context;
use clap::Parser;
use skyhook_bus::{init_tracing, shutdown_signal, Bus, BusArgs, ClockRole};
use skyhook_planner::node::{Controller, PlannerOptions};
use skyhook_planner::pid::PidConfig;
use skyhook_planner::random_pilot::PilotBounds;
use skyhook_planner::reference::PathShape;

/// Flies the payload along a reference path: reads skyhook/<drone>/state, publishes velocity
/// commands on skyhook/<drone>/cmd/vel at the control rate (hovering whenever the state is
/// stale or invalid), the reference on skyhook/<drone>/reference and (s, a, s') transitions on
/// skyhook/<drone>/transition.
#[derive(Parser, Debug)]
#[command(version)]
struct Args {
    #[command(flatten)]
    bus: BusArgs,
    /// What flies: `pid` follows the reference path; `random` is the data-collection pilot
    /// (the authors' step noise, kept in view), which ignores the path.
    #[arg(long, value_enum, default_value_t = ControllerKind::Pid)]
    controller: ControllerKind,
    /// Seed of the random pilot (with the node's name).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Reference path.
    #[arg(long, value_enum, default_value_t = PathShape::Circle)]
    path: PathShape,
    /// Fly the path once instead of lap after lap.
    #[arg(long)]
    once: bool,
    /// PID gains (TOML with lateral/vertical/depth = { kp, ki, kd }, max_speed_mps, max_integral_mps).
    #[arg(long)]
    pid: Option<std::path::PathBuf>,
    /// Control rate.
    #[arg(long, default_value_t = 4.0)]
    rate_hz: f64,
    /// Time-to-live of each command, milliseconds.
    #[arg(long, default_value_t = 500)]
    ttl_ms: u32,
    /// Hover when the newest observation is older than this, milliseconds.
    #[arg(long, default_value_t = 500)]
    stale_after_ms: u64,
}

#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
enum ControllerKind {
    Pid,
    Random,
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
    let pid: PidConfig = match &args.pid {
        Some(path) => {
            let text = std::fs::read_to_string(path)
                .with_context(|| format!("reading {}", path.display()))?;
            toml::from_str(&text)
                .with_context(|| format!("parsing PID gains {}", path.display()))?
        }
        None => PidConfig::default(),
    };
    let controller = match args.controller {
        ControllerKind::Pid => Controller::Pid(pid),
        ControllerKind::Random => Controller::Random {
            bounds: PilotBounds::default(),
            seed: args.seed,
        },
    };
    let options = PlannerOptions {
        controller,
        path: args.path,
        repeat: !args.once,
        control_period: Duration::from_secs_f64(1.0 / args.rate_hz),
        command_ttl_ms: args.ttl_ms,
        stale_after: Duration::from_millis(args.stale_after_ms),
        ..PlannerOptions::default()
    };
    let bus = Bus::open(&args.bus, "planner", ClockRole::Follower)
        .await
        .context("joining the bus")?;
    skyhook_planner::node::run(bus, options, shutdown_signal()).await
}
