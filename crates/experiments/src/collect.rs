//! `skyhook collect`: a data-collection flight through the real processes. A hub, the `sim`
//! in simulation time (lockstep, `--ticks`), `vision` and the `planner` with the random pilot
//! run as in `just up sim-fast`; this process joins the bus and writes every transition the
//! planner publishes to a dataset recording, crash-safely (at most the last second lost).
//!
//! A flight is asked for a number of transitions (`--minutes` of control ticks). Ticks where
//! the tracker did not see the payload at both ends give none, so the flight goes on past the
//! requested time to make them up, as an operator flies on until the data is in, up to
//! `--max-minutes` (15 % more by default: a Tello's 13-minute battery carries an 11.1-minute
//! request and the margin). A flight that still ends short (out of time, or the payload lost
//! for good) says so with the count against the request and fails, unless `--accept-short`.

use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::Context;
use skyhook_bus::{Bus, BusArgs, ClockMode, ClockRole, Delivery, Received, TypedSubscriber};
use skyhook_model::{Recording, RecordingWriter, TaskLabel};
use skyhook_msgs::keys::{CLOCK, TRANSITION};
use skyhook_msgs::{Clock, DroneId, Transition};

use skyhook_launch::{self as launcher, Deployment, LogSink, Restart};
use skyhook_planner::command_line::{ControllerKind, PlannerArgs};
use skyhook_sim::command_line::SimArgs;
use skyhook_vision::command_line::VisionArgs;

use crate::flight::node;

#[derive(clap::Args, Debug)]
pub struct CollectArgs {
    /// Cable length of the flight, metres: the task.
    #[arg(long)]
    pub cable: f64,
    /// Transitions requested, as minutes of control ticks (4 Hz: 240 a minute).
    #[arg(long, default_value_t = 5.0)]
    pub minutes: f64,
    /// Longest the flight may go on to make up for ticks without a transition, simulated
    /// minutes [default: 1.15 × --minutes].
    #[arg(long)]
    pub max_minutes: Option<f64>,
    /// Keep a flight that ended short of the requested transitions and exit 0 (it is still
    /// reported); without it such a flight exits non-zero, its recording kept.
    #[arg(long)]
    pub accept_short: bool,
    /// Dataset directory; the recording goes in as cable-<L>m-seed<S>.npz.
    #[arg(long)]
    pub out: PathBuf,
    /// Seed of the episode and of the pilot's noise.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Sim scenario (default: the built-in realistic lab, deploy/scenarios/realistic.toml).
    #[arg(long)]
    pub scenario: Option<PathBuf>,
    /// Drone id on the bus.
    #[arg(long, default_value = "collect")]
    pub drone: String,
    /// Hub endpoint (default: a free port on loopback).
    #[arg(long)]
    pub hub: Option<String>,
    /// The pilot's bounds and noise (TOML, as `skyhook-planner --pilot`; default: the pilot
    /// for the realistic lab).
    #[arg(long)]
    pub pilot: Option<PathBuf>,
}

/// Give up when no transition arrives for this long (wall clock).
const SILENCE_LIMIT: Duration = Duration::from_secs(60);

/// Control ticks without a transition after which the payload counts as lost for good: the
/// pilot looked for it and gave up, and the flight ends there with what it recorded, as a
/// person would land (40 s at 4 Hz).
const LOST_TICKS: u64 = 160;

/// How much longer than requested a flight may go on by default, to make up for ticks without
/// a transition.
pub const DEFAULT_OVERTIME_FRACTION: f64 = 0.15;

/// One data-collection flight through the processes.
#[derive(Clone)]
pub struct CollectFlight {
    pub cable_length_m: f64,
    /// Transitions requested, as minutes of control ticks.
    pub minutes: f64,
    /// Longest the flight may go on, simulated minutes (`None`: [`DEFAULT_OVERTIME_FRACTION`]
    /// more than `minutes`).
    pub max_minutes: Option<f64>,
    /// Seed of the episode and of the pilot's noise.
    pub seed: u64,
    /// Scenario file the sim flies (its built-in realistic lab when `None`).
    pub scenario: Option<PathBuf>,
    /// Drone id on the bus (unique among flights running at once on one hub).
    pub drone: String,
    /// Hub endpoint (a free loopback port when `None`).
    pub hub: Option<String>,
    /// The pilot's bounds file (the realistic lab's pilot when `None`).
    pub pilot: Option<PathBuf>,
    /// The recording's path (`.npz`).
    pub out: PathBuf,
    /// Node logs: the terminal, or a file.
    pub logs: LogSink,
    /// Show a progress bar (a terminal); otherwise a line every 10 % of the flight.
    pub progress_bar: bool,
}

impl CollectFlight {
    /// The control period of the flight's scenario; refuses a bad scenario file before any
    /// node starts.
    fn scenario(&self) -> anyhow::Result<skyhook_physics::scenario::Scenario> {
        match &self.scenario {
            Some(p) => skyhook_physics::scenario::Scenario::load(p)
                .with_context(|| format!("--scenario {}", p.display())),
            None => Ok(skyhook_physics::scenario::Scenario::default_scenario()),
        }
    }

    /// What the recording says produced it: a later run that would fly the same flight can
    /// reuse it.
    pub fn provenance(&self, scenario_description: &str) -> String {
        format!(
            "skyhook collect --cable {} --minutes {} --seed {} ({scenario_description})",
            self.cable_length_m, self.minutes, self.seed
        )
    }
}

pub async fn run(args: CollectArgs) -> anyhow::Result<()> {
    DroneId::new(args.drone.clone()).context("--drone")?;
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let task = TaskLabel::for_cable(args.cable);
    let path = args
        .out
        .join(format!("{}-seed{}.npz", task.name, args.seed));
    anyhow::ensure!(
        !path.exists(),
        "{} exists; choose another --seed or remove it",
        path.display()
    );
    let flight = CollectFlight {
        cable_length_m: args.cable,
        minutes: args.minutes,
        max_minutes: args.max_minutes,
        seed: args.seed,
        scenario: args.scenario.clone(),
        drone: args.drone.clone(),
        hub: args.hub.clone(),
        pilot: args.pilot.clone(),
        out: path.clone(),
        logs: LogSink::Stdout,
        progress_bar: true,
    };
    let mut description = match &args.scenario {
        Some(p) => format!("scenario {}", p.display()),
        None => "the built-in realistic lab".into(),
    };
    if let Some(p) = &args.pilot {
        description += &format!(", pilot {}", p.display());
    }
    let outcome = fly(&flight, &flight.provenance(&description)).await?;
    let segments = outcome.recorded.steps.last().map_or(0, |s| s.segment + 1);
    println!(
        "wrote {} of {} requested transitions ({:.1} %) in {segments} unbroken segments to {}",
        outcome.recorded.steps.len(),
        outcome.requested,
        100.0 * outcome.delivered_fraction(),
        path.display()
    );
    if let Some(shortfall) = outcome.shortfall() {
        if args.accept_short {
            eprintln!("warning: {shortfall} (kept: --accept-short)");
        } else {
            anyhow::bail!(
                "{shortfall}; the recording is kept at {} (pass --accept-short to accept it)",
                path.display()
            );
        }
    }
    Ok(())
}

/// How a collection flight ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FlightEnd {
    /// Every requested transition is in.
    Complete,
    /// The longest flight allowed was flown.
    OutOfTime { ticks: u64 },
    /// The payload stayed out of view from `since_tick` until `at_tick`, and the flight ended
    /// there, as a person would land.
    PayloadLost { since_tick: u64, at_tick: u64 },
    /// Ctrl-C.
    Interrupted,
}

/// What a collection flight brought back.
#[derive(Debug, Clone)]
pub struct CollectOutcome {
    pub recorded: Recording,
    /// Transitions the flight was asked for.
    pub requested: usize,
    pub end: FlightEnd,
    /// Control ticks flown.
    pub ticks_flown: u64,
}

impl CollectOutcome {
    /// The transitions recorded over those requested.
    pub fn delivered_fraction(&self) -> f64 {
        self.recorded.steps.len() as f64 / self.requested.max(1) as f64
    }

    /// Why the flight brought back fewer transitions than requested, if it did.
    pub fn shortfall(&self) -> Option<String> {
        let got = self.recorded.steps.len();
        if got >= self.requested {
            return None;
        }
        let why = match self.end {
            FlightEnd::Complete => "the flight ended".to_owned(),
            FlightEnd::OutOfTime { ticks } => format!(
                "the longest flight allowed ({ticks} ticks) was flown; raise --max-minutes to fly longer"
            ),
            FlightEnd::PayloadLost { since_tick, at_tick } => format!(
                "the payload was out of view from tick {since_tick} to tick {at_tick} and the flight ended there"
            ),
            FlightEnd::Interrupted => "the flight was interrupted".to_owned(),
        };
        Some(format!(
            "SHORT: {got} of {} requested transitions ({:.1} %): {why}",
            self.requested,
            100.0 * self.delivered_fraction()
        ))
    }
}

/// Flies `flight`: a hub, the sim in simulation time, vision and the random pilot; every
/// transition the planner publishes goes into the recording at `flight.out`, written
/// crash-safely as it comes (at most the last second lost), until the requested number is in
/// or the flight's longest time is flown. Returns what was recorded and how the flight ended;
/// `source` is the recording's provenance.
pub async fn fly(flight: &CollectFlight, source: &str) -> anyhow::Result<CollectOutcome> {
    let max_minutes = checked_max_minutes(flight)?;
    let drone = DroneId::new(flight.drone.clone()).context("--drone")?;
    let task = TaskLabel::for_cable(flight.cable_length_m);
    // The scenario sets the control rate; read it (and refuse a bad file) before any node starts.
    let scenario = flight.scenario()?;
    let control_period_s = 1.0 / scenario.physics.control_rate_hz;
    let requested = ((flight.minutes * 60.0 / control_period_s).round() as usize).max(1);
    let ticks = (max_minutes * 60.0 / control_period_s).round() as u64 + 1;
    let hub = match &flight.hub {
        Some(h) => h.clone(),
        None => format!(
            "tcp/127.0.0.1:{}",
            std::net::TcpListener::bind("127.0.0.1:0")?
                .local_addr()?
                .port()
        ),
    };
    let deployment = deployment(flight, &hub, ticks);

    // The hub first, then this process on it, then the nodes: no transition is missed.
    let hub_session = launcher::open_hub(&hub, std::path::Path::new("")).await?;
    let bus = Bus::open(
        &BusArgs::connecting_to(drone, &hub, ClockMode::Sim),
        "collector",
        ClockRole::Follower,
    )
    .await
    .context("joining the bus")?;
    let mut transitions = bus.subscriber(TRANSITION, Delivery::FIFO).await?;
    let mut clock = bus.subscriber(CLOCK, Delivery::FIFO).await?;
    let writer = RecordingWriter::create(
        &flight.out,
        Recording::new(task, control_period_s, source.to_owned()),
    )?;
    let progress = progress_bar(flight, requested, max_minutes);

    let (done_tx, done_rx) = tokio::sync::oneshot::channel::<()>();
    let nodes = tokio::spawn(launcher::run_logged(
        deployment,
        hub_session,
        async move {
            let _ = done_rx.await;
        },
        flight.logs.clone(),
    ));
    let mut recorder = TransitionRecorder::new(flight, requested, ticks, writer, progress);
    let outcome = recorder.record(&mut transitions, &mut clock).await;
    let TransitionRecorder {
        writer,
        progress,
        now_tick,
        ..
    } = recorder;
    progress.finish_and_clear();
    let _ = done_tx.send(());
    let recorded = writer.finish()?;
    let _ = nodes.await;
    bus.close().await;
    let end = outcome?;
    Ok(CollectOutcome {
        ticks_flown: now_tick + 1,
        recorded,
        requested,
        end,
    })
}

/// The longest `flight` may go on, simulated minutes, once its cable, its request and that
/// limit are checked: a flight that cannot fly is refused before anything starts.
fn checked_max_minutes(flight: &CollectFlight) -> anyhow::Result<f64> {
    anyhow::ensure!(
        flight.cable_length_m.is_finite() && (0.02..=2.0).contains(&flight.cable_length_m),
        "--cable must be within 0.02..=2 m"
    );
    anyhow::ensure!(
        flight.minutes.is_finite() && flight.minutes > 0.0,
        "--minutes must be positive"
    );
    let max_minutes = flight
        .max_minutes
        .unwrap_or(flight.minutes * (1.0 + DEFAULT_OVERTIME_FRACTION));
    anyhow::ensure!(
        max_minutes.is_finite() && max_minutes >= flight.minutes,
        "--max-minutes ({max_minutes}) must be at least --minutes ({})",
        flight.minutes
    );
    Ok(max_minutes)
}

/// The flight's nodes on `hub`: the sim in simulation time for `ticks` control ticks, vision,
/// and the planner flying the random pilot, both seeded with the flight's seed.
fn deployment(flight: &CollectFlight, hub: &str, ticks: u64) -> Deployment {
    let sim = SimArgs {
        ticks: Some(ticks),
        cable_length_m: Some(flight.cable_length_m),
        seed: Some(flight.seed),
        scenario: flight.scenario.clone(),
        ..SimArgs::default()
    };
    let pilot = PlannerArgs {
        controller: ControllerKind::Random,
        seed: flight.seed,
        pilot: flight.pilot.clone(),
        ..PlannerArgs::default()
    };
    Deployment {
        drone: flight.drone.clone(),
        clock: ClockMode::Sim,
        hub: hub.to_owned(),
        hub_config: None,
        nodes: vec![
            node("sim", &sim, Restart::Never),
            node("vision", &VisionArgs::default(), Restart::OnFailure),
            node("planner", &pilot, Restart::OnFailure),
        ],
    }
}

/// The flight's progress: on a terminal, a bar of the `requested` transitions, announced by a
/// line saying what the flight collects; otherwise hidden (the recorder prints a line every
/// 10 % instead).
fn progress_bar(
    flight: &CollectFlight,
    requested: usize,
    max_minutes: f64,
) -> indicatif::ProgressBar {
    if !flight.progress_bar {
        return indicatif::ProgressBar::hidden();
    }
    println!(
        "collecting {requested} transitions ({:.1} simulated minutes, at most {max_minutes:.1}) with a {} m cable into {}",
        flight.minutes,
        flight.cable_length_m,
        flight.out.display()
    );
    let bar = indicatif::ProgressBar::new(requested as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "{elapsed_precise} [{bar:30}] {pos}/{len} transitions {msg}",
        )
        .expect("valid template")
        .progress_chars("=> "),
    );
    bar
}

/// A collection flight's recording as it goes: writes each new transition the planner
/// publishes, follows the simulation clock, and says when the flight ends.
struct TransitionRecorder<'a> {
    flight: &'a CollectFlight,
    /// Transitions the flight was asked for.
    requested: usize,
    /// The sim's tick budget: the longest flight allowed.
    ticks: u64,
    writer: RecordingWriter,
    progress: indicatif::ProgressBar,
    /// When the recording started (wall clock).
    started: Instant,
    /// When the last transition arrived, a repeat included (wall clock).
    last_transition_at: Instant,
    /// The tick of the last transition recorded.
    last_tick: Option<u64>,
    /// The latest tick the clock announced.
    now_tick: u64,
    /// Which tenth of the request the next progress line waits for (no terminal).
    next_report: usize,
}

impl<'a> TransitionRecorder<'a> {
    fn new(
        flight: &'a CollectFlight,
        requested: usize,
        ticks: u64,
        writer: RecordingWriter,
        progress: indicatif::ProgressBar,
    ) -> Self {
        Self {
            flight,
            requested,
            ticks,
            writer,
            progress,
            started: Instant::now(),
            last_transition_at: Instant::now(),
            last_tick: None,
            now_tick: 0,
            next_report: 1,
        }
    }

    /// Records from `transitions`, following `clock`, until the flight ends: the request is
    /// in, the longest flight is flown, the payload is lost for good, or Ctrl-C. Fails when
    /// no transition arrives for [`SILENCE_LIMIT`] or the recording cannot be written.
    async fn record(
        &mut self,
        transitions: &mut TypedSubscriber<Transition>,
        clock: &mut TypedSubscriber<Clock>,
    ) -> anyhow::Result<FlightEnd> {
        loop {
            tokio::select! {
                _ = skyhook_bus::shutdown_signal() => {
                    self.progress.println("interrupted: keeping what was recorded");
                    return Ok(FlightEnd::Interrupted);
                }
                Some(c) = clock.recv() => {
                    if let Some(end) = self.take_clock_tick(c.message.tick) {
                        return Ok(end);
                    }
                }
                received = transitions.recv_timeout(Duration::from_millis(500)) => {
                    if let Some(end) = self.take_transition(received)? {
                        return Ok(end);
                    }
                }
            }
        }
    }

    /// Follows the clock to `tick`; the flight's end when the payload has been out of view
    /// for [`LOST_TICKS`] or the longest flight allowed is flown.
    fn take_clock_tick(&mut self, tick: u64) -> Option<FlightEnd> {
        self.now_tick = self.now_tick.max(tick);
        let now_tick = self.now_tick;
        let since_tick = self.last_tick.unwrap_or(0);
        if now_tick > since_tick + LOST_TICKS {
            self.progress.println(format!(
                "the payload has been out of view since tick {since_tick}: ending the flight at tick {now_tick} with what was recorded"
            ));
            return Some(FlightEnd::PayloadLost {
                since_tick,
                at_tick: now_tick,
            });
        }
        if now_tick + 1 >= self.ticks {
            return Some(FlightEnd::OutOfTime { ticks: self.ticks });
        }
        None
    }

    /// Takes what the transition feed gave in half a second (`None`: nothing); the flight's
    /// end when the request is in.
    fn take_transition(
        &mut self,
        received: Option<Received<Transition>>,
    ) -> anyhow::Result<Option<FlightEnd>> {
        match received {
            // The same transition again is a planner asking its adapter to answer
            // (simulation time, a message lost): the data already has it.
            Some(r) if self.last_tick == Some(r.message.tick) => {
                self.last_transition_at = Instant::now();
            }
            Some(r) => {
                let t = r.message;
                self.last_tick = Some(t.tick);
                self.writer.push_transition(
                    t.tick,
                    t.state.to_array(),
                    t.action.to_array(),
                    t.next_state.to_array(),
                )?;
                self.last_transition_at = Instant::now();
                let got = self.writer.len();
                self.progress.set_position(got as u64);
                self.progress.set_message(format!("tick {}", t.tick + 1));
                self.report_progress(got, t.tick);
                if got >= self.requested {
                    return Ok(Some(FlightEnd::Complete));
                }
            }
            None if self.last_transition_at.elapsed() > SILENCE_LIMIT => {
                anyhow::bail!("no transition for {SILENCE_LIMIT:?}; the nodes' logs say why")
            }
            None => {}
        }
        Ok(None)
    }

    /// Without a terminal (a log, CI, an experiment), prints a line each time another 10 % of
    /// the request is in: `got` transitions, the last at `tick`.
    fn report_progress(&mut self, got: usize, tick: u64) {
        if !self.flight.progress_bar && got * 10 >= self.next_report * self.requested {
            println!(
                "collect {} cm seed {}: {got}/{} transitions at tick {} ({:.0} s)",
                (self.flight.cable_length_m * 100.0).round(),
                self.flight.seed,
                self.requested,
                tick + 1,
                self.started.elapsed().as_secs_f64()
            );
            self.next_report += 1;
        }
    }
}
