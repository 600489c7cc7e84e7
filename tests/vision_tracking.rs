//! The tracker on frames rendered by the simulator, against the simulator's exact projection.

use opencv::core::{self, Mat, Rect, Scalar};
use opencv::prelude::*;
use opencv::videoio;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use skyhook_frames::capture::{CaptureSource, SourceSpec};
use skyhook_physics::scenario::Scenario;
use skyhook_physics::world::World;
use skyhook_physics::Vec3;
use skyhook_vision::calibrate::calibrate;
use skyhook_vision::gating::{Gated, GatingConfig, StableTrack};
use skyhook_vision::tracker::{TrackError, Tracker, TrackerConfig};

/// The first frame of a scenario's episode, with its ground truth.
fn first_frame(scenario: &Scenario, seed: u64) -> (Mat, skyhook_msgs::PayloadProjection) {
    let mut world = World::new(scenario);
    let mut renderer = world.renderer().unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let frame = renderer
        .render(&world.scene(), 1.0, &mut rng)
        .unwrap()
        .try_clone()
        .unwrap();
    (frame, world.payload_projection())
}

/// A flight of `seconds` with smooth commands; yields each frame and the truth beside it.
fn fly(
    scenario: &Scenario,
    seconds: f64,
    mut each: impl FnMut(&Mat, &skyhook_msgs::PayloadProjection),
) {
    let mut world = World::new(scenario);
    let mut renderer = world.renderer().unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    let frames = (seconds * 30.0) as usize;
    for i in 0..frames {
        let t = i as f64 / 30.0;
        if i % 7 == 0 {
            // Swings of about ±0.25 m across, ±0.2 m in depth, ±0.14 m in height.
            world.command_velocity(Vec3::new(
                0.2 * (t * 0.8).cos(),
                0.1 * (t * 0.5).cos(),
                0.15 * (t * 1.1).cos(),
            ));
        }
        world.advance_to(t);
        let truth = world.payload_projection();
        let frame = renderer
            .render(&world.scene(), 1.0, &mut rng)
            .unwrap()
            .try_clone()
            .unwrap();
        each(&frame, &truth);
    }
}

#[test]
fn track_matches_the_exact_projection_over_a_flight() {
    let scenario = Scenario::simple();
    let mut tracker = Tracker::new(TrackerConfig::default()).unwrap();
    let mut gate = StableTrack::new(GatingConfig::default());
    let (mut centre_errors, mut area_errors) = (Vec::new(), Vec::new());
    let mut in_view = 0;
    fly(&scenario, 20.0, |frame, truth| {
        let gated = gate.update(tracker.detect(frame).unwrap());
        in_view += usize::from(truth.in_view);
        if let (Gated::Tracked(b), true) = (gated, truth.in_view) {
            centre_errors.push((b.u_px - truth.u_px).hypot(b.v_px - truth.v_px));
            area_errors.push((b.area_px2 - truth.area_px2).abs() / truth.area_px2);
        }
    });
    assert!(
        in_view > 500,
        "the flight kept the payload in view in only {in_view} of 600 frames"
    );
    // All but the gate's start-up frames.
    assert!(
        centre_errors.len() + 10 >= in_view,
        "tracked {} of {in_view} frames in view",
        centre_errors.len()
    );
    let mean_centre = centre_errors.iter().sum::<f64>() / centre_errors.len() as f64;
    let mean_area = area_errors.iter().sum::<f64>() / area_errors.len() as f64;
    eprintln!(
        "mean centre error {mean_centre:.3} px, mean area error {:.2} %",
        mean_area * 100.0
    );
    assert!(mean_centre < 1.0, "mean centroid error {mean_centre:.3} px");
    assert!(
        mean_area < 0.10,
        "mean area error {:.1} %",
        mean_area * 100.0
    );
}

#[test]
fn motion_blurred_frames_are_still_tracked() {
    let text = "seed = 3\n[camera]\nexposure_time_s = 0.02\n";
    let scenario = Scenario::parse(text, "blur").unwrap();
    let mut tracker = Tracker::new(TrackerConfig::default()).unwrap();
    let mut errors = Vec::new();
    let mut in_view = 0;
    fly(&scenario, 8.0, |frame, truth| {
        in_view += usize::from(truth.in_view);
        if let (Some(b), true) = (tracker.detect(frame).unwrap(), truth.in_view) {
            errors.push((b.u_px - truth.u_px).hypot(b.v_px - truth.v_px));
        }
    });
    assert!(
        in_view > 200,
        "payload in view in only {in_view} of 240 frames"
    );
    assert_eq!(
        errors.len(),
        in_view,
        "detected in {} of {in_view} frames in view",
        errors.len()
    );
    let mean = errors.iter().sum::<f64>() / errors.len() as f64;
    assert!(mean < 1.5, "mean centre error with blur {mean:.2} px");
}

#[test]
fn missing_payload_goes_invalid_within_the_gating_window() {
    let scenario = Scenario::simple();
    let mut world = World::new(&scenario);
    let mut renderer = world.renderer().unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let config = GatingConfig::default();
    let mut tracker = Tracker::new(TrackerConfig::default()).unwrap();
    let mut gate = StableTrack::new(config);
    for _ in 0..10 {
        let frame = renderer
            .render(&world.scene(), 1.0, &mut rng)
            .unwrap()
            .try_clone()
            .unwrap();
        gate.update(tracker.detect(&frame).unwrap());
    }
    let mut empty = world.scene();
    empty.spheres.clear();
    let mut invalid_after = None;
    for i in 1..=20 {
        let frame = renderer
            .render(&empty, 1.0, &mut rng)
            .unwrap()
            .try_clone()
            .unwrap();
        if gate.update(tracker.detect(&frame).unwrap()) == Gated::Invalid {
            invalid_after = Some(i);
            break;
        }
    }
    assert_eq!(
        invalid_after,
        Some(config.hold_frames + 1),
        "invalid right after the hold window"
    );
}

#[test]
fn payload_leaving_the_image_goes_invalid() {
    let scenario = Scenario::simple();
    let mut tracker = Tracker::new(TrackerConfig::default()).unwrap();
    let mut gate = StableTrack::new(GatingConfig::default());
    let mut world = World::new(&scenario);
    let mut renderer = world.renderer().unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    // Fly right until well out of the picture.
    world.command_velocity(Vec3::new(0.8, 0.0, 0.0));
    let mut left_at = None;
    let mut invalid_at = None;
    for i in 0..150 {
        world.advance_to(i as f64 / 30.0);
        let frame = renderer
            .render(&world.scene(), 1.0, &mut rng)
            .unwrap()
            .try_clone()
            .unwrap();
        let gated = gate.update(tracker.detect(&frame).unwrap());
        if left_at.is_none() && !world.payload_projection().in_view {
            left_at = Some(i);
        }
        if left_at.is_some() && gated == Gated::Invalid {
            invalid_at = Some(i);
            break;
        }
    }
    let (left, invalid) = (
        left_at.expect("left the image"),
        invalid_at.expect("went invalid"),
    );
    assert!(
        invalid - left <= GatingConfig::default().hold_frames as usize + 1,
        "left at {left}, invalid at {invalid}"
    );
}

#[test]
fn distractors_of_other_colours_are_ignored() {
    // A bigger green and a bigger blue ball beside the payload.
    let text = "seed = 5
        [[distractors]]
        position_m = [0.08, 0.85, 1.1]
        radius_m = 0.03
        colour_bgr = [40, 180, 40]
        [[distractors]]
        position_m = [-0.1, 0.9, 1.05]
        radius_m = 0.025
        colour_bgr = [200, 80, 30]";
    let scenario = Scenario::parse(text, "distractors").unwrap();
    let (frame, truth) = first_frame(&scenario, 3);
    let blob = Tracker::new(TrackerConfig::default())
        .unwrap()
        .detect(&frame)
        .unwrap()
        .expect("payload found");
    assert!(
        (blob.u_px - truth.u_px).hypot(blob.v_px - truth.v_px) < 1.0,
        "{blob:?} vs {truth:?}"
    );
}

#[test]
fn a_video_file_written_by_opencv_gives_the_same_track() {
    let scenario = Scenario::simple();
    let path = std::env::temp_dir().join(format!("skyhook-track-{}.avi", std::process::id()));
    let fourcc = videoio::VideoWriter::fourcc('M', 'J', 'P', 'G').unwrap();
    let mut writer = videoio::VideoWriter::new(
        path.to_str().unwrap(),
        fourcc,
        30.0,
        core::Size::new(640, 480),
        true,
    )
    .unwrap();
    assert!(writer.is_opened().unwrap(), "OpenCV can write MJPG");
    let mut tracker = Tracker::new(TrackerConfig::default()).unwrap();
    let mut live = Vec::new();
    fly(&scenario, 3.0, |frame, _| {
        writer.write(frame).unwrap();
        live.push(tracker.detect(frame).unwrap());
    });
    writer.release().unwrap();

    let mut source = CaptureSource::new(SourceSpec::File(path.to_str().unwrap().to_owned()));
    let mut replayed = Vec::new();
    while let Ok(frame) = source.next_frame(&|| false) {
        let frame = frame.try_clone().unwrap();
        replayed.push(tracker.detect(&frame).unwrap());
    }
    let _ = std::fs::remove_file(&path);
    assert_eq!(replayed.len(), live.len(), "every frame read back");
    for (i, (a, b)) in live.iter().zip(&replayed).enumerate() {
        match (a, b) {
            (Some(a), Some(b)) => {
                // JPEG compression moves edges by a fraction of a pixel.
                let d = (a.u_px - b.u_px).hypot(a.v_px - b.v_px);
                assert!(d < 0.5, "frame {i}: {d:.2} px apart");
                assert!(
                    (a.area_px2 - b.area_px2).abs() / a.area_px2 < 0.1,
                    "frame {i}: area {} vs {}",
                    a.area_px2,
                    b.area_px2
                );
            }
            (None, None) => {}
            _ => panic!("frame {i}: detected in one and not the other: {a:?} {b:?}"),
        }
    }
}

#[test]
fn bad_frames_are_errors_not_crashes() {
    let mut tracker = Tracker::new(TrackerConfig::default()).unwrap();
    assert!(matches!(
        tracker.detect(&Mat::default()),
        Err(TrackError::Empty)
    ));
    let grey = Mat::new_rows_cols_with_default(48, 64, core::CV_8UC1, Scalar::all(0.0)).unwrap();
    assert!(matches!(
        tracker.detect(&grey),
        Err(TrackError::WrongType(_))
    ));
    let frame = skyhook_msgs::CameraFrame {
        header: Default::default(),
        tick: 0,
        width: 4,
        height: 2,
        encoding: skyhook_msgs::PixelEncoding::Mono8,
        stride_bytes: 4,
        data: vec![0; 8],
    };
    assert!(skyhook_vision::node::frame_as_mat(&frame).is_err());
}

#[test]
fn calibration_picks_a_range_that_selects_the_payload_and_little_else() {
    let scenario = Scenario::simple();
    let (frame, truth) = first_frame(&scenario, 4);
    let (u, v) = (truth.u_px.round() as i32, truth.v_px.round() as i32);
    let calibration = calibrate(&frame, Rect::new(u - 3, v - 3, 7, 7)).unwrap();
    assert!(calibration.region_selected_frac > 0.95, "{calibration:?}");
    assert!(calibration.image_selected_frac < 0.002, "{calibration:?}");
    // The chosen range tracks the payload.
    let config = TrackerConfig {
        colour_ranges: calibration.ranges.clone(),
        ..TrackerConfig::default()
    };
    let blob = Tracker::new(config)
        .unwrap()
        .detect(&frame)
        .unwrap()
        .expect("found with the calibrated range");
    assert!((blob.u_px - truth.u_px).hypot(blob.v_px - truth.v_px) < 1.0);
    assert!(
        calibrate(&frame, Rect::new(630, 470, 20, 20)).is_err(),
        "a region outside the image is refused"
    );
}

#[test]
fn realistic_lab_frames_are_tracked_and_the_tracker_noise_is_measured() {
    // The realistic lab's camera: 10 ms exposure blur, sensor noise of 2-4 grey levels, MJPEG
    // at quality 85. The frames are compared with the projection of the instant they show.
    let scenario = Scenario::realistic();
    let mut tracker = Tracker::new(TrackerConfig::default()).unwrap();
    let mut gate = StableTrack::new(GatingConfig::default());
    let (mut errors, mut detected, mut in_view) = (Vec::new(), 0, 0);
    fly(&scenario, 20.0, |frame, truth| {
        let gated = gate.update(tracker.detect(frame).unwrap());
        in_view += usize::from(truth.in_view);
        if let (Gated::Tracked(b), true) = (gated, truth.in_view) {
            detected += 1;
            errors.push((b.u_px - truth.u_px, b.v_px - truth.v_px));
        }
    });
    let n = errors.len() as f64;
    let mean_u = errors.iter().map(|e| e.0).sum::<f64>() / n;
    let mean_v = errors.iter().map(|e| e.1).sum::<f64>() / n;
    let std = |f: fn(&(f64, f64)) -> f64, m: f64| {
        (errors.iter().map(|e| (f(e) - m).powi(2)).sum::<f64>() / n).sqrt()
    };
    eprintln!(
        "realistic lab: tracked {detected} of {in_view} frames in view; centre error mean \
         ({mean_u:.2}, {mean_v:.2}) px, std ({:.2}, {:.2}) px",
        std(|e| e.0, mean_u),
        std(|e| e.1, mean_v)
    );
    assert!(detected + 10 >= in_view, "tracked {detected} of {in_view}");
}

#[test]
fn the_pickup_cargo_is_tracked_beside_the_magnet_sharing_its_colour_conversion() {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let scenario =
        Scenario::for_episode(Some(&root.join("deploy/scenarios/pickup.toml")), None, None)
            .unwrap();
    let config: skyhook_vision::node::CargoConfig = toml::from_str(
        &std::fs::read_to_string(root.join("deploy/vision/cargo-green.toml")).unwrap(),
    )
    .unwrap();
    let world = World::new(&scenario);
    let payload = &world.payloads()[0];
    let cargo_truth = world
        .camera
        .payload_projection(payload.position_m, payload.radius_m);
    for seed in 0..5 {
        let (frame, magnet_truth) = first_frame(&scenario, seed);
        let mut magnet = Tracker::new(TrackerConfig::default()).unwrap();
        let m = magnet.detect(&frame).unwrap().expect("the magnet");
        let mut cargo = Tracker::new(config.tracker.clone()).unwrap();
        let shared = cargo.detect_after(&magnet, &frame).unwrap();
        let alone = cargo.detect(&frame).unwrap();
        assert_eq!(
            shared, alone,
            "seed {seed}: sharing the HSV image changed the blob"
        );
        let c = shared.expect("the cargo");
        // Within the realistic lab's blur, noise and JPEG: a pixel or two.
        assert!(
            (c.u_px - cargo_truth.u_px).hypot(c.v_px - cargo_truth.v_px) < 2.0,
            "seed {seed}: cargo {c:?} vs {cargo_truth:?}"
        );
        assert!(
            (m.u_px - magnet_truth.u_px).hypot(m.v_px - magnet_truth.v_px) < 2.0,
            "seed {seed}: magnet {m:?} vs {magnet_truth:?}"
        );
    }
}
