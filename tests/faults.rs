//! Faults on the whole system, on the wall clock, through the launcher (`skyhook up`): each node
//! is SIGKILLed in turn mid-flight. The launcher restarts it; while the planner is dead the
//! drone's last command runs out its time-to-live and the sim hovers; while vision is dead the
//! planner's observations stop and it commands hover; no stale command is ever flown; and
//! tracking resumes once the node is back; killing the launcher itself takes its nodes with it.
//! The measured times are printed (run with
//! `--nocapture`) and quoted in docs/RELIABILITY.md.
//!
//! The bounds asserted are the design's, with slack for a loaded 2-core machine:
//! - restart: the launcher's first back-off, 250 ms, plus process start;
//! - hover after the planner dies: its last command lives for its TTL (500 ms) and the sim
//!   re-reads the gate every frame (33 ms);
//! - hover after vision dies: the planner's `silence_after` (300 ms) after the last
//!   observation arrived, which came at most a frame (33 ms) before the kill; the planner
//!   hovers at once then, between ticks.

use std::process::Stdio;
use std::time::{Duration, Instant};

use skyhook_bus::command_line::NodeArgs;
use skyhook_bus::{ClockMode, Delivery};
use skyhook_integration_tests::*;
use skyhook_msgs::keys::{CMD_VEL, STATE};
use skyhook_planner::command_line::{ControllerKind, PlannerArgs};
use skyhook_planner::reference::PathShape;
use tokio::io::{AsyncBufReadExt, BufReader};
use tokio::process::Command;
use tokio::sync::mpsc;

const NODES: [&str; 4] = ["sim", "vision", "adapter", "planner"];
const SLACK: Duration = Duration::from_millis(250);

/// Launcher output lines with the instant each was read.
struct Output {
    lines: mpsc::UnboundedReceiver<(Instant, String)>,
    all: Vec<(Instant, String)>,
}

impl Output {
    /// Where the output stands now (after what has arrived).
    fn mark(&mut self) -> usize {
        while let Ok(line) = self.lines.try_recv() {
            self.all.push(line);
        }
        self.all.len()
    }

    /// The first line after `mark` containing every needle, and when it came.
    async fn find(
        &mut self,
        mark: usize,
        needles: &[&str],
        timeout: Duration,
    ) -> (Instant, String) {
        let matches = |line: &str| needles.iter().all(|n| line.contains(n));
        if let Some(found) = self.all[mark..].iter().find(|(_, l)| matches(l)) {
            return found.clone();
        }
        let deadline = tokio::time::Instant::now() + timeout;
        loop {
            match tokio::time::timeout_at(deadline, self.lines.recv()).await {
                Ok(Some((at, line))) => {
                    self.all.push((at, line.clone()));
                    if matches(&line) {
                        return (at, line);
                    }
                }
                Ok(None) => panic!("launcher output ended before {needles:?}"),
                Err(_) => panic!("no line with {needles:?} within {timeout:?}"),
            }
        }
    }
}

fn pid_in(line: &str) -> i32 {
    let start = line.find("(pid ").expect("pid in line") + 5;
    line[start..].split(')').next().unwrap().parse().unwrap()
}

/// Waits for tracking: a valid state newer than `since`, then a moving command. Returns when.
async fn tracking(
    states: &mut skyhook_bus::TypedSubscriber<skyhook_msgs::PayloadObservation>,
    commands: &mut skyhook_bus::TypedSubscriber<skyhook_msgs::VelocityCommand>,
    since: Instant,
) -> Instant {
    let deadline = tokio::time::Instant::now() + Duration::from_secs(20);
    let mut seen_state = false;
    let mut seen_command = false;
    while !(seen_state && seen_command) {
        tokio::select! {
            Some(s) = states.recv() => {
                seen_state |= s.message.valid && Instant::now() > since;
            }
            Some(c) = commands.recv() => {
                let v = c.message.velocity;
                seen_command |= seen_state && (v.x_mps, v.y_mps, v.z_mps) != (0.0, 0.0, 0.0);
            }
            _ = tokio::time::sleep_until(deadline) => panic!("tracking did not resume within 20 s"),
        }
    }
    Instant::now()
}

/// How the drone was kept safe while a node was gone, and after how long.
#[derive(Debug, Clone, Copy)]
enum Safe {
    /// The sim hovered (its command ran out, or the planner commanded hover).
    Hovered(Duration),
    /// The restarted planner's fresh commands took over before the old one ran out.
    TakenOver(Duration),
}

impl Safe {
    fn after(self) -> Duration {
        match self {
            Safe::Hovered(d) | Safe::TakenOver(d) => d,
        }
    }
}

/// What one fault measured.
#[derive(Debug)]
struct Figures {
    node: &'static str,
    restart: Duration,
    alive: Duration,
    hover: Option<Safe>,
    resumed: Duration,
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
#[allow(
    clippy::too_many_lines,
    reason = "one scenario (each node killed in turn) read top to bottom"
)]
async fn every_node_killed_mid_flight_is_restarted_and_the_drone_hovers_until_it_is_back() {
    let drone = unique_drone("faults");
    let hub_endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let dir = std::env::temp_dir().join(format!("skyhook-faults-{}", drone.as_str()));
    std::fs::create_dir_all(&dir).unwrap();
    let deployment = dir.join("deployment.toml");
    let mut text = format!("drone = \"{drone}\"\nclock = \"wall\"\nhub = \"{hub_endpoint}\"\n");
    for node in NODES {
        text.push_str(&format!(
            "[[nodes]]\nname = \"{node}\"\nprogram = \"{}\"\n",
            bin_path(&format!("skyhook-{node}")).display()
        ));
        if node == "planner" {
            let pid_on_the_circle = PlannerArgs {
                controller: ControllerKind::Pid,
                path: PathShape::Circle,
                ..PlannerArgs::default()
            };
            text.push_str(&format!("args = {:?}\n", pid_on_the_circle.to_args()));
        }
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
    let (tx, rx) = mpsc::unbounded_channel();
    let mut reader = BufReader::new(launcher.stdout.take().unwrap()).lines();
    tokio::spawn(async move {
        while let Ok(Some(line)) = reader.next_line().await {
            if tx.send((Instant::now(), line)).is_err() {
                break;
            }
        }
    });
    let mut out = Output {
        lines: rx,
        all: Vec::new(),
    };
    let mut pids = std::collections::BTreeMap::new();
    while pids.len() < NODES.len() {
        let (_, line) = out
            .find(
                out.all.len(),
                &["[launcher] started"],
                Duration::from_secs(20),
            )
            .await;
        let node = NODES
            .iter()
            .find(|n| line.contains(&format!("started {n} ")))
            .expect("a node of the deployment");
        pids.insert(*node, pid_in(&line));
    }

    let client = skyhook_bus::BusArgs::connecting_to(drone.clone(), &hub_endpoint, ClockMode::Wall);
    let bus = skyhook_bus::Bus::open(&client, "test", skyhook_bus::ClockRole::Follower)
        .await
        .unwrap();
    for node in NODES {
        wait_alive(&bus, &drone, node, Duration::from_secs(20)).await;
    }
    let mut states = bus.subscriber(STATE, Delivery::FIFO).await.unwrap();
    let mut commands = bus.subscriber(CMD_VEL, Delivery::FIFO).await.unwrap();

    tracking(&mut states, &mut commands, Instant::now()).await;

    let mut figures = Vec::new();
    for node in ["planner", "vision", "adapter", "sim"] {
        // Let the flight settle, and forget what came before.
        tokio::time::sleep(Duration::from_secs(2)).await;
        let mark = out.mark();
        while states.try_recv().is_some() {}
        // The newest tick the running planner has commanded: a restarted one counts from 0.
        let mut newest_tick = 0;
        while let Some(c) = commands.try_recv() {
            newest_tick = newest_tick.max(c.message.tick);
        }
        let killed = Instant::now();
        nix::sys::signal::kill(
            nix::unistd::Pid::from_raw(pids[node]),
            nix::sys::signal::Signal::SIGKILL,
        )
        .unwrap();
        let hover = match node {
            "planner" => {
                // Either the last command runs out and the sim hovers, or the restarted planner
                // is back within the TTL and its fresh commands take over (no hover needed).
                let deadline = Instant::now() + Duration::from_secs(5);
                loop {
                    let now = out.mark();
                    if let Some((at, _)) = out.all[mark..now]
                        .iter()
                        .find(|(_, l)| l.contains("[sim") && l.contains("expired"))
                    {
                        break Some(Safe::Hovered(*at - killed));
                    }
                    if let Ok(Some(c)) =
                        tokio::time::timeout(Duration::from_millis(20), commands.recv()).await
                    {
                        if c.message.tick < newest_tick {
                            break Some(Safe::TakenOver(killed.elapsed()));
                        }
                    }
                    assert!(
                        Instant::now() < deadline,
                        "neither hover nor a new planner in 5 s"
                    );
                }
            }
            "vision" => {
                let (at, _) = out
                    .find(
                        mark,
                        &["[planner", "no fresh valid observation: hovering"],
                        Duration::from_secs(5),
                    )
                    .await;
                Some(Safe::Hovered(at - killed))
            }
            _ => None,
        };
        let (at, line) = out
            .find(
                mark,
                &[&format!("started {node} (pid"), "restart 1"],
                Duration::from_secs(10),
            )
            .await;
        let restart = at - killed;
        pids.insert(node, pid_in(&line));
        wait_alive(&bus, &drone, node, Duration::from_secs(10)).await;
        let alive = killed.elapsed();
        let resumed = tracking(&mut states, &mut commands, killed).await - killed;
        figures.push(Figures {
            node,
            restart,
            alive,
            hover,
            resumed,
        });
    }
    out.mark();
    // The sim refuses (and logs) a command past its TTL and one sent before the one in force.
    let refused = |what: &str| {
        out.all
            .iter()
            .filter(|(_, l)| l.contains("velocity command refused") && l.contains(what))
            .count()
    };
    let stale_flown = refused("time-to-live");
    let superseded = refused("older than the one in force");

    println!("node     restarted  alive    safe (hover or new planner)  tracking again");
    for f in &figures {
        println!(
            "{:<8} {:>6.0} ms {:>6.0} ms {:>8} {:>6.0} ms",
            f.node,
            f.restart.as_secs_f64() * 1e3,
            f.alive.as_secs_f64() * 1e3,
            f.hover
                .map(|h| match h {
                    Safe::Hovered(d) => format!("hover {:.0} ms", d.as_secs_f64() * 1e3),
                    Safe::TakenOver(d) => format!("new planner {:.0} ms", d.as_secs_f64() * 1e3),
                })
                .unwrap_or_else(|| "–".into()),
            f.resumed.as_secs_f64() * 1e3
        );
    }
    println!(
        "velocity commands refused: {stale_flown} stale, {superseded} sent before the one in force"
    );

    // Each node dies once, so the launcher waits its first back-off (250 ms,
    // `crates/launch/src/lib.rs`) before it starts the node again.
    let first_backoff = Duration::from_millis(250);
    for f in &figures {
        assert!(
            f.restart <= first_backoff + SLACK,
            "{} restarted after {:?} (bound: the first back-off {first_backoff:?} + {SLACK:?})",
            f.node,
            f.restart
        );
    }
    let ttl = Duration::from_millis(500);
    let frame = Duration::from_millis(34);
    let silence = Duration::from_millis(300);
    assert!(
        figures[0].hover.unwrap().after() <= ttl + frame + SLACK,
        "safe only {:?} after the planner died",
        figures[0].hover
    );
    assert!(
        matches!(figures[1].hover, Some(Safe::Hovered(d)) if d <= silence + frame + SLACK),
        "hover {:?} after vision died",
        figures[1].hover
    );
    // On loopback no command arrives past its TTL, and a restarted planner's commands (ticks
    // from 0 again, but sent later) are never taken for older ones.
    assert_eq!(stale_flown, 0, "a stale command reached the sim");
    assert_eq!(superseded, 0, "a fresh command was refused as older");

    // Last, the launcher itself is SIGKILLed: its nodes must not live on unsupervised.
    nix::sys::signal::kill(
        nix::unistd::Pid::from_raw(launcher.id().unwrap() as i32),
        nix::sys::signal::Signal::SIGKILL,
    )
    .unwrap();
    let _ = launcher.wait().await;
    let launcher_killed = Instant::now();
    let running = |pid: i32| process_stat(pid).is_some_and(|p| p.running());
    // A node notices within one poll of its parent (100 ms, `skyhook_bus::node::parent_gone`)
    // and leaves the bus within the close bound (the hub is gone with the launcher); whatever
    // else its shutdown waits on, it exits by the orphan deadline.
    let exit_bound = Duration::from_millis(100) + skyhook_bus::node::ORPHAN_EXIT_DEADLINE + SLACK;
    let mut exited = std::collections::BTreeMap::new();
    while exited.len() < pids.len() {
        for (node, &pid) in &pids {
            if !exited.contains_key(node) && !running(pid) {
                exited.insert(*node, launcher_killed.elapsed());
            }
        }
        if launcher_killed.elapsed() > exit_bound {
            break;
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    println!(
        "after the launcher's SIGKILL, exited: {}",
        exited
            .iter()
            .map(|(n, d)| format!("{n} {:.0} ms", d.as_secs_f64() * 1e3))
            .collect::<Vec<_>>()
            .join(", ")
    );
    let outlived: Vec<_> = pids
        .iter()
        .filter(|(n, _)| !exited.contains_key(*n))
        .collect();
    assert!(
        outlived.is_empty(),
        "nodes outlived the launcher by more than {exit_bound:?}: {outlived:?}"
    );
    bus.close().await;
    let _ = std::fs::remove_dir_all(&dir);
}
