//! `skyhook-sim`: the simulated drone and camera as a bus node.

use std::time::Duration;

use anyhow::Context;
use clap::Parser;
use skyhook_bus::{init_tracing, shutdown_signal, Bus, BusArgs, ClockRole};
use skyhook_physics::scenario::Scenario;
use skyhook_sim::command_line::SimArgs;
use skyhook_sim::node::{SimNode, SimNodeOptions};
use skyhook_sim::tello_peer::TelloPeerConfig;

/// Simulated Tello with a payload on a string, seen by a fixed camera. Publishes camera
/// frames, ground truth, telemetry and (in simulation time) the clock on skyhook/<drone>/...,
/// and flies the velocity and flight commands it receives.
#[derive(Parser, Debug)]
#[command(version)]
struct Cli {
    #[command(flatten)]
    bus: BusArgs,
    #[command(flatten)]
    node: SimArgs,
}

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    init_tracing();
    let Cli { bus, node: args } = Cli::parse();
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
    let bus = Bus::open(&bus, "sim", ClockRole::Owner)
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
