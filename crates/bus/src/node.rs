//! Opening a node's session on the bus.

use std::path::{Path, PathBuf};

use skyhook_msgs::keys::CLOCK;
use skyhook_msgs::{DroneId, Message, Topic};

use crate::clock::{Clock, ClockMode};
use crate::error::BusError;
use crate::typed::{Delivery, Publisher, TypedSubscriber};

/// How long [`Bus::close`] waits for Zenoh's goodbye before it leaves without it. On loopback a
/// close takes milliseconds; Zenoh's own bound (10 s) is met only when the hub is gone.
pub const CLOSE_TIMEOUT: std::time::Duration = std::time::Duration::from_secs(2);

/// How long a node whose launcher is gone may take to shut down before it exits regardless
/// (its files are crash-safe; its last command runs out its TTL: hover).
pub const ORPHAN_EXIT_DEADLINE: std::time::Duration = std::time::Duration::from_secs(3);

/// The session config every node uses unless told otherwise: `deploy/zenoh/peer.json5`,
/// built into the binary so a node runs from any directory.
pub const DEFAULT_PEER_CONFIG: &str = include_str!("../../../deploy/zenoh/peer.json5");

/// Command-line options every node shares (each also readable from the environment, which is
/// how the launcher and the tests configure the nodes they start).
#[derive(clap::Args, Debug, Clone)]
pub struct BusArgs {
    /// Drone this node serves: its keys are `skyhook/<drone>/...`.
    #[arg(long, env = "SKYHOOK_DRONE", default_value = "sim0")]
    pub drone: DroneId,
    /// Zenoh session config (JSON5). Default: deploy/zenoh/peer.json5, built in.
    #[arg(long, env = "SKYHOOK_ZENOH_CONFIG")]
    pub zenoh_config: Option<PathBuf>,
    /// Endpoints to connect to, replacing the config's (e.g. tcp/127.0.0.1:7447).
    #[arg(long = "connect", env = "SKYHOOK_CONNECT", value_delimiter = ',')]
    pub connect: Vec<String>,
    /// Endpoints to listen on, replacing the config's (e.g. tcp/0.0.0.0:0).
    #[arg(long = "listen", env = "SKYHOOK_LISTEN", value_delimiter = ',')]
    pub listen: Vec<String>,
    /// Which time the deployment runs on.
    #[arg(long, env = "SKYHOOK_CLOCK", value_enum, default_value_t = ClockMode::Wall)]
    pub clock: ClockMode,
}

impl BusArgs {
    /// Options for a node joining the hub at `endpoint` (tests, tools).
    pub fn connecting_to(drone: DroneId, endpoint: &str, clock: ClockMode) -> Self {
        Self {
            drone,
            zenoh_config: None,
            connect: vec![endpoint.to_owned()],
            listen: vec![],
            clock,
        }
    }

    /// The Zenoh config these options describe.
    pub fn zenoh_config(&self) -> Result<zenoh::Config, BusError> {
        let (origin, mut config) = match &self.zenoh_config {
            Some(path) => (path.display().to_string(), read_zenoh_config(path)?),
            None => {
                let origin = "(built-in peer.json5)".to_owned();
                let config = zenoh::Config::from_json5(DEFAULT_PEER_CONFIG).map_err(|source| {
                    BusError::Config {
                        origin: origin.clone(),
                        source,
                    }
                })?;
                (origin, config)
            }
        };
        let config_error = |source| BusError::Config {
            origin: origin.clone(),
            source,
        };
        if !self.connect.is_empty() {
            let endpoints = serde_json::to_string(&self.connect).expect("strings serialise");
            config
                .insert_json5("connect/endpoints", &endpoints)
                .map_err(config_error)?;
        }
        if !self.listen.is_empty() {
            let endpoints = serde_json::to_string(&self.listen).expect("strings serialise");
            config
                .insert_json5("listen/endpoints", &endpoints)
                .map_err(config_error)?;
        }
        Ok(config)
    }
}

/// The TLS files a Zenoh config may name (`transport/link/tls/...`).
const TLS_FILE_KEYS: [&str; 5] = [
    "root_ca_certificate",
    "listen_private_key",
    "listen_certificate",
    "connect_private_key",
    "connect_certificate",
];

/// Reads a Zenoh config file (JSON5). The TLS certificates and keys it names are taken
/// relative to the file's own directory, as a deployment's files are laid out, not to
/// wherever the node was started from; each must be readable, or the error names it.
pub fn read_zenoh_config(path: &Path) -> Result<zenoh::Config, BusError> {
    let origin = path.display().to_string();
    let text = std::fs::read_to_string(path).map_err(|source| BusError::ReadConfig {
        path: path.to_owned(),
        source,
    })?;
    let config_error = |source| BusError::Config {
        origin: origin.clone(),
        source,
    };
    let mut config = zenoh::Config::from_json5(&text).map_err(config_error)?;
    let base = path.parent().unwrap_or(Path::new("."));
    for name in TLS_FILE_KEYS {
        let key = format!("transport/link/tls/{name}");
        let Ok(json) = config.get_json(&key) else {
            continue;
        };
        let Ok(Some(file)) = serde_json::from_str::<Option<PathBuf>>(&json) else {
            continue;
        };
        let resolved = base.join(&file);
        if let Err(source) = std::fs::File::open(&resolved) {
            return Err(BusError::ConfigFile {
                origin,
                key,
                path: resolved,
                source,
            });
        }
        let value =
            serde_json::to_string(&resolved.display().to_string()).expect("strings serialise");
        config.insert_json5(&key, &value).map_err(config_error)?;
    }
    Ok(config)
}

/// Whether this node owns the simulation clock or follows it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ClockRole {
    /// The simulator: advances its own clock and publishes it.
    Owner,
    /// Everyone else: in simulation-time mode the clock follows `skyhook/<drone>/clock`.
    Follower,
}

/// One node's presence on the bus.
pub struct Bus {
    session: zenoh::Session,
    drone: DroneId,
    node: String,
    clock: Clock,
    _alive: zenoh::liveliness::LivelinessToken,
    clock_task: Option<tokio::task::JoinHandle<()>>,
}

impl Bus {
    /// Opens the session, declares the node's liveliness token and sets up its clock.
    pub async fn open(args: &BusArgs, node: &str, role: ClockRole) -> Result<Self, BusError> {
        let config = args.zenoh_config()?;
        let session = zenoh::open(config).await.map_err(BusError::Open)?;
        let drone = args.drone.clone();
        let alive_key = drone.alive_key(node);
        let alive = session
            .liveliness()
            .declare_token(alive_key.clone())
            .await
            .map_err(|source| BusError::Declare {
                key: alive_key,
                source,
            })?;
        let clock = Clock::new(args.clock);
        let clock_task = if args.clock == ClockMode::Sim && role == ClockRole::Follower {
            let mut sub = TypedSubscriber::<skyhook_msgs::Clock>::declare(
                &session,
                CLOCK.key(&drone),
                Delivery::Latest,
            )
            .await?;
            let following = clock.clone();
            // The subscriber (and so its Zenoh declaration) lives as long as the task.
            let task = tokio::spawn(async move {
                while let Some(r) = sub.recv().await {
                    following.advance_to_ns(r.message.header.stamp.sim_time_ns);
                }
            });
            Some(task)
        } else {
            None
        };
        tracing::info!(node, drone = %drone, clock = ?args.clock, zid = %session.zid(), "joined the bus");
        Ok(Self {
            session,
            drone,
            node: node.to_owned(),
            clock,
            _alive: alive,
            clock_task,
        })
    }

    pub fn drone(&self) -> &DroneId {
        &self.drone
    }

    pub fn node(&self) -> &str {
        &self.node
    }

    /// The name this node's commands carry (`VelocityCommand::sender`): its node name and its
    /// bus session's id, so that two instances of one node (a restarted planner, a second
    /// teleop) are two senders.
    pub fn sender(&self) -> String {
        let zid = self.session.zid().to_string();
        let short: String = zid.chars().take(8).collect();
        format!("{}/{short}", self.node)
    }

    pub fn clock(&self) -> &Clock {
        &self.clock
    }

    /// The underlying Zenoh session, for generic tools (monitor, recorder).
    pub fn session(&self) -> &zenoh::Session {
        &self.session
    }

    /// A lossless publisher: a congested link makes it wait rather than drop.
    pub async fn publisher<T: Message>(&self, topic: Topic<T>) -> Result<Publisher<T>, BusError> {
        Publisher::declare(
            &self.session,
            topic.key(&self.drone),
            self.clock.clone(),
            true,
        )
        .await
    }

    /// A publisher that drops messages on a congested link (high-rate data in wall-clock mode).
    pub async fn lossy_publisher<T: Message>(
        &self,
        topic: Topic<T>,
    ) -> Result<Publisher<T>, BusError> {
        Publisher::declare(
            &self.session,
            topic.key(&self.drone),
            self.clock.clone(),
            false,
        )
        .await
    }

    pub async fn subscriber<T: Message>(
        &self,
        topic: Topic<T>,
        delivery: Delivery,
    ) -> Result<TypedSubscriber<T>, BusError> {
        TypedSubscriber::declare(&self.session, topic.key(&self.drone), delivery).await
    }

    /// A subscriber to another drone id's key: a device that is on the bus under a name of its
    /// own (the lab's camera, or the simulator standing in for it beside a bridged drone).
    pub async fn subscriber_of<T: Message>(
        &self,
        drone: &DroneId,
        topic: Topic<T>,
        delivery: Delivery,
    ) -> Result<TypedSubscriber<T>, BusError> {
        TypedSubscriber::declare(&self.session, topic.key(drone), delivery).await
    }

    /// Leaves the bus: the liveliness token goes, then the session closes.
    pub async fn close(self) {
        crate::zenoh_noise::teardown_began();
        if let Some(task) = &self.clock_task {
            task.abort();
        }
        drop(self._alive);
        match tokio::time::timeout(CLOSE_TIMEOUT, self.session.close()).await {
            Ok(Ok(())) => {}
            Ok(Err(e)) => tracing::debug!("closing the session: {e}"),
            // The hub is gone (its launcher died with it) and Zenoh waits out its own 10 s:
            // leave without the goodbye rather than fly on unsupervised that long.
            Err(_) => tracing::warn!(
                "closing the session took over {CLOSE_TIMEOUT:?} (is the hub gone?): leaving without it"
            ),
        }
    }
}

/// Resolves on Ctrl-C or SIGTERM, or when the launcher that started this node is gone.
pub async fn shutdown_signal() {
    #[cfg(unix)]
    {
        use tokio::signal::unix::{signal, SignalKind};
        let mut term = match signal(SignalKind::terminate()) {
            Ok(s) => s,
            Err(e) => {
                tracing::warn!("cannot watch SIGTERM: {e}");
                let _ = tokio::signal::ctrl_c().await;
                crate::zenoh_noise::teardown_began();
                return;
            }
        };
        tokio::select! {
            _ = tokio::signal::ctrl_c() => {}
            _ = term.recv() => {}
            _ = parent_gone() => {
                tracing::warn!("the launcher that started this node is gone: stopping");
                // Whatever the node's own shutdown waits on, it is out by the deadline.
                std::thread::spawn(|| {
                    std::thread::sleep(ORPHAN_EXIT_DEADLINE);
                    eprintln!(
                        "the launcher is gone and shutting down took over {ORPHAN_EXIT_DEADLINE:?}: exiting now"
                    );
                    std::process::exit(1);
                });
            }
        }
    }
    #[cfg(not(unix))]
    {
        let _ = tokio::signal::ctrl_c().await;
    }
    crate::zenoh_noise::teardown_began();
}

/// Set by the launcher on the nodes it starts, to the launcher's own process id: a node whose
/// launcher dies (even by SIGKILL) stops, so none flies on unsupervised (its last command then
/// runs out: hover).
pub const EXIT_WITH_PARENT_ENV: &str = "SKYHOOK_EXIT_WITH_PARENT";

/// Resolves once this process's parent is no longer the launcher named in
/// [`EXIT_WITH_PARENT_ENV`] (it died and this process was re-parented); never when the variable
/// is unset. Polled every 100 ms. The launcher's id comes from the environment, not from the
/// parent seen at the first poll, so a launcher that dies while the node is still starting
/// (before anything polls this) is noticed too. A value that is not a process id (older
/// launchers set "1") falls back to the parent at the first poll.
#[cfg(unix)]
async fn parent_gone() {
    let Some(value) = std::env::var_os(EXIT_WITH_PARENT_ENV) else {
        return std::future::pending().await;
    };
    let launcher = value
        .to_str()
        .and_then(|v| v.parse::<u32>().ok())
        .filter(|&pid| pid > 1)
        .unwrap_or_else(std::os::unix::process::parent_id);
    loop {
        if std::os::unix::process::parent_id() != launcher {
            return;
        }
        tokio::time::sleep(std::time::Duration::from_millis(100)).await;
    }
}

/// Logs to stderr, filtered by `RUST_LOG` (default: info for Skyhook, warnings for Zenoh),
/// without Zenoh's known lines that no fault stands behind ([`crate::zenoh_noise`]).
pub fn init_tracing() {
    use tracing_subscriber::layer::SubscriberExt;
    use tracing_subscriber::util::SubscriberInitExt;
    use tracing_subscriber::Layer;
    let filter = tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| {
        tracing_subscriber::EnvFilter::new("info,zenoh=warn,zenoh_transport=warn")
    });
    let layer = tracing_subscriber::fmt::layer()
        .with_writer(std::io::stderr)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .with_target(false)
        .with_filter(filter)
        .with_filter(crate::zenoh_noise::ZenohNoise::default());
    let _ = tracing_subscriber::registry().with(layer).try_init();
}
