//! `skyhook`: launcher, monitor, benchmarks and offline jobs.

use std::path::PathBuf;
use std::time::Duration;

use anyhow::Context;
use clap::{Parser, Subcommand};
use skyhook_bus::{init_tracing, Bus, BusArgs, ClockRole};
use skyhook_experiments::{self as experiment, collect};
use skyhook_launch as launcher;

mod bench;
mod flight_log;
mod gamepad;
mod learning;
mod monitor;
mod teleop;
mod viewer_load;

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
    /// Fly a drone from the keyboard through the bus (a/d w/s ↑/↓, t takeoff, l land,
    /// e emergency, q quit), with the authors' step noise on idle axes when --noise is given.
    /// With --record the flight is recorded meanwhile; `skyhook dataset build` turns the
    /// recording into training data.
    Teleop {
        #[command(flatten)]
        bus: BusArgs,
        /// Speed of a key press, m/s (the authors' joystick scale: 0.8).
        #[arg(long, default_value_t = 0.4)]
        speed_mps: f64,
        /// Add the authors' step noise on the axes left idle.
        #[arg(long)]
        noise: bool,
        /// Seed of the noise.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Record every key of the drone to this MCAP file while flying.
        #[arg(long)]
        record: Option<PathBuf>,
        /// Linux joystick device of a gamepad [default: /dev/input/js0 when present].
        #[arg(long)]
        gamepad: Option<PathBuf>,
    },
    /// Save the next camera frame from the bus as an image (PNG, JPEG, ... by extension).
    Snapshot {
        #[command(flatten)]
        bus: BusArgs,
        /// Where to write it.
        #[arg(long, default_value = "frame.png")]
        out: PathBuf,
        /// The vision node's annotated frame (camera/debug) instead of the camera's.
        #[arg(long)]
        debug: bool,
        /// Give up after this many seconds.
        #[arg(long, default_value_t = 10.0)]
        timeout_s: f64,
    },
    /// Print HSV colour ranges that select a region of an image (a new payload's colour).
    Calibrate {
        /// Image file (PNG, JPEG, ...).
        #[arg(long, conflicts_with = "device")]
        image: Option<PathBuf>,
        /// Take one frame from this camera instead.
        #[arg(long)]
        device: Option<i32>,
        /// Region on the payload: x,y,width,height in pixels (or x,y for a 7x7 square).
        #[arg(long)]
        region: String,
    },
    /// Train a dynamics model on a dataset directory and write its checkpoint.
    Train(TrainArgs),
    /// Inspect a trained model.
    Model {
        #[command(subcommand)]
        command: ModelCommand,
    },
    /// Fly the simulator with the data-collection pilot through the real sim, vision and
    /// planner processes, and record the flight's transitions as a dataset recording.
    Collect(collect::CollectArgs),
    /// Record every key of a drone to an MCAP file (crash-safe) until Ctrl-C.
    Record {
        #[command(flatten)]
        bus: BusArgs,
        #[arg(long)]
        out: PathBuf,
        /// Stop after this many seconds.
        #[arg(long)]
        duration_s: Option<f64>,
    },
    /// Serve a live view of a drone to Foxglove (WebSocket): the camera image with the
    /// detection and the reference drawn on it, the payload, posterior, commands and telemetry
    /// as plots, the simulated drone in 3-D, nodes and key rates, phase events as log lines.
    /// In Foxglove: "Open connection", "Foxglove WebSocket", ws://HOST:PORT; the layout is
    /// deploy/foxglove/skyhook-layout.json.
    View {
        #[command(flatten)]
        bus: BusArgs,
        /// Address to listen on (loopback: only this machine's Foxglove can connect).
        #[arg(long, default_value = "127.0.0.1")]
        host: String,
        /// Port to listen on (0: any free port, logged).
        #[arg(long, default_value_t = 8765)]
        port: u16,
        /// JPEG quality of the camera image.
        #[arg(long, default_value_t = 80, value_parser = clap::value_parser!(i32).range(1..=100))]
        jpeg_quality: i32,
        /// At most this many camera images a second (0: every frame, 30 Hz in the sim).
        #[arg(long, default_value_t = 15.0)]
        max_image_hz: f64,
        /// Stop after this many seconds.
        #[arg(long)]
        duration_s: Option<f64>,
    },
    /// Convert a recording (`skyhook record`) into an MCAP file Foxglove decodes: the live
    /// view's channels, at the recorded times; or an experiment's flight record
    /// (`flights/*.json`), one sample per control tick. The input is only read.
    Export {
        /// The recording (`.mcap`) or flight record (`.json`).
        recording: PathBuf,
        /// The MCAP file to write for Foxglove (overwritten).
        #[arg(long)]
        foxglove: PathBuf,
        /// JPEG quality of the camera image.
        #[arg(long, default_value_t = 80, value_parser = clap::value_parser!(i32).range(1..=100))]
        jpeg_quality: i32,
    },
    /// Play an MCAP recording back onto the bus, so a flight can be re-run through any node.
    Replay {
        #[command(flatten)]
        bus: BusArgs,
        file: PathBuf,
        /// As fast as possible instead of at the recorded pace.
        #[arg(long)]
        fast: bool,
        /// Speed factor at the recorded pace (2 = twice as fast).
        #[arg(long, default_value_t = 1.0)]
        speed: f64,
        /// Publish on --drone's keys instead of the recorded drone's.
        #[arg(long)]
        retarget: bool,
    },
    /// Datasets: turn recordings into training data.
    Dataset {
        #[command(subcommand)]
        command: DatasetCommand,
    },
    /// The paper's experiments in simulation, through the real processes: tables, figures.
    Experiment {
        #[command(subcommand)]
        command: experiment::ExperimentCommand,
    },
    /// Performance figures, one `name: value unit` line each.
    Bench {
        #[command(subcommand)]
        part: BenchPart,
    },
}

#[derive(clap::Args, Debug)]
struct TrainArgs {
    /// Model variant: mbrl (s, a), history (+ past steps), known (+ cable length), latent (+ z).
    #[arg(long)]
    variant: skyhook_model::Variant,
    /// Dataset directory (.npz recordings, see `skyhook collect`).
    #[arg(long)]
    data: PathBuf,
    /// Checkpoint to write.
    #[arg(long)]
    out: PathBuf,
    /// Ensemble members.
    #[arg(long, default_value_t = 5)]
    members: usize,
    #[arg(long, default_value_t = 200)]
    hidden_width: usize,
    #[arg(long, default_value_t = 4)]
    hidden_layers: usize,
    /// Past steps in the input [default: 0 mbrl, 8 history, known and latent].
    #[arg(long)]
    history_steps: Option<usize>,
    /// Dimension of the latent z (latent variant).
    #[arg(long, default_value_t = 1)]
    latent_dim: usize,
    /// Rows per member per step.
    #[arg(long, default_value_t = 256)]
    batch_size: usize,
    #[arg(long, default_value_t = 1e-3)]
    learning_rate: f64,
    /// Weight of the KL term of the ELBO (1 = the paper's).
    #[arg(long, default_value_t = 1.0)]
    kl_weight: f64,
    /// Smallest standard deviation a task posterior may take (latent variant; none by
    /// default, as in the paper): the network is trained on a band of z around each task.
    #[arg(long, value_name = "SIGMA")]
    posterior_std_floor: Option<f64>,
    /// Control steps each training example is rolled out, the model's own predictions fed
    /// back into its state and history (1 = the paper's one-step loss; an ablation).
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u64).range(1..=50))]
    rollout_steps: u64,
    #[arg(long, default_value_t = 300)]
    max_epochs: usize,
    /// Stop after this many epochs without a 0.005-nat holdout improvement.
    #[arg(long, default_value_t = 12)]
    patience: usize,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Where to train: cpu, or gpu / gpu:N (a build with `--features skyhook-cli/gpu`).
    #[arg(long, default_value = "cpu")]
    device: skyhook_model::TrainDevice,
}

#[derive(Subcommand, Debug)]
enum DatasetCommand {
    /// MCAP recordings (a sim flight, or a flight flown with `skyhook teleop`) to dataset
    /// files: the planner's transitions when recorded, otherwise rebuilt at the control rate
    /// from observations and commands.
    Build(flight_log::DatasetBuildArgs),
    /// An experiment's flight records (`results/<run>/flights/*.json`) to dataset files, one
    /// per flight, of its cable's task: a controller's own flights as training data (what an
    /// on-policy round trains on, `skyhook experiment table1 --on-policy-trials`).
    FromFlights(flight_log::DatasetFromFlightsArgs),
}

#[derive(Subcommand, Debug)]
enum ModelCommand {
    /// One-step and k-step prediction error per task, and each task's posterior.
    Eval {
        #[arg(long)]
        model: PathBuf,
        #[arg(long)]
        data: PathBuf,
        /// Steps ahead for the multi-step error.
        #[arg(long, default_value_t = 5)]
        horizon: usize,
        /// For a task the model was not trained on (or every task, with --test-time):
        /// transitions to infer its posterior from.
        #[arg(long, default_value_t = 20)]
        adapt_transitions: usize,
        /// Infer every task's posterior from its first transitions, as the adapter would on a
        /// new flight, instead of using the training posterior of a task with the same name
        /// (for held-out flights of the training payloads).
        #[arg(long)]
        test_time: bool,
    },
}

#[derive(Subcommand, Debug)]
enum BenchPart {
    /// Training throughput and time to the holdout plateau of the paper-size latent model,
    /// and the time of one test-time gradient step for 50, 200 and 1,000 transitions.
    Model {
        /// Dataset size (the paper's is 16,000), half 18 cm and half 30 cm flights.
        #[arg(long, default_value_t = 16_000)]
        transitions: usize,
        #[arg(long, default_value_t = 300)]
        max_epochs: usize,
        #[arg(long, default_value_t = 0)]
        seed: u64,
    },
    /// Time of one CEM plan (the paper's horizon 5, 50 samples, 10 elites, 3 iterations, 20
    /// particles) over the paper-size latent ensemble on each kernel this CPU runs, against its
    /// measured multiply-add peak; the authors' one-network configuration; the largest
    /// population within 50 ms at p99; one oracle plan.
    Planner {
        /// Plans to time.
        #[arg(long, default_value_t = 40)]
        plans: usize,
        /// CEM settings instead of the paper's (TOML, as `skyhook-planner --cem`).
        #[arg(long)]
        cem: Option<PathBuf>,
    },
    /// What a connected Foxglove viewer costs the flight: the default deployment with
    /// `skyhook view` beside it, phases without a client and with one subscribed to every
    /// channel; the planner's plan time and frame capture → command latency in each, and
    /// their spread between rounds (the noise). Run from the repository's root.
    View {
        /// Length of each phase, s (at least 20: two of the planner's status windows).
        #[arg(long, default_value_t = 40.0)]
        phase_s: f64,
        /// Rounds of (without, with).
        #[arg(long, default_value_t = 2)]
        rounds: usize,
    },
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
    /// Tracker time per 640x480 frame (one thread and all threads).
    Vision {
        #[arg(long, default_value_t = 1000)]
        frames: usize,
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

/// The exit status of an experiment stopped by Ctrl-C or SIGTERM (128 + SIGINT, the shell's
/// convention for an interrupted command).
const INTERRUPTED_EXIT_CODE: i32 = 130;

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
        Command::Calibrate {
            image,
            device,
            region,
        } => calibrate(image, device, &region),
        Command::Teleop {
            bus,
            speed_mps,
            noise,
            seed,
            record,
            gamepad,
        } => {
            anyhow::ensure!(
                speed_mps.is_finite() && (0.0..=1.0).contains(&speed_mps),
                "--speed-mps must be within 0..=1"
            );
            let session = Bus::open(&bus, "teleop", ClockRole::Owner)
                .await
                .context("joining the bus")?;
            teleop::run(
                session,
                speed_mps,
                noise,
                seed,
                record.as_deref(),
                gamepad.as_deref(),
            )
            .await
        }
        Command::Snapshot {
            bus,
            out,
            debug,
            timeout_s,
        } => snapshot(&bus, &out, debug, seconds(timeout_s, "--timeout-s")?).await,
        Command::Train(a) => {
            let mut config = skyhook_model::ModelConfig::paper(a.variant);
            config.members = a.members;
            config.hidden_width = a.hidden_width;
            config.hidden_layers = a.hidden_layers;
            config.latent_dim = a.latent_dim;
            if let Some(h) = a.history_steps {
                config.history_steps = h;
            }
            let options = skyhook_model::TrainConfig {
                batch_size: a.batch_size,
                learning_rate: a.learning_rate,
                latent_learning_rate: a.learning_rate,
                kl_weight: a.kl_weight,
                min_posterior_std: a.posterior_std_floor,
                rollout_steps: a.rollout_steps as usize,
                max_epochs: a.max_epochs,
                patience: a.patience,
                seed: a.seed,
                device: a.device,
                ..skyhook_model::TrainConfig::default()
            };
            learning::train(&a.data, &a.out, &config, &options)
        }
        Command::Model {
            command:
                ModelCommand::Eval {
                    model,
                    data,
                    horizon,
                    adapt_transitions,
                    test_time,
                },
        } => learning::eval(&model, &data, horizon, adapt_transitions, test_time),
        Command::Collect(args) => collect::run(args).await,
        Command::Record {
            bus,
            out,
            duration_s,
        } => {
            let duration = duration_s.map(|s| seconds(s, "--duration-s")).transpose()?;
            flight_log::record(&bus, &out, duration).await
        }
        Command::View {
            bus,
            host,
            port,
            jpeg_quality,
            max_image_hz,
            duration_s,
        } => {
            anyhow::ensure!(
                max_image_hz.is_finite() && max_image_hz >= 0.0,
                "--max-image-hz must be a number of images a second (0: every frame)"
            );
            let duration = duration_s.map(|s| seconds(s, "--duration-s")).transpose()?;
            let session = Bus::open(&bus, "view", ClockRole::Follower)
                .await
                .context("joining the bus")?;
            let options = skyhook_view::live::ViewOptions {
                host,
                port,
                jpeg_quality,
                max_image_hz,
            };
            let shutdown = async move {
                match duration {
                    Some(d) => {
                        tokio::select! {
                            _ = tokio::time::sleep(d) => {}
                            _ = skyhook_bus::shutdown_signal() => {}
                        }
                    }
                    None => skyhook_bus::shutdown_signal().await,
                }
            };
            skyhook_view::live::serve(session, &options, shutdown)
                .await
                .context("serving the view")
        }
        Command::Export {
            recording,
            foxglove,
            jpeg_quality,
        } if recording.extension().is_some_and(|e| e == "json") => {
            let n = experiment::flight_export::export(&recording, &foxglove, jpeg_quality)?;
            println!(
                "{}: {n} messages -> {}",
                recording.display(),
                foxglove.display()
            );
            Ok(())
        }
        Command::Export {
            recording,
            foxglove,
            jpeg_quality,
        } => {
            let summary =
                skyhook_view::export::export_recording(&recording, &foxglove, jpeg_quality)
                    .with_context(|| format!("exporting {}", recording.display()))?;
            println!(
                "{}: {} messages of drone {} -> {} ({} rejected{})",
                recording.display(),
                summary.messages_read,
                summary.drone,
                foxglove.display(),
                summary.rejected,
                summary
                    .first_rejection
                    .map(|r| format!(", first: {r}"))
                    .unwrap_or_default()
            );
            if let Some(t) = summary.truncated {
                println!("the recording ends mid-record ({t}): everything before it was exported");
            }
            Ok(())
        }
        Command::Replay {
            bus,
            file,
            fast,
            speed,
            retarget,
        } => {
            anyhow::ensure!(speed.is_finite() && speed > 0.0, "--speed must be positive");
            let pace = if fast {
                skyhook_record::replay::Pace::AsFastAsPossible
            } else {
                skyhook_record::replay::Pace::Recorded { speed }
            };
            flight_log::replay(&bus, &file, retarget, pace).await
        }
        Command::Dataset {
            command: DatasetCommand::Build(args),
        } => flight_log::dataset_build(&args),
        Command::Dataset {
            command: DatasetCommand::FromFlights(args),
        } => flight_log::dataset_from_flights(&args),
        Command::Experiment { command } => {
            // An experiment runs for minutes to hours, much of it in blocking training or
            // waiting on many flights' nodes, and a collection flight inside it takes the
            // process's SIGTERM and Ctrl-C for itself: a watcher of its own stops the whole
            // run on the first one, whatever it is doing. The nodes it started see their
            // launcher gone and stop; what finished stays in the output directory.
            tokio::spawn(async {
                skyhook_bus::shutdown_signal().await;
                eprintln!(
                    "interrupted: the experiment stops here; the recordings, checkpoints and \
                     flights that finished are kept in its output directory (--reuse-models \
                     goes on from them)"
                );
                std::process::exit(INTERRUPTED_EXIT_CODE);
            });
            experiment::run(command).await
        }
        Command::Bench { part } => match part {
            BenchPart::View { phase_s, rounds } => viewer_load::run(phase_s, rounds).await,
            BenchPart::Bus {
                state_count,
                frame_count,
            } => bench::bus(state_count, frame_count).await,
            BenchPart::BusPublisher {
                state_count,
                frame_count,
            } => bench::bus_publisher(state_count, frame_count).await,
            BenchPart::Sim { seconds, frames } => bench::sim(seconds, frames),
            BenchPart::Model {
                transitions,
                max_epochs,
                seed,
            } => bench::model(transitions, max_epochs, seed),
            BenchPart::Vision { frames } => bench::vision(frames),
            BenchPart::Planner { plans, cem } => bench::planner(plans, cem.as_deref()),
        },
    }
}

fn calibrate(image: Option<PathBuf>, device: Option<i32>, region: &str) -> anyhow::Result<()> {
    use opencv::prelude::*;
    let numbers: Vec<i32> = region
        .split(',')
        .map(|n| n.trim().parse())
        .collect::<Result<_, _>>()
        .with_context(|| format!("--region `{region}`: expected x,y or x,y,width,height"))?;
    let rect = match numbers.as_slice() {
        [x, y] => opencv::core::Rect::new(x - 3, y - 3, 7, 7),
        [x, y, w, h] => opencv::core::Rect::new(*x, *y, *w, *h),
        _ => anyhow::bail!("--region `{region}`: expected x,y or x,y,width,height"),
    };
    let frame = match (image, device) {
        (Some(path), _) => {
            let mat = opencv::imgcodecs::imread(&path, opencv::imgcodecs::IMREAD_COLOR)?;
            anyhow::ensure!(!mat.empty(), "cannot read image {}", path.display());
            mat
        }
        (None, Some(index)) => {
            let mut source = skyhook_frames::capture::CaptureSource::new(
                skyhook_frames::capture::SourceSpec::Device(index),
            );
            source.next_frame(&|| false)?.try_clone()?
        }
        (None, None) => anyhow::bail!("give --image FILE or --device N"),
    };
    let c = skyhook_vision::calibrate::calibrate(&frame, rect)?;
    println!(
        "# {:.0} % of the region and {:.2} % of the image are selected",
        c.region_selected_frac * 100.0,
        c.image_selected_frac * 100.0
    );
    for r in &c.ranges {
        println!("[[colour_ranges]]\nlow = {:?}\nhigh = {:?}", r.low, r.high);
    }
    if c.image_selected_frac > 0.01 {
        println!("# warning: this colour covers much of the scene; the tracker may pick up other objects");
    }
    Ok(())
}

async fn snapshot(
    bus: &BusArgs,
    out: &std::path::Path,
    debug: bool,
    timeout: Duration,
) -> anyhow::Result<()> {
    let session = Bus::open(bus, "snapshot", ClockRole::Owner)
        .await
        .context("joining the bus")?;
    let topic = if debug {
        skyhook_msgs::keys::CAMERA_DEBUG
    } else {
        skyhook_msgs::keys::CAMERA_FRAME
    };
    let mut frames = session
        .subscriber(topic, skyhook_bus::Delivery::Latest)
        .await?;
    let frame = frames
        .recv_timeout(timeout)
        .await
        .with_context(|| {
            format!(
                "no frame on {} within {timeout:?}",
                topic.key(session.drone())
            )
        })?
        .message;
    let mat = skyhook_frames::frame_to_mat(&frame)?;
    let written = opencv::imgcodecs::imwrite(out, &mat, &opencv::core::Vector::new())?;
    anyhow::ensure!(written, "OpenCV could not write {}", out.display());
    println!(
        "wrote {} ({}x{}, tick {}, frame {})",
        out.display(),
        frame.width,
        frame.height,
        frame.tick,
        frame.header.seq
    );
    drop(frames);
    session.close().await;
    Ok(())
}
