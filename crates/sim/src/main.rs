//! `skyhook-sim`: the simulated drone and camera as a bus node.

use std::path::PathBuf;
use std::time::Duration;

use anyhow::Context;
use clap::Parser;
use skyhook_bus::{init_tracing, shutdown_signal, Bus, BusArgs, ClockRole, EnvelopeArgs};
use skyhook_physics::scenario::Scenario;
use skyhook_sim::node::{SimNode, SimNodeOptions};
use skyhook_sim::tello_peer::TelloPeerConfig;

/// Simulated Tello with a payload on a string, seen by a fixed camera. Publishes camera
/// frames, ground truth, telemetry and (in simulation time) the clock on skyhook/<drone>/...,
/// and flies the velocity and flight commands it receives.
#[derive(Parser, Debug)]
#[command(version)]
struct Args {
    #[command(flatten)]
    bus: BusArgs,
    /// The flight envelope bus commands pass (not applied with --tello-peer: there the bridge
    /// applies it, as for a real Tello).
    #[command(flatten)]
    envelope: EnvelopeArgs,
    /// Scenario file (TOML); default: the built-in deploy/scenarios/realistic.toml.
    #[arg(long, env = "SKYHOOK_SCENARIO")]
    scenario: Option<PathBuf>,
    /// Replace the scenario's seed.
    #[arg(long)]
    seed: Option<u64>,
    /// Simulation time only: stop after this many control ticks.
    #[arg(long)]
    ticks: Option<u64>,
    /// Cable length, metres, replacing the scenario's (the task of a data-collection flight).
    #[arg(long)]
    cable_length_m: Option<f64>,
    /// Simulation time only: fail if a tick's velocity command does not come within this many
    /// seconds of wall time.
    #[arg(long, default_value_t = 30.0)]
    command_timeout_s: f64,
    /// Also present the drone as a Tello on UDP (SDK 2.0 text protocol), for testing
    /// tello-bridge without hardware. The SDK is then the only way to command the drone.
    #[arg(long)]
    tello_peer: bool,
    /// Address the SDK peer listens on for commands.
    #[arg(long, default_value = "127.0.0.1:8889")]
    tello_command_addr: std::net::SocketAddr,
    /// Port on the client's host that receives the state string.
    #[arg(long, default_value_t = 8890)]
    tello_state_port: u16,
    /// Land by itself after this long without an SDK command.
    #[arg(long, default_value_t = 15.0)]
    tello_watchdog_s: f64,
    /// Probability (0..1) that the peer drops a reply.
    #[arg(long, default_value_t = 0.0)]
    tello_reply_loss: f64,
    /// Delay before each reply, milliseconds.
    #[arg(long, default_value_t = 0)]
    tello_reply_delay_ms: u64,
}

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    init_tracing();
    let args = Args::parse();
    // Everything is validated before the node joins the bus: nothing starts half-configured.
    let scenario = Scenario::for_episode(args.scenario.as_deref(), args.seed, args.cable_length_m)?;
    anyhow::ensure!(
        args.command_timeout_s.is_finite() && args.command_timeout_s > 0.0,
        "--command-timeout-s must be a positive number of seconds"
    );
    anyhow::ensure!(
        (0.0..=1.0).contains(&args.tello_reply_loss),
        "--tello-reply-loss must be within 0..=1"
    );
    anyhow::ensure!(
        args.tello_watchdog_s.is_finite() && args.tello_watchdog_s > 0.0,
        "--tello-watchdog-s must be a positive number of seconds"
    );
    let tello_peer = args.tello_peer.then(|| TelloPeerConfig {
        command_addr: args.tello_command_addr,
        state_port: args.tello_state_port,
        watchdog: Duration::from_secs_f64(args.tello_watchdog_s),
        reply_loss: args.tello_reply_loss,
        reply_delay: Duration::from_millis(args.tello_reply_delay_ms),
        ..TelloPeerConfig::default()
    });
    let bus = Bus::open(&args.bus, "sim", ClockRole::Owner)
        .await
        .context("joining the bus")?;
    let options = SimNodeOptions {
        ticks: args.ticks,
        command_timeout: Duration::from_secs_f64(args.command_timeout_s),
        tello_peer,
        envelope: args.envelope.envelope()?,
    };
    let node = SimNode::new(bus, &scenario, options).await?;
    node.run(shutdown_signal()).await
}
