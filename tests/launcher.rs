//! `skyhook up`: all nodes start as processes, a killed node is restarted, Ctrl-C stops all.

use std::process::Stdio;
use std::time::Duration;

use skyhook_bus::ClockMode;
use skyhook_integration_tests::*;
use tokio::io::{AsyncBufReadExt, BufReader};
use tokio::process::Command;

/// Reads launcher output until a line contains `needle`; returns that line.
async fn wait_for_line(
    lines: &mut tokio::io::Lines<BufReader<tokio::process::ChildStdout>>,
    needle: &str,
    timeout: Duration,
) -> String {
    let deadline = tokio::time::Instant::now() + timeout;
    loop {
        match tokio::time::timeout_at(deadline, lines.next_line()).await {
            Ok(Ok(Some(line))) if line.contains(needle) => return line,
            Ok(Ok(Some(_))) => continue,
            Ok(Ok(None)) => panic!("launcher output ended before `{needle}`"),
            Ok(Err(e)) => panic!("reading launcher output: {e}"),
            Err(_) => panic!("no `{needle}` within {timeout:?}"),
        }
    }
}

fn pid_in(line: &str) -> i32 {
    let start = line.find("(pid ").expect("pid in line") + 5;
    line[start..].split(')').next().unwrap().parse().unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn launcher_starts_every_node_restarts_a_killed_one_and_stops_all_on_ctrl_c() {
    let drone = unique_drone("launch");
    let hub_endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let dir = std::env::temp_dir().join(format!("skyhook-launcher-{}", drone.as_str()));
    std::fs::create_dir_all(&dir).unwrap();
    let deployment = dir.join("deployment.toml");
    let mut text = format!("drone = \"{drone}\"\nclock = \"wall\"\nhub = \"{hub_endpoint}\"\n");
    for node in ["sim", "vision", "adapter", "planner"] {
        text.push_str(&format!(
            "[[nodes]]\nname = \"{node}\"\nprogram = \"{}\"\n",
            bin_path(&format!("skyhook-{node}")).display()
        ));
    }
    std::fs::write(&deployment, text).unwrap();

    let mut launcher = Command::new(bin_path("skyhook"))
        .arg("up")
        .arg(&deployment)
        .current_dir(workspace_root())
        .env("RUST_LOG", "warn")
        .stdout(Stdio::piped())
        .stdin(Stdio::null())
        .kill_on_drop(true)
        .spawn()
        .unwrap();
    let mut lines = BufReader::new(launcher.stdout.take().unwrap()).lines();
    let mut vision_pid = 0;
    let mut started = Vec::new();
    while started.len() < 4 {
        let line = wait_for_line(&mut lines, "[launcher] started", Duration::from_secs(20)).await;
        if line.contains("started vision") {
            vision_pid = pid_in(&line);
        }
        started.push(line);
    }
    assert!(vision_pid > 0, "vision started: {started:?}");

    // Join the launcher's hub and see every node on the bus.
    let hub_client =
        skyhook_bus::BusArgs::connecting_to(drone.clone(), &hub_endpoint, ClockMode::Wall);
    let bus = skyhook_bus::Bus::open(&hub_client, "test", skyhook_bus::ClockRole::Owner)
        .await
        .unwrap();
    for node in ["sim", "vision", "adapter", "planner"] {
        wait_alive(&bus, &drone, node, Duration::from_secs(10)).await;
    }

    // SIGKILL vision: the launcher starts it again.
    nix::sys::signal::kill(
        nix::unistd::Pid::from_raw(vision_pid),
        nix::sys::signal::Signal::SIGKILL,
    )
    .unwrap();
    let restarted = wait_for_line(&mut lines, "started vision", Duration::from_secs(10)).await;
    assert!(restarted.contains("restart 1"), "{restarted}");
    assert_ne!(pid_in(&restarted), vision_pid);
    wait_alive(&bus, &drone, "vision", Duration::from_secs(10)).await;

    // Ctrl-C: every node stops, the launcher exits cleanly.
    nix::sys::signal::kill(
        nix::unistd::Pid::from_raw(launcher.id().unwrap() as i32),
        nix::sys::signal::Signal::SIGINT,
    )
    .unwrap();
    wait_for_line(&mut lines, "all nodes stopped", Duration::from_secs(15)).await;
    let status = tokio::time::timeout(Duration::from_secs(10), launcher.wait())
        .await
        .unwrap()
        .unwrap();
    assert!(status.success(), "launcher exit: {status}");
    bus.close().await;
    let _ = std::fs::remove_dir_all(&dir);
}
