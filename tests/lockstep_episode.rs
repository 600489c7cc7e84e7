//! Simulation time across processes: sim, vision and planner run an episode in lockstep, as
//! fast as the CPU allows, and the same seed gives the same flight.

use std::collections::BTreeMap;
use std::time::Duration;

use skyhook_bus::{ClockMode, Delivery};
use skyhook_integration_tests::*;
use skyhook_msgs::keys::{CMD_VEL, SIM_TRUTH};
use skyhook_planner::command_line::PlannerArgs;
use skyhook_sim::command_line::SimArgs;
use skyhook_vision::command_line::VisionArgs;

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
    let vision = NodeProcess::of(&VisionArgs::default(), &hub, &drone, ClockMode::Sim);
    let planner = NodeProcess::of(&PlannerArgs::default(), &hub, &drone, ClockMode::Sim);
    wait_alive(&bus, &drone, "vision", Duration::from_secs(10)).await;
    wait_alive(&bus, &drone, "planner", Duration::from_secs(10)).await;
    let mut sim = start_sim_episode(
        &hub,
        &drone,
        SimArgs {
            seed: Some(seed),
            ticks: Some(TICKS),
            command_timeout_s: 20.0,
            ..SimArgs::default()
        },
    );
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

/// When the sim's drone first moves after a 0.5 m/s command sent for tick 2 by this test
/// standing in for the planner, in a lab with no dead time and a command latency of
/// `latency_s` (simulated seconds from the tick).
async fn first_motion_after_the_command_s(latency_s: f64) -> f64 {
    use skyhook_msgs::keys::CLOCK;
    use skyhook_msgs::{Header, Stamp, Velocity3, VelocityCommand};
    let dir = fresh_temp_dir("latency");
    let scenario = dir.join("lab.toml");
    std::fs::write(
        &scenario,
        format!(
            "seed = 3\n[physics]\ncommand_latency_s = {latency_s}\n\
             [drone]\ntransport_delay_s = 0.0\ndrift_std_mps = 0.0\nvelocity_noise_std_mps = 0.0\n"
        ),
    )
    .unwrap();
    let hub = Hub::start().await;
    let drone = unique_drone("latency");
    let bus = hub.join(&drone, ClockMode::Sim).await;
    let mut clock = bus.subscriber(CLOCK, Delivery::FIFO).await.unwrap();
    let mut truths = bus
        .subscriber(SIM_TRUTH, Delivery::Fifo { capacity: 4096 })
        .await
        .unwrap();
    let commands = bus.publisher(CMD_VEL).await.unwrap();
    let mut sim = start_sim_episode(
        &hub,
        &drone,
        SimArgs {
            seed: Some(3),
            ticks: Some(6),
            command_timeout_s: 20.0,
            scenario: Some(scenario),
            ..SimArgs::default()
        },
    );
    // Every clock message is answered with its tick's command (a resent one again, which the
    // sim takes as the same command), until the last tick's.
    while let Some(c) = clock.recv_timeout(Duration::from_secs(10)).await {
        let tick = c.message.tick;
        let x_mps = if tick >= 2 { 0.5 } else { 0.0 };
        let command = VelocityCommand {
            header: Header::default(),
            tick,
            velocity: Velocity3 {
                x_mps,
                y_mps: 0.0,
                z_mps: 0.0,
            },
            yaw_rate_radps: 0.0,
            ttl_ms: 500,
            sender: "test/latency".to_owned(),
        };
        let stamp = Stamp {
            wall_time_ns: skyhook_bus::unix_time_ns(),
            sim_time_ns: c.message.header.stamp.sim_time_ns,
        };
        commands.publish_stamped(command, stamp).await.unwrap();
        if tick >= 5 {
            break;
        }
    }
    let status = tokio::time::timeout(Duration::from_secs(30), sim.child.wait())
        .await
        .expect("the episode finishes")
        .unwrap();
    assert!(status.success(), "sim exited with {status}");
    let mut first_motion_s = None;
    while let Some(r) = truths.recv_timeout(Duration::from_millis(300)).await {
        let t = r.message;
        let at_s = t.header.stamp.sim_time_ns as f64 * 1e-9;
        if t.drone_velocity_mps[0] > 1e-6 {
            first_motion_s = Some(first_motion_s.map_or(at_s, |f: f64| f.min(at_s)));
        }
    }
    bus.close().await;
    hub.close().await;
    first_motion_s.expect("the drone moved") - 0.5
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_ticks_command_acts_the_episodes_command_latency_after_the_tick() {
    // Frames every 1/32 s; the command of tick 2 (t = 0.5 s) acts at once without latency, and
    // after 100 ms with it: the frames at 31, 63 and 94 ms still show the drone at rest.
    let frame_s = 0.25 / 8.0;
    let without = first_motion_after_the_command_s(0.0).await;
    assert!(
        (without - frame_s).abs() < 1e-6,
        "without latency the drone moves by the first frame: {without} s"
    );
    let with = first_motion_after_the_command_s(0.1).await;
    assert!(
        (with - 4.0 * frame_s).abs() < 1e-6,
        "with 100 ms it moves by the first frame after 100 ms: {with} s"
    );
}
