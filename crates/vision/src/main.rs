//! `skyhook-vision`: payload tracking node.

use anyhow::Context;
use clap::Parser;
use skyhook_bus::{init_tracing, shutdown_signal, Bus, BusArgs, ClockRole};
use skyhook_vision::tracker::{Tracker, TrackerConfig};

/// Tracks the payload in every frame on skyhook/<drone>/camera/frame and publishes its
/// normalised image state on skyhook/<drone>/state.
#[derive(Parser, Debug)]
#[command(version)]
struct Args {
    #[command(flatten)]
    bus: BusArgs,
    /// Tracker settings (TOML: colour_ranges, blur_px, open_px, min_area_px2, max_area_px2).
    #[arg(long)]
    tracker: Option<std::path::PathBuf>,
}

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    init_tracing();
    let args = Args::parse();
    let config = match &args.tracker {
        Some(path) => {
            let text = std::fs::read_to_string(path)
                .with_context(|| format!("reading {}", path.display()))?;
            toml::from_str(&text)
                .with_context(|| format!("parsing tracker settings {}", path.display()))?
        }
        None => TrackerConfig::default(),
    };
    let tracker = Tracker::new(config)?;
    let bus = Bus::open(&args.bus, "vision", ClockRole::Follower)
        .await
        .context("joining the bus")?;
    skyhook_vision::node::run(bus, tracker, shutdown_signal()).await
}
