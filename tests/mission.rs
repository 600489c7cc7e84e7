//! The pick-up task through real processes in simulation time: the sim with the pick-up
//! scenario, vision with its phase detector, and the PID planner flying
//! `deploy/missions/pickup.toml`. The magnet picks the payload up, the planner releases it when
//! the goal is reached and flies back. The legs end on the phases vision detects from the
//! camera (`phase`); the simulator's own events (`sim/phase`) are only compared with them.

use std::time::Duration;

use skyhook_bus::command_line::NodeArgs;
use skyhook_bus::{ClockMode, Delivery};
use skyhook_frames::capture::SourceSpec;
use skyhook_integration_tests::*;
use skyhook_msgs::keys::{CMD_FLIGHT, PHASE, REFERENCE, SIM_PHASE};
use skyhook_msgs::{DroneId, FlightAction, Phase, PhaseEvent, Reference, ReferenceStatus};
use skyhook_planner::command_line::{ControllerKind, PlannerArgs};
use skyhook_sim::command_line::SimArgs;
use skyhook_vision::command_line::VisionArgs;

/// What the planner's reference names: a leg (`pickup/approach`, …) while it is followed, or
/// the mission's end.
fn leg_of(reference: &Reference) -> String {
    match reference.status {
        ReferenceStatus::Following => reference.path_name.clone(),
        ReferenceStatus::MissionComplete => MISSION_COMPLETE.into(),
        ReferenceStatus::MissionAborted => MISSION_ABORTED.into(),
    }
}

const MISSION_COMPLETE: &str = "the mission complete";
const MISSION_ABORTED: &str = "the mission aborted";

/// The wall-clock test's timing must not be skewed by the lockstep flights beside it.
static SERIAL: tokio::sync::Mutex<()> = tokio::sync::Mutex::const_new(());

/// A phase event: what, the tick, and its simulation time in nanoseconds.
type Event = (Phase, u64, u64);

fn event(p: &PhaseEvent) -> Event {
    (p.phase, p.tick, p.header.stamp.sim_time_ns)
}

/// What a pick-up flight did: the legs announced (name, start tick), the phase events vision
/// detected, the simulator's, and the first flight command sent.
#[derive(Debug, PartialEq)]
struct Flown {
    legs: Vec<(String, u64)>,
    detected: Vec<Event>,
    truth: Vec<Event>,
    release: Option<FlightAction>,
}

/// The PID planner flying `deploy/missions/pickup.toml`.
fn pid_on_the_mission(hub: &Hub, drone: &DroneId, clock: ClockMode) -> NodeProcess {
    let options = PlannerArgs {
        controller: ControllerKind::Pid,
        mission: Some(workspace_root().join("deploy/missions/pickup.toml")),
        ..PlannerArgs::default()
    };
    NodeProcess::of(&options, hub, drone, clock)
}

async fn fly_pickup(seed: u64) -> Flown {
    let root = workspace_root();
    let scenario = root.join("deploy/scenarios/pickup.toml");
    let hub = Hub::start().await;
    let drone = unique_drone("mission");
    let bus = hub.join(&drone, ClockMode::Sim).await;
    let cargo = root.join("deploy/vision/cargo-green.toml");
    let mut phases = bus.subscriber(PHASE, Delivery::FIFO).await.unwrap();
    let mut true_phases = bus.subscriber(SIM_PHASE, Delivery::FIFO).await.unwrap();
    let mut references = bus.subscriber(REFERENCE, Delivery::FIFO).await.unwrap();
    let mut flight = bus.subscriber(CMD_FLIGHT, Delivery::FIFO).await.unwrap();
    let vision = NodeProcess::of(
        &VisionArgs {
            cargo: Some(cargo),
            ..VisionArgs::default()
        },
        &hub,
        &drone,
        ClockMode::Sim,
    );
    let planner = pid_on_the_mission(&hub, &drone, ClockMode::Sim);
    wait_alive(&bus, &drone, "vision", Duration::from_secs(10)).await;
    wait_alive(&bus, &drone, "planner", Duration::from_secs(10)).await;
    let sim = start_sim_episode(
        &hub,
        &drone,
        SimArgs {
            seed: Some(seed),
            ticks: Some(400),
            command_timeout_s: 20.0,
            scenario: Some(scenario),
            ..SimArgs::default()
        },
    );

    // The legs as the planner announces them, until the mission is over.
    let mut legs: Vec<(String, u64)> = Vec::new();
    let deadline = tokio::time::Instant::now() + Duration::from_secs(180);
    while !legs
        .last()
        .is_some_and(|(n, _)| n == MISSION_COMPLETE || n == MISSION_ABORTED)
    {
        let r = tokio::time::timeout_at(deadline, references.recv())
            .await
            .expect("the mission ends within 3 minutes")
            .expect("the planner publishes its references");
        let leg = leg_of(&r.message);
        if legs.last().is_none_or(|(n, _)| *n != leg) {
            legs.push((leg, r.message.start_tick));
        }
    }
    let mut detected = Vec::new();
    while let Some(p) = phases.recv_timeout(Duration::from_millis(300)).await {
        detected.push(event(&p.message));
    }
    let mut truth = Vec::new();
    while let Some(p) = true_phases.recv_timeout(Duration::from_millis(300)).await {
        truth.push(event(&p.message));
    }
    let release = flight
        .recv_timeout(Duration::from_millis(300))
        .await
        .map(|r| r.message.action);
    sim.stop().await;
    vision.stop().await;
    planner.stop().await;
    bus.close().await;
    hub.close().await;
    Flown {
        legs,
        detected,
        truth,
        release,
    }
}

/// Longest a detection may come after its event (issue 20): two control periods.
const DETECTION_WITHIN_NS: u64 = 500_000_000;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_pid_planner_picks_up_carries_and_releases_on_the_phases_vision_detects() {
    let _serial = SERIAL.lock().await;
    let flown = fly_pickup(100).await;
    let Flown {
        legs,
        detected,
        truth,
        release,
    } = &flown;
    let names: Vec<&str> = legs.iter().map(|(n, _)| n.as_str()).collect();
    assert_eq!(
        names,
        [
            "pickup/approach",
            "pickup/carry",
            "pickup/return",
            MISSION_COMPLETE
        ]
    );
    let phases = |events: &[Event]| events.iter().map(|e| e.0).collect::<Vec<_>>();
    assert_eq!(
        phases(truth),
        [Phase::PayloadAttached, Phase::PayloadDetached],
        "picked up once, released once"
    );
    assert_eq!(
        phases(detected),
        phases(truth),
        "vision saw each, once, in order"
    );
    for (d, t) in detected.iter().zip(truth) {
        assert!(
            d.2 >= t.2 && d.2 - t.2 <= DETECTION_WITHIN_NS,
            "{:?} detected {:.3} s after it happened (within 0.5 s asked)",
            t.0,
            (d.2 as f64 - t.2 as f64) * 1e-9
        );
    }
    // The carry leg begins on the tick that sees the detection: the detection's own tick when
    // it was decided on the tick's frame, the next when on a frame between ticks.
    let attached = detected[0].1;
    assert!(
        (attached..=attached + 1).contains(&legs[1].1),
        "carry begins at tick {} for a pick-up detected in tick {attached}",
        legs[1].1
    );
    // The release happens in the very tick the planner ended the carry leg (it sends the
    // release before that tick's velocity, and the sim acts on it before stepping).
    assert_eq!(
        legs[2].1, truth[1].1,
        "released in the tick the goal was reached"
    );
    assert_eq!(*release, Some(FlightAction::ReleasePayload));

    // The same seed flies the same task: every leg and phase on the same tick.
    assert_eq!(fly_pickup(100).await, flown, "not reproducible");
}

/// The bridge deployment of the pick-up task (`deploy/tello-pickup.toml`'s nodes) against the
/// simulator's Tello SDK peer, on the wall clock: the sim is the drone over UDP and, under a
/// drone id of its own, the lab's camera; vision reads that camera (`--source bus:<camera>`)
/// with the deployment's cargo detector; the PID planner flies the mission through the
/// bridge. The first two legs: down to the payload until vision sees it picked up, then
/// carried toward the goal until it is reached (the planner then sends the release, which a
/// Tello ignores: the paper's detacher is external) or the leg times out. Whether the PID
/// planner reaches the goal within the carry leg's 10 s through the bridge on the wall clock
/// varies from run to run (seed 100 reached it and released in the run measured last), so the
/// test holds the legs' order and the detection, and accepts either end of the carry leg.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
#[allow(
    clippy::too_many_lines,
    reason = "one scenario (a mission's legs on detected phases) read top to bottom"
)]
async fn the_bridge_deployment_flies_the_first_two_legs_on_the_phases_vision_detects() {
    let _serial = SERIAL.lock().await;
    let root = workspace_root();
    let deployment =
        skyhook_launch::Deployment::load(&root.join("deploy/tello-pickup.toml")).unwrap();
    let cargo_arg = "deploy/vision/cargo-green.toml";
    let vision = deployment
        .nodes
        .iter()
        .find(|n| n.program == VisionArgs::PROGRAM)
        .map(|n| VisionArgs::from_args(&n.args).unwrap());
    assert_eq!(
        vision.and_then(|v| v.cargo),
        Some(cargo_arg.into()),
        "the bridge deployment runs the detector this test runs"
    );
    let hub = Hub::start().await;
    let drone = unique_drone("tello-pickup");
    let camera = DroneId::new(format!("{}-lab", drone.as_str())).unwrap();
    let scenario = root.join("deploy/scenarios/pickup.toml");
    let tello = SimulatedTello::start(
        &hub,
        &camera,
        &scenario,
        SimArgs {
            seed: Some(100),
            ..SimArgs::default()
        },
    );
    let bus = hub.join(&drone, ClockMode::Wall).await;
    let camera_bus = hub.join(&camera, ClockMode::Wall).await;
    let mut true_phases = camera_bus
        .subscriber(SIM_PHASE, Delivery::FIFO)
        .await
        .unwrap();
    let mut phases = bus.subscriber(PHASE, Delivery::FIFO).await.unwrap();
    let mut references = bus.subscriber(REFERENCE, Delivery::FIFO).await.unwrap();
    let mut flight = bus.subscriber(CMD_FLIGHT, Delivery::FIFO).await.unwrap();
    let states = bus
        .subscriber(skyhook_msgs::keys::STATE, Delivery::Latest)
        .await
        .unwrap();
    wait_alive(&camera_bus, &camera, "sim", Duration::from_secs(10)).await;
    let bridge = NodeProcess::of(&tello.bridge_args(), &hub, &drone, ClockMode::Wall);
    let vision = NodeProcess::of(
        &VisionArgs {
            source: SourceSpec::BusOf(camera.clone()),
            cargo: Some(root.join(cargo_arg)),
            ..VisionArgs::default()
        },
        &hub,
        &drone,
        ClockMode::Wall,
    );
    wait_alive(&bus, &drone, "tello-bridge", Duration::from_secs(10)).await;
    wait_alive(&bus, &drone, "vision", Duration::from_secs(10)).await;
    let planner = pid_on_the_mission(&hub, &drone, ClockMode::Wall);

    // The legs as the planner announces them, until the carry leg has ended.
    let mut legs: Vec<String> = Vec::new();
    let deadline = tokio::time::Instant::now() + Duration::from_secs(90);
    while legs.len() < 3 {
        let r = tokio::time::timeout_at(deadline, references.recv())
            .await
            .unwrap_or_else(|_| panic!("the first two legs end within 90 s; legs so far {legs:?}"))
            .expect("the planner publishes its references");
        let leg = leg_of(&r.message);
        if legs.last() != Some(&leg) {
            legs.push(leg);
            let at = states
                .latest()
                .map(|s| (s.message.u_px, s.message.v_px, s.message.area_px2));
            eprintln!(
                "leg {}: the magnet at {at:?} (u, v px, area px²)",
                r.message.path_name
            );
        }
    }
    let release = flight
        .recv_timeout(Duration::from_secs(2))
        .await
        .map(|r| r.message.action);
    let detected: Vec<PhaseEvent> = std::iter::from_fn(|| phases.try_recv())
        .map(|p| p.message)
        .collect();
    let truth: Vec<PhaseEvent> = std::iter::from_fn(|| true_phases.try_recv())
        .map(|p| p.message)
        .collect();
    planner.stop().await;
    vision.stop().await;
    bridge.stop().await;
    tello.sim.stop().await;
    bus.close().await;
    camera_bus.close().await;
    hub.close().await;

    assert_eq!(
        legs[..2],
        ["pickup/approach", "pickup/carry"],
        "the carry leg begins on the pick-up vision saw"
    );
    match legs[2].as_str() {
        "pickup/return" => assert_eq!(release, Some(FlightAction::ReleasePayload)),
        MISSION_ABORTED => assert_eq!(release, None, "no release away from the goal"),
        other => panic!("the carry leg ended in {other}"),
    }
    let phases_of = |events: &[PhaseEvent]| events.iter().map(|e| e.phase).collect::<Vec<_>>();
    assert_eq!(phases_of(&truth), [Phase::PayloadAttached], "{truth:?}");
    assert_eq!(
        phases_of(&detected),
        [Phase::PayloadAttached],
        "vision saw the pick-up once and nothing else: {detected:?}"
    );
    assert!(
        !detected[0].evidence.is_empty() && detected[0].confidence > 0.0,
        "{detected:?}"
    );
}
