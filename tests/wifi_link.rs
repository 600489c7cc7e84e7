//! Faults on the Wi-Fi hop (issue 22): the circle flown end to end through `tello-bridge` and
//! the simulator's Tello SDK peer on the wall clock, with a user-space relay impairing the UDP
//! link between them in both directions ([`wifi::WifiRelay`]): 30 ± 20 ms of delay with 5 % and
//! with 20 % datagram loss, and a 2 s blackout. The paper's method flies (the shipped latent
//! model and its adapter; the PID planner loses the payload through the bridge even on a
//! clean link, and a drone the failsafe has landed before the blackout would make its drift
//! a measure of nothing); vision reads the sim's camera from the bus.
//!
//! What a real Tello does when `rc` stops arriving (published reports: it holds the last `rc`
//! until a new one comes, and lands after 15 s of silence) the peer does too, so during a
//! blackout the drone flies on its last command: the test measures how far, and checks the
//! bridge's rules around it — no command past its time-to-live ever leaves the bridge as a
//! moving `rc`, and once the link is declared lost the bridge sends hover (so the first datagram
//! to get through stops the drone) and hover again first when the link is back.

use std::collections::BTreeMap;
use std::net::SocketAddr;
use std::time::Duration;

use skyhook_adapter::command_line::AdapterArgs;
use skyhook_bus::ClockMode;
use skyhook_frames::capture::SourceSpec;
use skyhook_integration_tests::wifi::{Counts, Impairment, SentRc, WifiRelay};
use skyhook_integration_tests::*;
use skyhook_msgs::keys::{CMD_FLIGHT, CMD_VEL, SIM_TRUTH, STATE, TRANSITION};
use skyhook_msgs::{
    DroneId, FlightAction, FlightCommand, Header, SimGroundTruth, Velocity3, VelocityCommand,
};
use skyhook_planner::command_line::{ControllerKind, PlannerArgs};
use skyhook_planner::reference::PathShape;
use skyhook_sim::command_line::SimArgs;
use skyhook_tello_bridge::command_line::BridgeArgs;
use skyhook_vision::command_line::VisionArgs;

/// Seconds of flight after the planner's first command.
const FLIGHT_S: u64 = 25;
const BLACKOUT_AT: Duration = Duration::from_secs(15);
const BLACKOUT: Duration = Duration::from_secs(2);
/// The drone's dead time plus its velocity loop's time constant, at the realistic lab's
/// upper bounds (0.5 s + 0.9 s): how long a last command acts after the link is back.
const REACTION: Duration = Duration::from_millis(1400);
/// Through a blackout the Tello flies its last rc, at most the envelope's 0.8 m/s × 1.84 on
/// every axis, for the blackout and one reaction after it: √3 × 1.47 m/s × 3.4 s.
const BLACKOUT_DRIFT_BOUND_M: f64 = 1.732_050_8 * 0.8 * 1.84 * 3.4;

/// Blackout flights flown at most, for one that is still flying when the blackout begins.
const BLACKOUT_FLIGHTS: usize = 3;

/// The realistic lab's Wi-Fi: 30 ± 20 ms one way.
fn wifi(loss: f64) -> Impairment {
    Impairment {
        delay: Duration::from_millis(30),
        jitter: Duration::from_millis(20),
        loss,
        blackout: None,
    }
}

struct Flown {
    /// `rc 20 0 0 0`s the bridge sent for the test's 300 ms command (about three at 10 Hz:
    /// the check of stale commands has something to check).
    last_word_rc: usize,
    /// When the planner's first command was stamped (ns): the flight counts from here.
    started_ns: u64,
    tracking_px: f64,
    scored: usize,
    /// Ground truth of the drone, by the sim's wall-clock stamp (ns).
    truth: Vec<(u64, SimGroundTruth)>,
    /// The planner's commands: wall-clock stamp (ns), time-to-live (ms).
    commands: Vec<(u64, u32)>,
    /// When `Land` was commanded (wall-clock stamps, ns).
    lands: Vec<u64>,
    /// Vision's observations: the frame's wall-clock stamp (ns) and whether the payload was
    /// found in it (what the planner's failsafe goes by).
    observations: Vec<(u64, bool)>,
    rc_sent: Vec<SentRc>,
    counts: (Counts, Counts),
    relay_started_ns: u64,
    /// When the test killed the planner (wall clock, ns): its failsafe acts no later.
    planner_killed_ns: u64,
    bridge_log: String,
}

impl Flown {
    /// Frames out of view since the flight started, and the seconds into it of the first and
    /// last of them.
    fn out_of_view(&self) -> usize {
        self.out_of_view_at().len()
    }

    fn out_of_view_at(&self) -> Vec<f64> {
        self.truth
            .iter()
            .filter(|(at, t)| *at >= self.started_ns && !t.projection.in_view)
            .map(|(at, _)| (at - self.started_ns) as f64 * 1e-9)
            .collect()
    }

    fn frames(&self) -> usize {
        self.truth
            .iter()
            .filter(|(at, _)| *at >= self.started_ns)
            .count()
    }

    /// Moving `rc`s the bridge sent when no command of the planner's was alive (stamped
    /// before and not past its TTL), with 5 ms for the order of the clock reads.
    fn stale_rc(&self) -> usize {
        let slack_ns = 5_000_000;
        self.rc_sent
            .iter()
            .filter(|(_, rc)| rc[..3] != [0, 0, 0])
            .filter(|(at, _)| {
                !self.commands.iter().any(|(stamp, ttl_ms)| {
                    *stamp <= at + slack_ns
                        && *at <= stamp + u64::from(*ttl_ms) * 1_000_000 + slack_ns
                })
            })
            .count()
    }

    /// How far the drone got from where it was when the blackout began to one reaction after
    /// its end.
    fn blackout_drift_m(&self) -> f64 {
        let start_ns = self.relay_started_ns + BLACKOUT_AT.as_nanos() as u64;
        let end_ns = start_ns + (BLACKOUT + REACTION).as_nanos() as u64;
        let (p0, p1) = (self.drone_at(start_ns), self.drone_at(end_ns));
        p0.iter()
            .zip(p1)
            .map(|(a, b)| (b - a).powi(2))
            .sum::<f64>()
            .sqrt()
    }

    /// Stretches of the flight in which vision found no payload (what the planner's failsafe
    /// goes by) that lasted past the failsafe's 3 s plus a tick, while the planner lived,
    /// without a `Land` commanded within them: (start, seconds). What vision sees after the
    /// test has killed the planner no failsafe can answer, so a stretch counts up to then.
    fn lost_without_failsafe(&self) -> Vec<(f64, f64)> {
        let limit_ns = 3_250_000_000;
        let mut stretches: Vec<(u64, u64)> = Vec::new();
        for (at, valid) in self
            .observations
            .iter()
            .filter(|(at, _)| (self.started_ns..self.planner_killed_ns).contains(at))
        {
            if *valid {
                continue;
            }
            match stretches.last_mut() {
                Some((_, end)) if at - *end < 200_000_000 => *end = *at,
                _ => stretches.push((*at, *at)),
            }
        }
        stretches
            .into_iter()
            .filter(|(start, end)| end - start > limit_ns)
            .filter(|(start, _)| {
                !self
                    .lands
                    .iter()
                    .any(|l| *l >= *start && *l <= start + limit_ns)
            })
            .map(|(start, end)| {
                (
                    (start - self.started_ns) as f64 * 1e-9,
                    (end - start) as f64 * 1e-9,
                )
            })
            .collect()
    }

    /// Where the drone was at `at_ns` (the first truth at or after it).
    fn drone_at(&self, at_ns: u64) -> [f64; 3] {
        self.truth
            .iter()
            .find(|(t, _)| *t >= at_ns)
            .map(|(_, t)| t.drone_position_m)
            .expect("truth covers the flight")
    }
}

/// The circle flown by the paper's method (the shipped latent model with its adapter) through
/// a hop impaired by `up` (bridge → drone) and `down` (drone → bridge).
#[allow(
    clippy::too_many_lines,
    reason = "one flight's processes, relay and checks, read top to bottom"
)]
async fn fly(up: Impairment, down: Impairment) -> Flown {
    let root = workspace_root();
    let hub = Hub::start().await;
    let drone = unique_drone("wifi");
    let camera = DroneId::new(format!("{}-lab", drone.as_str())).unwrap();
    let (peer_port, bridge_state_port) = (free_udp_port(), free_udp_port());
    let relay = WifiRelay::start(
        SocketAddr::from(([127, 0, 0, 1], peer_port)),
        SocketAddr::from(([127, 0, 0, 1], bridge_state_port)),
        up,
        down,
        7,
    )
    .await;
    let scenario = root.join("deploy/scenarios/realistic.toml");
    let tello = SimulatedTello::on_ports(
        &hub,
        &camera,
        &scenario,
        peer_port,
        relay.peer_state_port,
        SimArgs {
            seed: Some(11),
            ..SimArgs::default()
        },
    );
    let camera_bus = hub.join(&camera, ClockMode::Wall).await;
    let mut truths = record(&camera_bus, SIM_TRUTH).await;
    wait_alive(&camera_bus, &camera, "sim", Duration::from_secs(10)).await;
    let bus = hub.join(&drone, ClockMode::Wall).await;
    let mut transitions = record(&bus, TRANSITION).await;
    let mut commands = record(&bus, CMD_VEL).await;
    let mut flights = record(&bus, CMD_FLIGHT).await;
    // This test's own commands at the end, declared now so that the bridge has heard of them.
    let flight = bus.publisher(CMD_FLIGHT).await.unwrap();
    let velocity = bus.publisher(CMD_VEL).await.unwrap();
    let mut states = record(&bus, STATE).await;
    // The bridge talks to the peer through the relay.
    let bridge = NodeProcess::of_logged(
        &BridgeArgs {
            tello: relay.command_addr,
            state_bind: SocketAddr::from(([127, 0, 0, 1], bridge_state_port)),
            command_bind: SocketAddr::from(([127, 0, 0, 1], 0)),
            ..BridgeArgs::default()
        },
        &hub,
        &drone,
        ClockMode::Wall,
    );
    let vision = NodeProcess::of(
        &VisionArgs {
            source: SourceSpec::BusOf(camera.clone()),
            ..VisionArgs::default()
        },
        &hub,
        &drone,
        ClockMode::Wall,
    );
    let model = root.join("deploy/models/latent.skm");
    let adapter = NodeProcess::of(
        &AdapterArgs {
            model: Some(model.clone()),
            ..AdapterArgs::default()
        },
        &hub,
        &drone,
        ClockMode::Wall,
    );
    let planner = NodeProcess::of(
        &PlannerArgs {
            controller: ControllerKind::Latent,
            model: Some(model),
            path: PathShape::Circle,
            ..PlannerArgs::default()
        },
        &hub,
        &drone,
        ClockMode::Wall,
    );
    // The flight counts from the planner's first command.
    let first = commands
        .recv_timeout(Duration::from_secs(30))
        .await
        .expect("the planner commands within 30 s");
    let mut flown_commands = vec![(
        first.message.header.stamp.wall_time_ns,
        first.message.ttl_ms,
    )];
    // 5 s in, this test takes control and sends one moving command of 300 ms, then nothing
    // for a second: the bridge must stop flying it when its time-to-live runs out, whatever the
    // link does. Then it hands control back.
    tokio::time::sleep(Duration::from_secs(5)).await;
    let probe = |action| FlightCommand {
        header: Header::default(),
        action,
        sender: "test/last-word".into(),
    };
    flight
        .publish(probe(FlightAction::TakeControl))
        .await
        .unwrap();
    // Two keys, no order between them: the hand-over first.
    tokio::time::sleep(Duration::from_millis(200)).await;
    let last_word = VelocityCommand {
        header: Header::default(),
        tick: 0,
        velocity: Velocity3 {
            x_mps: 0.2,
            y_mps: 0.0,
            z_mps: 0.0,
        },
        yaw_rate_radps: 0.0,
        ttl_ms: 300,
        sender: "test/last-word".into(),
    };
    let stamp = bus.clock().stamp();
    velocity.publish_stamped(last_word, stamp).await.unwrap();
    flown_commands.push((stamp.wall_time_ns, 300));
    let last_word_ns = stamp.wall_time_ns;
    tokio::time::sleep(Duration::from_secs(1)).await;
    flight
        .publish(probe(FlightAction::ReleaseControl))
        .await
        .unwrap();
    tokio::time::sleep(Duration::from_secs(FLIGHT_S - 6)).await;

    // The planner dies without a word (no hover on the way out): its last command stops
    // flying by its time-to-live.
    let planner_killed_ns = bus.clock().stamp().wall_time_ns;
    nix::sys::signal::kill(
        nix::unistd::Pid::from_raw(planner.pid() as i32),
        nix::sys::signal::Signal::SIGKILL,
    )
    .unwrap();
    tokio::time::sleep(Duration::from_secs(1)).await;
    let _ = planner.stop().await;
    tokio::time::sleep(Duration::from_millis(1500)).await;
    adapter.stop().await;
    vision.stop().await;
    bridge.interrupt();
    let (_, bridge_log) = bridge.finish(Duration::from_secs(30)).await;
    tello.sim.stop().await;
    while let Some(c) = commands.try_recv() {
        flown_commands.push((c.message.header.stamp.wall_time_ns, c.message.ttl_ms));
    }
    let lands = std::iter::from_fn(|| flights.try_recv())
        .filter(|f| f.message.action == FlightAction::Land)
        .map(|f| f.message.header.stamp.wall_time_ns)
        .collect();
    let observations = std::iter::from_fn(|| states.try_recv())
        .map(|s| (s.message.frame_stamp.wall_time_ns, s.message.valid))
        .collect();
    let mut states = BTreeMap::new();
    while let Some(t) = transitions.try_recv() {
        add_transition(&mut states, &t.message);
    }
    let mut truth = Vec::new();
    while let Some(t) = truths.try_recv() {
        truth.push((t.message.header.stamp.wall_time_ns, t.message));
    }
    let (tracking_px, scored) = circle_tracking_error_px(&states);
    let rc_sent = relay.rc_sent();
    let last_word_rc = rc_sent
        .iter()
        .filter(|(at, rc)| (last_word_ns..last_word_ns + 1_000_000_000).contains(at) && rc[0] == 20)
        .count();
    let flown = Flown {
        last_word_rc,
        started_ns: flown_commands[0].0,
        tracking_px,
        scored,
        truth,
        commands: flown_commands,
        lands,
        observations,
        rc_sent,
        counts: relay.counts(),
        relay_started_ns: relay.started_unix_ns,
        planner_killed_ns,
        bridge_log,
    };
    drop(relay);
    bus.close().await;
    camera_bus.close().await;
    hub.close().await;
    flown
}

fn report(name: &str, f: &Flown) {
    let (up, down) = f.counts;
    println!(
        "{name}: {:.1} px over {} scored ticks, {} of {} frames out of view (at {}), {} rc sent ({} moving with no live command, {} for the last 300 ms command); \
         up {}/{} lost/{} blacked out, down {}/{} lost/{} blacked out (delivered/lost/blackout)",
        f.tracking_px,
        f.scored,
        f.out_of_view(),
        f.frames(),
        match f.out_of_view_at()[..] {
            [] => "–".to_owned(),
            [first, .., last] => format!("{first:.1}–{last:.1} s"),
            [only] => format!("{only:.1} s"),
        },
        f.rc_sent.len(),
        f.stale_rc(),
        f.last_word_rc,
        up.delivered,
        up.lost,
        up.blacked_out,
        down.delivered,
        down.lost,
        down.blacked_out
    );
}

/// The flights run one at a time: two at once would share the machine's two cores.
static SERIAL: tokio::sync::Mutex<()> = tokio::sync::Mutex::const_new(());

/// The bridge's rules through a bad link (run in CI): with 20 % of the datagrams lost each way
/// and through a 2 s blackout, no moving `rc` leaves the bridge without a live command; the
/// blackout is noticed, hover goes out while the link is lost and first when it is back; the
/// drone's drift in the blackout stays within what its last `rc` can do (measured on a flight
/// whose drone is still up when the blackout begins: one the failsafe landed earlier is
/// flown again, at most three in all); while the planner runs, vision never goes without the
/// payload past the failsafe's 3 s without the planner landing the drone.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn through_a_lossy_wifi_hop_and_a_blackout_no_stale_command_flies_and_the_drift_is_bounded() {
    let _serial = SERIAL.lock().await;
    let very_lossy = fly(wifi(0.20), wifi(0.20)).await;
    report("30 ± 20 ms, 20 % lost", &very_lossy);
    let blackout = Impairment {
        blackout: Some((BLACKOUT_AT, BLACKOUT)),
        ..wifi(0.0)
    };
    // The drift is measured on a drone that flies into the blackout. One the failsafe has
    // landed before it (the payload lost for 3 s: the wall-clock latent controller on two
    // shared cores loses it in some flights, and landing is then the right answer, which the
    // checks below hold it to) measures nothing, and its flight is flown again, at most
    // BLACKOUT_FLIGHTS times in all. The bridge's rules are checked on every flight flown.
    let mut landed_early = Vec::new();
    let dark = loop {
        let dark = fly(blackout, blackout).await;
        report("30 ± 20 ms, 2 s blackout", &dark);
        let at_blackout = dark.drone_at(dark.relay_started_ns + BLACKOUT_AT.as_nanos() as u64);
        if at_blackout[2] > 0.2 {
            break dark;
        }
        println!(
            "the drone was down when the blackout began ({at_blackout:?}): its drift measures nothing; flying again"
        );
        landed_early.push(dark);
        assert!(
            landed_early.len() < BLACKOUT_FLIGHTS,
            "in {BLACKOUT_FLIGHTS} flights the drone was never flying when the blackout began"
        );
    };
    let drift_m = dark.blackout_drift_m();
    println!("blackout: the drone moved {drift_m:.2} m from its start to 1.4 s after its end");

    let flown = [("20 %", &very_lossy), ("blackout", &dark)]
        .into_iter()
        .chain(
            landed_early
                .iter()
                .map(|f| ("blackout, landed before it", f)),
        );
    for (name, f) in flown {
        assert_eq!(
            f.stale_rc(),
            0,
            "{name}: the bridge sent a moving rc with no live command"
        );
        assert!(
            f.last_word_rc > 0,
            "{name}: the bridge never flew the test's last command"
        );
        assert_eq!(
            f.lost_without_failsafe(),
            [],
            "{name}: no payload found past the failsafe's time and no landing (start s, length s)"
        );
    }
    assert!(
        drift_m <= BLACKOUT_DRIFT_BOUND_M,
        "the drone drifted {drift_m:.2} m in the blackout (bound {BLACKOUT_DRIFT_BOUND_M:.2})"
    );
    assert!(
        dark.bridge_log.contains("link lost"),
        "the bridge did not notice the blackout:\n{}",
        dark.bridge_log
    );
    assert!(
        dark.bridge_log.contains("hovering"),
        "the bridge did not hover first when the link came back:\n{}",
        dark.bridge_log
    );
}

/// The circle through a Wi-Fi hop of 30 ± 20 ms and 5 % loss each way, flown by the paper's
/// method, against the same flight through a clean hop: the payload in view throughout, the
/// tracking error within 1.5 × the clean flight's. Not run in CI: wall-clock flights race
/// real time (four fault-free wall-clock flights of the latent controller spread 26–48 px on
/// this 2-core machine, nearly 2 × from timing alone; docs/RELIABILITY.md); run by hand with
/// `cargo test --workspace --test wifi_link -- --ignored --nocapture`.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
#[ignore = "wall-clock tracking comparison; run by hand"]
async fn the_circle_through_a_wifi_hop_with_5_percent_loss_tracks_within_1_5_times_a_clean_hop() {
    let _serial = SERIAL.lock().await;
    let clean = fly(Impairment::NONE, Impairment::NONE).await;
    report("unimpaired", &clean);
    let lossy = fly(wifi(0.05), wifi(0.05)).await;
    report("30 ± 20 ms, 5 % lost", &lossy);
    for (name, f) in [("unimpaired", &clean), ("5 %", &lossy)] {
        assert_eq!(
            f.stale_rc(),
            0,
            "{name}: the bridge sent a moving rc with no live command"
        );
        assert_eq!(f.out_of_view(), 0, "{name}: the payload left the view");
    }
    assert!(
        lossy.tracking_px <= 1.5 * clean.tracking_px,
        "5 % lost: {:.1} px against {:.1} unimpaired",
        lossy.tracking_px,
        clean.tracking_px
    );
}
