//! Simulation time across processes: sim, vision and planner run an episode in lockstep, as
//! fast as the CPU allows, and the same seed gives the same flight.

use std::collections::BTreeMap;
use std::time::Duration;

use skyhook_bus::{ClockMode, Delivery};
use skyhook_integration_tests::*;
use skyhook_msgs::keys::{CMD_VEL, SIM_TRUTH};

const TICKS: u64 = 30;

#[derive(Debug, PartialEq)]
struct Episode {
    /// Velocity commanded at each tick.
    commands: BTreeMap<u64, [f64; 3]>,
    /// Drone and payload positions at each frame instant (simulated ns).
    truth: BTreeMap<u64, ([f64; 3], [f64; 3])>,
}

async fn fly(seed: u64) -> Episode {
    let hub = Hub::start().await;
    let drone = unique_drone("lockstep");
    let bus = hub.join(&drone, ClockMode::Sim).await;
    let mut commands = bus.subscriber(CMD_VEL, Delivery::FIFO).await.unwrap();
    let mut truths = bus
        .subscriber(SIM_TRUTH, Delivery::Fifo { capacity: 4096 })
        .await
        .unwrap();
    let vision = NodeProcess::start("skyhook-vision", &[], &hub, &drone, ClockMode::Sim);
    let planner = NodeProcess::start("skyhook-planner", &[], &hub, &drone, ClockMode::Sim);
    wait_alive(&bus, &drone, "vision", Duration::from_secs(10)).await;
    wait_alive(&bus, &drone, "planner", Duration::from_secs(10)).await;
    let mut sim = start_sim_episode(&hub, &drone, seed, TICKS, 20, &[]);
    let status = tokio::time::timeout(Duration::from_secs(60), sim.child.wait())
        .await
        .expect("the episode finishes")
        .unwrap();
    assert!(status.success(), "sim exited with {status}");

    let mut episode = Episode {
        commands: BTreeMap::new(),
        truth: BTreeMap::new(),
    };
    while let Some(r) = commands.recv_timeout(Duration::from_millis(300)).await {
        let v = r.message.velocity;
        // A resent tick is answered again with the same command.
        let previous = episode
            .commands
            .insert(r.message.tick, [v.x_mps, v.y_mps, v.z_mps]);
        assert!(previous.is_none_or(|p| p == [v.x_mps, v.y_mps, v.z_mps]));
    }
    while let Some(r) = truths.recv_timeout(Duration::from_millis(300)).await {
        let t = r.message;
        episode.truth.insert(
            t.header.stamp.sim_time_ns,
            (t.drone_position_m, t.payload_position_m),
        );
    }
    vision.stop().await;
    planner.stop().await;
    bus.close().await;
    hub.close().await;
    episode
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn same_seed_gives_the_same_episode_through_real_processes() {
    let first = fly(5).await;
    assert_eq!(
        first.commands.keys().copied().collect::<Vec<_>>(),
        (0..TICKS).collect::<Vec<_>>(),
        "a command for every tick"
    );
    // 8 frames per 0.25 s tick (the camera is triggered on the tick grid in simulation time).
    assert_eq!(
        first.truth.len() as u64,
        TICKS * 8,
        "every frame's ground truth"
    );
    let moved = first
        .commands
        .values()
        .filter(|v| v.iter().any(|c| c.abs() > 1e-3))
        .count();
    assert!(
        moved > TICKS as usize / 2,
        "the planner flew: {moved} non-zero commands"
    );

    let again = fly(5).await;
    assert_eq!(first, again, "same seed, same flight");
    let other = fly(6).await;
    assert_ne!(first.truth, other.truth, "another seed, another flight");
}
