//! The vision process reading a video file through OpenCV instead of the bus.

use std::time::Duration;

use opencv::prelude::*;
use opencv::{core, videoio};
use rand::SeedableRng;
use skyhook_bus::{ClockMode, Delivery};
use skyhook_frames::capture::SourceSpec;
use skyhook_integration_tests::*;
use skyhook_msgs::keys::{CAMERA_DEBUG, STATE};
use skyhook_physics::scenario::Scenario;
use skyhook_physics::world::World;
use skyhook_vision::command_line::VisionArgs;

const FRAMES: usize = 45;

fn write_flight_video(path: &std::path::Path) {
    let scenario = Scenario::simple();
    let mut world = World::new(&scenario);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(8);
    let mut renderer = world.renderer().unwrap();
    let fourcc = videoio::VideoWriter::fourcc('M', 'J', 'P', 'G').unwrap();
    let mut writer = videoio::VideoWriter::new(
        path.to_str().unwrap(),
        fourcc,
        30.0,
        core::Size::new(640, 480),
        true,
    )
    .unwrap();
    for i in 0..FRAMES {
        world.advance_to(i as f64 / 30.0);
        writer
            .write(renderer.render(&world.scene(), 1.0, &mut rng).unwrap())
            .unwrap();
    }
    writer.release().unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn vision_tracks_a_video_file_and_publishes_debug_frames() {
    let path =
        std::env::temp_dir().join(format!("skyhook-vision-source-{}.avi", std::process::id()));
    write_flight_video(&path);
    let hub = Hub::start().await;
    let drone = unique_drone("file-source");
    let bus = hub.join(&drone, ClockMode::Wall).await;
    let mut states = bus
        .subscriber(STATE, Delivery::Fifo { capacity: 256 })
        .await
        .unwrap();
    let mut debug = bus
        .subscriber(CAMERA_DEBUG, Delivery::Fifo { capacity: 256 })
        .await
        .unwrap();
    // Wait for the test's subscriptions to reach the hub before the file is read.
    tokio::time::sleep(Duration::from_millis(300)).await;
    let mut vision = NodeProcess::of(
        &VisionArgs {
            source: SourceSpec::File(path.display().to_string()),
            debug_frames: true,
            ..VisionArgs::default()
        },
        &hub,
        &drone,
        ClockMode::Wall,
    );
    let status = tokio::time::timeout(Duration::from_secs(30), vision.child.wait())
        .await
        .expect("vision stops at the end of the file")
        .unwrap();
    assert!(status.success(), "{status}");
    let mut observations = Vec::new();
    while let Some(r) = states.recv_timeout(Duration::from_millis(500)).await {
        observations.push(r.message);
    }
    let mut annotated = 0;
    while debug
        .recv_timeout(Duration::from_millis(200))
        .await
        .is_some()
    {
        annotated += 1;
    }
    let _ = std::fs::remove_file(&path);
    assert_eq!(
        observations.len(),
        FRAMES,
        "one observation per frame of the file"
    );
    // Debug frames go out on a lossy publisher (a congested link drops them rather than
    // delay tracking), and the file is read as fast as it decodes: one may be dropped now and
    // then (44 of 45 once in the full suite). Most must arrive, none may be invented.
    assert!(
        (FRAMES * 9 / 10..=FRAMES).contains(&annotated),
        "{annotated} debug frames for {FRAMES} frames"
    );
    // The gate trusts the track from its 7th consistent frame on.
    assert!(observations[..6].iter().all(|o| !o.valid));
    assert!(
        observations[6..].iter().all(|o| o.valid),
        "tracked once stable"
    );
    let frame_seqs: Vec<u64> = observations.iter().map(|o| o.frame_seq).collect();
    assert_eq!(
        frame_seqs,
        (0..FRAMES as u64).collect::<Vec<_>>(),
        "frames in order"
    );
    bus.close().await;
    hub.close().await;
}
