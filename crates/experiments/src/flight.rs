//! One evaluation flight through the real processes: a hub, `sim` in simulation time,
//! `vision`, the `planner` with the method's controller and, for the methods that infer the
//! dynamics variable, the `adapter`. This process joins the bus, keeps what the nodes publish
//! and stops the flight once the path is flown or the payload leaves the camera's view.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::Context;
use skyhook_adapter::command_line::AdapterArgs;
use skyhook_bus::command_line::NodeArgs;
use skyhook_bus::{Bus, BusArgs, ClockMode, ClockRole, Delivery, TypedSubscriber};
use skyhook_launch::{self as launcher, Deployment, LogSink, NodeSpec, Restart};
use skyhook_msgs::keys::{
    CLOCK, PHASE, POSTERIOR, REFERENCE_SET, SIM_PHASE, SIM_TRUTH, TRANSITION,
};
use skyhook_msgs::{
    DroneId, LatentPosterior, PhaseEvent, Reference, ReferenceStatus, SimGroundTruth, Transition,
};
use skyhook_planner::command_line::{PlannerArgs, PosteriorSource};
use skyhook_planner::reference::ReferenceFollower;
use skyhook_sim::command_line::SimArgs;
use skyhook_vision::command_line::VisionArgs;

use crate::flight_record::FlightRecord;
use crate::trial::{Course, FlightSpec, Method, Sabotage};

/// What a trial's record is kept from, subscribed on the flight's bus before its nodes start:
/// the planner's transitions, the adapter's posteriors, the simulator's truth, and the phase
/// events, the deployment's (`phase`) and the simulator's (`sim/phase`).
pub struct Feeds {
    pub transitions: TypedSubscriber<Transition>,
    pub posteriors: TypedSubscriber<LatentPosterior>,
    pub truths: TypedSubscriber<SimGroundTruth>,
    pub phases: TypedSubscriber<PhaseEvent>,
    pub true_phases: TypedSubscriber<PhaseEvent>,
}

impl Feeds {
    pub async fn subscribe(bus: &Bus) -> anyhow::Result<Self> {
        Ok(Self {
            transitions: bus
                .subscriber(TRANSITION, Delivery::Fifo { capacity: 4096 })
                .await?,
            posteriors: bus
                .subscriber(POSTERIOR, Delivery::Fifo { capacity: 4096 })
                .await?,
            truths: bus
                .subscriber(SIM_TRUTH, Delivery::Fifo { capacity: 16384 })
                .await?,
            phases: bus
                .subscriber(PHASE, Delivery::Fifo { capacity: 64 })
                .await?,
            true_phases: bus
                .subscriber(SIM_PHASE, Delivery::Fifo { capacity: 64 })
                .await?,
        })
    }
}

/// No transition for this long (wall clock) means a node is stuck: the flight is abandoned.
pub const SILENCE_LIMIT: Duration = Duration::from_secs(60);

/// A node of an experiment's flight: `options`' program with their command line.
pub(crate) fn node<A: NodeArgs>(name: &str, options: &A, restart: Restart) -> NodeSpec {
    NodeSpec {
        name: name.into(),
        program: A::PROGRAM.into(),
        args: options.to_args(),
        // One thread per node: flights side by side share the machine's cores, and
        // one-thread arithmetic is reproducible.
        env: [("RAYON_NUM_THREADS".to_string(), "1".to_string())].into(),
        restart,
    }
}

/// The cargo tracker and phase detector every flight's vision runs, as this binary was built.
pub const CARGO_CONFIG_TEXT: &str = include_str!("../../../deploy/vision/cargo-green.toml");

/// The nodes of `spec`'s flight; the sim stops after `ticks` control ticks.
fn deployment(
    spec: &FlightSpec,
    drone: &str,
    hub: &str,
    waypoint_file: &Path,
    ticks: u64,
) -> anyhow::Result<Deployment> {
    let vision = VisionArgs {
        cargo: Some(write_cargo_config(spec)?),
        ..VisionArgs::default()
    };
    let mut nodes = vec![
        node("sim", &sim_args(spec, ticks), Restart::Never),
        node("vision", &vision, Restart::Never),
        node(
            "planner",
            &planner_args(spec, waypoint_file)?,
            Restart::Never,
        ),
    ];
    if spec.method.adapts() && spec.sabotage != Some(Sabotage::AdapterDead) {
        let adapter = AdapterArgs {
            model: Some(model_path(spec)?),
            seed: spec.seed,
            ..AdapterArgs::default()
        };
        let mut adapter_node = node("adapter", &adapter, Restart::Never);
        adapter_node.args = adapter_command_line(&adapter, &spec.adapter_args)?;
        nodes.push(adapter_node);
    }
    Ok(Deployment {
        drone: drone.into(),
        clock: ClockMode::Sim,
        hub: hub.into(),
        hub_config: None,
        nodes,
    })
}

/// `adapter`'s command line with an ablation's `extra` arguments after it, checked by the
/// adapter's own parser: an unknown or repeated option is refused here, before the flight's
/// nodes start (and, through [`check_adapter_extras`], before a run's first flight).
fn adapter_command_line(adapter: &AdapterArgs, extra: &[String]) -> anyhow::Result<Vec<String>> {
    let line = [adapter.to_args(), extra.to_vec()].concat();
    AdapterArgs::from_args(&line)
        .with_context(|| format!("the adapter's arguments {}", extra.join(" ")))?;
    Ok(line)
}

/// Checks a run's `--adapter-arg` extras with the adapter's own parser, on the options every
/// flight's adapter starts from (a model and a seed added later change none of the flags).
pub(crate) fn check_adapter_extras(extra: &[String]) -> anyhow::Result<()> {
    if extra.is_empty() {
        return Ok(());
    }
    adapter_command_line(&AdapterArgs::default(), extra).map(drop)
}

/// The model `spec`'s method flies; an error for a method without one.
fn model_path(spec: &FlightSpec) -> anyhow::Result<PathBuf> {
    spec.model
        .clone()
        .with_context(|| format!("{} needs a model", spec.method.name()))
}

/// The planner's options for `spec`: its controller and seed, the course (a waypoint course
/// written to `waypoint_file`), the method's model, the oracles' copy of the sim's episode,
/// the plan audit, the sabotage and the CEM settings.
fn planner_args(spec: &FlightSpec, waypoint_file: &Path) -> anyhow::Result<PlannerArgs> {
    let mut planner = PlannerArgs {
        controller: spec.method.controller(),
        once: true,
        seed: spec.seed,
        ..PlannerArgs::default()
    };
    set_course(&mut planner, spec, waypoint_file)?;
    set_method(&mut planner, spec)?;
    // The oracle, and the plan audit's oracles, copy the sim's episode.
    if spec.method == Method::Oracle || spec.audited() {
        planner.oracle_seed = Some(spec.seed);
        planner.oracle_cable_length_m = Some(spec.cable_length_m);
        planner.oracle_scenario.clone_from(&spec.scenario);
    }
    if spec.audited() {
        planner.audit_out = Some(spec.audit_file());
    }
    if spec.method.adapts() && spec.sabotage == Some(Sabotage::PosteriorAtPrior) {
        planner.posterior = PosteriorSource::Prior;
    }
    if spec.method != Method::Pid {
        planner.cem.clone_from(&spec.cem);
    }
    Ok(planner)
}

/// Sets the planner's course for `spec`: a named path, the mission file the caller wrote to
/// `waypoint_file`, or waypoints (a moving target's first position) written there.
fn set_course(
    planner: &mut PlannerArgs,
    spec: &FlightSpec,
    waypoint_file: &Path,
) -> anyhow::Result<()> {
    match &spec.course {
        Course::Path(p) => planner.path = *p,
        // The caller wrote the mission file there.
        Course::Mission(_) => planner.mission = Some(waypoint_file.to_path_buf()),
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
            planner.waypoints = Some(waypoint_file.to_path_buf());
        }
    }
    Ok(())
}

/// Sets the planner's options for `spec`'s method: its model (at the prior for the latent
/// method's ablation), or the PID's gains when they are not the built-in ones.
fn set_method(planner: &mut PlannerArgs, spec: &FlightSpec) -> anyhow::Result<()> {
    match spec.method {
        Method::Latent | Method::Known | Method::Mbrl | Method::History => {
            planner.model = Some(model_path(spec)?);
        }
        Method::LatentPrior => {
            planner.model = Some(model_path(spec)?);
            planner.posterior = PosteriorSource::Prior;
        }
        Method::Oracle => {}
        Method::Pid => planner.pid.clone_from(&spec.pid),
    }
    Ok(())
}

/// Writes [`CARGO_CONFIG_TEXT`] beside `spec`'s log and returns its path. Every flight watches
/// for a cargo as the pick-up deployment does: on the paths, where no pick-up happens, any
/// phase event is a false detection.
fn write_cargo_config(spec: &FlightSpec) -> anyhow::Result<PathBuf> {
    let cargo_file = spec.log.with_extension("cargo.toml");
    std::fs::write(&cargo_file, CARGO_CONFIG_TEXT)
        .with_context(|| format!("writing {}", cargo_file.display()))?;
    Ok(cargo_file)
}

/// The sim's options for `spec`'s episode, stopping after `ticks` control ticks.
fn sim_args(spec: &FlightSpec, ticks: u64) -> SimArgs {
    SimArgs {
        seed: Some(spec.seed),
        ticks: Some(ticks),
        cable_length_m: Some(spec.cable_length_m),
        command_timeout_s: 60.0,
        scenario: spec.scenario.clone(),
        ..SimArgs::default()
    }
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
        let hub = launcher::free_loopback_endpoint()?;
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

/// Flies `spec`'s path, waypoints or moving target on drone id `drone` (unique among flights
/// running at once). A mission is [`crate::mission::fly`]'s; [`crate::flights::fly_trial`] picks.
pub async fn fly(spec: &FlightSpec, drone: &str) -> anyhow::Result<FlightRecord> {
    anyhow::ensure!(
        !matches!(spec.course, Course::Mission(_)),
        "{} is a mission: it is flown by mission::fly",
        spec.course.name()
    );
    let started = Instant::now();
    let waypoint_file = spec.log.with_extension("waypoints.toml");
    let mut session = FlightSession::join(drone).await?;
    let bus = &session.bus;
    let mut feeds = Feeds::subscribe(bus).await?;
    let moving = match &spec.course {
        Course::MovingTarget { positions, .. } => Some(positions.clone()),
        _ => None,
    };
    let mut clock = bus
        .subscriber(CLOCK, Delivery::Fifo { capacity: 4096 })
        .await?;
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
                t = feeds.transitions.recv_timeout(Duration::from_millis(500)) => match t {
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
                            status: ReferenceStatus::Following,
                        })
                        .await?;
                }
                Some(p) = feeds.posteriors.recv() => record.take_posterior(&p.message),
                Some(p) = feeds.phases.recv() => record.take_phase(&p.message, true),
                Some(p) = feeds.true_phases.recv() => record.take_phase(&p.message, false),
                Some(g) = feeds.truths.recv() => {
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
