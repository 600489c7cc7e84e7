//! One evaluation flight through the real processes: a hub, `sim` in simulation time,
//! `vision`, the `planner` with the method's controller and, for the methods that infer the
//! dynamics variable, the `adapter`. This process joins the bus, keeps what the nodes publish
//! and stops the flight once the path is flown or the payload leaves the camera's view.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::Context;
use serde::{Deserialize, Serialize};
use skyhook_bus::{Bus, BusArgs, ClockMode, ClockRole, Delivery, TypedSubscriber};
use skyhook_msgs::keys::{
    CLOCK, PHASE, POSTERIOR, REFERENCE_SET, SIM_PHASE, SIM_TRUTH, TRANSITION,
};
use skyhook_msgs::{DroneId, PayloadState, PhaseEvent, Reference};
use skyhook_planner::reference::{PathShape, ReferenceFollower};

use super::mission::{LegFlown, PickupTask};
use crate::launcher::{self, Deployment, LogSink, NodeSpec, Restart};

/// The methods of the paper's Table I, and the oracle as the limit.
#[derive(
    Debug,
    Clone,
    Copy,
    PartialEq,
    Eq,
    Hash,
    PartialOrd,
    Ord,
    Serialize,
    Deserialize,
    clap::ValueEnum,
)]
#[serde(rename_all = "kebab-case")]
pub enum Method {
    Latent,
    /// The latent model with z held at the prior N(0, I): the same controller without
    /// adaptation, which the quick check requires latent to beat.
    LatentPrior,
    Known,
    Mbrl,
    History,
    Pid,
    Oracle,
}

impl Method {
    pub fn name(self) -> &'static str {
        match self {
            Method::Latent => "latent",
            Method::LatentPrior => "latent-prior",
            Method::Known => "known",
            Method::Mbrl => "mbrl",
            Method::History => "history",
            Method::Pid => "pid",
            Method::Oracle => "oracle",
        }
    }

    /// The row label the paper uses.
    pub fn label(self) -> &'static str {
        match self {
            Method::Latent => "Ours (unknown variable)",
            Method::LatentPrior => "Ours, z held at the prior (no adaptation)",
            Method::Known => "Ours (known variable)",
            Method::Mbrl => "MBRL",
            Method::History => "MBRL with history",
            Method::Pid => "PID controller",
            Method::Oracle => "Oracle (CEM on the simulator)",
        }
    }

    /// The model variant it plans with, if it learns one.
    pub fn variant(self) -> Option<skyhook_model::Variant> {
        use skyhook_model::Variant;
        match self {
            Method::Latent | Method::LatentPrior => Some(Variant::Latent),
            Method::Known => Some(Variant::Known),
            Method::Mbrl => Some(Variant::Mbrl),
            Method::History => Some(Variant::History),
            Method::Pid | Method::Oracle => None,
        }
    }

    /// Whether the adapter infers its dynamics variable during the flight.
    pub fn adapts(self) -> bool {
        matches!(self, Method::Latent | Method::Known)
    }

    /// The method whose checkpoint this one flies (itself, or latent for latent-prior).
    pub fn model_owner(self) -> Method {
        match self {
            Method::LatentPrior => Method::Latent,
            m => m,
        }
    }

    /// The planner's `--controller` for this method.
    pub fn controller(self) -> &'static str {
        self.model_owner().name()
    }
}

/// A deliberate break of the adapting methods, to show that a check notices when adaptation
/// does not work (the quick check's negative controls).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum Sabotage {
    /// The adapter infers the posterior as usual, but the planner plans with z held at the
    /// prior (`skyhook-planner --posterior prior`): inference works, control ignores it.
    PosteriorAtPrior,
    /// No adapter at all: the planner waits for a posterior that never comes, then flies on
    /// the prior, as after an adapter crash at the start.
    AdapterDead,
}

/// What the payload is asked to follow.
#[derive(Debug, Clone)]
pub enum Course {
    /// One of the paper's paths, flown once from the moment its first waypoint is reached.
    Path(PathShape),
    /// Waypoints one per control step, given to the planner as a waypoint file.
    Waypoints {
        name: String,
        waypoints: Vec<PayloadState>,
    },
    /// A target that moves whatever the payload does: `positions[k]` at tick `k`, the last held
    /// after. This process publishes where it is on `reference/set` every tick, so the planner
    /// knows only where it is now, not where it will go.
    MovingTarget {
        name: String,
        positions: Vec<PayloadState>,
    },
    /// The pick-up task, flown by the planner as a mission ([`super::mission`]).
    Mission(Box<PickupTask>),
}

impl Course {
    pub fn name(&self) -> &str {
        match self {
            Course::Path(p) => p.name(),
            Course::Waypoints { name, .. } | Course::MovingTarget { name, .. } => name,
            Course::Mission(_) => "pickup",
        }
    }

    pub fn waypoints(&self) -> Vec<PayloadState> {
        match self {
            Course::Path(p) => p.waypoints(),
            Course::Waypoints { waypoints, .. } => waypoints.clone(),
            Course::MovingTarget { positions, .. } => positions.clone(),
            Course::Mission(task) => task.waypoints(),
        }
    }

    /// The paper's path this is, if it is one.
    pub fn shape(&self) -> Option<PathShape> {
        match self {
            Course::Path(p) => Some(*p),
            _ => None,
        }
    }
}

/// What to fly.
#[derive(Debug, Clone)]
pub struct FlightSpec {
    pub method: Method,
    pub course: Course,
    pub cable_length_m: f64,
    /// Seed of the episode (initial state, drift, noise) and of the nodes' sampling.
    pub seed: u64,
    /// Checkpoint, for the learned methods.
    pub model: Option<PathBuf>,
    /// CEM settings file for the planners that plan (the paper's when `None`).
    pub cem: Option<PathBuf>,
    /// Control ticks allowed for reaching the path's first waypoint.
    pub lead_in_ticks: u64,
    /// Scenario file for the sim (the built-in default when `None`).
    pub scenario: Option<PathBuf>,
    /// PID gains file for the PID baseline (its built-in gains when `None`).
    pub pid: Option<PathBuf>,
    /// Break the adapting methods on purpose (`None`: fly as shipped).
    pub sabotage: Option<Sabotage>,
    /// Appended to the adapter's command line (an ablation; empty: as shipped).
    pub adapter_args: Vec<String>,
    /// Node logs go here.
    pub log: PathBuf,
}

/// The sim's exact view of one control tick (its first frame).
#[derive(Debug, Clone, Copy, Serialize, Deserialize)]
pub struct TruthSample {
    pub drone_position_m: [f64; 3],
    pub u_px: f64,
    pub v_px: f64,
    pub area_px2: f64,
    pub in_view: bool,
    /// The tracked body's centre, metres (world frame).
    #[serde(default)]
    pub body_position_m: [f64; 3],
}

/// Subscribes to the phase events a flight's record keeps: the deployment's (`phase`) and the
/// simulator's truth (`sim/phase`).
pub async fn phase_subscribers(
    bus: &Bus,
) -> anyhow::Result<(TypedSubscriber<PhaseEvent>, TypedSubscriber<PhaseEvent>)> {
    let detected = bus
        .subscriber(PHASE, Delivery::Fifo { capacity: 64 })
        .await?;
    let truth = bus
        .subscriber(SIM_PHASE, Delivery::Fifo { capacity: 64 })
        .await?;
    Ok((detected, truth))
}

/// One phase event as a flight record keeps it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PhaseMark {
    pub tick: u64,
    /// `attached`, `detached` or `flush`.
    pub phase: String,
    /// When: the frame it was decided on (a detection), the physics step (the truth).
    pub sim_time_s: f64,
    pub confidence: f64,
    pub evidence: String,
}

impl PhaseMark {
    pub fn of(p: &skyhook_msgs::PhaseEvent) -> Self {
        use skyhook_msgs::Phase;
        Self {
            tick: p.tick,
            phase: match p.phase {
                Phase::PayloadAttached => "attached",
                Phase::PayloadDetached => "detached",
                Phase::Flush => "flush",
            }
            .into(),
            sim_time_s: p.header.stamp.sim_time_ns as f64 * 1e-9,
            confidence: p.confidence,
            evidence: p.evidence.clone(),
        }
    }
}

/// Everything kept from a flight.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct FlightRecord {
    pub method: Method,
    pub path: String,
    pub cable_length_m: f64,
    pub seed: u64,
    /// The payload state the planner saw at each tick.
    pub states: BTreeMap<u64, PayloadState>,
    pub truth: BTreeMap<u64, TruthSample>,
    /// (tick of the newest transition behind it, mean, variance) of each posterior published.
    pub posteriors: Vec<(u64, Vec<f64>, Vec<f64>)>,
    /// Tick at which the path's first waypoint was reached.
    pub started_at: Option<u64>,
    /// First tick with the payload's centre outside the image.
    pub left_view_at: Option<u64>,
    /// Whether the whole path was flown.
    pub finished: bool,
    pub wall_s: f64,
    /// The waypoints followed (a path's, or the moving target's positions by tick).
    pub waypoints: Vec<PayloadState>,
    /// True for a moving target: waypoint k applies at tick k, whatever the payload does.
    pub time_indexed_from_zero: bool,
    /// The goal aimed at each tick, for a course whose reference changes during the flight (a
    /// mission); empty otherwise, the goals then follow from `waypoints`.
    #[serde(default)]
    pub goals: BTreeMap<u64, PayloadState>,
    /// The phase events the deployment acted on (`phase`: vision's phase detector).
    #[serde(default)]
    pub detected_phases: Vec<PhaseMark>,
    /// What the simulator's physics did (`sim/phase`): the truth the detections are scored
    /// against.
    #[serde(default)]
    pub true_phases: Vec<PhaseMark>,
    /// A mission's legs as the planner announced them.
    #[serde(default)]
    pub legs: Vec<LegFlown>,
}

impl FlightRecord {
    /// An empty record of `spec`'s flight.
    pub fn new(spec: &FlightSpec) -> Self {
        Self {
            method: spec.method,
            path: spec.course.name().into(),
            cable_length_m: spec.cable_length_m,
            seed: spec.seed,
            states: BTreeMap::new(),
            truth: BTreeMap::new(),
            posteriors: Vec::new(),
            started_at: None,
            left_view_at: None,
            finished: false,
            wall_s: 0.0,
            waypoints: spec.course.waypoints(),
            time_indexed_from_zero: matches!(spec.course, Course::MovingTarget { .. }),
            goals: BTreeMap::new(),
            detected_phases: Vec::new(),
            true_phases: Vec::new(),
            legs: Vec::new(),
        }
    }

    /// Keeps a phase event: one the deployment detected (`phase`), or the simulator's truth
    /// (`sim/phase`).
    pub fn take_phase(&mut self, p: &skyhook_msgs::PhaseEvent, detected: bool) {
        let mark = PhaseMark::of(p);
        if detected {
            self.detected_phases.push(mark);
        } else {
            self.true_phases.push(mark);
        }
    }

    /// Keeps a transition's two states.
    /// Whether `t` was taken already: the planner sends a transition again while the adapter's
    /// answer is late (simulation time), and a flight must not count it twice (transitions
    /// come in tick order, so only a repeat finds its next state recorded).
    pub fn is_repeat(&self, t: &skyhook_msgs::Transition) -> bool {
        self.states.contains_key(&(t.tick + 1))
    }

    pub fn take_transition(&mut self, t: &skyhook_msgs::Transition) {
        self.states.insert(t.tick, t.state);
        self.states.insert(t.tick + 1, t.next_state);
    }

    /// Keeps the sim's view of a tick (its first frame). Returns false when the flight is
    /// over by the sim's account: the tracked body has left the image, or the sim has flown
    /// past `last_tick`, the last tick scored (even if no transition closed it: the planner
    /// hovers without transitions while vision sees nothing).
    pub fn take_truth(&mut self, g: &skyhook_msgs::SimGroundTruth, last_tick: u64) -> bool {
        let projection = g.projection;
        self.truth.entry(g.tick).or_insert(TruthSample {
            drone_position_m: g.drone_position_m,
            u_px: projection.u_px,
            v_px: projection.v_px,
            area_px2: projection.area_px2,
            in_view: projection.in_view,
            body_position_m: g.payload_position_m,
        });
        if !projection.in_view && self.left_view_at.is_none() {
            self.left_view_at = Some(g.tick);
        }
        projection.in_view && g.tick <= last_tick
    }

    pub fn take_posterior(&mut self, p: &skyhook_msgs::LatentPosterior) {
        self.posteriors
            .push((p.tick, p.mean.clone(), p.variance.clone()));
    }
}

/// No transition for this long (wall clock) means a node is stuck: the flight is abandoned.
pub const SILENCE_LIMIT: Duration = Duration::from_secs(60);

fn free_hub_endpoint() -> anyhow::Result<String> {
    let port = std::net::TcpListener::bind("127.0.0.1:0")?
        .local_addr()?
        .port();
    Ok(format!("tcp/127.0.0.1:{port}"))
}

fn node(name: &str, program: &str, args: Vec<String>) -> NodeSpec {
    NodeSpec {
        name: name.into(),
        program: program.into(),
        args,
        // One thread per node: two flights share the machine's cores, and one-thread
        // arithmetic is reproducible.
        env: [("RAYON_NUM_THREADS".to_string(), "1".to_string())].into(),
        restart: Restart::Never,
    }
}

/// The nodes of `spec`'s flight; the sim stops after `ticks` control ticks.
/// The cargo tracker and phase detector every flight's vision runs, as this binary was built.
pub const CARGO_CONFIG_TEXT: &str = include_str!("../../../../deploy/vision/cargo-green.toml");

fn deployment(
    spec: &FlightSpec,
    drone: &str,
    hub: &str,
    waypoint_file: &Path,
    ticks: u64,
) -> anyhow::Result<Deployment> {
    let seed = spec.seed.to_string();
    let cable = spec.cable_length_m.to_string();
    let model = || -> anyhow::Result<String> {
        Ok(spec
            .model
            .as_ref()
            .with_context(|| format!("{} needs a model", spec.method.name()))?
            .display()
            .to_string())
    };
    let mut planner: Vec<String> = vec![
        "--controller".into(),
        spec.method.controller().into(),
        "--once".into(),
        "--seed".into(),
        seed.clone(),
    ];
    match &spec.course {
        Course::Path(p) => planner.extend(["--path".into(), p.name().into()]),
        // The caller wrote the mission file there.
        Course::Mission(_) => {
            planner.extend(["--mission".into(), waypoint_file.display().to_string()])
        }
        Course::Waypoints { name, waypoints }
        | Course::MovingTarget {
            name,
            positions: waypoints,
        } => {
            // A moving target starts from its first position; the live updates replace it.
            let first = if matches!(spec.course, Course::MovingTarget { .. }) {
                &waypoints[..1]
            } else {
                &waypoints[..]
            };
            let rows: Vec<String> = first
                .iter()
                .map(|w| format!("[{:e}, {:e}, {:e}]", w.u_frac, w.v_frac, w.area_frac))
                .collect();
            std::fs::write(
                waypoint_file,
                format!(
                    "name = \"{name}\"\nwaypoints = [\n  {},\n]\n",
                    rows.join(",\n  ")
                ),
            )
            .with_context(|| format!("writing {}", waypoint_file.display()))?;
            planner.extend(["--waypoints".into(), waypoint_file.display().to_string()]);
        }
    }
    match spec.method {
        Method::Latent | Method::Known | Method::Mbrl | Method::History => {
            planner.extend(["--model".into(), model()?]);
        }
        Method::LatentPrior => {
            planner.extend([
                "--model".into(),
                model()?,
                "--posterior".into(),
                "prior".into(),
            ]);
        }
        Method::Oracle => {
            planner.extend([
                "--oracle-seed".into(),
                seed.clone(),
                "--oracle-cable-length-m".into(),
                cable.clone(),
            ]);
            if let Some(scenario) = &spec.scenario {
                planner.extend(["--oracle-scenario".into(), scenario.display().to_string()]);
            }
        }
        Method::Pid => {
            if let Some(pid) = &spec.pid {
                planner.extend(["--pid".into(), pid.display().to_string()]);
            }
        }
    }
    if spec.method.adapts() && spec.sabotage == Some(Sabotage::PosteriorAtPrior) {
        planner.extend(["--posterior".into(), "prior".into()]);
    }
    if let (Some(cem), true) = (&spec.cem, spec.method != Method::Pid) {
        planner.extend(["--cem".into(), cem.display().to_string()]);
    }
    // Every flight watches for a cargo as the pick-up deployment does: on the paths, where
    // no pick-up happens, any phase event is a false detection.
    let cargo_file = spec.log.with_extension("cargo.toml");
    std::fs::write(&cargo_file, CARGO_CONFIG_TEXT)
        .with_context(|| format!("writing {}", cargo_file.display()))?;
    let mut sim = vec![
        "--seed".into(),
        seed.clone(),
        "--ticks".into(),
        ticks.to_string(),
        "--cable-length-m".into(),
        cable,
        "--command-timeout-s".into(),
        "60".into(),
    ];
    if let Some(scenario) = &spec.scenario {
        sim.extend(["--scenario".into(), scenario.display().to_string()]);
    }
    let mut nodes = vec![
        node("sim", "skyhook-sim", sim),
        node(
            "vision",
            "skyhook-vision",
            vec!["--cargo".into(), cargo_file.display().to_string()],
        ),
        node("planner", "skyhook-planner", planner),
    ];
    if spec.method.adapts() && spec.sabotage != Some(Sabotage::AdapterDead) {
        nodes.push(node(
            "adapter",
            "skyhook-adapter",
            [
                vec!["--model".into(), model()?, "--seed".into(), seed],
                spec.adapter_args.clone(),
            ]
            .concat(),
        ));
    }
    Ok(Deployment {
        drone: drone.into(),
        clock: ClockMode::Sim,
        hub: hub.into(),
        hub_config: None,
        nodes,
    })
}

/// One flight's nodes running, with this process on their bus. Subscribe on `bus` before
/// [`FlightSession::launch`], so nothing the nodes publish is missed.
pub struct FlightSession {
    pub bus: Bus,
    hub: String,
    hub_session: Option<zenoh::Session>,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    nodes: Option<tokio::task::JoinHandle<anyhow::Result<()>>>,
}

impl FlightSession {
    /// Opens a hub on a free loopback port and joins it as drone `drone`.
    pub async fn join(drone: &str) -> anyhow::Result<Self> {
        let hub = free_hub_endpoint()?;
        let drone_id = DroneId::new(drone).context("drone id")?;
        let hub_session = launcher::open_hub(&hub, Path::new("")).await?;
        let bus = Bus::open(
            &BusArgs::connecting_to(drone_id, &hub, ClockMode::Sim),
            "experiment",
            ClockRole::Follower,
        )
        .await
        .context("joining the flight's bus")?;
        Ok(Self {
            bus,
            hub,
            hub_session: Some(hub_session),
            stop: None,
            nodes: None,
        })
    }

    /// Starts `spec`'s nodes (the sim stops after `ticks`), their logs to `spec.log`.
    pub fn launch(
        &mut self,
        spec: &FlightSpec,
        drone: &str,
        waypoint_file: &Path,
        ticks: u64,
    ) -> anyhow::Result<()> {
        let deployment = deployment(spec, drone, &self.hub, waypoint_file, ticks)?;
        let hub_session = self.hub_session.take().context("launched twice")?;
        let log = LogSink::file(&spec.log)?;
        let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
        self.nodes = Some(tokio::spawn(launcher::run_logged(
            deployment,
            hub_session,
            async move {
                let _ = stop_rx.await;
            },
            log,
        )));
        self.stop = Some(stop_tx);
        Ok(())
    }

    /// Stops the nodes and leaves the bus.
    pub async fn close(mut self) {
        if let Some(stop) = self.stop.take() {
            let _ = stop.send(());
        }
        if let Some(nodes) = self.nodes.take() {
            let _ = nodes.await;
        }
        self.bus.close().await;
    }
}

/// Flies `spec` on drone id `drone` (unique among flights running at once).
pub async fn fly(spec: &FlightSpec, drone: &str) -> anyhow::Result<FlightRecord> {
    if let Course::Mission(task) = &spec.course {
        return super::mission::fly(spec, task, drone).await;
    }
    let started = Instant::now();
    let waypoint_file = spec.log.with_extension("waypoints.toml");
    let mut session = FlightSession::join(drone).await?;
    let bus = &session.bus;
    let mut transitions = bus
        .subscriber(TRANSITION, Delivery::Fifo { capacity: 4096 })
        .await?;
    let mut posteriors = bus
        .subscriber(POSTERIOR, Delivery::Fifo { capacity: 4096 })
        .await?;
    let mut truths = bus
        .subscriber(SIM_TRUTH, Delivery::Fifo { capacity: 16384 })
        .await?;
    let moving = match &spec.course {
        Course::MovingTarget { positions, .. } => Some(positions.clone()),
        _ => None,
    };
    let mut clock = bus
        .subscriber(CLOCK, Delivery::Fifo { capacity: 4096 })
        .await?;
    let (mut phases, mut true_phases) = phase_subscribers(bus).await?;
    let target = bus.publisher(REFERENCE_SET).await?;
    let path_len = spec.course.waypoints().len() as u64;
    // Lead-in, one lap, and the tick that closes the last transition.
    session.launch(
        spec,
        drone,
        &waypoint_file,
        spec.lead_in_ticks + path_len + 2,
    )?;

    let mut record = FlightRecord::new(spec);
    let mut follower = ReferenceFollower::new(spec.course.waypoints(), false);
    let last_tick = spec.lead_in_ticks + path_len;
    let mut last_transition = Instant::now();
    let outcome: anyhow::Result<()> = async {
        loop {
            tokio::select! {
                t = transitions.recv_timeout(Duration::from_millis(500)) => match t {
                    Some(t) if record.is_repeat(&t.message) => last_transition = Instant::now(),
                    Some(t) => {
                        let t = t.message;
                        last_transition = Instant::now();
                        record.take_transition(&t);
                        if let Some(positions) = &moving {
                            // The target does not wait: it runs from tick 0.
                            record.started_at = Some(0);
                            if t.tick + 1 >= positions.len() as u64 {
                                record.finished = true;
                                return Ok(());
                            }
                        } else {
                            follower.step(&t.state);
                            if follower.started() && record.started_at.is_none() {
                                record.started_at = Some(t.tick);
                            }
                            if follower.finished() {
                                record.finished = true;
                                return Ok(());
                            }
                            if record.started_at.is_none() && t.tick >= spec.lead_in_ticks {
                                return Ok(()); // never reached the start
                            }
                        }
                        if t.tick + 1 >= last_tick {
                            return Ok(());
                        }
                    }
                    None if last_transition.elapsed() > SILENCE_LIMIT => anyhow::bail!(
                        "no transition for {SILENCE_LIMIT:?}; see {}", spec.log.display()
                    ),
                    None => {}
                },
                Some(c) = clock.recv(), if moving.is_some() => {
                    let positions = moving.as_ref().expect("guarded");
                    let tick = c.message.tick;
                    let here = positions[(tick as usize).min(positions.len() - 1)];
                    target
                        .publish(Reference {
                            header: Default::default(),
                            path_name: "live".into(),
                            start_tick: tick.max(1),
                            waypoints: vec![here],
                        })
                        .await?;
                }
                Some(p) = posteriors.recv() => record.take_posterior(&p.message),
                Some(p) = phases.recv() => record.take_phase(&p.message, true),
                Some(p) = true_phases.recv() => record.take_phase(&p.message, false),
                Some(g) = truths.recv() => {
                    if !record.take_truth(&g.message, last_tick) {
                        return Ok(());
                    }
                }
            }
        }
    }
    .await;
    session.close().await;
    outcome?;
    record.wall_s = started.elapsed().as_secs_f64();
    Ok(record)
}
