//! The access-controlled profile (`deploy/zenoh/secure/`): every session is a TLS client of a
//! hub that checks client certificates; a publisher without the right to command the drone is
//! not obeyed, one with the planner's certificate is; telemetry from anyone but the bridge's
//! certificate never reaches a subscriber; a client without a certificate of the profile's CA
//! (none, or a self-made one claiming to be the planner) cannot join at all.

use std::path::Path;
use std::time::Duration;

use skyhook_bus::command_line::NodeArgs;
use skyhook_bus::{Bus, BusArgs, ClockMode, ClockRole, Delivery};
use skyhook_integration_tests::*;
use skyhook_msgs::keys::{CMD_VEL, SIM_TRUTH, TELEMETRY};
use skyhook_msgs::*;
use skyhook_sim::command_line::SimArgs;

/// The secure profile's session config of `identity` (node, planner or bridge).
fn secure_config(identity: &str) -> std::path::PathBuf {
    workspace_root().join(format!("deploy/zenoh/secure/{identity}.json5"))
}

/// Opens a session with the Zenoh config at `config`.
async fn try_join(hub: &Hub, drone: &DroneId, config: &Path, name: &str) -> Result<Bus, String> {
    let args = BusArgs {
        zenoh_config: Some(config.to_owned()),
        ..BusArgs::connecting_to(drone.clone(), &hub.endpoint, ClockMode::Wall)
    };
    tokio::time::timeout(
        Duration::from_secs(15),
        Bus::open(&args, name, ClockRole::Follower),
    )
    .await
    .map_err(|_| "no answer in 15 s".to_owned())?
    .map_err(|e| format!("{e:#}"))
}

/// A session of the secure profile with the certificate of `identity`.
async fn join(hub: &Hub, drone: &DroneId, identity: &str, name: &str) -> Bus {
    try_join(hub, drone, &secure_config(identity), name)
        .await
        .unwrap_or_else(|e| panic!("{name} joins: {e}"))
}

/// Commands +0.4 m/s sideways for 2 s from `bus`; returns the fastest sideways speed the
/// sim's drone reached meanwhile.
async fn command_and_watch(
    bus: &Bus,
    truths: &mut skyhook_bus::TypedSubscriber<SimGroundTruth>,
    first_tick: u64,
) -> f64 {
    let commands = bus.publisher(CMD_VEL).await.unwrap();
    let mut fastest: f64 = 0.0;
    for tick in first_tick..first_tick + 20 {
        commands
            .publish(VelocityCommand {
                header: Header::default(),
                tick,
                velocity: Velocity3 {
                    x_mps: 0.4,
                    y_mps: 0.0,
                    z_mps: 0.0,
                },
                yaw_rate_radps: 0.0,
                ttl_ms: 500,
                sender: "test/0".to_owned(),
            })
            .await
            .unwrap();
        let until = tokio::time::Instant::now() + Duration::from_millis(100);
        while let Ok(Some(t)) = tokio::time::timeout_at(until, truths.recv()).await {
            fastest = fastest.max(t.message.drone_velocity_mps[0].abs());
        }
    }
    fastest
}

/// A subscription to the sim's truth that has delivered: truth must be flowing before speeds
/// are judged on it. Once a run saw none at all in either phase (0.000 m/s twice, where hover
/// noise alone gives about 0.01), the subscription not yet through the hub while the other
/// test's handshakes loaded the cores; and a subscription waited on for 15 s has got nothing
/// while the sim published at 30 Hz (2 of 10 runs on a 2-core machine, the cause not yet
/// found). So the subscription is declared again every 5 s, three times at most; each attempt
/// that gets nothing is printed.
async fn truth_flowing(observer: &Bus) -> skyhook_bus::TypedSubscriber<SimGroundTruth> {
    for attempt in 1..=3 {
        let mut truths = observer
            .subscriber(SIM_TRUTH, Delivery::Fifo { capacity: 4096 })
            .await
            .unwrap();
        match tokio::time::timeout(Duration::from_secs(5), truths.recv()).await {
            Ok(Some(_)) => return truths,
            Ok(None) => panic!("the truth subscription closed"),
            Err(_) => eprintln!(
                "attempt {attempt}: no truth within 5 s; declaring the subscription again"
            ),
        }
    }
    panic!("the sim's truth did not reach the observer in three 5 s attempts");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn only_the_planner_commands_and_only_the_bridge_reports_telemetry() {
    let hub = Hub::start_with_config("deploy/zenoh/secure/hub.json5").await;
    let drone = unique_drone("acl");
    let mut sim = tokio::process::Command::new(bin_path(SimArgs::PROGRAM))
        .current_dir(workspace_root())
        .env("SKYHOOK_CONNECT", &hub.endpoint)
        .env("SKYHOOK_DRONE", drone.as_str())
        .env("SKYHOOK_CLOCK", "wall")
        .env("SKYHOOK_ZENOH_CONFIG", secure_config("bridge"))
        .env("RUST_LOG", "warn")
        .kill_on_drop(true)
        .spawn()
        .unwrap();
    let observer = join(&hub, &drone, "node", "observer").await;
    wait_alive(&observer, &drone, "sim", Duration::from_secs(20)).await;
    let mut truths = truth_flowing(&observer).await;
    let mut telemetry = observer
        .subscriber(TELEMETRY, Delivery::Fifo { capacity: 4096 })
        .await
        .unwrap();

    // A node of the deployment (a valid certificate, CN=node) without the planner's right:
    // commands and fake telemetry.
    let rogue = join(&hub, &drone, "node", "rogue").await;
    let fake = rogue.publisher(TELEMETRY).await.unwrap();
    for _ in 0..5 {
        fake.publish(Telemetry {
            header: Header::default(),
            link: LinkState::Connected,
            flying: true,
            pitch_deg: 0.0,
            roll_deg: 0.0,
            yaw_deg: 0.0,
            velocity: Velocity3::ZERO,
            height_m: 1.0,
            tof_m: 1.0,
            flight_time_s: 1.0,
            battery_pct: 7,
            temperature_c: 40.0,
        })
        .await
        .unwrap();
    }
    let rogue_speed = command_and_watch(&rogue, &mut truths, 1).await;
    // The planner's identity: obeyed.
    let planner = join(&hub, &drone, "planner", "planner").await;
    let planner_speed = command_and_watch(&planner, &mut truths, 100).await;
    println!("drone speed: {rogue_speed:.3} m/s under the rogue, {planner_speed:.3} m/s under the planner");
    // Without commands the drone hovers; its velocity is the hold's drift (σ 0.02 m/s) and
    // noise (σ 0.01 m/s): 0.1 m/s is five drift σ.
    assert!(
        rogue_speed < 0.1,
        "the rogue's commands moved the drone to {rogue_speed} m/s"
    );
    // 2 s of 0.4 m/s through a 0.2 s velocity loop (with its 0.1 s delay) reaches ~0.4.
    assert!(
        planner_speed > 0.3,
        "the planner's commands were not obeyed: {planner_speed} m/s"
    );
    // Everything that came on `telemetry` meanwhile (it keeps coming at 10 Hz).
    let mut reports = 0;
    while let Some(t) = telemetry.try_recv() {
        assert_ne!(
            t.message.battery_pct, 7,
            "the rogue's telemetry got through"
        );
        reports += 1;
    }
    assert!(
        reports > 10,
        "the sim's own telemetry arrives: {reports} reports"
    );

    let _ = sim.kill().await;
    for bus in [planner, rogue, observer] {
        bus.close().await;
    }
    hub.close().await;
}

/// A client config like the node's, with `certificate` and `key` (absolute paths) or none.
fn client_config(
    dir: &Path,
    name: &str,
    certificate: Option<(&Path, &Path)>,
) -> std::path::PathBuf {
    let ca = workspace_root().join("deploy/zenoh/secure/certs/ca.pem");
    let identity = match certificate {
        Some((cert, key)) => format!(
            "enable_mtls: true, connect_certificate: {:?}, connect_private_key: {:?},",
            cert.display().to_string(),
            key.display().to_string()
        ),
        None => String::new(),
    };
    let text = format!(
        r#"{{
  mode: "client",
  connect: {{ endpoints: [], timeout_ms: {{ client: 0 }}, exit_on_failure: {{ client: true }} }},
  scouting: {{ multicast: {{ enabled: false }}, gossip: {{ enabled: false }} }},
  transport: {{ link: {{ tls: {{ root_ca_certificate: {ca:?}, {identity} }} }} }},
}}"#,
        ca = ca.display().to_string(),
    );
    let path = dir.join(format!("{name}.json5"));
    std::fs::write(&path, text).unwrap();
    path
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_client_without_a_certificate_of_the_profile_cannot_join() {
    let hub = Hub::start_with_config("deploy/zenoh/secure/hub.json5").await;
    let drone = unique_drone("acl-tls");
    let dir = fresh_temp_dir("acl-tls");
    // No client certificate: the hub's mutual TLS refuses the link.
    let anonymous = client_config(&dir, "anonymous", None);
    let refused = try_join(&hub, &drone, &anonymous, "anonymous").await;
    println!("no certificate: {:?}", refused.as_ref().err());
    assert!(refused.is_err(), "a client without a certificate joined");
    // A self-made CA's certificate claiming to be the planner: refused as well.
    let forged_dir = &dir.join("forged");
    let made = std::process::Command::new(workspace_root().join("deploy/zenoh/secure/make-certs"))
        .arg(forged_dir.as_os_str())
        .arg("2")
        .output()
        .expect("make-certs runs (it needs openssl)");
    assert!(
        made.status.success(),
        "make-certs: {}",
        String::from_utf8_lossy(&made.stderr)
    );
    let forged = client_config(
        &dir,
        "forged",
        Some((
            &forged_dir.join("planner.pem"),
            &forged_dir.join("planner-key.pem"),
        )),
    );
    let refused = try_join(&hub, &drone, &forged, "forged-planner").await;
    println!("forged planner certificate: {:?}", refused.as_ref().err());
    assert!(refused.is_err(), "a forged planner certificate joined");
    // The profile's own certificate of the same shape joins (so the refusals are the
    // certificates', not the config's).
    let genuine = client_config(
        &dir,
        "genuine",
        Some((
            &workspace_root().join("deploy/zenoh/secure/certs/planner.pem"),
            &workspace_root().join("deploy/zenoh/secure/certs/planner-key.pem"),
        )),
    );
    let joined = try_join(&hub, &drone, &genuine, "planner")
        .await
        .expect("the genuine planner joins");
    joined.close().await;
    hub.close().await;
    let _ = std::fs::remove_dir_all(&dir);
}
