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
use std::time::Duration;

use anyhow::Context;
use skyhook_bus::{Bus, CommandGate, Delivery, DroneFix, Envelope, EnvelopeGuard};
use skyhook_msgs::keys::{CAMERA_FRAME, CAMERA_LATENCY, CMD_FLIGHT, CMD_VEL, TELEMETRY};
use skyhook_msgs::{FlightAction, LinkState};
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

/// Notes a failed send (no route to the drone, Wi-Fi gone) without stopping the bridge: the
/// link monitor reports the loss and reconnects, and the drone lands by itself if it stays gone.
fn sent(result: Result<(), LinkError>, failures: &mut u64) {
    if let Err(e) = result {
        *failures += 1;
        if *failures % 100 == 1 {
            tracing::warn!(
                send_failures = *failures,
                "sending to the Tello failed: {e}"
            );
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
    let video_stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let video = match options.video {
        Some(bind) => {
            // Bound before `streamon` so that the first key frame is not missed.
            let socket = UdpSocket::bind(bind)
                .await
                .with_context(|| format!("binding the video port {bind}"))?;
            client
                .control("streamon", options.handshake)
                .await
                .context("turning the video stream on")?;
            Some(
                spawn_video(
                    socket,
                    bus.lossy_publisher(CAMERA_FRAME).await?,
                    bus.lossy_publisher(CAMERA_LATENCY).await?,
                    video_stop.clone(),
                )
                .context("starting the video relay")?,
            )
        }
        None => None,
    };

    let telemetry = bus.lossy_publisher(TELEMETRY).await?;
    let mut velocities = bus.subscriber(CMD_VEL, Delivery::FIFO).await?;
    let mut flights = bus.subscriber(CMD_FLIGHT, Delivery::FIFO).await?;
    let clock = bus.clock().clone();
    let mut gate = CommandGate::new();
    let mut envelope = EnvelopeGuard::new(options.envelope);
    let mut odometry = Odometry::new(options.takeoff_position_m);
    let mut last_command_at = Instant::now();
    let mut last_state_at = Instant::now();
    let mut link = LinkState::Connected;
    let mut latest_state: Option<TelloState> = None;
    let mut flying = false;
    let mut pending: Option<Pending> = None;
    let mut malformed_states = 0u64;
    let mut send_failures = 0u64;
    let mut next_reconnect = Instant::now();
    let mut rc_ticker = tokio::time::interval(options.rc_period);
    rc_ticker.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    let mut state_buf = [0u8; 2048];
    tokio::pin!(shutdown);

    loop {
        tokio::select! {
            _ = &mut shutdown => break,
            v = velocities.recv() => {
                let Some(v) = v else { break };
                last_command_at = Instant::now();
                gate.offer_or_warn(v.message, &clock);
            }
            f = flights.recv() => {
                let Some(f) = f else { break };
                let action = f.message.action;
                let sender = f.message.sender;
                match action {
                    FlightAction::TakeControl => gate.take_control(&sender, &clock),
                    FlightAction::ReleaseControl => {
                        gate.release_control(&sender);
                    }
                    FlightAction::Emergency => {
                        tracing::warn!("emergency stop");
                        for _ in 0..3 {
                            sent(client.send("emergency").await, &mut send_failures);
                        }
                        pending = None;
                        flying = false;
                        odometry.landed();
                        gate.clear();
                    }
                    FlightAction::Takeoff | FlightAction::Land => {
                        let command = if action == FlightAction::Takeoff { "takeoff" } else { "land" };
                        tracing::info!("sending {command}");
                        gate.clear();
                        client.drain();
                        sent(client.send(command).await, &mut send_failures);
                        pending = Some(Pending { action, deadline: Instant::now() + options.manoeuvre_timeout });
                    }
                    FlightAction::ReleasePayload => {
                        tracing::warn!("a Tello has no payload release: ignored (the paper's detacher is external)");
                    }
                }
            }
            reply = client.next_reply() => {
                let Some(reply) = reply else { break };
                match pending.take() {
                    Some(p) if reply.eq_ignore_ascii_case("ok") => {
                        flying = p.action == FlightAction::Takeoff;
                        if flying {
                            odometry.took_off(Instant::now().into_std());
                        } else {
                            odometry.landed();
                        }
                        tracing::info!(action = ?p.action, "done");
                    }
                    Some(p) => tracing::error!(action = ?p.action, "the Tello answered `{reply}`"),
                    None if link == LinkState::Lost && reply.eq_ignore_ascii_case("ok") => {
                        // The answer to a reconnection `command`: hover before anything else.
                        tracing::info!("link restored; hovering");
                        link = LinkState::Connected;
                        last_state_at = Instant::now();
                        gate.clear();
                        sent(client.rc(HOVER).await, &mut send_failures);
                    }
                    None => tracing::debug!("unexpected reply `{reply}`"),
                }
            }
            received = state_socket.recv_from(&mut state_buf) => {
                let (n, _) = received.context("reading the state port")?;
                match parse_state(&state_buf[..n]) {
                    Ok(state) => {
                        last_state_at = Instant::now();
                        if link == LinkState::Lost {
                            tracing::info!("state strings are back; hovering");
                            link = LinkState::Connected;
                            gate.clear();
                            sent(client.rc(HOVER).await, &mut send_failures);
                        }
                        latest_state = Some(state);
                        odometry.report(state.velocity(), Instant::now().into_std());
                        if let Err(e) = telemetry.publish(state.telemetry(link, flying)).await {
                            tracing::warn!("publishing telemetry: {e}");
                        }
                        if flying && pending.is_none() && state.battery_pct < f64::from(options.low_battery_pct) {
                            tracing::warn!(battery_pct = state.battery_pct, "battery low: landing");
                            sent(client.send("land").await, &mut send_failures);
                            pending = Some(Pending { action: FlightAction::Land, deadline: Instant::now() + options.manoeuvre_timeout });
                        }
                    }
                    Err(e) => {
                        malformed_states += 1;
                        if malformed_states % 100 == 1 {
                            tracing::warn!(malformed_states, "skipped a malformed state string: {e}");
                        }
                    }
                }
            }
            _ = rc_ticker.tick() => {
                let now = Instant::now();
                if let Some(p) = &pending {
                    if now > p.deadline {
                        tracing::error!(action = ?p.action, "no answer within {:?}", options.manoeuvre_timeout);
                        pending = None;
                    }
                }
                if link == LinkState::Connected && now.duration_since(last_state_at) > options.link_timeout {
                    tracing::warn!("no state string for {:?}: link lost", options.link_timeout);
                    link = LinkState::Lost;
                    let last = latest_state.unwrap_or_default();
                    if let Err(e) = telemetry.publish(last.telemetry(LinkState::Lost, flying)).await {
                            tracing::warn!("publishing telemetry: {e}");
                        }
                }
                if link == LinkState::Lost {
                    // A Tello flies its last rc until a new one arrives: hover at the rc rate,
                    // so the first datagram that gets through stops it.
                    sent(client.rc(HOVER).await, &mut send_failures);
                    if now >= next_reconnect {
                        next_reconnect = now + Duration::from_secs(1);
                        sent(client.send("command").await, &mut send_failures);
                        if let Err(e) = telemetry.publish(latest_state.unwrap_or_default().telemetry(LinkState::Lost, flying)).await {
                            tracing::warn!("publishing telemetry: {e}");
                        }
                    }
                    continue;
                }
                let velocity = if now.duration_since(last_command_at) > options.silence_hover_after {
                    gate.clear();
                    skyhook_msgs::Velocity3::ZERO
                } else {
                    gate.velocity(&clock)
                };
                let fix = DroneFix {
                    height_m: latest_state.map(|s| s.tof_cm / 100.0),
                    horizontal_m: odometry.position_m(),
                    velocity_mps: latest_state
                        .map(|s| s.velocity())
                        .unwrap_or(skyhook_msgs::Velocity3::ZERO),
                };
                let sticks = if pending.is_some() {
                    HOVER
                } else {
                    let flown = envelope.apply(velocity, &fix, gate.commander(&clock));
                    rc(flown, options.rc_per_mps)
                };
                sent(client.rc(sticks).await, &mut send_failures);
            }
        }
    }

    if flying && options.land_on_exit {
        tracing::info!("shutting down: landing first");
        match client
            .control(
                "land",
                Retry {
                    timeout: options.manoeuvre_timeout,
                    attempts: 1,
                },
            )
            .await
        {
            Ok(()) => tracing::info!("landed"),
            Err(LinkError::Refused { reply, .. }) => {
                tracing::error!("the Tello refused to land: `{reply}`")
            }
            Err(e) => tracing::error!("landing on exit: {e}"),
        }
    }
    // The video thread may be blocked inside FFmpeg waiting for a stream that stopped; it is
    // told to stop and left to end with the process rather than waited for.
    video_stop.store(true, std::sync::atomic::Ordering::SeqCst);
    if let Some((relay, _decoder)) = video {
        relay.abort();
    }
    tracing::info!(
        commands_sent = client.sent,
        send_failures,
        malformed_states,
        "bridge stopped"
    );
    bus.close().await;
    Ok(())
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
