//! Data safety: a flight recorder (`skyhook record`) and a dataset writer (`skyhook collect`)
//! SIGKILLed mid-write leave files that load, missing at most the last flush period
//! (`FLUSH_EVERY`, 1 s of wall time) of what was on the bus before the kill.

use std::collections::BTreeMap;
use std::time::{Duration, Instant};

use skyhook_bus::{ClockMode, Delivery};
use skyhook_integration_tests::*;
use skyhook_msgs::keys::{SIM_TRUTH, TRANSITION};
use skyhook_sim::command_line::SimArgs;

/// The flush period plus the time a write takes on a loaded machine.
const LOSS_BOUND: Duration = Duration::from_millis(1000 + 300);

fn sigkill(pid: u32) {
    nix::sys::signal::kill(
        nix::unistd::Pid::from_raw(pid as i32),
        nix::sys::signal::Signal::SIGKILL,
    )
    .unwrap();
}

/// Child processes of `pid` (Linux /proc), to clean up after killing their parent.
fn children_of(pid: u32) -> Vec<u32> {
    processes()
        .into_iter()
        .filter(|p| p.parent == pid as i32)
        .map(|p| p.pid as u32)
        .collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_recorder_killed_mid_flight_leaves_a_recording_missing_at_most_the_last_second() {
    let hub = Hub::start().await;
    let drone = unique_drone("rec-kill");
    let bus = hub.join(&drone, ClockMode::Wall).await;
    let mut truths = bus
        .subscriber(SIM_TRUTH, Delivery::Fifo { capacity: 4096 })
        .await
        .unwrap();
    let dir = std::env::temp_dir().join(format!("skyhook-rec-kill-{}", drone.as_str()));
    std::fs::create_dir_all(&dir).unwrap();
    let file = dir.join("flight.mcap");
    let recorder = NodeProcess::start(
        "skyhook",
        &["record", "--out", file.to_str().unwrap()],
        &hub,
        &drone,
        ClockMode::Wall,
    );
    tokio::time::sleep(Duration::from_secs(1)).await;
    let sim = NodeProcess::of(&SimArgs::default(), &hub, &drone, ClockMode::Wall);

    // Every sim/truth frame seen here, by its sequence number, with when it came.
    let mut seen: BTreeMap<u64, Instant> = BTreeMap::new();
    let until = Instant::now() + Duration::from_secs(4);
    while Instant::now() < until {
        if let Some(t) = truths.recv_timeout(Duration::from_millis(200)).await {
            seen.insert(t.message.header.seq, Instant::now());
        }
    }
    let killed = Instant::now();
    sigkill(recorder.pid());
    assert!(seen.len() > 60, "the sim published: {} frames", seen.len());

    let recording = skyhook_record::read(&file).expect("a killed recorder's file reads");
    let key = SIM_TRUTH.key(&drone);
    let recorded: std::collections::BTreeSet<u64> = recording
        .messages
        .iter()
        .filter(|m| m.key == key)
        .filter_map(|m| skyhook_msgs::decode::<skyhook_msgs::SimGroundTruth>(&m.data).ok())
        .map(|t| t.header.seq)
        .collect();
    let lost: Vec<u64> = seen
        .iter()
        .filter(|(seq, &at)| killed - at > LOSS_BOUND && !recorded.contains(seq))
        .map(|(seq, _)| *seq)
        .collect();
    println!(
        "recorder killed: {} of {} frames recorded, tail lost {:.0} ms, truncated: {:?}",
        recorded.len(),
        seen.len(),
        seen.iter()
            .filter(|(s, _)| !recorded.contains(s))
            .map(|(_, &at)| (killed - at).as_secs_f64() * 1e3)
            .fold(0.0, f64::max),
        recording.truncated
    );
    assert!(
        lost.is_empty(),
        "frames older than {LOSS_BOUND:?} at the kill were lost: {lost:?}"
    );
    sim.stop().await;
    bus.close().await;
    hub.close().await;
    let _ = std::fs::remove_dir_all(&dir);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_dataset_writer_killed_mid_flight_leaves_a_dataset_missing_at_most_the_last_second() {
    let drone = unique_drone("collect-kill");
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let dir = std::env::temp_dir().join(format!("skyhook-collect-kill-{}", drone.as_str()));
    std::fs::create_dir_all(&dir).unwrap();
    let mut collect = tokio::process::Command::new(bin_path("skyhook"))
        .args([
            "collect",
            "--cable",
            "0.24",
            "--minutes",
            "30",
            "--seed",
            "3",
        ])
        .args(["--out", dir.to_str().unwrap(), "--drone", drone.as_str()])
        .args(["--hub", &endpoint])
        .current_dir(workspace_root())
        .env("RUST_LOG", "warn")
        .stdin(std::process::Stdio::null())
        .kill_on_drop(true)
        .spawn()
        .unwrap();
    let pid = collect.id().unwrap();

    // Join its hub and watch the transitions it is writing.
    let client = skyhook_bus::BusArgs::connecting_to(drone.clone(), &endpoint, ClockMode::Sim);
    let mut bus = None;
    for _ in 0..50 {
        tokio::time::sleep(Duration::from_millis(200)).await;
        if let Ok(b) =
            skyhook_bus::Bus::open(&client, "test", skyhook_bus::ClockRole::Follower).await
        {
            bus = Some(b);
            break;
        }
    }
    let bus = bus.expect("joined the collect hub");
    let mut transitions = bus
        .subscriber(TRANSITION, Delivery::Fifo { capacity: 65536 })
        .await
        .unwrap();
    let mut seen: BTreeMap<u64, Instant> = BTreeMap::new();
    let until = Instant::now() + Duration::from_secs(6);
    while Instant::now() < until {
        if let Some(t) = transitions.recv_timeout(Duration::from_millis(200)).await {
            seen.insert(t.message.tick, Instant::now());
        }
    }
    let nodes = children_of(pid);
    let killed = Instant::now();
    sigkill(pid);
    let _ = collect.wait().await;
    for child in nodes {
        let _ = nix::sys::signal::kill(
            nix::unistd::Pid::from_raw(child as i32),
            nix::sys::signal::Signal::SIGKILL,
        );
    }
    assert!(seen.len() > 40, "transitions seen: {}", seen.len());

    let file = std::fs::read_dir(&dir)
        .unwrap()
        .flatten()
        .map(|e| e.path())
        .find(|p| p.extension().is_some_and(|e| e == "npz"))
        .expect("the dataset file exists");
    let recording = skyhook_model::Recording::load(&file).expect("a killed writer's file loads");
    let written: std::collections::BTreeSet<u64> = recording.steps.iter().map(|s| s.tick).collect();
    let lost: Vec<u64> = seen
        .iter()
        .filter(|(tick, &at)| killed - at > LOSS_BOUND && !written.contains(tick))
        .map(|(t, _)| *t)
        .collect();
    println!(
        "dataset writer killed: {} of {} transitions written, tail lost {:.0} ms",
        written.len(),
        seen.len(),
        seen.iter()
            .filter(|(t, _)| !written.contains(t))
            .map(|(_, &at)| (killed - at).as_secs_f64() * 1e3)
            .fold(0.0, f64::max)
    );
    assert!(
        lost.is_empty(),
        "transitions older than {LOSS_BOUND:?} at the kill were lost: {lost:?}"
    );
    bus.close().await;
    let _ = std::fs::remove_dir_all(&dir);
}
