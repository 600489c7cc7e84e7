//! `skyhook up`: starts every node of a deployment as its own process, prefixes their logs,
//! restarts a node that dies, and shuts all down cleanly on Ctrl-C.
//!
//! The launcher also runs the deployment's Zenoh hub (a router session on the deployment's
//! `hub` endpoint) that every node connects to; nodes find each other through it.

use std::collections::BTreeMap;
use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{bail, Context};
use serde::Deserialize;
use skyhook_adapter::command_line::AdapterArgs;
use skyhook_bus::command_line::NodeArgs;
use skyhook_bus::ClockMode;
use skyhook_msgs::DroneId;
use skyhook_planner::command_line::PlannerArgs;
use skyhook_sim::command_line::SimArgs;
use skyhook_tello_bridge::command_line::BridgeArgs;
use skyhook_vision::command_line::VisionArgs;
use tokio::io::{AsyncBufReadExt, BufReader};
use tokio::process::{Child, Command};

/// A deployment file (`deploy/*.toml`).
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Deployment {
    /// Drone id of every node.
    pub drone: String,
    pub clock: ClockMode,
    /// Endpoint of the hub the launcher runs and every node connects to.
    pub hub: String,
    /// Zenoh config of the hub, relative to the deployment file; default deploy/zenoh/hub.json5.
    #[serde(default)]
    pub hub_config: Option<PathBuf>,
    pub nodes: Vec<NodeSpec>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum Restart {
    /// Restart whenever the node exits.
    #[default]
    Always,
    /// Restart only after a non-zero exit or a signal.
    OnFailure,
    Never,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NodeSpec {
    pub name: String,
    /// Executable: a name found beside the `skyhook` binary, or a path.
    pub program: String,
    #[serde(default)]
    pub args: Vec<String>,
    #[serde(default)]
    pub env: BTreeMap<String, String>,
    #[serde(default)]
    pub restart: Restart,
}

impl NodeSpec {
    /// The executable's file name (`skyhook-planner` for `target/debug/skyhook-planner` as
    /// for `skyhook-planner`): which node the program is.
    pub fn program_name(&self) -> &str {
        Path::new(&self.program)
            .file_name()
            .and_then(|name| name.to_str())
            .unwrap_or_default()
    }
}

impl Deployment {
    pub fn load(path: &Path) -> anyhow::Result<Self> {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("reading deployment {}", path.display()))?;
        let deployment: Deployment =
            toml::from_str(&text).with_context(|| format!("deployment {}", path.display()))?;
        DroneId::new(deployment.drone.clone())
            .with_context(|| format!("deployment {}: field `drone`", path.display()))?;
        if deployment.nodes.is_empty() {
            bail!("deployment {}: no [[nodes]]", path.display());
        }
        let mut names: Vec<&str> = deployment.nodes.iter().map(|n| n.name.as_str()).collect();
        names.sort_unstable();
        if let Some(w) = names.windows(2).find(|w| w[0] == w[1]) {
            bail!(
                "deployment {}: node name `{}` appears twice",
                path.display(),
                w[0]
            );
        }
        for node in &deployment.nodes {
            check_node_arguments(node).with_context(|| {
                format!(
                    "deployment {}: node `{}` ({})",
                    path.display(),
                    node.name,
                    node.program
                )
            })?;
        }
        Ok(deployment)
    }
}

/// Reads a Skyhook node's arguments with that node's own options, as the node will, so that a
/// misspelt or renamed option stops the deployment before any process starts instead of one
/// node while the others fly. Other programs' arguments are theirs to check. The bus options
/// are the deployment's (drone, hub, clock), set through the environment, not arguments.
pub fn check_node_arguments(node: &NodeSpec) -> anyhow::Result<()> {
    fn read<A: NodeArgs>(args: &[String]) -> anyhow::Result<()> {
        A::from_args(args)
            .map(drop)
            .map_err(|e| anyhow::anyhow!("{}", e.render().to_string().trim_end()))
    }
    match node.program_name() {
        SimArgs::PROGRAM => read::<SimArgs>(&node.args),
        VisionArgs::PROGRAM => read::<VisionArgs>(&node.args),
        AdapterArgs::PROGRAM => read::<AdapterArgs>(&node.args),
        PlannerArgs::PROGRAM => read::<PlannerArgs>(&node.args),
        BridgeArgs::PROGRAM => read::<BridgeArgs>(&node.args),
        _ => Ok(()),
    }
}

/// Where node programs are looked up: beside the running `skyhook` binary.
fn resolve_program(program: &str) -> anyhow::Result<PathBuf> {
    let candidate = PathBuf::from(program);
    if candidate.components().count() > 1 {
        anyhow::ensure!(
            candidate.exists(),
            "node program {} does not exist",
            candidate.display()
        );
        return Ok(candidate);
    }
    let dir = std::env::current_exe()
        .context("locating the skyhook binary")?
        .parent()
        .map(Path::to_path_buf)
        .context("the skyhook binary has no directory")?;
    let beside = dir.join(program);
    anyhow::ensure!(
        beside.exists(),
        "node program `{program}` not found beside {} (build it: cargo build --workspace --bins)",
        dir.display()
    );
    Ok(beside)
}

const COLOURS: [&str; 6] = [
    "\x1b[36m", "\x1b[33m", "\x1b[35m", "\x1b[32m", "\x1b[34m", "\x1b[31m",
];
const RESET: &str = "\x1b[0m";
/// Longest wait between restarts of a crashing node.
const MAX_BACKOFF: Duration = Duration::from_secs(5);
const FIRST_BACKOFF: Duration = Duration::from_millis(250);
/// A node that ran this long before dying is restarted without back-off.
const HEALTHY_RUN: Duration = Duration::from_secs(10);
/// How long nodes get to exit after SIGTERM before SIGKILL.
const STOP_GRACE: Duration = Duration::from_secs(5);

fn say(line: &str) {
    print_line(&format!("[launcher] {line}"));
}

/// Writes one line to stdout; a closed stdout (`just up | head`) must not stop the launcher.
fn print_line(line: &str) {
    use std::io::Write;
    let _ = writeln!(std::io::stdout().lock(), "{line}");
}

/// Where the launcher's own lines and the nodes' output go.
#[derive(Clone)]
pub enum LogSink {
    Stdout,
    /// Appended to a file (experiments run many deployments; their logs are kept per flight).
    File(Arc<std::sync::Mutex<std::fs::File>>),
}

impl LogSink {
    pub fn file(path: &Path) -> anyhow::Result<Self> {
        let file = std::fs::File::create(path)
            .with_context(|| format!("creating the log {}", path.display()))?;
        Ok(Self::File(Arc::new(std::sync::Mutex::new(file))))
    }

    fn line(&self, line: &str) {
        match self {
            LogSink::Stdout => print_line(line),
            LogSink::File(file) => {
                use std::io::Write;
                let mut file = file.lock().unwrap_or_else(|p| p.into_inner());
                let _ = writeln!(file, "{line}");
            }
        }
    }

    fn say(&self, line: &str) {
        self.line(&format!("[launcher] {line}"));
    }

    fn is_terminal(&self) -> bool {
        matches!(self, LogSink::Stdout) && std::io::stdout().is_terminal()
    }
}

struct Supervised {
    spec: NodeSpec,
    program: PathBuf,
    prefix: String,
}

/// Runs the deployment until Ctrl-C/SIGTERM (or `stop_after`).
pub async fn up(deployment_path: &Path, stop_after: Option<Duration>) -> anyhow::Result<()> {
    let deployment = Deployment::load(deployment_path)?;
    let hub_config = match &deployment.hub_config {
        Some(p) => deployment_path.parent().unwrap_or(Path::new(".")).join(p),
        None => PathBuf::new(),
    };
    let stop = async move {
        match stop_after {
            Some(d) => {
                tokio::select! {
                    _ = skyhook_bus::shutdown_signal() => {}
                    _ = tokio::time::sleep(d) => say(&format!("stopping after {d:?}")),
                }
            }
            None => skyhook_bus::shutdown_signal().await,
        }
    };
    run(deployment, &hub_config, stop).await
}

/// Runs `deployment` (its hub configured by `hub_config`, empty for the built-in one) until
/// `stop` completes, then stops every node.
pub async fn run(
    deployment: Deployment,
    hub_config: &Path,
    stop: impl std::future::Future<Output = ()>,
) -> anyhow::Result<()> {
    let hub = open_hub(&deployment.hub, hub_config).await?;
    run_with_hub(deployment, hub, stop).await
}

/// Like [`run`], with the hub already open (so a caller can join it before any node starts).
pub async fn run_with_hub(
    deployment: Deployment,
    hub: zenoh::Session,
    stop: impl std::future::Future<Output = ()>,
) -> anyhow::Result<()> {
    run_logged(deployment, hub, stop, LogSink::Stdout).await
}

/// Like [`run_with_hub`], with the launcher's lines and the nodes' output going to `log`.
pub async fn run_logged(
    deployment: Deployment,
    hub: zenoh::Session,
    stop: impl std::future::Future<Output = ()>,
    log: LogSink,
) -> anyhow::Result<()> {
    let colour = log.is_terminal();
    let mut nodes = Vec::new();
    for (i, spec) in deployment.nodes.iter().enumerate() {
        let program = resolve_program(&spec.program)?;
        let prefix = if colour {
            format!("{}[{}]{RESET}", COLOURS[i % COLOURS.len()], spec.name)
        } else {
            format!("[{}]", spec.name)
        };
        nodes.push(Supervised {
            spec: spec.clone(),
            program,
            prefix,
        });
    }

    log.say(&format!(
        "hub listening on {} for drone `{}` ({:?} clock); {} nodes",
        deployment.hub,
        deployment.drone,
        deployment.clock,
        nodes.len()
    ));

    let stopping = Arc::new(AtomicBool::new(false));
    let (children_tx, mut children_rx) = tokio::sync::mpsc::unbounded_channel::<(String, u32)>();
    let mut tasks = Vec::new();
    for node in nodes {
        let stopping = stopping.clone();
        let deployment = deployment.clone();
        let children_tx = children_tx.clone();
        let log = log.clone();
        tasks.push(tokio::spawn(async move {
            supervise(node, deployment, stopping, children_tx, log).await
        }));
    }
    drop(children_tx);

    // Track live children so shutdown can signal them.
    let live: Arc<std::sync::Mutex<BTreeMap<String, u32>>> = Default::default();
    let live_writer = live.clone();
    tokio::spawn(async move {
        while let Some((name, pid)) = children_rx.recv().await {
            let mut map = live_writer.lock().unwrap_or_else(|p| p.into_inner());
            if pid == 0 {
                map.remove(&name);
            } else {
                map.insert(name, pid);
            }
        }
    });

    stop.await;
    log.say("shutting down");
    stopping.store(true, Ordering::SeqCst);
    let pids: Vec<(String, u32)> = live
        .lock()
        .unwrap_or_else(|p| p.into_inner())
        .iter()
        .map(|(n, p)| (n.clone(), *p))
        .collect();
    for (name, pid) in &pids {
        signal(*pid, nix::sys::signal::Signal::SIGTERM, name);
    }
    let deadline = Instant::now() + STOP_GRACE;
    for task in tasks {
        let left = deadline.saturating_duration_since(Instant::now());
        if tokio::time::timeout(left, task).await.is_err() {
            break;
        }
    }
    for (name, pid) in live.lock().unwrap_or_else(|p| p.into_inner()).iter() {
        // The map may not have heard yet of a node that has just exited.
        let gone = nix::sys::signal::kill(nix::unistd::Pid::from_raw(*pid as i32), None).is_err();
        if gone {
            continue;
        }
        log.say(&format!(
            "{name} did not stop within {STOP_GRACE:?}: killing it"
        ));
        signal(*pid, nix::sys::signal::Signal::SIGKILL, name);
    }
    let _ = hub.close().await;
    log.say("all nodes stopped");
    Ok(())
}

fn signal(pid: u32, sig: nix::sys::signal::Signal, name: &str) {
    let pid = nix::unistd::Pid::from_raw(pid as i32);
    if let Err(e) = nix::sys::signal::kill(pid, sig) {
        tracing::debug!("signalling {name}: {e}");
    }
}

/// A hub endpoint on a loopback TCP port free at the time of asking, for a deployment of its
/// own (an experiment's flight, a benchmark) beside any other on this machine.
pub fn free_loopback_endpoint() -> anyhow::Result<String> {
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|listener| listener.local_addr())
        .context("no free loopback port for a hub")?
        .port();
    Ok(format!("tcp/127.0.0.1:{port}"))
}

/// Opens a deployment's hub: a Zenoh router listening on `endpoint`.
pub async fn open_hub(endpoint: &str, config_path: &Path) -> anyhow::Result<zenoh::Session> {
    let mut config = if config_path.as_os_str().is_empty() {
        zenoh::Config::from_json5(include_str!("../../../deploy/zenoh/hub.json5"))
            .map_err(|e| anyhow::anyhow!("built-in hub config: {e}"))?
    } else {
        skyhook_bus::read_zenoh_config(config_path).context("the hub's config")?
    };
    config
        .insert_json5("listen/endpoints", &serde_json::to_string(&[endpoint])?)
        .map_err(|e| anyhow::anyhow!("hub endpoint {endpoint}: {e}"))?;
    zenoh::open(config).await.map_err(|e| {
        anyhow::anyhow!("cannot open the hub on {endpoint} (is another deployment running?): {e}")
    })
}

async fn supervise(
    node: Supervised,
    deployment: Deployment,
    stopping: Arc<AtomicBool>,
    children: tokio::sync::mpsc::UnboundedSender<(String, u32)>,
    log: LogSink,
) {
    let mut backoff = FIRST_BACKOFF;
    let mut starts = 0u32;
    while !stopping.load(Ordering::SeqCst) {
        let started = Instant::now();
        let mut child = match spawn(&node, &deployment) {
            Ok(c) => c,
            Err(e) => {
                log.say(&format!("cannot start {}: {e:#}", node.spec.name));
                tokio::time::sleep(backoff).await;
                backoff = (backoff * 2).min(MAX_BACKOFF);
                continue;
            }
        };
        starts += 1;
        let pid = child.id().unwrap_or(0);
        let _ = children.send((node.spec.name.clone(), pid));
        log.say(&format!(
            "started {} (pid {pid}){}",
            node.spec.name,
            if starts > 1 {
                format!(", restart {}", starts - 1)
            } else {
                String::new()
            }
        ));
        forward_output(&mut child, &node.prefix, &log);
        let status = child.wait().await;
        let _ = children.send((node.spec.name.clone(), 0));
        let ran = started.elapsed();
        let failed = !matches!(&status, Ok(s) if s.success());
        let how = match &status {
            Ok(s) => describe_exit(s),
            Err(e) => format!("could not be waited on: {e}"),
        };
        if stopping.load(Ordering::SeqCst) {
            log.say(&format!("{} stopped ({how})", node.spec.name));
            break;
        }
        let restart = match node.spec.restart {
            Restart::Always => true,
            Restart::OnFailure => failed,
            Restart::Never => false,
        };
        if !restart {
            log.say(&format!(
                "{} exited ({how}); not restarting",
                node.spec.name
            ));
            break;
        }
        if ran >= HEALTHY_RUN {
            backoff = FIRST_BACKOFF;
        }
        log.say(&format!(
            "{} exited ({how}) after {:.1} s; restarting in {backoff:?}",
            node.spec.name,
            ran.as_secs_f64()
        ));
        tokio::time::sleep(backoff).await;
        backoff = (backoff * 2).min(MAX_BACKOFF);
    }
}

fn describe_exit(status: &std::process::ExitStatus) -> String {
    use std::os::unix::process::ExitStatusExt;
    match (status.code(), status.signal()) {
        (Some(code), _) => format!("exit code {code}"),
        (None, Some(sig)) => format!("killed by signal {sig}"),
        _ => "unknown status".to_owned(),
    }
}

fn spawn(node: &Supervised, deployment: &Deployment) -> anyhow::Result<Child> {
    let mut command = Command::new(&node.program);
    command
        .args(&node.spec.args)
        .env("SKYHOOK_DRONE", &deployment.drone)
        .env("SKYHOOK_CONNECT", &deployment.hub)
        .env(
            "SKYHOOK_CLOCK",
            match deployment.clock {
                ClockMode::Wall => "wall",
                ClockMode::Sim => "sim",
            },
        )
        .envs(&node.spec.env)
        .stdin(std::process::Stdio::null())
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .kill_on_drop(true);
    // Nodes stop when the launcher is gone, even after a SIGKILL: none flies on unsupervised
    // (the last command then runs out its TTL: hover). The node watches its parent
    // (`shutdown_signal`); PR_SET_PDEATHSIG would fire when the spawning *thread* exits, which
    // a tokio runtime does at will.
    command.env(
        skyhook_bus::node::EXIT_WITH_PARENT_ENV,
        std::process::id().to_string(),
    );
    command
        .spawn()
        .with_context(|| format!("spawning {}", node.program.display()))
}

fn forward_output(child: &mut Child, prefix: &str, log: &LogSink) {
    if let Some(out) = child.stdout.take() {
        let (prefix, log) = (prefix.to_owned(), log.clone());
        tokio::spawn(async move {
            let mut lines = BufReader::new(out).lines();
            while let Ok(Some(line)) = lines.next_line().await {
                log.line(&format!("{prefix} {line}"));
            }
        });
    }
    if let Some(err) = child.stderr.take() {
        let (prefix, log) = (prefix.to_owned(), log.clone());
        tokio::spawn(async move {
            let mut lines = BufReader::new(err).lines();
            while let Ok(Some(line)) = lines.next_line().await {
                log.line(&format!("{prefix} {line}"));
            }
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// This package's directory, as cargo gives it when running the test (read at run time: a
    /// test binary reused from a clone at another path would otherwise look in that clone).
    fn manifest_dir() -> std::path::PathBuf {
        std::env::var_os("CARGO_MANIFEST_DIR")
            .map(std::path::PathBuf::from)
            .unwrap_or_else(|| env!("CARGO_MANIFEST_DIR").into())
    }

    /// Every deployment in `deploy/` loads, names only nodes that exist, and the Zenoh configs
    /// and mission or scenario files it points at are there; one that flies a mission detects
    /// its phases.
    #[test]
    fn every_deployment_in_deploy_loads() {
        let deploy = manifest_dir().join("../../deploy");
        let mut checked = 0;
        for entry in std::fs::read_dir(&deploy).unwrap() {
            let path = entry.unwrap().path();
            let text = std::fs::read_to_string(&path).unwrap_or_default();
            if path.extension().is_none_or(|e| e != "toml") || !text.contains("[[nodes]]") {
                continue;
            }
            let d = Deployment::load(&path).unwrap_or_else(|e| panic!("{e:#}"));
            if let Some(hub) = &d.hub_config {
                assert!(
                    deploy.join(hub).is_file(),
                    "{}: {}",
                    path.display(),
                    hub.display()
                );
            }
            for node in &d.nodes {
                assert!(
                    node.program.starts_with("skyhook-"),
                    "{}: {}",
                    path.display(),
                    node.program
                );
                let files = node
                    .args
                    .iter()
                    .chain(node.env.values())
                    .filter(|a| a.starts_with("deploy/"));
                for file in files {
                    let on_disk = deploy.join("..").join(file);
                    assert!(on_disk.exists(), "{}: {file} is missing", path.display());
                }
            }
            // A mission's legs end on phase events: something must detect them.
            let flies_mission = d.nodes.iter().any(|n| {
                n.program == PlannerArgs::PROGRAM
                    && PlannerArgs::from_args(&n.args).is_ok_and(|p| p.mission.is_some())
            });
            if flies_mission {
                assert!(
                    d.nodes.iter().any(|n| n.program == VisionArgs::PROGRAM
                        && VisionArgs::from_args(&n.args).is_ok_and(|v| v.cargo.is_some())),
                    "{}: flies a mission, but no vision node detects its phases (--cargo)",
                    path.display()
                );
            }
            checked += 1;
        }
        assert!(checked >= 5, "only {checked} deployments found");
    }

    /// A misspelt option stops the deployment at load, naming the file, the node and the
    /// option; another program's arguments are its own.
    #[test]
    fn a_node_option_its_node_does_not_have_stops_the_deployment_at_load() {
        let dir = std::env::temp_dir().join(format!("skyhook-launch-args-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let file = dir.join("typo.toml");
        let deployment = |planner_args: &str| {
            format!(
                "drone = \"sim0\"\nclock = \"wall\"\nhub = \"tcp/127.0.0.1:7447\"\n\
                 [[nodes]]\nname = \"planner\"\nprogram = \"skyhook-planner\"\nargs = [{planner_args}]\n\
                 [[nodes]]\nname = \"view\"\nprogram = \"skyhook\"\nargs = [\"view\", \"--port\", \"8765\"]\n"
            )
        };
        std::fs::write(
            &file,
            deployment("\"--controller\", \"pid\", \"--paht\", \"circle\""),
        )
        .unwrap();
        let error = format!("{:#}", Deployment::load(&file).unwrap_err());
        assert!(error.contains("typo.toml"), "{error}");
        assert!(
            error.contains("node `planner` (skyhook-planner)"),
            "{error}"
        );
        assert!(error.contains("--paht"), "{error}");
        std::fs::write(
            &file,
            deployment("\"--controller\", \"pid\", \"--path\", \"circle\""),
        )
        .unwrap();
        Deployment::load(&file).unwrap();
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
