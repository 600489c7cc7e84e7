//! A flood of malformed payloads: subscribers drop and count them and keep serving valid ones.

use std::time::Duration;

use skyhook_bus::{ClockMode, Delivery};
use skyhook_integration_tests::*;
use skyhook_msgs::keys::{CAMERA_FRAME, CMD_VEL, STATE};
use skyhook_msgs::*;
use skyhook_vision::command_line::VisionArgs;

fn command(tick: u64) -> VelocityCommand {
    VelocityCommand {
        header: Header::default(),
        tick,
        velocity: Velocity3 {
            x_mps: 0.1,
            y_mps: 0.0,
            z_mps: 0.0,
        },
        yaw_rate_radps: 0.0,
        ttl_ms: 500,
        sender: "test/0".to_owned(),
    }
}

/// Every kind of bad payload: garbage, truncations, another schema version, NaN, infinity,
/// trailing bytes, an overlong varint.
fn bad_payloads(valid: &[u8]) -> Vec<Vec<u8>> {
    let mut bad = vec![vec![], vec![0xff; 7], b"not postcard at all".to_vec()];
    for cut in [1, valid.len() / 2, valid.len() - 1] {
        bad.push(valid[..cut].to_vec());
    }
    let mut other_version = command(0);
    other_version.header.schema_version = SCHEMA_VERSION + 1;
    bad.push(encode(&other_version).unwrap());
    for number in [f64::NAN, f64::INFINITY] {
        let mut c = command(0);
        c.velocity.x_mps = number;
        bad.push(encode(&c).unwrap());
    }
    let mut trailing = valid.to_vec();
    trailing.push(0);
    bad.push(trailing);
    // The default header (4 bytes), then an overlong varint where the tick should be.
    let mut overlong = valid[..4].to_vec();
    overlong.extend_from_slice(&[0xff; 12]);
    bad.push(overlong);
    bad
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn typed_subscriber_counts_bad_payloads_and_delivers_every_valid_one() {
    let hub = Hub::start().await;
    let drone = unique_drone("flood");
    let receiver = hub.join(&drone, ClockMode::Wall).await;
    let sender = hub.join(&drone, ClockMode::Wall).await;
    let mut commands = receiver.subscriber(CMD_VEL, Delivery::FIFO).await.unwrap();
    let publisher = sender.publisher(CMD_VEL).await.unwrap();
    assert!(
        publisher
            .wait_for_subscribers(Duration::from_secs(10))
            .await
    );

    let valid = encode(&command(0)).unwrap();
    let bad = bad_payloads(&valid);
    let rounds = 50;
    for round in 0..rounds {
        for payload in &bad {
            publisher.put_bytes(payload.clone()).await.unwrap();
        }
        publisher.publish(command(round)).await.unwrap();
    }
    let mut ticks = Vec::new();
    while ticks.len() < rounds as usize {
        let r = commands
            .recv_timeout(Duration::from_secs(10))
            .await
            .expect("every valid command arrives");
        ticks.push(r.message.tick);
    }
    assert_eq!(
        ticks,
        (0..rounds).collect::<Vec<_>>(),
        "valid commands in order, none lost"
    );
    // Give the last bad payloads time to be counted.
    let expected = (rounds as usize * bad.len()) as u64;
    let deadline = tokio::time::Instant::now() + Duration::from_secs(5);
    while commands.stats().rejected() < expected && tokio::time::Instant::now() < deadline {
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    assert_eq!(commands.stats().rejected(), expected);
    assert_eq!(commands.stats().accepted(), rounds);
    sender.close().await;
    receiver.close().await;
    hub.close().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn vision_process_keeps_tracking_through_a_flood_of_malformed_frames() {
    let hub = Hub::start().await;
    let drone = unique_drone("vision-flood");
    let bus = hub.join(&drone, ClockMode::Wall).await;
    let mut states = bus.subscriber(STATE, Delivery::FIFO).await.unwrap();
    let frames = bus.publisher(CAMERA_FRAME).await.unwrap();
    let vision = NodeProcess::of(&VisionArgs::default(), &hub, &drone, ClockMode::Wall);
    wait_alive(&bus, &drone, "vision", Duration::from_secs(10)).await;
    assert!(frames.wait_for_subscribers(Duration::from_secs(10)).await);

    // A valid grey frame, and broken ones: sizes that disagree with the data, garbage.
    let good = CameraFrame {
        header: Header::default(),
        tick: 0,
        width: 64,
        height: 48,
        encoding: PixelEncoding::Bgr8,
        stride_bytes: 64 * 3,
        data: vec![128; 64 * 48 * 3],
    };
    let mut short = good.clone();
    short.data.truncate(100);
    let mut wrong_stride = good.clone();
    wrong_stride.stride_bytes = 10;
    let mut huge = good.clone();
    huge.width = 100_000;
    let broken: Vec<Vec<u8>> = vec![
        encode(&short).unwrap(),
        encode(&wrong_stride).unwrap(),
        encode(&huge).unwrap(),
        vec![0u8; 1000],
        encode(&good).unwrap()[..50].to_vec(),
    ];
    let rounds = 30;
    for round in 0..rounds {
        for payload in &broken {
            frames.put_bytes(payload.clone()).await.unwrap();
        }
        let mut frame = good.clone();
        frame.tick = round;
        frames.publish(frame).await.unwrap();
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    let mut answered = Vec::new();
    while answered.len() < rounds as usize {
        let r = states
            .recv_timeout(Duration::from_secs(10))
            .await
            .expect("an observation per valid frame");
        assert!(!r.message.valid, "a grey frame has no payload");
        answered.push(r.message.tick);
    }
    assert_eq!(answered, (0..rounds).collect::<Vec<_>>());
    assert!(
        is_alive(&bus, &drone, "vision").await,
        "vision still on the bus"
    );
    assert!(
        vision.stop().await.success(),
        "vision exits cleanly after the flood"
    );
    bus.close().await;
    hub.close().await;
}
