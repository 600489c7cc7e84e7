//! `skyhook-tello-bridge`: the real drone on the bus.

use anyhow::Context;
use clap::Parser;
use skyhook_bus::{init_tracing, shutdown_signal, Bus, BusArgs, ClockRole};

/// Connects skyhook/<drone>/cmd/* to a DJI Tello over its SDK and publishes its telemetry.
/// The SDK link is not implemented yet: the node reports the link as lost.
#[derive(Parser, Debug)]
#[command(version)]
struct Args {
    #[command(flatten)]
    bus: BusArgs,
}

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    init_tracing();
    let args = Args::parse();
    let bus = Bus::open(&args.bus, "tello-bridge", ClockRole::Follower)
        .await
        .context("joining the bus")?;
    skyhook_tello_bridge::run(bus, shutdown_signal()).await
}
