//! Helpers for tests that start real Skyhook processes on a loopback Zenoh bus.
//!
//! Each test gets its own hub (a Zenoh router on a free port) and its own drone id, so tests
//! running in parallel never hear each other.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::process::Stdio;
use std::sync::atomic::{AtomicU32, Ordering};
use std::time::Duration;

use skyhook_adapter::command_line::AdapterArgs;
use skyhook_bus::command_line::NodeArgs;
use skyhook_bus::{Bus, BusArgs, ClockMode, ClockRole};
use skyhook_msgs::DroneId;
use skyhook_planner::command_line::{ControllerKind, PlannerArgs};
use skyhook_planner::reference::PathShape;
use skyhook_sim::command_line::SimArgs;
use skyhook_tello_bridge::command_line::BridgeArgs;
use skyhook_vision::command_line::VisionArgs;
use tokio::process::{Child, Command};

pub mod wifi;

/// Where the workspace's binaries are: beside the directory holding this test executable.
pub fn bin_path(name: &str) -> PathBuf {
    let exe = std::env::current_exe().expect("test executable path");
    let dir = exe
        .parent()
        .and_then(|d| d.parent())
        .expect("target directory");
    let path = dir.join(name);
    assert!(
        path.exists(),
        "{} is missing: build the binaries first (`cargo build --workspace --bins`, which `just test` does)",
        path.display()
    );
    path
}

/// This package's directory, as cargo gives it when running the test (read at run time: a
/// test binary reused from a clone at another path would otherwise look in that clone).
fn manifest_dir() -> std::path::PathBuf {
    std::env::var_os("CARGO_MANIFEST_DIR")
        .map(std::path::PathBuf::from)
        .unwrap_or_else(|| env!("CARGO_MANIFEST_DIR").into())
}

pub fn workspace_root() -> PathBuf {
    manifest_dir().join("..")
}

pub fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// A free UDP port on loopback (for SDK command and state ports).
pub fn free_udp_port() -> u16 {
    std::net::UdpSocket::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// A unique drone id per test in this process.
/// An empty directory of this test process under the system's temp dir, named after `name`
/// (whatever an earlier run left there is removed).
pub fn fresh_temp_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("skyhook-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// A subscriber that keeps everything on `topic` for a test to count (a queue deep enough for a
/// whole flight's frames).
pub async fn record<T: skyhook_msgs::Message>(
    bus: &Bus,
    topic: skyhook_msgs::keys::Topic<T>,
) -> skyhook_bus::TypedSubscriber<T> {
    bus.subscriber(topic, skyhook_bus::Delivery::Fifo { capacity: 16384 })
        .await
        .unwrap_or_else(|e| panic!("subscribing to {}: {e}", topic.suffix))
}

pub fn unique_drone(prefix: &str) -> DroneId {
    static COUNTER: AtomicU32 = AtomicU32::new(0);
    let n = COUNTER.fetch_add(1, Ordering::Relaxed);
    DroneId::new(format!("{prefix}-{}-{n}", std::process::id())).unwrap()
}

/// A Zenoh router on a free loopback port: the test's hub.
pub struct Hub {
    pub endpoint: String,
    session: Option<zenoh::Session>,
}

impl Hub {
    pub async fn start() -> Self {
        let mut config = zenoh::Config::default();
        config.insert_json5("mode", r#""router""#).unwrap();
        config
            .insert_json5("scouting/multicast/enabled", "false")
            .unwrap();
        Self::open(config, "tcp").await
    }

    /// A router on a free loopback port from a Zenoh config file of `deploy/` (its listen
    /// endpoints replaced, on the same protocol: tcp or tls).
    pub async fn start_with_config(relative_path: &str) -> Self {
        let config = skyhook_bus::read_zenoh_config(&workspace_root().join(relative_path))
            .unwrap_or_else(|e| panic!("{relative_path}: {e}"));
        let protocol = match config.get_json("listen/endpoints") {
            Ok(endpoints) if endpoints.contains("\"tls/") => "tls",
            _ => "tcp",
        };
        Self::open(config, protocol).await
    }

    /// Opens `config` as a router listening on a free loopback port.
    async fn open(mut config: zenoh::Config, protocol: &str) -> Self {
        let endpoint = format!("{protocol}/127.0.0.1:{}", free_port());
        config
            .insert_json5(
                "listen/endpoints",
                &serde_json::to_string(&[&endpoint]).unwrap(),
            )
            .unwrap();
        let session = zenoh::open(config).await.expect("hub opens");
        Self {
            endpoint,
            session: Some(session),
        }
    }

    /// A session for the test itself, joined to this hub.
    pub async fn join(&self, drone: &DroneId, clock: ClockMode) -> Bus {
        let args = BusArgs::connecting_to(drone.clone(), &self.endpoint, clock);
        Bus::open(&args, "test", ClockRole::Owner)
            .await
            .expect("test session opens")
    }

    pub async fn close(mut self) {
        if let Some(s) = self.session.take() {
            let _ = s.close().await;
        }
    }
}

/// A node process, killed when dropped.
pub struct NodeProcess {
    pub name: String,
    pub child: Child,
}

impl NodeProcess {
    /// `A`'s node ([`NodeArgs::PROGRAM`]) with `options` ([`NodeArgs::to_args`]): the way to
    /// start a Skyhook node, so that a renamed option is a compile error here.
    pub fn of<A: NodeArgs>(options: &A, hub: &Hub, drone: &DroneId, clock: ClockMode) -> Self {
        Self::spawn(
            A::PROGRAM,
            &options.to_args(),
            &[],
            hub,
            drone,
            clock,
            false,
        )
    }

    /// Like [`NodeProcess::of`], with extra environment variables (fault injection).
    pub fn of_with_env<A: NodeArgs>(
        options: &A,
        env: &[(&str, &str)],
        hub: &Hub,
        drone: &DroneId,
        clock: ClockMode,
    ) -> Self {
        Self::spawn(
            A::PROGRAM,
            &options.to_args(),
            env,
            hub,
            drone,
            clock,
            false,
        )
    }

    /// Like [`NodeProcess::of`], with stderr piped so the test can read the node's log.
    pub fn of_logged<A: NodeArgs>(
        options: &A,
        hub: &Hub,
        drone: &DroneId,
        clock: ClockMode,
    ) -> Self {
        Self::spawn(A::PROGRAM, &options.to_args(), &[], hub, drone, clock, true)
    }

    /// `program` with `args` as they are: for the `skyhook` command line itself (whose parsing
    /// the tests exercise); a node starts with [`NodeProcess::of`].
    pub fn start(
        program: &str,
        args: &[&str],
        hub: &Hub,
        drone: &DroneId,
        clock: ClockMode,
    ) -> Self {
        Self::spawn(program, args, &[], hub, drone, clock, false)
    }

    /// Like [`NodeProcess::start`], with stderr piped so the test can read the program's log.
    pub fn start_logged(
        program: &str,
        args: &[&str],
        hub: &Hub,
        drone: &DroneId,
        clock: ClockMode,
    ) -> Self {
        Self::spawn(program, args, &[], hub, drone, clock, true)
    }

    fn spawn<S: AsRef<std::ffi::OsStr>>(
        program: &str,
        args: &[S],
        env: &[(&str, &str)],
        hub: &Hub,
        drone: &DroneId,
        clock: ClockMode,
        logged: bool,
    ) -> Self {
        let log_filter = if logged {
            "info".to_owned()
        } else {
            std::env::var("RUST_LOG").unwrap_or_else(|_| "warn".into())
        };
        let child = Command::new(bin_path(program))
            .args(args)
            .current_dir(workspace_root())
            .env("SKYHOOK_CONNECT", &hub.endpoint)
            .env("SKYHOOK_DRONE", drone.as_str())
            .env(
                "SKYHOOK_CLOCK",
                match clock {
                    ClockMode::Wall => "wall",
                    ClockMode::Sim => "sim",
                },
            )
            .env("RUST_LOG", log_filter)
            .envs(env.iter().copied())
            .stdin(Stdio::null())
            .stderr(if logged {
                Stdio::piped()
            } else {
                Stdio::inherit()
            })
            .kill_on_drop(true)
            .spawn()
            .unwrap_or_else(|e| panic!("starting {program}: {e}"));
        Self {
            name: program.to_owned(),
            child,
        }
    }

    pub fn pid(&self) -> u32 {
        self.child.id().expect("running")
    }

    /// Waits for the process to exit and returns its status and everything it logged.
    pub async fn finish(mut self, timeout: Duration) -> (std::process::ExitStatus, String) {
        use tokio::io::AsyncReadExt;
        let mut stderr = self
            .child
            .stderr
            .take()
            .expect("started logged (of_logged, start_logged)");
        let mut log = String::new();
        let read = async {
            stderr.read_to_string(&mut log).await.unwrap();
            self.child.wait().await.unwrap()
        };
        let status = tokio::time::timeout(timeout, read)
            .await
            .unwrap_or_else(|_| panic!("{} did not exit within {timeout:?}", self.name));
        (status, log)
    }

    /// Sends SIGINT (Ctrl-C).
    pub fn interrupt(&self) {
        if let Some(pid) = self.child.id() {
            let _ = nix::sys::signal::kill(
                nix::unistd::Pid::from_raw(pid as i32),
                nix::sys::signal::Signal::SIGINT,
            );
        }
    }

    /// Asks the process to stop (SIGTERM) and waits for it.
    pub async fn stop(mut self) -> std::process::ExitStatus {
        if let Some(pid) = self.child.id() {
            let _ = nix::sys::signal::kill(
                nix::unistd::Pid::from_raw(pid as i32),
                nix::sys::signal::Signal::SIGTERM,
            );
        }
        tokio::time::timeout(Duration::from_secs(10), self.child.wait())
            .await
            .unwrap_or_else(|_| panic!("{} did not stop within 10 s of SIGTERM", self.name))
            .unwrap()
    }
}

/// The simulator as a DJI Tello on loopback UDP (its SDK peer, `--tello-peer`), on a drone id
/// of its own so its keys stay apart from the bridged drone's, and the options that point a
/// `skyhook-tello-bridge` at it.
pub struct SimulatedTello {
    pub sim: NodeProcess,
    command_addr: SocketAddr,
    state_bind: SocketAddr,
}

impl SimulatedTello {
    /// Starts it on the wall clock with `scenario` and the other options of `sim`.
    pub fn start(hub: &Hub, sim_drone: &DroneId, scenario: &std::path::Path, sim: SimArgs) -> Self {
        Self::sending_state_to(hub, sim_drone, scenario, free_udp_port(), sim)
    }

    /// As [`SimulatedTello::start`], sending its state string to `state_port` on loopback (a
    /// port the caller may already hold).
    pub fn sending_state_to(
        hub: &Hub,
        sim_drone: &DroneId,
        scenario: &std::path::Path,
        state_port: u16,
        sim: SimArgs,
    ) -> Self {
        Self::on_ports(hub, sim_drone, scenario, free_udp_port(), state_port, sim)
    }

    /// As [`SimulatedTello::start`], listening for commands on `command_port` and sending its
    /// state string to `state_port` on loopback (a relay's, see [`wifi::WifiRelay`]). The SDK
    /// peer's address and state port and the scenario replace `sim`'s.
    pub fn on_ports(
        hub: &Hub,
        sim_drone: &DroneId,
        scenario: &std::path::Path,
        command_port: u16,
        state_port: u16,
        sim: SimArgs,
    ) -> Self {
        let command_addr = SocketAddr::from(([127, 0, 0, 1], command_port));
        let options = SimArgs {
            tello_peer: true,
            tello_command_addr: command_addr,
            tello_state_port: state_port,
            scenario: Some(scenario.to_owned()),
            ..sim
        };
        let sim = NodeProcess::of(&options, hub, sim_drone, ClockMode::Wall);
        Self {
            sim,
            state_bind: SocketAddr::from(([127, 0, 0, 1], state_port)),
            command_addr,
        }
    }

    /// Where the peer listens for SDK commands.
    pub fn command_addr(&self) -> SocketAddr {
        self.command_addr
    }

    /// The bridge's options: this peer, its state port, any free command port.
    pub fn bridge_args(&self) -> BridgeArgs {
        BridgeArgs {
            tello: self.command_addr,
            state_bind: self.state_bind,
            command_bind: SocketAddr::from(([127, 0, 0, 1], 0)),
            ..BridgeArgs::default()
        }
    }
}

/// The model the deployments ship, relative to the repository's root.
pub const SHIPPED_LATENT_MODEL: &str = "deploy/models/latent.skm";

/// Vision, the adapter (seed 3) and the latent planner flying the circle, on the shipped
/// model, in simulation time: a deployment without its drone (start the sim for an episode).
pub fn start_latent_deployment(hub: &Hub, drone: &DroneId) -> [NodeProcess; 3] {
    let model = PathBuf::from(SHIPPED_LATENT_MODEL);
    [
        NodeProcess::of(&VisionArgs::default(), hub, drone, ClockMode::Sim),
        NodeProcess::of(
            &AdapterArgs {
                model: Some(model.clone()),
                seed: 3,
                ..AdapterArgs::default()
            },
            hub,
            drone,
            ClockMode::Sim,
        ),
        NodeProcess::of(
            &PlannerArgs {
                controller: ControllerKind::Latent,
                model: Some(model),
                path: PathShape::Circle,
                ..PlannerArgs::default()
            },
            hub,
            drone,
            ClockMode::Sim,
        ),
    ]
}

/// A simulation-time episode: the sim with `sim`'s options (its `ticks` set, so that the
/// episode ends; `command_timeout_s` fails it when a tick's command is missing that long).
pub fn start_sim_episode(hub: &Hub, drone: &DroneId, sim: SimArgs) -> NodeProcess {
    assert!(sim.ticks.is_some(), "an episode of how many ticks?");
    NodeProcess::of(&sim, hub, drone, ClockMode::Sim)
}

/// Waits until `node`'s liveliness token for `drone` is visible, or panics after `timeout`.
pub async fn wait_alive(bus: &Bus, drone: &DroneId, node: &str, timeout: Duration) {
    let key = drone.alive_key(node);
    let deadline = tokio::time::Instant::now() + timeout;
    loop {
        let replies = bus.session().liveliness().get(key.clone()).await.unwrap();
        let mut found = false;
        while let Ok(reply) = replies.recv_async().await {
            if reply.result().is_ok() {
                found = true;
            }
        }
        if found {
            return;
        }
        assert!(
            tokio::time::Instant::now() < deadline,
            "{node} never joined the bus as {key}"
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

/// Whether `node`'s liveliness token is visible now.
pub async fn is_alive(bus: &Bus, drone: &DroneId, node: &str) -> bool {
    let replies = bus
        .session()
        .liveliness()
        .get(drone.alive_key(node))
        .await
        .unwrap();
    let mut found = false;
    while let Ok(reply) = replies.recv_async().await {
        found |= reply.result().is_ok();
    }
    found
}

/// The mean pixel distance of the payload to the circle's waypoint it was sent to, one tick
/// later, as the planner's follower saw it, and the number of ticks that scored (a tick without
/// an observation does not). NaN when none did.
pub fn circle_tracking_error_px(
    states: &std::collections::BTreeMap<u64, skyhook_msgs::PayloadState>,
) -> (f64, usize) {
    let px = skyhook_planner::mpc::TrackingCost::Pixels {
        width_px: 640.0,
        height_px: 480.0,
    };
    let errors = skyhook_planner::reference::tracking_errors(
        skyhook_planner::reference::PathShape::Circle.waypoints(),
        true,
        states,
        |a, b| px.of(a, b),
    );
    let mean = errors.iter().map(|e| e.1).sum::<f64>() / errors.len() as f64;
    (mean, errors.len())
}

/// Records each transition's two states by tick.
pub fn add_transition(
    states: &mut std::collections::BTreeMap<u64, skyhook_msgs::PayloadState>,
    t: &skyhook_msgs::Transition,
) {
    states.insert(t.tick, t.state);
    states.insert(t.tick + 1, t.next_state);
}

/// A process as Linux's `/proc/<pid>/stat` describes it: the fields the tests look at.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ProcessStat {
    pub pid: i32,
    /// `R`, `S`, `Z` (exited, not yet reaped), …
    pub state: char,
    pub parent: i32,
    pub group: i32,
}

impl ProcessStat {
    /// Whether it still runs: not gone, and not a zombie waiting to be reaped.
    pub fn running(&self) -> bool {
        self.state != 'Z'
    }
}

/// `/proc/<pid>/stat` of one process; `None` when it is gone.
pub fn process_stat(pid: i32) -> Option<ProcessStat> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    // pid (comm) state ppid pgrp ...: comm may hold spaces, so split after the last ')'.
    let mut fields = stat[stat.rfind(')')? + 1..].split_whitespace();
    Some(ProcessStat {
        pid,
        state: fields.next()?.chars().next()?,
        parent: fields.next()?.parse().ok()?,
        group: fields.next()?.parse().ok()?,
    })
}

/// Every process `/proc` lists now.
pub fn processes() -> Vec<ProcessStat> {
    let Ok(entries) = std::fs::read_dir("/proc") else {
        return Vec::new();
    };
    entries
        .flatten()
        .filter_map(|entry| process_stat(entry.file_name().to_str()?.parse().ok()?))
        .collect()
}
