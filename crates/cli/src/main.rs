//! `skyhook`: launcher, monitor, benchmarks and offline jobs.

use std::path::PathBuf;
use std::time::Duration;

use anyhow::Context;
use clap::{Parser, Subcommand};
use skyhook_bus::{init_tracing, Bus, BusArgs, ClockRole};

mod bench;
mod launcher;
mod monitor;

/// Skyhook: adaptive flight with suspended payloads.
#[derive(Parser, Debug)]
#[command(version, propagate_version = true)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Start every node of a deployment as its own process; restart those that die; stop all
    /// on Ctrl-C. Node logs are printed with the node's name in front.
    Up {
        /// Deployment file.
        #[arg(default_value = "deploy/sim.toml")]
        deployment: PathBuf,
        /// Stop everything after this many seconds.
        #[arg(long)]
        stop_after_s: Option<f64>,
    },
    /// Show every key of a drone with its rate and its last message, decoded.
    Monitor {
        #[command(flatten)]
        bus: BusArgs,
        /// Watch every drone on the bus, not only --drone.
        #[arg(long)]
        all: bool,
        /// Stop after this many seconds.
        #[arg(long)]
        duration_s: Option<f64>,
    },
    /// Performance figures, one `name: value unit` line each.
    Bench {
        #[command(subcommand)]
        part: BenchPart,
    },
}

#[derive(Subcommand, Debug)]
enum BenchPart {
    /// Publish-to-receive latency between two processes on loopback.
    Bus {
        #[arg(long, default_value_t = 1000)]
        state_count: usize,
        #[arg(long, default_value_t = 300)]
        frame_count: usize,
    },
    /// The publishing side of `bench bus` (started by it).
    #[command(hide = true)]
    BusPublisher {
        #[arg(long)]
        state_count: usize,
        #[arg(long)]
        frame_count: usize,
    },
    /// Physics steps per second, real-time factor, frames rendered per second.
    Sim {
        /// Simulated seconds of physics to time.
        #[arg(long, default_value_t = 120.0)]
        seconds: f64,
        /// Frames to render.
        #[arg(long, default_value_t = 600)]
        frames: usize,
    },
}

fn seconds(s: f64, flag: &str) -> anyhow::Result<Duration> {
    anyhow::ensure!(
        s.is_finite() && s >= 0.0,
        "{flag} must be a non-negative number of seconds"
    );
    Ok(Duration::from_secs_f64(s))
}

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    init_tracing();
    let cli = Cli::parse();
    match cli.command {
        Command::Up {
            deployment,
            stop_after_s,
        } => {
            let stop_after = stop_after_s
                .map(|s| seconds(s, "--stop-after-s"))
                .transpose()?;
            launcher::up(&deployment, stop_after).await
        }
        Command::Monitor {
            bus,
            all,
            duration_s,
        } => {
            let duration = duration_s.map(|s| seconds(s, "--duration-s")).transpose()?;
            let key_expr = if all {
                format!("{}/**", skyhook_msgs::keys::ROOT)
            } else {
                bus.drone.everything()
            };
            let session = Bus::open(&bus, "monitor", ClockRole::Owner)
                .await
                .context("joining the bus")?;
            monitor::run(session, key_expr, duration).await
        }
        Command::Bench { part } => match part {
            BenchPart::Bus {
                state_count,
                frame_count,
            } => bench::bus(state_count, frame_count).await,
            BenchPart::BusPublisher {
                state_count,
                frame_count,
            } => bench::bus_publisher(state_count, frame_count).await,
            BenchPart::Sim { seconds, frames } => bench::sim(seconds, frames),
        },
    }
}
