//! The bridge's loop: bus commands → SDK, SDK state → bus telemetry, with the safety rules.
//!
//! - Velocity commands pass the [`CommandGate`]: one commander at a time (`TakeControl` and
//!   `ReleaseControl` hand it over); a command past its time-to-live, or none for
//!   `silence_hover_after`, becomes hover (`rc 0 0 0 0`). The current rc goes out every
//!   `rc_period` whatever happens, which also keeps the drone's 15 s auto-land watchdog quiet.
//! - Every rc passes the [`Envelope`] (speed cap, height floor and ceiling on the
//!   time-of-flight height, geofence on the velocity odometry of [`Odometry`]), the same
//!   envelope the simulated drone applies.
//! - `takeoff` and `land` are sent without blocking the loop (their `ok` comes seconds later);
//!   `emergency` goes out at once, three times, whatever else is pending.
//! - No state string for `link_timeout`: the link is reported lost, hover goes out at the rc
//!   rate (a Tello flies its last rc until a new one arrives: the first that gets through
//!   stops it) and `command` is retried every second; when the drone answers again, hover is
//!   sent first.
//! - Battery below `low_battery_pct` while flying: land.
//! - On shutdown, a flying drone is landed before the bridge exits.

use std::net::SocketAddr;
use std::sync::atomic::AtomicBool;
use std::sync::Arc;
use std::time::Duration;

use anyhow::Context;
use skyhook_bus::{
    Bus, Clock, CommandGate, Delivery, DroneFix, Envelope, EnvelopeGuard, Publisher,
};
use skyhook_msgs::keys::{CAMERA_FRAME, CAMERA_LATENCY, CMD_FLIGHT, CMD_VEL, TELEMETRY};
use skyhook_msgs::{FlightAction, LinkState, Telemetry, Velocity3, VelocityCommand};
use tokio::net::UdpSocket;
use tokio::time::Instant;

use crate::sdk::{LinkError, Retry, SdkClient};
use crate::state::{parse_state, TelloState};
use crate::sticks::{rc, Odometry};
use crate::video;

#[derive(Debug, Clone)]
pub struct BridgeOptions {
    /// The drone's command address (the Tello's own access point: 192.168.10.1:8889).
    pub tello: SocketAddr,
    /// Local address of the command socket.
    pub command_bind: SocketAddr,
    /// Local address the state string arrives on (the SDK's 8890).
    pub state_bind: SocketAddr,
    /// Entering SDK mode: per-attempt timeout and attempts.
    pub handshake: Retry,
    /// How long `takeoff` and `land` may take to be answered.
    pub manoeuvre_timeout: Duration,
    pub rc_period: Duration,
    /// No command at all for this long: hover.
    pub silence_hover_after: Duration,
    /// No state string for this long: the link is lost.
    pub link_timeout: Duration,
    pub low_battery_pct: u8,
    pub envelope: Envelope,
    /// rc units per m/s (the authors' lab convention: 100).
    pub rc_per_mps: f64,
    /// World-frame x, y of the take-off point: where the odometry the geofence is judged on
    /// starts.
    pub takeoff_position_m: [f64; 2],
    /// Land a flying drone before exiting.
    pub land_on_exit: bool,
    /// Turn the drone's camera on and publish its frames on `camera/frame` (and each frame's
    /// latency on `camera/latency`); the H.264 stream arrives on this address (the SDK sends
    /// it to port 11111).
    pub video: Option<SocketAddr>,
}

impl Default for BridgeOptions {
    fn default() -> Self {
        Self {
            tello: "192.168.10.1:8889".parse().expect("valid"),
            command_bind: "0.0.0.0:0".parse().expect("valid"),
            state_bind: "0.0.0.0:8890".parse().expect("valid"),
            handshake: Retry {
                timeout: Duration::from_secs(1),
                attempts: 5,
            },
            manoeuvre_timeout: Duration::from_secs(20),
            rc_period: Duration::from_millis(100),
            // Plus at most one rc period: hover within 0.5 s of the last command.
            silence_hover_after: Duration::from_millis(400),
            link_timeout: Duration::from_secs(1),
            low_battery_pct: 15,
            envelope: Envelope::default(),
            rc_per_mps: 100.0,
            takeoff_position_m: [0.0, 0.0],
            land_on_exit: true,
            video: None,
        }
    }
}

/// A manoeuvre sent and not yet answered.
struct Pending {
    action: FlightAction,
    deadline: Instant,
}

const HOVER: [i32; 4] = [0, 0, 0, 0];

pub async fn run(
    bus: Bus,
    options: BridgeOptions,
    shutdown: impl std::future::Future<Output = ()>,
) -> anyhow::Result<()> {
    let mut client = SdkClient::bind(options.command_bind, options.tello)
        .await
        .with_context(|| format!("binding the command socket on {}", options.command_bind))?;
    let state_socket = UdpSocket::bind(options.state_bind)
        .await
        .with_context(|| format!("binding the state port {}", options.state_bind))?;
    tracing::info!(tello = %options.tello, "entering SDK mode");
    client.control("command", options.handshake).await?;
    tracing::info!(tello = %options.tello, "connected");
    let video_stop = Arc::new(AtomicBool::new(false));
    let video = match options.video {
        Some(bind) => {
            Some(start_video(&bus, &mut client, bind, &options, video_stop.clone()).await?)
        }
        None => None,
    };

    let telemetry = bus.lossy_publisher(TELEMETRY).await?;
    let mut velocities = bus.subscriber(CMD_VEL, Delivery::FIFO).await?;
    let mut flights = bus.subscriber(CMD_FLIGHT, Delivery::FIFO).await?;
    let mut bridge = Bridge::new(options, client, telemetry, bus.clock().clone());
    let mut rc_ticker = tokio::time::interval(bridge.options.rc_period);
    rc_ticker.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    let mut state_buf = [0u8; 2048];
    tokio::pin!(shutdown);

    loop {
        tokio::select! {
            _ = &mut shutdown => break,
            v = velocities.recv() => {
                let Some(v) = v else { break };
                bridge.on_velocity(v.message);
            }
            f = flights.recv() => {
                let Some(f) = f else { break };
                bridge.on_flight(f.message.action, &f.message.sender).await;
            }
            reply = bridge.client.next_reply() => {
                let Some(reply) = reply else { break };
                bridge.on_reply(&reply).await;
            }
            received = state_socket.recv_from(&mut state_buf) => {
                let (n, _) = received.context("reading the state port")?;
                bridge.on_state(&state_buf[..n]).await;
            }
            _ = rc_ticker.tick() => bridge.on_rc_tick().await,
        }
    }

    bridge.land_on_exit().await;
    // The video thread may be blocked inside FFmpeg waiting for a stream that stopped; it is
    // told to stop and left to end with the process rather than waited for.
    video_stop.store(true, std::sync::atomic::Ordering::SeqCst);
    if let Some((relay, _decoder)) = video {
        relay.abort();
    }
    tracing::info!(
        commands_sent = bridge.client.sent,
        send_failures = bridge.send_failures,
        malformed_states = bridge.malformed_states,
        "bridge stopped"
    );
    bus.close().await;
    Ok(())
}

/// Turns the drone's camera on and starts relaying its frames onto the bus.
async fn start_video(
    bus: &Bus,
    client: &mut SdkClient,
    bind: SocketAddr,
    options: &BridgeOptions,
    stop: Arc<AtomicBool>,
) -> anyhow::Result<(tokio::task::JoinHandle<()>, std::thread::JoinHandle<()>)> {
    // Bound before `streamon` so that the first key frame is not missed.
    let socket = UdpSocket::bind(bind)
        .await
        .with_context(|| format!("binding the video port {bind}"))?;
    client
        .control("streamon", options.handshake)
        .await
        .context("turning the video stream on")?;
    spawn_video(
        socket,
        bus.lossy_publisher(CAMERA_FRAME).await?,
        bus.lossy_publisher(CAMERA_LATENCY).await?,
        stop,
    )
    .context("starting the video relay")
}

/// What the bridge knows between events: the link, the drone's last state, what it was told
/// and what it has sent. Each event of the loop is one method.
struct Bridge {
    options: BridgeOptions,
    client: SdkClient,
    telemetry: Publisher<Telemetry>,
    clock: Clock,
    gate: CommandGate,
    envelope: EnvelopeGuard,
    odometry: Odometry,
    last_command_at: Instant,
    last_state_at: Instant,
    link: LinkState,
    latest_state: Option<TelloState>,
    flying: bool,
    pending: Option<Pending>,
    malformed_states: u64,
    send_failures: u64,
    next_reconnect: Instant,
}

impl Bridge {
    fn new(
        options: BridgeOptions,
        client: SdkClient,
        telemetry: Publisher<Telemetry>,
        clock: Clock,
    ) -> Self {
        Self {
            gate: CommandGate::new(),
            envelope: EnvelopeGuard::new(options.envelope),
            odometry: Odometry::new(options.takeoff_position_m),
            options,
            client,
            telemetry,
            clock,
            last_command_at: Instant::now(),
            last_state_at: Instant::now(),
            link: LinkState::Connected,
            latest_state: None,
            flying: false,
            pending: None,
            malformed_states: 0,
            send_failures: 0,
            next_reconnect: Instant::now(),
        }
    }

    /// Notes a failed send (no route to the drone, Wi-Fi gone) without stopping the bridge:
    /// the link monitor reports the loss and reconnects, and the drone lands by itself if it
    /// stays gone.
    fn sent(&mut self, result: Result<(), LinkError>) {
        if let Err(e) = result {
            self.send_failures += 1;
            if self.send_failures % 100 == 1 {
                tracing::warn!(
                    send_failures = self.send_failures,
                    "sending to the Tello failed: {e}"
                );
            }
        }
    }

    async fn send(&mut self, command: &str) {
        let result = self.client.send(command).await;
        self.sent(result);
    }

    async fn send_rc(&mut self, sticks: [i32; 4]) {
        let result = self.client.rc(sticks).await;
        self.sent(result);
    }

    async fn publish_telemetry(&mut self, link: LinkState) {
        let state = self.latest_state.unwrap_or_default();
        if let Err(e) = self
            .telemetry
            .publish(state.telemetry(link, self.flying))
            .await
        {
            tracing::warn!("publishing telemetry: {e}");
        }
    }

    fn on_velocity(&mut self, command: VelocityCommand) {
        self.last_command_at = Instant::now();
        self.gate.offer_or_warn(command, &self.clock);
    }

    async fn on_flight(&mut self, action: FlightAction, sender: &str) {
        match action {
            FlightAction::TakeControl => self.gate.take_control(sender, &self.clock),
            FlightAction::ReleaseControl => {
                self.gate.release_control(sender);
            }
            FlightAction::Emergency => {
                tracing::warn!("emergency stop");
                for _ in 0..3 {
                    self.send("emergency").await;
                }
                self.pending = None;
                self.flying = false;
                self.odometry.landed();
                self.gate.clear();
            }
            FlightAction::Takeoff | FlightAction::Land => {
                let command = if action == FlightAction::Takeoff {
                    "takeoff"
                } else {
                    "land"
                };
                tracing::info!("sending {command}");
                self.gate.clear();
                self.client.drain();
                self.send(command).await;
                self.pending = Some(Pending {
                    action,
                    deadline: Instant::now() + self.options.manoeuvre_timeout,
                });
            }
            FlightAction::ReleasePayload => {
                tracing::warn!(
                    "a Tello has no payload release: ignored (the paper's detacher is external)"
                );
            }
        }
    }

    async fn on_reply(&mut self, reply: &str) {
        match self.pending.take() {
            Some(p) if reply.eq_ignore_ascii_case("ok") => {
                self.flying = p.action == FlightAction::Takeoff;
                if self.flying {
                    self.odometry.took_off(Instant::now().into_std());
                } else {
                    self.odometry.landed();
                }
                tracing::info!(action = ?p.action, "done");
            }
            Some(p) => tracing::error!(action = ?p.action, "the Tello answered `{reply}`"),
            None if self.link == LinkState::Lost && reply.eq_ignore_ascii_case("ok") => {
                // The answer to a reconnection `command`: hover before anything else.
                tracing::info!("link restored; hovering");
                self.link = LinkState::Connected;
                self.last_state_at = Instant::now();
                self.gate.clear();
                self.send_rc(HOVER).await;
            }
            None => tracing::debug!("unexpected reply `{reply}`"),
        }
    }

    async fn on_state(&mut self, datagram: &[u8]) {
        let state = match parse_state(datagram) {
            Ok(state) => state,
            Err(e) => {
                self.malformed_states += 1;
                if self.malformed_states % 100 == 1 {
                    tracing::warn!(
                        malformed_states = self.malformed_states,
                        "skipped a malformed state string: {e}"
                    );
                }
                return;
            }
        };
        self.last_state_at = Instant::now();
        if self.link == LinkState::Lost {
            tracing::info!("state strings are back; hovering");
            self.link = LinkState::Connected;
            self.gate.clear();
            self.send_rc(HOVER).await;
        }
        self.latest_state = Some(state);
        self.odometry
            .report(state.velocity(), Instant::now().into_std());
        self.publish_telemetry(self.link).await;
        if self.flying
            && self.pending.is_none()
            && state.battery_pct < f64::from(self.options.low_battery_pct)
        {
            tracing::warn!(battery_pct = state.battery_pct, "battery low: landing");
            self.send("land").await;
            self.pending = Some(Pending {
                action: FlightAction::Land,
                deadline: Instant::now() + self.options.manoeuvre_timeout,
            });
        }
    }

    /// Every rc period: an unanswered manoeuvre expires, a silent link is declared lost (then
    /// hover and reconnect), and otherwise the gate's velocity goes out through the envelope.
    async fn on_rc_tick(&mut self) {
        let now = Instant::now();
        if let Some(p) = &self.pending {
            if now > p.deadline {
                tracing::error!(action = ?p.action, "no answer within {:?}", self.options.manoeuvre_timeout);
                self.pending = None;
            }
        }
        if self.link == LinkState::Connected
            && now.duration_since(self.last_state_at) > self.options.link_timeout
        {
            tracing::warn!(
                "no state string for {:?}: link lost",
                self.options.link_timeout
            );
            self.link = LinkState::Lost;
            self.publish_telemetry(LinkState::Lost).await;
        }
        if self.link == LinkState::Lost {
            // A Tello flies its last rc until a new one arrives: hover at the rc rate, so the
            // first datagram that gets through stops it.
            self.send_rc(HOVER).await;
            if now >= self.next_reconnect {
                self.next_reconnect = now + Duration::from_secs(1);
                self.send("command").await;
                self.publish_telemetry(LinkState::Lost).await;
            }
            return;
        }
        let velocity =
            if now.duration_since(self.last_command_at) > self.options.silence_hover_after {
                self.gate.clear();
                Velocity3::ZERO
            } else {
                self.gate.velocity(&self.clock)
            };
        let fix = DroneFix {
            height_m: self.latest_state.map(|s| s.tof_cm / 100.0),
            horizontal_m: self.odometry.position_m(),
            velocity_mps: self
                .latest_state
                .map(|s| s.velocity())
                .unwrap_or(Velocity3::ZERO),
        };
        let sticks = if self.pending.is_some() {
            HOVER
        } else {
            let flown = self
                .envelope
                .apply(velocity, &fix, self.gate.commander(&self.clock));
            rc(flown, self.options.rc_per_mps)
        };
        self.send_rc(sticks).await;
    }

    /// On shutdown, a flying drone lands first (if `land_on_exit`).
    async fn land_on_exit(&mut self) {
        if !(self.flying && self.options.land_on_exit) {
            return;
        }
        tracing::info!("shutting down: landing first");
        let retry = Retry {
            timeout: self.options.manoeuvre_timeout,
            attempts: 1,
        };
        match self.client.control("land", retry).await {
            Ok(()) => tracing::info!("landed"),
            Err(LinkError::Refused { reply, .. }) => {
                tracing::error!("the Tello refused to land: `{reply}`")
            }
            Err(e) => tracing::error!("landing on exit: {e}"),
        }
    }
}

/// Relays the drone's H.264 stream from `socket` to OpenCV's FFmpeg decoder on a loopback
/// port (timestamping each datagram, see [`crate::video`]), and on a blocking thread decodes
/// and publishes each frame and its latency. The decoder is reopened with back-off when the
/// stream drops (the first pictures after `streamon` often fail until a key frame arrives).
fn spawn_video(
    socket: UdpSocket,
    frames: skyhook_bus::Publisher<skyhook_msgs::CameraFrame>,
    latencies: skyhook_bus::Publisher<skyhook_msgs::FrameLatency>,
    stop: std::sync::Arc<std::sync::atomic::AtomicBool>,
) -> anyhow::Result<(tokio::task::JoinHandle<()>, std::thread::JoinHandle<()>)> {
    use skyhook_frames::capture::{CaptureSource, SourceSpec};
    use skyhook_frames::mat_to_frame;
    use std::sync::{Arc, Mutex};

    let decoder_port = video::free_loopback_port().context("finding a port for the decoder")?;
    let clock = Arc::new(Mutex::new(video::LatencyClock::new()));
    let relay = tokio::spawn({
        let clock = clock.clone();
        let decoder = SocketAddr::from(([127, 0, 0, 1], decoder_port));
        async move {
            if let Err(e) = video::relay(socket, decoder, clock).await {
                tracing::error!("video relay stopped: {e}");
            }
        }
    });
    let runtime = tokio::runtime::Handle::current();
    // A plain thread, not the runtime's blocking pool: FFmpeg can sit in a read for a while
    // after the stream stops, and the runtime would wait for it at exit.
    let decode = std::thread::spawn(move || {
        let mut source = CaptureSource::new(SourceSpec::Url(video::decoder_url(decoder_port)));
        source.before_open({
            let clock = clock.clone();
            // A decoder about to open starts at the next key frame: so does the pairing.
            move || clock.lock().unwrap_or_else(|p| p.into_inner()).restart()
        });
        let give_up = || stop.load(std::sync::atomic::Ordering::SeqCst);
        let mut decoded = 0u64;
        while !give_up() {
            let frame = source.next_frame(&give_up).map(|mat| mat_to_frame(mat, 0));
            match frame {
                Ok(Ok(frame)) => {
                    decoded += 1;
                    // Read as the frame is handed to the bus, not after the publish returns:
                    // a thread descheduled in between would add that wait to the figure.
                    let handed_over = std::time::Instant::now();
                    if let Err(e) = runtime.block_on(frames.publish(frame)) {
                        tracing::warn!("publishing a video frame: {e}");
                    }
                    let mut clock = clock.lock().unwrap_or_else(|p| p.into_inner());
                    let resynchronised = clock.resynchronised;
                    let latency = clock.decoded(handed_over);
                    let frame = clock.frames();
                    drop(clock);
                    if let Some(latency) = latency {
                        let message = skyhook_msgs::FrameLatency {
                            header: skyhook_msgs::Header::default(),
                            frame,
                            latency_ms: latency.as_secs_f64() * 1e3,
                            resynchronised,
                        };
                        if let Err(e) = runtime.block_on(latencies.publish(message)) {
                            tracing::warn!("publishing a frame latency: {e}");
                        }
                    }
                }
                Ok(Err(e)) => tracing::warn!("converting a video frame: {e}"),
                Err(e) => {
                    if !give_up() {
                        tracing::error!("video stream: {e}");
                    }
                    break;
                }
            }
        }
        tracing::info!(decoded, "video stopped");
    });
    Ok((relay, decode))
}
