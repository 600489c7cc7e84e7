//! The pick-up task through real processes in simulation time: the sim with the pick-up
//! scenario, vision, and the PID planner flying `deploy/missions/pickup.toml`. The magnet picks
//! the payload up, the planner releases it when the goal is reached and flies back; the phase
//! events, the legs' references and the release command all go over the bus.

use std::time::Duration;

use skyhook_bus::{ClockMode, Delivery};
use skyhook_integration_tests::*;
use skyhook_msgs::keys::{CMD_FLIGHT, PHASE, REFERENCE};
use skyhook_msgs::{FlightAction, Phase};

/// What a pick-up flight did: the legs announced (name, start tick), the phase events (phase,
/// tick) and the first flight command sent.
type Flown = (Vec<(String, u64)>, Vec<(Phase, u64)>, Option<FlightAction>);

async fn fly_pickup(seed: u64) -> Flown {
    let root = workspace_root();
    let mission = root.join("deploy/missions/pickup.toml");
    let scenario = root.join("deploy/scenarios/pickup.toml");
    let hub = Hub::start().await;
    let drone = unique_drone("mission");
    let bus = hub.join(&drone, ClockMode::Sim).await;
    let mut phases = bus.subscriber(PHASE, Delivery::FIFO).await.unwrap();
    let mut references = bus.subscriber(REFERENCE, Delivery::FIFO).await.unwrap();
    let mut flight = bus.subscriber(CMD_FLIGHT, Delivery::FIFO).await.unwrap();
    let vision = NodeProcess::start("skyhook-vision", &[], &hub, &drone, ClockMode::Sim);
    let planner = NodeProcess::start(
        "skyhook-planner",
        &[
            "--controller",
            "pid",
            "--mission",
            mission.to_str().unwrap(),
        ],
        &hub,
        &drone,
        ClockMode::Sim,
    );
    wait_alive(&bus, &drone, "vision", Duration::from_secs(10)).await;
    wait_alive(&bus, &drone, "planner", Duration::from_secs(10)).await;
    let sim = start_sim_episode(
        &hub,
        &drone,
        seed,
        400,
        20,
        &["--scenario", scenario.to_str().unwrap()],
    );

    // The legs as the planner announces them, until the mission is over.
    let mut legs: Vec<(String, u64)> = Vec::new();
    let deadline = tokio::time::Instant::now() + Duration::from_secs(180);
    while !legs
        .last()
        .is_some_and(|(n, _)| n == "pickup/complete" || n == "pickup/aborted")
    {
        let r = tokio::time::timeout_at(deadline, references.recv())
            .await
            .expect("the mission ends within 3 minutes")
            .expect("the planner publishes its references");
        if legs.last().is_none_or(|(n, _)| *n != r.message.path_name) {
            legs.push((r.message.path_name.clone(), r.message.start_tick));
        }
    }
    let mut events = Vec::new();
    while let Some(p) = phases.recv_timeout(Duration::from_millis(300)).await {
        events.push((p.message.phase, p.message.tick));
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
    (legs, events, release)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_pid_planner_picks_up_carries_and_releases_the_payload_as_its_mission_says() {
    let (legs, events, release) = fly_pickup(100).await;
    let names: Vec<&str> = legs.iter().map(|(n, _)| n.as_str()).collect();
    assert_eq!(
        names,
        [
            "pickup/approach",
            "pickup/carry",
            "pickup/return",
            "pickup/complete"
        ]
    );
    assert_eq!(
        events.iter().map(|e| e.0).collect::<Vec<_>>(),
        [Phase::PayloadAttached, Phase::PayloadDetached],
        "picked up once, released once"
    );
    // The carry leg begins on the first tick after the pick-up; the release happens in the
    // very tick the planner ended the carry leg (it sends the release before that tick's
    // velocity, and the sim acts on it before stepping).
    let (attached, detached) = (events[0].1, events[1].1);
    assert_eq!(
        legs[1].1,
        attached + 1,
        "carry begins the tick after the pick-up"
    );
    assert_eq!(
        legs[2].1, detached,
        "released in the tick the goal was reached"
    );
    assert_eq!(release, Some(FlightAction::ReleasePayload));

    // The same seed flies the same task: every leg and phase on the same tick.
    assert_eq!(
        fly_pickup(100).await,
        (legs, events, release),
        "not reproducible"
    );
}
