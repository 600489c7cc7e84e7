//! Real node processes exchange typed messages over Zenoh on loopback.

use std::time::Duration;

use skyhook_bus::{ClockMode, Delivery};
use skyhook_integration_tests::*;
use skyhook_msgs::keys::{CAMERA_FRAME, SIM_TRUTH, STATE, TELEMETRY};
use skyhook_msgs::{LinkState, PixelEncoding};

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sim_and_vision_processes_exchange_frames_and_observations() {
    let hub = Hub::start().await;
    let drone = unique_drone("exchange");
    let bus = hub.join(&drone, ClockMode::Wall).await;
    let mut frames = bus.subscriber(CAMERA_FRAME, Delivery::FIFO).await.unwrap();
    let mut truths = bus.subscriber(SIM_TRUTH, Delivery::FIFO).await.unwrap();
    let mut states = bus.subscriber(STATE, Delivery::FIFO).await.unwrap();
    let mut telemetry = bus.subscriber(TELEMETRY, Delivery::FIFO).await.unwrap();

    let sim = NodeProcess::start("skyhook-sim", &[], &hub, &drone, ClockMode::Wall);
    let vision = NodeProcess::start("skyhook-vision", &[], &hub, &drone, ClockMode::Wall);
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
