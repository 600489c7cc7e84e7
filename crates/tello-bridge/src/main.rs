//! `skyhook-tello-bridge`: the real drone on the bus.

use std::time::Duration;

use anyhow::Context;
use clap::Parser;
use skyhook_bus::{init_tracing, shutdown_signal, Bus, BusArgs, ClockRole};
use skyhook_tello_bridge::command_line::BridgeArgs;
use skyhook_tello_bridge::sdk::Retry;
use skyhook_tello_bridge::BridgeOptions;

/// Flies a DJI Tello from the bus: skyhook/<drone>/cmd/vel becomes `rc` at 10 Hz (hover when a
/// command is stale or none comes), skyhook/<drone>/cmd/flight becomes takeoff/land/emergency,
/// and the drone's state string becomes skyhook/<drone>/telemetry. Lands the drone on Ctrl-C.
#[derive(Parser, Debug)]
#[command(version)]
struct Cli {
    #[command(flatten)]
    bus: BusArgs,
    #[command(flatten)]
    node: BridgeArgs,
}

/// OpenCV's variable for options of the FFmpeg input it opens (demuxer and protocol).
const FFMPEG_OPTIONS: &str = "OPENCV_FFMPEG_CAPTURE_OPTIONS";

fn positive(v: f64, flag: &str) -> anyhow::Result<f64> {
    anyhow::ensure!(v.is_finite() && v > 0.0, "{flag} must be a positive number");
    Ok(v)
}

fn takeoff(xy: &[f64]) -> anyhow::Result<[f64; 2]> {
    match *xy {
        [x, y] if x.is_finite() && y.is_finite() => Ok([x, y]),
        _ => anyhow::bail!("--takeoff-position-m must be two finite numbers x,y (m), got {xy:?}"),
    }
}

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    init_tracing();
    let Cli { bus, node: args } = Cli::parse();
    if args.video && std::env::var_os(FFMPEG_OPTIONS).is_none() {
        // Open the stream after 0.5 s of probing instead of 5 s (FFmpeg's default), so frames
        // flow soon after `streamon`. (`fflags;nobuffer`, which Tello users often set, drops
        // the probed pictures: 94 of 270 lost in the loopback test.) Set before any thread
        // reads the environment.
        std::env::set_var(FFMPEG_OPTIONS, "probesize;32768|analyzeduration;500000");
    }
    let options = BridgeOptions {
        tello: args.tello,
        command_bind: args.command_bind,
        state_bind: args.state_bind,
        handshake: Retry {
            timeout: Duration::from_secs_f64(positive(
                args.handshake_timeout_s,
                "--handshake-timeout-s",
            )?),
            attempts: args.handshake_attempts.max(1),
        },
        rc_period: Duration::from_secs_f64(1.0 / positive(args.rc_rate_hz, "--rc-rate-hz")?),
        low_battery_pct: args.low_battery_pct,
        envelope: args.envelope.envelope()?,
        rc_per_mps: positive(args.rc_per_mps, "--rc-per-mps")?,
        takeoff_position_m: takeoff(&args.takeoff_position_m)?,
        land_on_exit: !args.no_land_on_exit,
        video: args.video.then_some(args.video_bind),
        ..BridgeOptions::default()
    };
    let bus = Bus::open(&bus, "tello-bridge", ClockRole::Follower)
        .await
        .context("joining the bus")?;
    skyhook_tello_bridge::run(bus, options, shutdown_signal()).await
}
