//! `skyhook-adapter`: online adaptation node.

use std::time::Duration;

use anyhow::Context;
use clap::Parser;
use skyhook_adapter::AdapterOptions;
use skyhook_bus::{init_tracing, shutdown_signal, Bus, BusArgs, ClockRole};

/// Keeps the current flight's transitions (skyhook/<drone>/transition, flushed on
/// skyhook/<drone>/phase) and publishes the posterior over the dynamics variable on
/// skyhook/<drone>/posterior. Test-time inference is not implemented yet: it publishes the prior.
#[derive(Parser, Debug)]
#[command(version)]
struct Args {
    #[command(flatten)]
    bus: BusArgs,
    /// Dimension of the dynamics variable z.
    #[arg(long, default_value_t = 1)]
    latent_dim: usize,
    /// Keep only the newest N transitions.
    #[arg(long)]
    window: Option<usize>,
    /// Posterior publishing rate in wall-clock mode.
    #[arg(long, default_value_t = 4.0)]
    rate_hz: f64,
}

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    init_tracing();
    let args = Args::parse();
    anyhow::ensure!(
        (1..=skyhook_msgs::MAX_LATENT_DIM).contains(&args.latent_dim),
        "--latent-dim must be within 1..={}",
        skyhook_msgs::MAX_LATENT_DIM
    );
    anyhow::ensure!(
        args.rate_hz.is_finite() && (0.1..=1000.0).contains(&args.rate_hz),
        "--rate-hz must be within 0.1..=1000"
    );
    let options = AdapterOptions {
        latent_dim: args.latent_dim,
        window: args.window,
        publish_period: Duration::from_secs_f64(1.0 / args.rate_hz),
    };
    let bus = Bus::open(&args.bus, "adapter", ClockRole::Follower)
        .await
        .context("joining the bus")?;
    skyhook_adapter::run(bus, options, shutdown_signal()).await
}
