//! `skyhook-vision`: payload tracking node.

use anyhow::Context;
use clap::Parser;
use skyhook_bus::{init_tracing, shutdown_signal, Bus, BusArgs, ClockRole};
use skyhook_frames::capture::SourceSpec;
use skyhook_vision::gating::GatingConfig;
use skyhook_vision::node::{CargoConfig, CargoWatch, VisionOptions};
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
    /// Also track a cargo of another colour and publish pick-ups and releases on
    /// skyhook/<drone>/phase (TOML: a [tracker] table as --tracker's, and an optional
    /// [detector] table; e.g. deploy/vision/cargo-green.toml).
    #[arg(long)]
    cargo: Option<std::path::PathBuf>,
    /// Frame source: bus (skyhook/<drone>/camera/frame), bus:CAMERA (skyhook/<CAMERA>/camera/frame:
    /// a camera on the bus under an id of its own), device:N, file:PATH or url:URL (e.g.
    /// url:udp://0.0.0.0:11111 for the Tello's own camera).
    #[arg(long, default_value = "bus")]
    source: SourceSpec,
    /// Consistent frames (strictly more than this) before a track is trusted.
    #[arg(long, default_value_t = 6)]
    stable_after_frames: u32,
    /// Largest jump between frames that is still the same payload, pixels.
    #[arg(long, default_value_t = 50.0)]
    jump_gate_px: f64,
    /// Bad frames a stable track bridges by holding its last value.
    #[arg(long, default_value_t = 6)]
    hold_frames: u32,
    /// Publish annotated frames on skyhook/<drone>/camera/debug.
    #[arg(long)]
    debug_frames: bool,
    /// With a device, file or URL source, also publish its frames on skyhook/<drone>/camera/frame.
    #[arg(long)]
    publish_frames: bool,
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
    let bus = Bus::open(&args.bus, "vision", ClockRole::Follower)
        .await
        .context("joining the bus")?;
    skyhook_vision::node::run(bus, tracker, cargo, options, shutdown_signal()).await
}
