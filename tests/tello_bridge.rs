//! tello-bridge against a scripted Tello on loopback UDP (to see exactly what it sends) and
//! against the simulator's SDK peer (to see the drone fly).

use std::net::SocketAddr;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use skyhook_bus::{Bus, ClockMode, Delivery, Publisher};
use skyhook_integration_tests::*;
use skyhook_msgs::keys::{CMD_FLIGHT, CMD_VEL, SIM_TRUTH, TELEMETRY};
use skyhook_msgs::*;
use skyhook_sim::command_line::SimArgs;
use skyhook_tello_bridge::command_line::BridgeArgs;
use tokio::net::UdpSocket;

/// These tests check timing (rates, time to hover); they run one at a time so that
/// parallel tests on a small machine do not skew each other.
static SERIAL: tokio::sync::Mutex<()> = tokio::sync::Mutex::const_new(());

const STATE: &str = "pitch:0;roll:0;yaw:0;vgx:0;vgy:0;vgz:0;templ:60;temph:62;tof:100;h:100;bat:80;baro:1.00;time:5;agx:0.00;agy:0.00;agz:-1000.00;\r\n";

/// What the scripted Tello does with replies.
#[derive(Clone, Copy)]
enum Replies {
    All,
    /// Drop the first reply and every fifth after it (20 %).
    DropFifth,
    None,
}

/// A Tello that answers `ok` to everything but rc, and logs every datagram it receives.
struct FakeTello {
    addr: SocketAddr,
    log: Arc<Mutex<Vec<(Instant, String)>>>,
}

impl FakeTello {
    async fn start(replies: Replies) -> Self {
        let socket = UdpSocket::bind("127.0.0.1:0").await.unwrap();
        let addr = socket.local_addr().unwrap();
        let log: Arc<Mutex<Vec<(Instant, String)>>> = Arc::default();
        let writer = log.clone();
        tokio::spawn(async move {
            let mut buf = [0u8; 256];
            let mut answered = 0u32;
            while let Ok((n, from)) = socket.recv_from(&mut buf).await {
                let text = String::from_utf8_lossy(&buf[..n]).into_owned();
                writer.lock().unwrap().push((Instant::now(), text.clone()));
                if text.starts_with("rc ") {
                    continue;
                }
                answered += 1;
                let drop = match replies {
                    Replies::All => false,
                    Replies::DropFifth => answered % 5 == 1,
                    Replies::None => true,
                };
                if !drop {
                    let _ = socket.send_to(b"ok", from).await;
                }
            }
        });
        Self { addr, log }
    }

    fn received(&self) -> Vec<(Instant, String)> {
        self.log.lock().unwrap().clone()
    }

    fn rc_since(&self, since: Instant) -> Vec<(Instant, String)> {
        self.received()
            .into_iter()
            .filter(|(t, s)| *t >= since && s.starts_with("rc "))
            .collect()
    }
}

/// Sends `text` to the bridge's state port every 100 ms until dropped.
fn pump_state(port: u16, texts: Vec<String>) -> tokio::task::JoinHandle<()> {
    tokio::spawn(async move {
        let socket = UdpSocket::bind("127.0.0.1:0").await.unwrap();
        for text in texts.iter().cycle() {
            let _ = socket.send_to(text.as_bytes(), ("127.0.0.1", port)).await;
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
    })
}

struct Rig {
    hub: Hub,
    bus: Bus,
    bridge: NodeProcess,
    tello: FakeTello,
    state_port: u16,
    velocity: Publisher<VelocityCommand>,
    flight: Publisher<FlightCommand>,
}

/// A bridge with `options`, pointed at a fresh scripted Tello (its address, state port and
/// command port replace `options`').
async fn rig(replies: Replies, options: BridgeArgs) -> Rig {
    let hub = Hub::start().await;
    let drone = unique_drone("bridge");
    let bus = hub.join(&drone, ClockMode::Wall).await;
    let tello = FakeTello::start(replies).await;
    let state_port = free_udp_port();
    let options = BridgeArgs {
        tello: tello.addr,
        state_bind: SocketAddr::from(([127, 0, 0, 1], state_port)),
        command_bind: SocketAddr::from(([127, 0, 0, 1], 0)),
        ..options
    };
    let bridge = NodeProcess::of_logged(&options, &hub, &drone, ClockMode::Wall);
    let velocity = bus.publisher(CMD_VEL).await.unwrap();
    let flight = bus.publisher(CMD_FLIGHT).await.unwrap();
    Rig {
        hub,
        bus,
        bridge,
        tello,
        state_port,
        velocity,
        flight,
    }
}

fn command(x: f64, y: f64, z: f64, ttl_ms: u32) -> VelocityCommand {
    VelocityCommand {
        header: Header::default(),
        tick: 0,
        velocity: Velocity3 {
            x_mps: x,
            y_mps: y,
            z_mps: z,
        },
        yaw_rate_radps: 0.0,
        ttl_ms,
        sender: "test/0".to_owned(),
    }
}

impl Rig {
    /// Asks for take-off on the bus and waits until the Tello has been sent `takeoff`.
    async fn take_off(&self) {
        let takeoff = FlightCommand {
            header: Header::default(),
            action: FlightAction::Takeoff,
            sender: "test/0".to_owned(),
        };
        self.flight.publish(takeoff).await.unwrap();
        let deadline = Instant::now() + Duration::from_secs(5);
        while !self.tello.received().iter().any(|(_, s)| s == "takeoff") {
            assert!(Instant::now() < deadline, "takeoff never sent");
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    }

    /// Ctrl-C on the bridge; its exit status and log.
    async fn shut_down(self) -> (std::process::ExitStatus, String) {
        self.bridge.interrupt();
        let finished = self.bridge.finish(Duration::from_secs(15)).await;
        self.bus.close().await;
        self.hub.close().await;
        finished
    }
}

async fn wait_connected(rig: &Rig) {
    let drone = rig.bus.drone().clone();
    wait_alive(&rig.bus, &drone, "tello-bridge", Duration::from_secs(15)).await;
    assert!(
        rig.velocity
            .wait_for_subscribers(Duration::from_secs(10))
            .await
    );
    assert!(
        rig.flight
            .wait_for_subscribers(Duration::from_secs(10))
            .await
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn velocity_becomes_rc_at_the_control_rate_and_stale_or_silent_commands_hover() {
    let _serial = SERIAL.lock().await;
    let rig = rig(Replies::All, BridgeArgs::default()).await;
    let _state = pump_state(rig.state_port, vec![STATE.to_owned()]);
    wait_connected(&rig).await;
    assert_eq!(rig.tello.received()[0].1, "command", "SDK mode first");

    // A steady stream of commands: rc at 10 Hz with rc = 100 v.
    let start = Instant::now();
    while start.elapsed() < Duration::from_millis(1500) {
        rig.velocity
            .publish(command(0.3, -0.2, 0.1, 500))
            .await
            .unwrap();
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    let window = rig.tello.rc_since(start + Duration::from_millis(500));
    let in_one_second: Vec<_> = window
        .iter()
        .filter(|(t, _)| *t < start + Duration::from_millis(1500))
        .collect();
    assert!(
        (9..=11).contains(&in_one_second.len()),
        "{} rc in 1 s",
        in_one_second.len()
    );
    assert!(
        in_one_second.iter().all(|(_, s)| s == "rc 30 -20 10 0"),
        "{in_one_second:?}"
    );

    // Silence: hover within 0.5 s of the last command.
    let last = Instant::now();
    tokio::time::sleep(Duration::from_millis(900)).await;
    let hover_at = rig
        .tello
        .rc_since(last)
        .into_iter()
        .find(|(_, s)| s == "rc 0 0 0 0")
        .expect("hover")
        .0;
    assert!(
        hover_at.duration_since(last) <= Duration::from_millis(500),
        "hover after {:?}",
        hover_at.duration_since(last)
    );

    // A command outliving its ttl: flown while alive, hover after.
    let sent = Instant::now();
    rig.velocity
        .publish(command(0.5, 0.0, 0.0, 200))
        .await
        .unwrap();
    tokio::time::sleep(Duration::from_millis(800)).await;
    let after: Vec<_> = rig.tello.rc_since(sent);
    let moving: Vec<_> = after.iter().filter(|(_, s)| s == "rc 50 0 0 0").collect();
    assert!(!moving.is_empty(), "the command was flown while alive");
    let last_moving = moving.last().unwrap().0;
    assert!(
        last_moving.duration_since(sent) <= Duration::from_millis(300),
        "flown {:?} after a 200 ms ttl",
        last_moving.duration_since(sent)
    );
    assert!(
        after
            .iter()
            .any(|(t, s)| *t > last_moving && s == "rc 0 0 0 0"),
        "hover after the ttl"
    );

    // A stale command is never flown.
    let mut stale = command(0.7, 0.0, 0.0, 100);
    let stamp = Stamp {
        wall_time_ns: skyhook_bus::unix_time_ns() - 1_000_000_000,
        sim_time_ns: 0,
    };
    stale.header.stamp = stamp;
    let before = Instant::now();
    rig.velocity.publish_stamped(stale, stamp).await.unwrap();
    tokio::time::sleep(Duration::from_millis(400)).await;
    assert!(
        rig.tello
            .rc_since(before)
            .iter()
            .all(|(_, s)| s != "rc 70 0 0 0"),
        "a stale command reached the motors"
    );

    let (status, _) = rig.shut_down().await;
    assert!(status.success());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn connects_through_20_percent_reply_loss() {
    let _serial = SERIAL.lock().await;
    let rig = rig(
        Replies::DropFifth,
        BridgeArgs {
            handshake_timeout_s: 0.3,
            ..BridgeArgs::default()
        },
    )
    .await;
    let _state = pump_state(rig.state_port, vec![STATE.to_owned()]);
    wait_connected(&rig).await;
    let commands = rig
        .tello
        .received()
        .iter()
        .filter(|(_, s)| s == "command")
        .count();
    assert!(
        commands >= 2,
        "the dropped first reply was retried ({commands} attempts)"
    );
    let (status, log) = rig.shut_down().await;
    assert!(status.success(), "{log}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn no_reply_at_all_is_a_clear_error_not_a_hang() {
    let _serial = SERIAL.lock().await;
    let rig = rig(
        Replies::None,
        BridgeArgs {
            handshake_timeout_s: 0.3,
            handshake_attempts: 3,
            ..BridgeArgs::default()
        },
    )
    .await;
    let started = Instant::now();
    let (status, log) = rig.bridge.finish(Duration::from_secs(10)).await;
    assert!(!status.success());
    assert!(log.contains("no reply from the Tello"), "{log}");
    assert!(log.contains("3 attempts"), "{log}");
    assert!(
        started.elapsed() < Duration::from_secs(5),
        "gave up after {:?}",
        started.elapsed()
    );
    assert_eq!(rig.tello.received().len(), 3);
    rig.bus.close().await;
    rig.hub.close().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn malformed_state_strings_are_skipped_and_counted() {
    let _serial = SERIAL.lock().await;
    let rig = rig(Replies::All, BridgeArgs::default()).await;
    let mut telemetry = rig.bus.subscriber(TELEMETRY, Delivery::FIFO).await.unwrap();
    wait_connected(&rig).await;
    let socket = UdpSocket::bind("127.0.0.1:0").await.unwrap();
    let bad = [
        "garbage",
        "pitch:1;roll:2",
        &STATE.replace("h:100", "h:NaN"),
        &STATE.replace("bat:80", "bat:x"),
    ];
    for _ in 0..3 {
        for b in bad {
            socket
                .send_to(b.as_bytes(), ("127.0.0.1", rig.state_port))
                .await
                .unwrap();
        }
        socket
            .send_to(STATE.as_bytes(), ("127.0.0.1", rig.state_port))
            .await
            .unwrap();
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    let mut valid = 0;
    while let Some(t) = telemetry.recv_timeout(Duration::from_millis(500)).await {
        assert_eq!(t.message.link, LinkState::Connected);
        assert_eq!(t.message.height_m, 1.0);
        valid += 1;
    }
    assert_eq!(valid, 3, "telemetry for the valid strings only");
    let (status, log) = rig.shut_down().await;
    assert!(status.success());
    assert!(log.contains("malformed_states=12"), "{log}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn ctrl_c_lands_a_flying_drone_before_exiting() {
    let _serial = SERIAL.lock().await;
    let rig = rig(Replies::All, BridgeArgs::default()).await;
    let _state = pump_state(rig.state_port, vec![STATE.to_owned()]);
    wait_connected(&rig).await;
    rig.take_off().await;
    tokio::time::sleep(Duration::from_millis(300)).await;
    rig.bridge.interrupt();
    let (status, log) = rig.bridge.finish(Duration::from_secs(15)).await;
    assert!(status.success(), "{log}");
    assert_eq!(
        rig.tello.received().last().map(|(_, s)| s.as_str()),
        Some("land"),
        "landed last"
    );
    rig.bus.close().await;
    rig.hub.close().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bridge_flies_the_simulated_tello_end_to_end() {
    let _serial = SERIAL.lock().await;
    let hub = Hub::start().await;
    let drone = unique_drone("e2e");
    // The sim is the drone, not a bus node of this drone: its own keys stay apart.
    let sim_drone = DroneId::new(format!("{}-sim", drone.as_str())).unwrap();
    let scenario = workspace_root().join("tests/scenarios/landed.toml");
    let tello = SimulatedTello::start(&hub, &sim_drone, &scenario, SimArgs::default());
    let bus = hub.join(&drone, ClockMode::Wall).await;
    wait_alive(&bus, &sim_drone, "sim", Duration::from_secs(10)).await;
    let bridge = NodeProcess::of_logged(&tello.bridge_args(), &hub, &drone, ClockMode::Wall);
    let sim_bus = hub.join(&sim_drone, ClockMode::Wall).await;
    let truth = sim_bus
        .subscriber(SIM_TRUTH, Delivery::Latest)
        .await
        .unwrap();
    let mut telemetry = bus.subscriber(TELEMETRY, Delivery::Latest).await.unwrap();
    let velocity = bus.publisher(CMD_VEL).await.unwrap();
    let flight = bus.publisher(CMD_FLIGHT).await.unwrap();
    wait_alive(&bus, &drone, "tello-bridge", Duration::from_secs(10)).await;
    assert!(flight.wait_for_subscribers(Duration::from_secs(10)).await);

    flight
        .publish(FlightCommand {
            header: Header::default(),
            action: FlightAction::Takeoff,
            sender: "test/0".to_owned(),
        })
        .await
        .unwrap();
    let deadline = Instant::now() + Duration::from_secs(15);
    loop {
        let t = telemetry
            .recv_timeout(Duration::from_secs(2))
            .await
            .expect("telemetry from the bridge")
            .message;
        if t.flying && t.height_m > 0.8 {
            break;
        }
        assert!(Instant::now() < deadline, "never took off: {t:?}");
    }
    // Fly right at 0.3 m/s for 2 s.
    let start = Instant::now();
    while start.elapsed() < Duration::from_secs(2) {
        velocity.publish(command(0.3, 0.0, 0.0, 500)).await.unwrap();
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    let v = truth
        .latest()
        .expect("sim truth")
        .message
        .drone_velocity_mps;
    assert!(
        (v[0] - 0.3).abs() < 0.06,
        "drone velocity {v:?} for a 0.3 m/s command"
    );
    // Ctrl-C on the bridge lands the simulated drone.
    bridge.interrupt();
    let (status, log) = bridge.finish(Duration::from_secs(20)).await;
    assert!(status.success(), "{log}");
    assert!(log.contains("landed"), "{log}");
    let z = truth.latest().unwrap().message.drone_position_m[2];
    assert!(z < 0.05, "on the floor after landing: z = {z}");
    tello.sim.stop().await;
    bus.close().await;
    sim_bus.close().await;
    hub.close().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn link_loss_is_reported_and_recovery_starts_with_hover() {
    let _serial = SERIAL.lock().await;
    let rig = rig(Replies::All, BridgeArgs::default()).await;
    let mut telemetry = rig.bus.subscriber(TELEMETRY, Delivery::FIFO).await.unwrap();
    let pump = pump_state(rig.state_port, vec![STATE.to_owned()]);
    wait_connected(&rig).await;
    let flying = tokio::spawn({
        let velocity = rig.bus.publisher(CMD_VEL).await.unwrap();
        async move {
            for _ in 0..60 {
                velocity.publish(command(0.2, 0.0, 0.0, 500)).await.unwrap();
                tokio::time::sleep(Duration::from_millis(100)).await;
            }
        }
    });
    tokio::time::sleep(Duration::from_millis(500)).await;
    pump.abort();
    let silent_since = Instant::now();
    let mut lost_at = None;
    while let Some(t) = telemetry.recv_timeout(Duration::from_secs(3)).await {
        if t.message.link == LinkState::Lost {
            lost_at = Some(Instant::now());
            break;
        }
    }
    let lost_at = lost_at.expect("link loss reported on the bus");
    assert!(
        silent_since.elapsed() < Duration::from_millis(1600),
        "after {:?}",
        silent_since.elapsed()
    );
    tokio::time::sleep(Duration::from_millis(1200)).await;
    let reconnects = rig
        .tello
        .received()
        .iter()
        .filter(|(t, s)| *t > silent_since && s == "command")
        .count();
    assert!(reconnects >= 1, "reconnection attempted");
    let _pump = pump_state(rig.state_port, vec![STATE.to_owned()]);
    tokio::time::sleep(Duration::from_millis(600)).await;
    assert!(lost_at > silent_since);
    // The bridge stops streaming when the link is lost and sends `command` until the drone
    // answers; the first rc after that is hover, though velocity commands never stopped.
    let reconnect_at = rig
        .tello
        .received()
        .into_iter()
        .find(|(t, s)| *t > silent_since && s == "command")
        .expect("a reconnection attempt")
        .0;
    let after_loss = rig.tello.rc_since(reconnect_at);
    assert_eq!(
        after_loss.first().map(|(_, s)| s.as_str()),
        Some("rc 0 0 0 0"),
        "hover first after the link comes back"
    );
    assert!(
        after_loss.iter().any(|(_, s)| s == "rc 20 0 0 0"),
        "then the commands are flown again"
    );
    flying.abort();
    rig.shut_down().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn low_battery_lands_the_drone() {
    let _serial = SERIAL.lock().await;
    let rig = rig(
        Replies::All,
        BridgeArgs {
            low_battery_pct: 20,
            ..BridgeArgs::default()
        },
    )
    .await;
    let pump = pump_state(rig.state_port, vec![STATE.to_owned()]);
    wait_connected(&rig).await;
    rig.take_off().await;
    tokio::time::sleep(Duration::from_millis(500)).await;
    pump.abort();
    let low = Instant::now();
    let _low = pump_state(rig.state_port, vec![STATE.replace("bat:80", "bat:12")]);
    tokio::time::sleep(Duration::from_millis(500)).await;
    assert!(
        rig.tello
            .received()
            .iter()
            .any(|(t, s)| *t > low && s == "land"),
        "no land at 12 % battery"
    );
    rig.shut_down().await;
}

/// Bits of the picture index drawn on each frame.
const INDEX_BITS: usize = 8;
const INDEX_BLOCK_PX: i32 = 40;

/// Frames of a coloured ball crossing a 640×480 view, as the Tello's camera would see one, with
/// the picture's index drawn as a row of black and white blocks (readable after compression).
fn moving_ball_frames(count: usize) -> Vec<opencv::core::Mat> {
    use opencv::core::{Mat, Point, Rect, Scalar, CV_8UC3};
    (0..count)
        .map(|i| {
            let mut frame = Mat::new_rows_cols_with_default(
                480,
                640,
                CV_8UC3,
                Scalar::new(90.0, 110.0, 100.0, 0.0),
            )
            .unwrap();
            let centre = Point::new(60 + (i as i32 * 520) / count as i32, 240);
            opencv::imgproc::circle(
                &mut frame,
                centre,
                40,
                Scalar::new(40.0, 200.0, 60.0, 0.0),
                -1,
                opencv::imgproc::LINE_8,
                0,
            )
            .unwrap();
            for bit in 0..INDEX_BITS {
                let level = if i >> bit & 1 == 1 { 255.0 } else { 0.0 };
                opencv::imgproc::rectangle(
                    &mut frame,
                    Rect::new(
                        bit as i32 * INDEX_BLOCK_PX,
                        0,
                        INDEX_BLOCK_PX,
                        INDEX_BLOCK_PX,
                    ),
                    Scalar::all(level),
                    -1,
                    opencv::imgproc::LINE_8,
                    0,
                )
                .unwrap();
            }
            frame
        })
        .collect()
}

/// The picture index drawn by [`moving_ball_frames`], read from block centres.
fn picture_index(frame: &opencv::core::Mat) -> usize {
    use opencv::prelude::*;
    (0..INDEX_BITS)
        .map(|bit| {
            let centre = *frame
                .at_2d::<opencv::core::Vec3b>(
                    INDEX_BLOCK_PX / 2,
                    bit as i32 * INDEX_BLOCK_PX + INDEX_BLOCK_PX / 2,
                )
                .unwrap();
            usize::from(centre[0] > 127) << bit
        })
        .sum()
}

/// `frames` encoded as a raw H.264 elementary stream (Annex B) by OpenCV's FFmpeg writer
/// (libx264), with low-latency settings like the Tello's: no B-frames, a key frame every 12.
fn h264_stream(frames: &[opencv::core::Mat]) -> Vec<u8> {
    use opencv::prelude::*;
    use opencv::videoio::{VideoWriter, CAP_FFMPEG};
    let dir = std::env::temp_dir().join(format!("skyhook-h264-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("stream.h264");
    let fourcc = VideoWriter::fourcc('H', '2', '6', '4').unwrap();
    let mut writer = VideoWriter::new_with_backend(
        path.to_str().unwrap(),
        CAP_FFMPEG,
        fourcc,
        30.0,
        opencv::core::Size::new(640, 480),
        true,
    )
    .unwrap();
    assert!(
        writer.is_opened().unwrap(),
        "OpenCV's FFmpeg backend cannot write H.264 here (is libx264 installed?)"
    );
    for frame in frames {
        writer.write(frame).unwrap();
    }
    writer.release().unwrap();
    std::fs::read(&path).unwrap()
}

/// Splits an Annex-B stream into access units: a new one starts at a parameter set or at a
/// picture's first slice, once the current unit holds a picture.
fn access_units(stream: &[u8]) -> Vec<&[u8]> {
    let mut starts = Vec::new();
    let mut i = 0;
    while i + 3 < stream.len() {
        if stream[i..i + 3] == [0, 0, 1] {
            let begin = if i > 0 && stream[i - 1] == 0 {
                i - 1
            } else {
                i
            };
            starts.push((begin, stream[i + 3] & 0x1f, stream.get(i + 4).copied()));
            i += 3;
        } else {
            i += 1;
        }
    }
    let mut units = Vec::new();
    let mut unit_start = 0;
    let mut has_picture = false;
    for &(begin, nal_type, next) in &starts {
        let first_slice = matches!(nal_type, 1 | 5) && next.is_some_and(|b| b & 0x80 != 0);
        if has_picture && (first_slice || matches!(nal_type, 7..=9)) {
            units.push(&stream[unit_start..begin]);
            unit_start = begin;
            has_picture = false;
        }
        has_picture |= first_slice;
    }
    units.push(&stream[unit_start..]);
    units
}

fn mean_abs_difference(a: &opencv::core::Mat, b: &opencv::core::Mat) -> f64 {
    let mut diff = opencv::core::Mat::default();
    opencv::core::absdiff(a, b, &mut diff).unwrap();
    let m = opencv::core::mean(&diff, &opencv::core::no_array()).unwrap();
    (m[0] + m[1] + m[2]) / 3.0
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
#[allow(
    clippy::too_many_lines,
    reason = "one scenario (video in, frames out, latency checked) read top to bottom"
)]
async fn tello_video_is_decoded_onto_the_bus_with_each_frames_latency() {
    use skyhook_msgs::keys::{CAMERA_FRAME, CAMERA_LATENCY};
    let _serial = SERIAL.lock().await;
    const PICTURES: usize = 90;
    const PASSES: usize = 3;
    let source = moving_ball_frames(PICTURES);
    let stream = h264_stream(&source);
    let units = access_units(&stream);
    assert_eq!(units.len(), PICTURES, "one access unit per picture");

    let video_bind = SocketAddr::from(([127, 0, 0, 1], free_udp_port()));
    let rig = rig(
        Replies::All,
        BridgeArgs {
            video: true,
            video_bind,
            ..BridgeArgs::default()
        },
    )
    .await;
    let mut frames = rig
        .bus
        .subscriber(CAMERA_FRAME, Delivery::Fifo { capacity: 1024 })
        .await
        .unwrap();
    let mut latencies = rig
        .bus
        .subscriber(CAMERA_LATENCY, Delivery::Fifo { capacity: 1024 })
        .await
        .unwrap();
    let _state = pump_state(rig.state_port, vec![STATE.to_owned()]);
    wait_connected(&rig).await;
    assert!(
        rig.tello.received().iter().any(|(_, s)| s == "streamon"),
        "streamon sent"
    );
    // Frames are taken off the bus as they come, with the time each arrived.
    let receiver = tokio::spawn(async move {
        let mut got = Vec::new();
        while let Some(frame) = frames.recv_timeout(Duration::from_secs(3)).await {
            got.push((Instant::now(), frame.message));
        }
        got
    });

    // The Tello's way: each picture as a burst of datagrams of at most 1460 bytes, 30 a second.
    // The stream is sent several times over, so the decoder's start-up is not all there is.
    let sender = UdpSocket::bind("127.0.0.1:0").await.unwrap();
    let mut ticker = tokio::time::interval(Duration::from_secs_f64(1.0 / 30.0));
    let mut sent_at = Vec::new();
    for _ in 0..PASSES {
        for unit in &units {
            ticker.tick().await;
            sent_at.push(Instant::now());
            for chunk in unit.chunks(1460) {
                sender.send_to(chunk, video_bind).await.unwrap();
            }
        }
    }
    let decoded = receiver.await.unwrap();
    let mut measured = Vec::new();
    while let Some(l) = latencies.try_recv() {
        measured.push(l.message);
    }
    let (status, log) = rig.shut_down().await;
    assert!(status.success(), "{log}");
    assert!(
        decoded.len() >= PICTURES * PASSES * 9 / 10,
        "{} frames decoded of {} sent\n{log}",
        decoded.len(),
        PICTURES * PASSES
    );

    // Each decoded frame is its encoded picture up to compression, and they come in order.
    let mut sent_index = Vec::new();
    let mut pass = 0;
    let mut previous = None;
    for (_, frame) in &decoded {
        assert_eq!((frame.width, frame.height), (640, 480));
        let mat = skyhook_frames::frame_to_mat(frame).unwrap();
        let index = picture_index(&mat);
        assert!(index < PICTURES, "unreadable picture index {index}");
        if previous.is_some_and(|p| index <= p) {
            pass += 1;
        }
        previous = Some(index);
        let difference = mean_abs_difference(&mat, &source[index]);
        assert!(
            difference < 4.0,
            "decoded picture {index} differs from the encoded one by {difference:.1} grey levels"
        );
        sent_index.push(pass * PICTURES + index);
    }
    assert!(pass < PASSES, "frames out of order");

    // The bridge's figure for each frame (first datagram in → frame handed to the bus) cannot
    // exceed what this test sees (first datagram sent → frame received); 10 ms of slack, far
    // below a whole frame period (33 ms), which a pairing off by one picture would add.
    assert!(
        measured.len() + 12 >= decoded.len(),
        "{} latencies for {} frames",
        measured.len(),
        decoded.len()
    );
    let mut bridge_ms = Vec::new();
    let mut end_to_end_ms = Vec::new();
    // (frame, the bridge's figure, this test's, the bridge's resynchronisations) for each.
    let mut pairs = Vec::new();
    // The bridge's frame n (counted from 1; its decoder opens once here) is the n-th frame it
    // published: header seq n - 1. Paired by seq, not by the order this test received them, so
    // a frame the subscriber missed (the first ones can go out before the bridge's session has
    // heard of it) does not shift every later pair by one.
    let by_seq: std::collections::HashMap<u64, usize> = decoded
        .iter()
        .enumerate()
        .map(|(i, (_, frame))| (frame.header.seq, i))
        .collect();
    for latency in &measured {
        assert!(latency.latency_ms.is_finite() && latency.latency_ms >= 0.0);
        let Some(&i) = by_seq.get(&(latency.frame - 1)) else {
            continue;
        };
        let (received_at, _) = &decoded[i];
        let end_to_end = received_at
            .duration_since(sent_at[sent_index[i]])
            .as_secs_f64()
            * 1e3;
        pairs.push((
            latency.frame,
            latency.latency_ms,
            end_to_end,
            latency.resynchronised,
        ));
        bridge_ms.push(latency.latency_ms);
        end_to_end_ms.push(end_to_end);
    }
    assert!(
        pairs.len() + 12 >= decoded.len(),
        "only {} of {} frames paired with the bridge's latency",
        pairs.len(),
        decoded.len()
    );
    if let Some(bad) = pairs.iter().find(|p| p.1 > p.2 + 10.0) {
        let around: Vec<String> = pairs
            .iter()
            .filter(|p| p.0.abs_diff(bad.0) <= 5)
            .map(|p| format!("#{} {:.1}/{:.1} ms (resync {})", p.0, p.1, p.2, p.3))
            .collect();
        panic!(
            "frame {}: the bridge says {:.1} ms, but it reached this test {:.1} ms after it was \
             sent; bridge/test around it: {}; {} frames received, seq {:?}..{:?}",
            bad.0,
            bad.1,
            bad.2,
            around.join(", "),
            decoded.len(),
            decoded.first().map(|d| d.1.header.seq),
            decoded.last().map(|d| d.1.header.seq),
        );
    }
    let median = |v: &mut Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    println!(
        "video: {} frames decoded of {} sent; latency p50 {:.1} ms as the bridge measures it, {:.1} ms sender to subscriber",
        decoded.len(),
        PICTURES * PASSES,
        median(&mut bridge_ms),
        median(&mut end_to_end_ms),
    );
}
