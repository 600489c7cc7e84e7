//! Real node processes exchange typed messages over Zenoh on loopback.

use std::time::Duration;

use skyhook_bus::{ClockMode, Delivery};
use skyhook_integration_tests::*;
use skyhook_msgs::keys::{CAMERA_FRAME, SIM_TRUTH, STATE, TELEMETRY};
use skyhook_msgs::{LinkState, PixelEncoding};
use skyhook_sim::command_line::SimArgs;
use skyhook_vision::command_line::VisionArgs;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sim_and_vision_processes_exchange_frames_and_observations() {
    let hub = Hub::start().await;
    let drone = unique_drone("exchange");
    let bus = hub.join(&drone, ClockMode::Wall).await;
    let mut frames = bus.subscriber(CAMERA_FRAME, Delivery::FIFO).await.unwrap();
    let mut truths = bus.subscriber(SIM_TRUTH, Delivery::FIFO).await.unwrap();
    let mut states = bus.subscriber(STATE, Delivery::FIFO).await.unwrap();
    let mut telemetry = bus.subscriber(TELEMETRY, Delivery::FIFO).await.unwrap();

    let sim = NodeProcess::of(&SimArgs::default(), &hub, &drone, ClockMode::Wall);
    let vision = NodeProcess::of(&VisionArgs::default(), &hub, &drone, ClockMode::Wall);
    wait_alive(&bus, &drone, "sim", Duration::from_secs(10)).await;
    wait_alive(&bus, &drone, "vision", Duration::from_secs(10)).await;

    // Frames from the sim process: the camera's size and encoding, numbered in order.
    let frame = frames
        .recv_timeout(Duration::from_secs(10))
        .await
        .expect("a frame")
        .message;
    assert_eq!(
        (frame.width, frame.height, frame.encoding),
        (640, 480, PixelEncoding::Bgr8)
    );
    assert_eq!(frame.data.len(), 640 * 480 * 3);
    let next = frames
        .recv_timeout(Duration::from_secs(2))
        .await
        .expect("another frame")
        .message;
    assert!(next.header.seq > frame.header.seq);

    let telemetry = telemetry
        .recv_timeout(Duration::from_secs(5))
        .await
        .expect("telemetry")
        .message;
    assert_eq!(telemetry.link, LinkState::Simulated);
    assert!(telemetry.flying);

    // Observations from the vision process: valid, and where the sim says the payload is.
    let mut truth_by_frame = std::collections::HashMap::new();
    let mut checked = 0;
    let deadline = tokio::time::Instant::now() + Duration::from_secs(15);
    while checked < 20 && tokio::time::Instant::now() < deadline {
        while let Some(t) = truths.try_recv() {
            truth_by_frame.insert(t.message.frame_seq, t.message.projection);
        }
        let Some(observation) = states.recv_timeout(Duration::from_secs(2)).await else {
            continue;
        };
        let observation = observation.message;
        while let Some(t) = truths.try_recv() {
            truth_by_frame.insert(t.message.frame_seq, t.message.projection);
        }
        let Some(truth) = truth_by_frame.get(&observation.frame_seq) else {
            continue;
        };
        assert!(truth.in_view);
        // The gate trusts the track after a few consistent frames; from then on it must hold.
        if !observation.valid && checked == 0 {
            continue;
        }
        assert!(
            observation.valid,
            "vision lost the payload in frame {}",
            observation.frame_seq
        );
        // A few pixels: blur, noise and pixel-grid effects on a ~16 px blob.
        let error_px = (observation.u_px - truth.u_px).hypot(observation.v_px - truth.v_px);
        assert!(
            error_px < 2.0,
            "frame {}: centre off by {error_px:.2} px",
            observation.frame_seq
        );
        assert!((observation.state.u_frac - observation.u_px / 640.0).abs() < 1e-12);
        checked += 1;
    }
    assert_eq!(
        checked, 20,
        "matched only {checked} observations to ground truth"
    );

    assert!(vision.stop().await.success());
    assert!(sim.stop().await.success());
    bus.close().await;
    hub.close().await;
}

/// A `Latest` reader keeps the newest message by its stamp: one delayed past a later one (as
/// a lossy, reordering link delivers them) does not replace it, and is counted.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_latest_reader_is_not_set_back_by_a_late_older_message() {
    use skyhook_msgs::keys::CMD_VEL;
    use skyhook_msgs::{Header, Stamp, Velocity3, VelocityCommand};
    let hub = Hub::start().await;
    let drone = unique_drone("latest");
    let receiver = hub.join(&drone, ClockMode::Wall).await;
    let sender = hub.join(&drone, ClockMode::Wall).await;
    let mut latest = receiver
        .subscriber(CMD_VEL, Delivery::Latest)
        .await
        .unwrap();
    let publisher = sender.publisher(CMD_VEL).await.unwrap();
    assert!(
        publisher
            .wait_for_subscribers(Duration::from_secs(10))
            .await
    );
    let command = |tick: u64| VelocityCommand {
        header: Header::default(),
        tick,
        velocity: Velocity3::ZERO,
        yaw_rate_radps: 0.0,
        ttl_ms: 500,
        sender: "test/0".to_owned(),
    };
    let now = skyhook_bus::unix_time_ns();
    let at = |offset_ms: i64| Stamp {
        wall_time_ns: (now as i64 + offset_ms * 1_000_000) as u64,
        sim_time_ns: 0,
    };
    // Sent in the order 1, 0 (0 stamped 100 ms earlier: a late one).
    publisher.publish_stamped(command(1), at(0)).await.unwrap();
    publisher
        .publish_stamped(command(0), at(-100))
        .await
        .unwrap();
    let newest = latest.recv_timeout(Duration::from_secs(5)).await.unwrap();
    // Let the late one arrive (it is dropped in the callback, so `recv` would not see it).
    let deadline = tokio::time::Instant::now() + Duration::from_secs(5);
    while latest.stats().superseded() < 1 && tokio::time::Instant::now() < deadline {
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    assert_eq!(newest.message.tick, 1);
    assert_eq!(latest.stats().superseded(), 1, "the late one was refused");
    assert_eq!(latest.latest().unwrap().message.tick, 1);
    // Sent 10 s earlier still: beyond the reorder window, a new stream, taken; then 3.
    for (tick, offset_ms) in [(2, -10_000), (3, -9_990)] {
        publisher
            .publish_stamped(command(tick), at(offset_ms))
            .await
            .unwrap();
        let got = latest.recv_timeout(Duration::from_secs(5)).await.unwrap();
        assert_eq!(got.message.tick, tick);
    }
    assert_eq!(latest.stats().superseded(), 1);
    sender.close().await;
    receiver.close().await;
    hub.close().await;
}
