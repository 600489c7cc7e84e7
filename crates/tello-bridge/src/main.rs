//! `skyhook-tello-bridge`: the real drone on the bus.

use std::net::SocketAddr;
use std::time::Duration;

use anyhow::Context;
use clap::Parser;
use skyhook_bus::{init_tracing, shutdown_signal, Bus, BusArgs, ClockRole, EnvelopeArgs};
use skyhook_tello_bridge::sdk::Retry;
use skyhook_tello_bridge::BridgeOptions;

/// Flies a DJI Tello from the bus: skyhook/<drone>/cmd/vel becomes `rc` at 10 Hz (hover when a
/// command is stale or none comes), skyhook/<drone>/cmd/flight becomes takeoff/land/emergency,
/// and the drone's state string becomes skyhook/<drone>/telemetry. Lands the drone on Ctrl-C.
#[derive(Parser, Debug)]
#[command(version)]
struct Args {
    #[command(flatten)]
    bus: BusArgs,
    /// The Tello's command address.
    #[arg(long, default_value = "192.168.10.1:8889")]
    tello: SocketAddr,
    /// Local address of the command socket.
    #[arg(long, default_value = "0.0.0.0:0")]
    command_bind: SocketAddr,
    /// Local address the state string arrives on.
    #[arg(long, default_value = "0.0.0.0:8890")]
    state_bind: SocketAddr,
    /// Seconds to wait for each reply while entering SDK mode.
    #[arg(long, default_value_t = 1.0)]
    handshake_timeout_s: f64,
    /// Attempts at entering SDK mode before giving up.
    #[arg(long, default_value_t = 5)]
    handshake_attempts: u32,
    /// rc stream rate.
    #[arg(long, default_value_t = 10.0)]
    rc_rate_hz: f64,
    /// rc units per m/s.
    #[arg(long, default_value_t = 100.0)]
    rc_per_mps: f64,
    /// The flight envelope every rc passes (the same flags as the simulated drone's).
    #[command(flatten)]
    envelope: EnvelopeArgs,
    /// World-frame x,y of the take-off point (m): where the velocity odometry that the
    /// geofence is judged on starts.
    #[arg(long, value_delimiter = ',', allow_hyphen_values = true, default_values_t = [0.0, 0.0])]
    takeoff_position_m: Vec<f64>,
    /// Land when the battery falls below this, %.
    #[arg(long, default_value_t = 15)]
    low_battery_pct: u8,
    /// Leave a flying drone in the air on exit (it will land by itself after 15 s).
    #[arg(long)]
    no_land_on_exit: bool,
    /// Turn the Tello's camera on and publish its frames on skyhook/<drone>/camera/frame, and
    /// each frame's latency on skyhook/<drone>/camera/latency.
    #[arg(long)]
    video: bool,
    /// Where the Tello's H.264 stream arrives (the bridge relays it to the decoder).
    #[arg(long, default_value = "0.0.0.0:11111")]
    video_bind: SocketAddr,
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
    let args = Args::parse();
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
    let bus = Bus::open(&args.bus, "tello-bridge", ClockRole::Follower)
        .await
        .context("joining the bus")?;
    skyhook_tello_bridge::run(bus, options, shutdown_signal()).await
}
