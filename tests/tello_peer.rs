//! The simulator as a Tello SDK 2.0 peer on loopback UDP.

use std::net::SocketAddr;
use std::time::Duration;

use skyhook_bus::ClockMode;
use skyhook_integration_tests::*;
use skyhook_sim::command_line::SimArgs;
use tokio::net::UdpSocket;

/// These tests check timing; they run one at a time so that parallel tests on a small
/// machine do not skew each other.
static SERIAL: tokio::sync::Mutex<()> = tokio::sync::Mutex::const_new(());

struct Client {
    socket: UdpSocket,
    drone: SocketAddr,
    state: UdpSocket,
}

impl Client {
    async fn ask(&self, text: &str, timeout: Duration) -> Option<String> {
        self.socket
            .send_to(text.as_bytes(), self.drone)
            .await
            .unwrap();
        let mut buf = [0u8; 256];
        match tokio::time::timeout(timeout, self.socket.recv_from(&mut buf)).await {
            Ok(Ok((n, _))) => Some(String::from_utf8_lossy(&buf[..n]).into_owned()),
            _ => None,
        }
    }

    async fn send(&self, text: &str) {
        self.socket
            .send_to(text.as_bytes(), self.drone)
            .await
            .unwrap();
    }

    /// The newest state string's field, waiting for one to arrive.
    async fn state_field(&self, field: &str) -> f64 {
        let mut buf = [0u8; 512];
        // Skip the backlog: the freshest string is the last one queued.
        let mut newest = None;
        while let Ok((n, _)) = self.state.try_recv_from(&mut buf) {
            newest = Some(String::from_utf8_lossy(&buf[..n]).into_owned());
        }
        let text = match newest {
            Some(text) => text,
            None => {
                let (n, _) =
                    tokio::time::timeout(Duration::from_secs(2), self.state.recv_from(&mut buf))
                        .await
                        .expect("a state string within 2 s")
                        .unwrap();
                String::from_utf8_lossy(&buf[..n]).into_owned()
            }
        };
        text.split(';')
            .find_map(|kv| kv.strip_prefix(&format!("{field}:")))
            .unwrap_or_else(|| panic!("no {field} in {text:?}"))
            .trim()
            .parse()
            .unwrap()
    }
}

/// Starts a sim with the SDK peer and `sim`'s other options; with `handshake`, waits until it
/// answers `command`.
async fn start(sim: SimArgs, handshake: bool) -> (Hub, NodeProcess, Client) {
    let hub = Hub::start().await;
    let drone = unique_drone("peer");
    let state = UdpSocket::bind("127.0.0.1:0").await.unwrap();
    let state_port = state.local_addr().unwrap().port();
    let scenario = workspace_root().join("tests/scenarios/landed.toml");
    let tello = SimulatedTello::sending_state_to(&hub, &drone, &scenario, state_port, sim);
    let client = Client {
        socket: UdpSocket::bind("127.0.0.1:0").await.unwrap(),
        drone: tello.command_addr(),
        state,
    };
    let sim = tello.sim;
    let bus = hub.join(&drone, ClockMode::Wall).await;
    wait_alive(&bus, &drone, "sim", Duration::from_secs(10)).await;
    bus.close().await;
    if handshake {
        let deadline = tokio::time::Instant::now() + Duration::from_secs(10);
        while client
            .ask("command", Duration::from_millis(200))
            .await
            .as_deref()
            != Some("ok")
        {
            assert!(
                tokio::time::Instant::now() < deadline,
                "the SDK peer never answered `command`"
            );
        }
    }
    (hub, sim, client)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn peer_speaks_the_sdk_flies_rc_and_lands_on_its_watchdog() {
    let _serial = SERIAL.lock().await;
    let (hub, sim, c) = start(
        SimArgs {
            tello_watchdog_s: 2.0,
            ..SimArgs::default()
        },
        true,
    )
    .await;
    assert_eq!(
        c.ask("command", Duration::from_secs(1)).await.as_deref(),
        Some("ok")
    );
    let battery: u32 = c
        .ask("battery?", Duration::from_secs(1))
        .await
        .unwrap()
        .parse()
        .unwrap();
    assert!(battery <= 100);
    assert_eq!(
        c.ask("rc 500 0 0 0", Duration::from_secs(1))
            .await
            .as_deref(),
        Some("error")
    );
    assert_eq!(
        c.ask("flip l", Duration::from_secs(1)).await.as_deref(),
        Some("error")
    );
    assert_eq!(c.state_field("h").await, 0.0, "landed at the start");

    assert_eq!(
        c.ask("takeoff", Duration::from_secs(10)).await.as_deref(),
        Some("ok"),
        "answered once airborne"
    );
    assert!(c.state_field("h").await >= 85.0);

    // rc a = 50: half stick to the right, 0.5 m/s with the default rc gain; keep it alive.
    for _ in 0..15 {
        c.send("rc 50 0 0 0").await;
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    let vgy = c.state_field("vgy").await;
    assert!(
        (vgy - 50.0).abs() < 10.0,
        "lateral speed {vgy} cm/s for rc 50"
    );
    c.send("rc 0 0 0 0").await;

    // Silence: after the 2 s watchdog the drone lands by itself.
    let deadline = tokio::time::Instant::now() + Duration::from_secs(10);
    loop {
        if c.state_field("h").await < 2.0 {
            break;
        }
        assert!(
            tokio::time::Instant::now() < deadline,
            "never landed after the watchdog"
        );
    }
    assert!(sim.stop().await.success());
    hub.close().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn peer_ignores_commands_before_sdk_mode() {
    let _serial = SERIAL.lock().await;
    let (hub, sim, c) = start(SimArgs::default(), false).await;
    assert_eq!(
        c.ask("takeoff", Duration::from_millis(500)).await,
        None,
        "no answer before `command`"
    );
    assert_eq!(
        c.ask("command", Duration::from_secs(1)).await.as_deref(),
        Some("ok")
    );
    assert_eq!(
        c.state_field("h").await,
        0.0,
        "the takeoff before SDK mode was ignored"
    );
    assert!(sim.stop().await.success());
    hub.close().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn peer_can_drop_every_reply() {
    let _serial = SERIAL.lock().await;
    let (hub, sim, c) = start(
        SimArgs {
            tello_reply_loss: 1.0,
            ..SimArgs::default()
        },
        false,
    )
    .await;
    for _ in 0..5 {
        assert_eq!(
            c.ask("command", Duration::from_millis(300)).await,
            None,
            "every reply dropped"
        );
    }
    assert!(sim.stop().await.success());
    hub.close().await;
}
