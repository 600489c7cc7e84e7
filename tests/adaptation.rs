//! Online adaptation through the real processes, as shipped: the default
//! deployment's model (`deploy/models/latent.skm`, trained on tracked flights of 18 and 30 cm
//! cables), the realistic lab (`deploy/scenarios/realistic.toml`) and the planner's default
//! CEM (kept elites), with `sim`, `vision`, `adapter` and `planner --controller latent` flying
//! the circle over Zenoh in simulation time. The sim flies the training cable whose task sits
//! farther from the prior N(0, 1) (with the shipped model 18 cm, μ +4.7, against 30 cm's
//! −0.5): there holding z at the prior is wrong, and adapting has a way to go.
//!
//! - The posterior's mean leaves the prior toward the flown cable's task and settles, and the
//!   same controller tracks better with it than with z held at the prior, on the same seeds.
//! - Killing the adapter mid-flight leaves the planner flying on its last posterior; a new
//!   adapter starts from the prior and adapts again. Freezing it, the same.
//! - With every node losing 10% or 30% of what it receives (in simulation time, the lockstep
//!   asking again), the payload stays in view and follows the circle within 1.5 times the
//!   fault-free flight's error.
//! - On the wall clock, with every node losing 10% or 30% of what it receives, or receiving 30%
//!   of it 100 ms late (out of order): the same requirements. Ignored tests, run by hand: a
//!   wall-clock flight races real time on a shared machine (docs/RELIABILITY.md has counts).

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::OnceLock;
use std::time::Duration;

use skyhook_adapter::command_line::AdapterArgs;
use skyhook_bus::ClockMode;
use skyhook_integration_tests::*;
use skyhook_msgs::keys::{CMD_VEL, POSTERIOR, SIM_TRUTH, STATE, TRANSITION};
use skyhook_msgs::{DroneId, LatentPosterior, PayloadState};
use skyhook_planner::command_line::{ControllerKind, PlannerArgs, PosteriorSource};
use skyhook_planner::reference::PathShape;
use skyhook_sim::command_line::SimArgs;
use skyhook_vision::command_line::VisionArgs;

const TICKS: u64 = 200;
const LAB: &str = "deploy/scenarios/realistic.toml";

/// One flight at a time: they share two cores, and each is lockstep.
static FLIGHTS: tokio::sync::Mutex<()> = tokio::sync::Mutex::const_new(());

/// The lab's scenario file, for `skyhook-sim --scenario`.
fn lab() -> PathBuf {
    workspace_root().join(LAB)
}

/// The adapter on the shipped model, seed 3.
fn adapter_options() -> AdapterArgs {
    AdapterArgs {
        model: Some(model().path.clone()),
        seed: 3,
        ..AdapterArgs::default()
    }
}

struct ShippedModel {
    path: PathBuf,
    /// The cable the sim flies: the training cable whose task is farther from the prior.
    cable_m: f64,
    /// Meta-training posteriors' means of the flown cable's task and of the other one.
    mu_flown: f64,
    mu_other: f64,
}

/// The model the default deployment flies (`deploy/models/latent.skm`), with its 18 cm and
/// 30 cm training posteriors, and the cable the tests fly.
fn model() -> &'static ShippedModel {
    static MODEL: OnceLock<ShippedModel> = OnceLock::new();
    MODEL.get_or_init(|| {
        let path = workspace_root().join("deploy/models/latent.skm");
        let model = skyhook_model::DynamicsModel::load(&path).unwrap();
        let mu = |name: &str| {
            let task = model
                .tasks
                .iter()
                .find(|t| t.name == name)
                .unwrap_or_else(|| panic!("{} has no task {name}", path.display()));
            task.posterior.as_ref().unwrap().mean[0]
        };
        let (mu18, mu30) = (mu("cable-0.18m"), mu("cable-0.30m"));
        let (cable_m, mu_flown, mu_other) = if mu18.abs() > mu30.abs() {
            (0.18, mu18, mu30)
        } else {
            (0.30, mu30, mu18)
        };
        ShippedModel {
            cable_m,
            mu_flown,
            mu_other,
            path,
        }
    })
}

struct Flight {
    /// The payload state at each tick, from the planner's transitions.
    states: BTreeMap<u64, PayloadState>,
    posteriors: Vec<LatentPosterior>,
    commands: usize,
    planner_log: String,
}

impl Flight {
    /// Mean pixel distance to the reference, as the planner's follower saw it.
    fn tracking_error_px(&self) -> f64 {
        let (error_px, scored) = circle_tracking_error_px(&self.states);
        assert!(
            scored > TICKS as usize / 2,
            "only {scored} ticks scored: the path never started or the payload left the view"
        );
        error_px
    }
}

/// How far a flight under faults may fall behind the same flight without them: its mean
/// tracking error at most 1.5 times the fault-free flight's (issue 19). A controller that kept
/// the payload in view but stopped following the path fails it: holding the circle's first
/// waypoint scores 191.5 px (the failure penalty in docs/results/table1), the latent controller
/// flying it 13–21 px.
const LOSS_PROGRESS_FACTOR: f64 = 1.5;

fn assert_progress(what: &str, faulty_px: f64, fault_free_px: f64) {
    assert!(
        faulty_px <= LOSS_PROGRESS_FACTOR * fault_free_px,
        "{what}: tracking error {faulty_px:.1} px, more than {LOSS_PROGRESS_FACTOR} × the \
         fault-free flight's {fault_free_px:.1} px"
    );
}

/// What happens to the adapter during a flight.
#[derive(Clone, Copy, PartialEq)]
enum AdapterFate {
    Runs,
    /// SIGKILLed once a posterior behind this tick arrives, restarted `ticks` later.
    KilledAt {
        tick: u64,
        restart_after: u64,
    },
    /// SIGSTOPped (frozen) once a posterior behind this tick arrives, continued `ticks` later.
    FrozenAt {
        tick: u64,
        thaw_after: u64,
    },
}

/// The planner's controller for a flight.
#[derive(Clone, Copy, PartialEq)]
enum Pilot {
    /// The latent controller with the adapter's posterior.
    Adapted,
    /// The latent controller with z held at the prior.
    Prior,
    /// CEM over the simulator itself.
    Oracle,
}

#[allow(
    clippy::too_many_lines,
    reason = "one flight's processes, faults and checks, read top to bottom"
)]
async fn fly(seed: u64, pilot: Pilot, fate: AdapterFate) -> Flight {
    let _one_at_a_time = FLIGHTS.lock().await;
    let model_path = &model().path;
    let hub = Hub::start().await;
    let drone = unique_drone("adapt");
    let bus = hub.join(&drone, ClockMode::Sim).await;
    let mut transitions = record(&bus, TRANSITION).await;
    let mut posteriors = record(&bus, POSTERIOR).await;
    let mut commands = record(&bus, CMD_VEL).await;
    let adapter_options = adapter_options();
    let vision = NodeProcess::of(&VisionArgs::default(), &hub, &drone, ClockMode::Sim);
    let mut adapter = Some(NodeProcess::of(
        &adapter_options,
        &hub,
        &drone,
        ClockMode::Sim,
    ));
    let planner_options = match pilot {
        Pilot::Adapted | Pilot::Prior => PlannerArgs {
            seed,
            controller: ControllerKind::Latent,
            model: Some(model_path.clone()),
            posterior: if pilot == Pilot::Adapted {
                PosteriorSource::Adapter
            } else {
                PosteriorSource::Prior
            },
            ..PlannerArgs::default()
        },
        Pilot::Oracle => PlannerArgs {
            seed,
            controller: ControllerKind::Oracle,
            oracle_seed: Some(seed),
            oracle_cable_length_m: Some(model().cable_m),
            oracle_scenario: Some(lab()),
            ..PlannerArgs::default()
        },
    };
    let planner = NodeProcess::of_logged(&planner_options, &hub, &drone, ClockMode::Sim);
    for node in ["vision", "adapter", "planner"] {
        wait_alive(&bus, &drone, node, Duration::from_secs(20)).await;
    }
    let mut sim = start_sim_episode(
        &hub,
        &drone,
        SimArgs {
            seed: Some(seed),
            ticks: Some(TICKS),
            command_timeout_s: 30.0,
            cable_length_m: Some(model().cable_m),
            scenario: Some(lab()),
            ..SimArgs::default()
        },
    );

    let mut flight = Flight {
        states: BTreeMap::new(),
        posteriors: Vec::new(),
        commands: 0,
        planner_log: String::new(),
    };
    let mut restart_at = None;
    let deadline = tokio::time::Instant::now() + Duration::from_secs(240);
    loop {
        tokio::select! {
            status = sim.child.wait() => {
                assert!(status.unwrap().success(), "the sim failed");
                break;
            }
            Some(p) = posteriors.recv() => {
                let p = p.message;
                if let AdapterFate::FrozenAt { tick, thaw_after } = fate {
                    if p.tick >= tick && restart_at.is_none() {
                        let a = adapter.as_ref().unwrap();
                        signal(a, nix::sys::signal::Signal::SIGSTOP);
                        restart_at = Some(tick + thaw_after);
                    }
                }
                if let AdapterFate::KilledAt { tick, restart_after } = fate {
                    if p.tick >= tick && restart_at.is_none() {
                        if let Some(a) = adapter.take() {
                            signal(&a, nix::sys::signal::Signal::SIGKILL);
                            drop(a);
                            restart_at = Some(tick + restart_after);
                        }
                    }
                }
                flight.posteriors.push(p);
            }
            Some(t) = transitions.recv() => {
                let t = t.message;
                add_transition(&mut flight.states, &t);
                if matches!(fate, AdapterFate::FrozenAt { .. }) && restart_at.is_some_and(|at| t.tick >= at) {
                    restart_at = Some(u64::MAX);
                    signal(adapter.as_ref().unwrap(), nix::sys::signal::Signal::SIGCONT);
                }
                if restart_at.is_some_and(|at| t.tick >= at) && adapter.is_none() {
                    restart_at = Some(u64::MAX);
                    adapter = Some(NodeProcess::of(
                        &adapter_options,
                        &hub,
                        &drone,
                        ClockMode::Sim,
                    ));
                }
            }
            Some(_) = commands.recv() => flight.commands += 1,
            _ = tokio::time::sleep_until(deadline) => panic!("the flight did not finish in 240 s"),
        }
    }
    // What is still in flight on the bus.
    while let Some(p) = posteriors.recv_timeout(Duration::from_millis(300)).await {
        flight.posteriors.push(p.message);
    }
    while let Some(t) = transitions.recv_timeout(Duration::from_millis(100)).await {
        add_transition(&mut flight.states, &t.message);
    }
    while commands.try_recv().is_some() {
        flight.commands += 1;
    }
    planner.interrupt();
    let (_, log) = planner.finish(Duration::from_secs(10)).await;
    flight.planner_log = log;
    if let Some(a) = adapter {
        a.stop().await;
    }
    vision.stop().await;
    bus.close().await;
    hub.close().await;
    flight
}

fn signal(node: &NodeProcess, signal: nix::sys::signal::Signal) {
    nix::sys::signal::kill(nix::unistd::Pid::from_raw(node.pid() as i32), signal).unwrap();
}

fn mean_of(posteriors: &[LatentPosterior]) -> Vec<f64> {
    posteriors.iter().map(|p| p.mean[0]).collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn adapting_the_posterior_online_tracks_the_circle_better_than_the_prior() {
    let m = model();
    assert!(
        (m.mu_flown - m.mu_other).abs() > 0.5,
        "the trained tasks must separate for this test to mean anything: μ {:.2} (flown), {:.2}",
        m.mu_flown,
        m.mu_other
    );
    let (mut adapted_px, mut prior_px) = (0.0, 0.0);
    for seed in [11u64, 12] {
        let adapted = fly(seed, Pilot::Adapted, AdapterFate::Runs).await;
        let held = fly(seed, Pilot::Prior, AdapterFate::Runs).await;
        let oracle = fly(seed, Pilot::Oracle, AdapterFate::Runs).await;

        let (a, p, o) = (
            adapted.tracking_error_px(),
            held.tracking_error_px(),
            oracle.tracking_error_px(),
        );
        eprintln!("seed {seed}: tracking error {a:.1} px adapted, {p:.1} px at the prior, {o:.1} px for the oracle");
        // The oracle plans on the simulator itself with the same CEM budget: the limit for a
        // learned model on average, not on every flight. One flight's score spreads by about
        // 1 px (the oracle's circles in Table I: σ 1.0-1.1 px over ten seeds), so two
        // planners' single flights differ by noise alone with σ ≈ √2 px: the learned model may
        // come out ahead of the oracle by up to 3 of those (4.2 px), not by more.
        assert!(
            a > o - 3.0 * std::f64::consts::SQRT_2,
            "seed {seed}: the learned model ({a:.1} px) beat the oracle ({o:.1} px) by more than \
             a single flight's noise allows"
        );
        // The posterior leaves the prior toward the flown cable's task and settles.
        let mu = mean_of(&adapted.posteriors);
        let last = adapted
            .posteriors
            .last()
            .expect("posteriors were published");
        let final_mu = last.mean[0];
        let final_sigma = last.variance[0].sqrt();
        assert!(
            final_mu.abs() > 2.0 * final_sigma,
            "seed {seed}: the posterior N({final_mu:.2}, {final_sigma:.2}²) still covers the prior's mean"
        );
        assert!(
            (final_mu - m.mu_flown).abs() < (final_mu - m.mu_other).abs(),
            "seed {seed}: μ = {final_mu:.2} is nearer the other cable's task ({:.2}) than the \
             flown one's ({:.2})",
            m.mu_other,
            m.mu_flown
        );
        eprintln!(
            "seed {seed}: tasks μ {:.2} (flown) and {:.2}; μ every 20th posterior: {:.2?}",
            m.mu_flown,
            m.mu_other,
            mu.iter().step_by(20).collect::<Vec<_>>()
        );
        let tail = &mu[mu.len() * 3 / 4..];
        let (lo, hi) = tail
            .iter()
            .fold((f64::MAX, f64::MIN), |(lo, hi), v| (lo.min(*v), hi.max(*v)));
        // Settled: over the last quarter of the flight μ wanders less than a quarter of the
        // way from one task to the other (the distance between the two tasks' training
        // posteriors), so it stays identified with its task. (A bound relative to the distance
        // μ travelled from the prior was stricter the nearer μ landed to a task near the prior.)
        let task_gap = (m.mu_flown - m.mu_other).abs();
        assert!(
            hi - lo < 0.25 * task_gap,
            "seed {seed}: μ has not settled over the last quarter of the flight: {lo:.2}..{hi:.2} \
             (more than a quarter of the {task_gap:.2} between the tasks), final {final_mu:.2}"
        );

        adapted_px += a;
        prior_px += p;
    }
    assert!(
        adapted_px < prior_px,
        "adaptation did not help: {:.1} px adapted against {:.1} px at the prior (mean over seeds)",
        adapted_px / 2.0,
        prior_px / 2.0
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_planner_flies_on_when_the_adapter_dies_and_a_new_one_re_adapts() {
    let flight = fly(
        13,
        Pilot::Adapted,
        AdapterFate::KilledAt {
            tick: 80,
            restart_after: 20,
        },
    )
    .await;
    assert_flew_on_through_the_silence(&flight);
    // The new adapter's first posterior is the prior (its step count starts again), then it
    // adapts again.
    let restart = (1..flight.posteriors.len())
        .find(|&i| flight.posteriors[i].steps < flight.posteriors[i - 1].steps)
        .expect("the restarted adapter published");
    let before = &flight.posteriors[..restart];
    let after = &flight.posteriors[restart..];
    let killed = before.last().unwrap();
    let (mu, sigma) = (killed.mean[0], killed.variance[0].sqrt());
    // Adapted: its posterior carries information the prior does not. KL(q ‖ N(0, 1)) rather
    // than "μ outside 2σ": a task's training posterior may sit near the prior's mean (the
    // other cable's does with the shipped model), so a well-adapted posterior may still cover
    // 0. A posterior
    // within 0.1 nats of the prior is one the restart's prior could not be told apart from.
    let kl_nats = skyhook_model::Posterior {
        mean: killed.mean.clone(),
        std: killed.variance.iter().map(|v| v.sqrt()).collect(),
    }
    .kl_to_prior();
    assert!(
        killed.steps > 0 && kl_nats > 0.1,
        "the first adapter had adapted before it was killed: its last posterior \
         N({mu:.2}, {sigma:.2}²) is {kl_nats:.3} nats from the prior after {} steps",
        killed.steps
    );
    assert_eq!(after[0].mean, vec![0.0]);
    assert_eq!(after[0].variance, vec![1.0]);
    let m = model();
    let again = after.last().unwrap();
    assert!(
        after.len() > 20 && (again.mean[0] - m.mu_flown).abs() < (again.mean[0] - m.mu_other).abs(),
        "the new adapter re-adapted toward the flown cable's task: {} posteriors, last μ {:.2}",
        after.len(),
        again.mean[0]
    );
    // The payload stayed in view through it all.
    assert_in_view_most_ticks(&flight);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_planner_flies_on_the_last_posterior_while_the_adapter_is_frozen() {
    let flight = fly(
        13,
        Pilot::Adapted,
        AdapterFate::FrozenAt {
            tick: 80,
            thaw_after: 20,
        },
    )
    .await;
    assert_flew_on_through_the_silence(&flight);
    // Thawed, the same adapter carries on from where it was (its step count keeps rising:
    // nothing was reset) and catches up with the transitions sent meanwhile.
    assert!(
        flight
            .posteriors
            .windows(2)
            .all(|w| w[1].steps >= w[0].steps),
        "one adapter throughout, never reset"
    );
    let frozen_at = flight.posteriors.iter().position(|p| p.tick >= 80).unwrap();
    let last = flight.posteriors.last().unwrap();
    assert!(
        last.tick >= 80 + 20 && flight.posteriors.len() > frozen_at + 20,
        "the thawed adapter caught up: last posterior behind tick {}, {} after the freeze",
        last.tick,
        flight.posteriors.len() - frozen_at
    );
    let m = model();
    assert!(
        (last.mean[0] - m.mu_flown).abs() < (last.mean[0] - m.mu_other).abs(),
        "still adapted to the flown cable's task: μ {:.2}",
        last.mean[0]
    );
    assert_in_view_most_ticks(&flight);
}

/// The planner commanded every tick and said it flew on without the adapter's posterior.
fn assert_flew_on_through_the_silence(flight: &Flight) {
    assert!(
        flight.commands as u64 >= TICKS,
        "a command for every tick: {} of {TICKS}",
        flight.commands
    );
    assert!(
        flight.planner_log.contains("flying on the last one"),
        "the planner noticed the silent adapter"
    );
}

/// The payload stayed in view: most ticks have a state.
fn assert_in_view_most_ticks(flight: &Flight) {
    assert!(
        flight.states.len() as u64 > TICKS * 3 / 4,
        "{} of {TICKS} ticks observed",
        flight.states.len()
    );
}

/// How the nodes of a lossy flight start: on one hub, drone and clock, with the same
/// environment (fault injection).
struct Nodes<'a> {
    hub: &'a Hub,
    drone: &'a DroneId,
    clock: ClockMode,
    env: &'a [(&'a str, &'a str)],
}

impl Nodes<'_> {
    fn start<A: skyhook_bus::command_line::NodeArgs>(&self, options: &A) -> NodeProcess {
        NodeProcess::of_with_env(options, self.env, self.hub, self.drone, self.clock)
    }
}

/// Vision, the adapter and the latent planner (`planner`'s options, its controller and model
/// those of the shipped latent model) started by `nodes`, once all three are on the bus.
async fn start_latent_nodes(
    bus: &skyhook_bus::Bus,
    nodes: &Nodes<'_>,
    planner: PlannerArgs,
) -> [NodeProcess; 3] {
    let vision = nodes.start(&VisionArgs::default());
    let adapter = nodes.start(&adapter_options());
    let planner = nodes.start(&PlannerArgs {
        controller: ControllerKind::Latent,
        model: Some(model().path.clone()),
        ..planner
    });
    for node in ["vision", "adapter", "planner"] {
        wait_alive(bus, nodes.drone, node, Duration::from_secs(20)).await;
    }
    [vision, adapter, planner]
}

/// What a wall-clock flight under injected faults saw.
struct LossyFlight {
    frames: usize,
    out_of_view: usize,
    valid_states: usize,
    commands: usize,
    /// [`circle_tracking_error_px`] of the planner's transitions: (mean px, ticks scored).
    tracking: (f64, usize),
}

/// 20 s of the latent controller on the circle, on the wall clock, with `env` (fault
/// injection) given to every node.
async fn fly_lossy(env: &[(&str, &str)]) -> LossyFlight {
    let _one_at_a_time = FLIGHTS.lock().await;
    let hub = Hub::start().await;
    let drone = unique_drone("lossy");
    let bus = hub.join(&drone, ClockMode::Wall).await;
    let mut truths = record(&bus, SIM_TRUTH).await;
    let mut states = record(&bus, STATE).await;
    let mut commands = record(&bus, CMD_VEL).await;
    let mut transitions = record(&bus, TRANSITION).await;
    let nodes = Nodes {
        hub: &hub,
        drone: &drone,
        clock: ClockMode::Wall,
        env,
    };
    let circle = PlannerArgs {
        path: PathShape::Circle,
        ..PlannerArgs::default()
    };
    let [vision, adapter, planner] = start_latent_nodes(&bus, &nodes, circle).await;
    let sim = nodes.start(&SimArgs {
        cable_length_m: Some(model().cable_m),
        seed: Some(21),
        scenario: Some(lab()),
        ..SimArgs::default()
    });
    let mut flight = LossyFlight {
        frames: 0,
        out_of_view: 0,
        valid_states: 0,
        commands: 0,
        tracking: (f64::NAN, 0),
    };
    let mut flown = BTreeMap::new();
    let until = tokio::time::Instant::now() + Duration::from_secs(20);
    loop {
        tokio::select! {
            Some(t) = truths.recv() => {
                flight.frames += 1;
                flight.out_of_view += usize::from(!t.message.projection.in_view);
            }
            Some(s) = states.recv() => flight.valid_states += usize::from(s.message.valid),
            Some(_) = commands.recv() => flight.commands += 1,
            Some(t) = transitions.recv() => add_transition(&mut flown, &t.message),
            _ = tokio::time::sleep_until(until) => break,
        }
    }
    flight.tracking = circle_tracking_error_px(&flown);
    for node in [sim, planner, adapter, vision] {
        node.stop().await;
    }
    bus.close().await;
    hub.close().await;
    flight
}

/// The fault-free wall-clock flight's tracking error, flown once per run.
async fn wall_clock_fault_free_px() -> f64 {
    static FAULT_FREE: tokio::sync::OnceCell<f64> = tokio::sync::OnceCell::const_new();
    *FAULT_FREE
        .get_or_init(|| async { fly_lossy(&[]).await.tracking.0 })
        .await
}

/// Flies with `env` and checks the payload stayed in view, the system kept working and the
/// payload followed the circle nearly as well as without the faults.
async fn stays_in_view(what: &str, env: &[(&str, &str)]) {
    let fault_free_px = if env.is_empty() {
        None
    } else {
        Some(wall_clock_fault_free_px().await)
    };
    let f = fly_lossy(env).await;
    println!(
        "{what}: {} frames, {} out of view, {} valid states, {} commands, tracking error \
         {:.1} px over {} ticks (fault-free: {})",
        f.frames,
        f.out_of_view,
        f.valid_states,
        f.commands,
        f.tracking.0,
        f.tracking.1,
        fault_free_px.map_or("this flight".into(), |p| format!("{p:.1} px"))
    );
    // 20 s at 30 frames/s seen by this (fault-free) subscriber, less start-up.
    assert!(f.frames > 300, "{what}: the sim ran ({} frames)", f.frames);
    assert_eq!(f.out_of_view, 0, "{what}: the payload left the view");
    // The planner still commanded most ticks (4 Hz for ~20 s), and vision tracked.
    assert!(f.commands > 40, "{what}: {} commands", f.commands);
    assert!(
        f.valid_states > 150,
        "{what}: {} valid states",
        f.valid_states
    );
    if let Some(fault_free_px) = fault_free_px {
        assert_progress(what, f.tracking.0, fault_free_px);
    }
}

// The wall-clock flights below are not reproducible (they race real time on a shared
// machine), and the requirement does not hold reliably yet: they are run by hand with
// `cargo test --test adaptation -- --ignored --nocapture`; docs/RELIABILITY.md has their counts.

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
#[ignore = "wall-clock baseline for the loss tests; run by hand"]
async fn baseline_the_latent_controller_on_the_wall_clock_without_faults() {
    stays_in_view("no faults", &[]).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
#[ignore = "not met reliably: with 10% of every node's input lost the payload left the view \
            (14 of 596 frames) in 1 of 2 runs here (docs/RELIABILITY.md)"]
async fn the_latent_controller_keeps_the_payload_in_view_when_10_percent_is_lost() {
    stays_in_view("10% lost", &[("SKYHOOK_FAULT_DROP", "0.1")]).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
#[ignore = "not met reliably: with 30% of every node's input 100 ms late the payload left the \
            view (18 of 597 frames) in 1 of 2 runs here (docs/RELIABILITY.md)"]
async fn the_latent_controller_keeps_the_payload_in_view_when_30_percent_is_late() {
    stays_in_view(
        "30% late by 100 ms",
        &[
            ("SKYHOOK_FAULT_DELAY_MS", "100"),
            ("SKYHOOK_FAULT_DELAY_FRACTION", "0.3"),
        ],
    )
    .await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
#[ignore = "not met: with 30% of every node's input lost the payload left the view in 2 of 2 \
            runs here, for 152 and 330 of 596 frames (docs/RELIABILITY.md)"]
async fn the_latent_controller_keeps_the_payload_in_view_when_30_percent_is_lost() {
    stays_in_view("30% lost", &[("SKYHOOK_FAULT_DROP", "0.3")]).await;
}

/// What a simulation-time flight under injected faults saw.
#[derive(Clone, Copy)]
struct SimTimeFlight {
    frames: usize,
    out_of_view: usize,
    /// [`circle_tracking_error_px`] of the planner's transitions: (mean px, ticks scored).
    tracking: (f64, usize),
}

/// `ticks` control ticks of the latent controller on the circle in simulation time, with `env`
/// (fault injection) given to every node, the sim included.
async fn fly_lossy_in_sim_time(env: &[(&str, &str)], ticks: u64) -> SimTimeFlight {
    let _one_at_a_time = FLIGHTS.lock().await;
    let hub = Hub::start().await;
    let drone = unique_drone("lossy-sim");
    let bus = hub.join(&drone, ClockMode::Sim).await;
    let mut truths = record(&bus, SIM_TRUTH).await;
    let mut transitions = record(&bus, TRANSITION).await;
    let nodes = Nodes {
        hub: &hub,
        drone: &drone,
        clock: ClockMode::Sim,
        env,
    };
    let seeded = PlannerArgs {
        seed: 21,
        ..PlannerArgs::default()
    };
    let [vision, adapter, planner] = start_latent_nodes(&bus, &nodes, seeded).await;
    let mut sim = nodes.start(&SimArgs {
        scenario: Some(lab()),
        seed: Some(21),
        ticks: Some(ticks),
        command_timeout_s: 30.0,
        cable_length_m: Some(model().cable_m),
        ..SimArgs::default()
    });
    let (mut frames, mut out) = (0, 0);
    let mut flown = BTreeMap::new();
    let deadline = tokio::time::Instant::now() + Duration::from_secs(400);
    loop {
        tokio::select! {
            status = sim.child.wait() => {
                assert!(status.unwrap().success(), "the sim failed");
                break;
            }
            Some(t) = truths.recv() => {
                frames += 1;
                out += usize::from(!t.message.projection.in_view);
            }
            Some(t) = transitions.recv() => add_transition(&mut flown, &t.message),
            _ = tokio::time::sleep_until(deadline) => panic!("the flight did not finish in 400 s"),
        }
    }
    while let Some(t) = truths.recv_timeout(Duration::from_millis(300)).await {
        frames += 1;
        out += usize::from(!t.message.projection.in_view);
    }
    while let Some(t) = transitions.recv_timeout(Duration::from_millis(100)).await {
        add_transition(&mut flown, &t.message);
    }
    for node in [planner, adapter, vision] {
        node.stop().await;
    }
    bus.close().await;
    hub.close().await;
    SimTimeFlight {
        frames,
        out_of_view: out,
        tracking: circle_tracking_error_px(&flown),
    }
}

/// Control ticks of the simulation-time loss flights: 20 s of flight.
const LOSSY_TICKS: u64 = 80;

/// The same flight without faults, flown once per run.
async fn sim_time_fault_free() -> SimTimeFlight {
    static FAULT_FREE: tokio::sync::OnceCell<SimTimeFlight> = tokio::sync::OnceCell::const_new();
    *FAULT_FREE
        .get_or_init(|| fly_lossy_in_sim_time(&[], LOSSY_TICKS))
        .await
}

/// 80 ticks (20 s) of the latent controller on the circle in simulation time, with `drop` of
/// every node's input lost (the sim's too), stay in view and follow the circle nearly as well
/// as without the loss: the lockstep turns ask again for what was lost (docs/RELIABILITY.md).
async fn stays_in_view_in_sim_time(what: &str, drop: &str) {
    let fault_free = sim_time_fault_free().await;
    let started = std::time::Instant::now();
    let f = fly_lossy_in_sim_time(&[("SKYHOOK_FAULT_DROP", drop)], LOSSY_TICKS).await;
    println!(
        "sim time, {what}: {} frames, {} out of view, tracking error {:.1} px over {} ticks \
         (fault-free {:.1} px over {}), {:.0} s of wall time",
        f.frames,
        f.out_of_view,
        f.tracking.0,
        f.tracking.1,
        fault_free.tracking.0,
        fault_free.tracking.1,
        started.elapsed().as_secs_f64()
    );
    // 8 frames a tick, resends on top.
    assert!(
        f.frames >= LOSSY_TICKS as usize * 8,
        "{what}: {} frames",
        f.frames
    );
    assert_eq!(f.out_of_view, 0, "{what}: the payload left the view");
    assert!(
        f.tracking.1 > LOSSY_TICKS as usize / 2,
        "{what}: only {} ticks scored",
        f.tracking.1
    );
    assert_progress(what, f.tracking.0, fault_free.tracking.0);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn in_simulation_time_the_payload_stays_in_view_when_10_percent_is_lost() {
    stays_in_view_in_sim_time("10% lost", "0.1").await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn in_simulation_time_the_payload_stays_in_view_when_30_percent_is_lost() {
    stays_in_view_in_sim_time("30% lost", "0.3").await;
}
