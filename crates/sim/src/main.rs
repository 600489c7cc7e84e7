//! `skyhook-sim`: the simulated drone and camera as a bus node.

use std::path::PathBuf;
use std::time::Duration;

use anyhow::Context;
use clap::Parser;
use skyhook_bus::{init_tracing, shutdown_signal, Bus, BusArgs, ClockRole};
use skyhook_sim::node::{SimNode, SimNodeOptions};
use skyhook_sim::scenario::Scenario;

/// Simulated Tello with a payload on a string, seen by a fixed camera. Publishes camera
/// frames, ground truth, telemetry and (in simulation time) the clock on skyhook/<drone>/...,
/// and flies the velocity and flight commands it receives.
#[derive(Parser, Debug)]
#[command(version)]
struct Args {
    #[command(flatten)]
    bus: BusArgs,
    /// Scenario file (TOML); default: the built-in deploy/scenarios/default.toml.
    #[arg(long, env = "SKYHOOK_SCENARIO")]
    scenario: Option<PathBuf>,
    /// Replace the scenario's seed.
    #[arg(long)]
    seed: Option<u64>,
    /// Simulation time only: stop after this many control ticks.
    #[arg(long)]
    ticks: Option<u64>,
    /// Simulation time only: fail if a tick's velocity command does not come within this many
    /// seconds of wall time.
    #[arg(long, default_value_t = 30.0)]
    command_timeout_s: f64,
}

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    init_tracing();
    let args = Args::parse();
    // Everything is validated before the node joins the bus: nothing starts half-configured.
    let mut scenario = match &args.scenario {
        Some(path) => Scenario::load(path)?,
        None => Scenario::default_scenario(),
    };
    if let Some(seed) = args.seed {
        scenario.seed = seed;
    }
    anyhow::ensure!(
        args.command_timeout_s.is_finite() && args.command_timeout_s > 0.0,
        "--command-timeout-s must be a positive number of seconds"
    );
    let bus = Bus::open(&args.bus, "sim", ClockRole::Owner)
        .await
        .context("joining the bus")?;
    let options = SimNodeOptions {
        ticks: args.ticks,
        command_timeout: Duration::from_secs_f64(args.command_timeout_s),
    };
    let node = SimNode::new(bus, &scenario, options).await?;
    node.run(shutdown_signal()).await
}
