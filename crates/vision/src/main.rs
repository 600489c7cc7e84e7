//! `skyhook-vision`: payload tracking node.

use anyhow::Context;
use clap::Parser;
use skyhook_bus::{init_tracing, shutdown_signal, Bus, BusArgs, ClockRole};
use skyhook_vision::command_line::VisionArgs;
use skyhook_vision::gating::GatingConfig;
use skyhook_vision::node::{CargoConfig, CargoWatch, VisionOptions};
use skyhook_vision::tracker::{Tracker, TrackerConfig};

/// Tracks the payload in every frame on skyhook/<drone>/camera/frame and publishes its
/// normalised image state on skyhook/<drone>/state.
#[derive(Parser, Debug)]
#[command(version)]
struct Cli {
    #[command(flatten)]
    bus: BusArgs,
    #[command(flatten)]
    node: VisionArgs,
}

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    init_tracing();
    let Cli { bus, node: args } = Cli::parse();
    let config = match &args.tracker {
        Some(path) => {
            let text = std::fs::read_to_string(path)
                .with_context(|| format!("reading {}", path.display()))?;
            toml::from_str(&text)
                .with_context(|| format!("parsing tracker settings {}", path.display()))?
        }
        None => TrackerConfig::default(),
    };
    anyhow::ensure!(
        args.jump_gate_px.is_finite() && args.jump_gate_px > 0.0,
        "--jump-gate-px must be positive"
    );
    let tracker = Tracker::new(config)?;
    let cargo = match &args.cargo {
        Some(path) => {
            let text = std::fs::read_to_string(path)
                .with_context(|| format!("reading {}", path.display()))?;
            let config: CargoConfig = toml::from_str(&text)
                .with_context(|| format!("parsing cargo settings {}", path.display()))?;
            Some(CargoWatch::new(config).with_context(|| path.display().to_string())?)
        }
        None => None,
    };
    let options = VisionOptions {
        source: args.source,
        gating: GatingConfig {
            stable_after_frames: args.stable_after_frames,
            jump_gate_px: args.jump_gate_px,
            hold_frames: args.hold_frames,
        },
        debug_frames: args.debug_frames,
        publish_frames: args.publish_frames,
    };
    let bus = Bus::open(&bus, "vision", ClockRole::Follower)
        .await
        .context("joining the bus")?;
    skyhook_vision::node::run(bus, tracker, cargo, options, shutdown_signal()).await
}
