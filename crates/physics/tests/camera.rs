//! The camera model against OpenCV's own `projectPoints`, and the renderer against the
//! ground truth it reports.

use opencv::core::{self, Mat, Point3d, Vector, CV_64F};
use opencv::prelude::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use skyhook_physics::camera::{PinholeCamera, Renderer};
use skyhook_physics::scenario::{fixed3, CameraConfig, Param, Scenario};
use skyhook_physics::world::World;
use skyhook_physics::Vec3;

fn opencv_projection(camera: &PinholeCamera, points: &[Vec3]) -> Vec<(f64, f64)> {
    // OpenCV's extrinsics: p_c = R p + t with t = −R C.
    let r = camera.rotation;
    let rotation = Mat::from_slice_2d(&[
        [r[(0, 0)], r[(0, 1)], r[(0, 2)]],
        [r[(1, 0)], r[(1, 1)], r[(1, 2)]],
        [r[(2, 0)], r[(2, 1)], r[(2, 2)]],
    ])
    .unwrap();
    let mut rvec = Mat::default();
    opencv::calib3d::rodrigues_def(&rotation, &mut rvec).unwrap();
    let t = -(camera.rotation * camera.position_m);
    let tvec = Mat::from_slice(&[t.x, t.y, t.z])
        .unwrap()
        .t()
        .unwrap()
        .to_mat()
        .unwrap();
    let intrinsics = Mat::from_slice_2d(&[
        [camera.fx_px, 0.0, camera.cx_px],
        [0.0, camera.fy_px, camera.cy_px],
        [0.0, 0.0, 1.0],
    ])
    .unwrap();
    let mut distortion =
        Mat::new_rows_cols_with_default(1, 5, CV_64F, core::Scalar::all(0.0)).unwrap();
    for (i, k) in camera.distortion.iter().enumerate() {
        *distortion.at_2d_mut::<f64>(0, i as i32).unwrap() = *k;
    }
    let object: Vector<Point3d> = points.iter().map(|p| Point3d::new(p.x, p.y, p.z)).collect();
    let mut image: Vector<core::Point2d> = Vector::new();
    opencv::calib3d::project_points_def(
        &object,
        &rvec,
        &tvec,
        &intrinsics,
        &distortion,
        &mut image,
    )
    .unwrap();
    image.iter().map(|p| (p.x, p.y)).collect()
}

#[test]
fn projection_matches_opencv_project_points() {
    let mut config = CameraConfig::default();
    for (position, look_at, distortion) in [
        (
            [0.0, 0.0, 1.0],
            [0.0, 1.0, 1.0],
            [0.134, -0.312, 0.0, 0.0, 0.0],
        ),
        (
            [0.3, -0.2, 1.2],
            [0.0, 1.0, 1.0],
            [0.05, -0.1, 0.002, -0.001, 0.01],
        ),
    ] {
        config.position_m = fixed3(position);
        config.look_at_m = fixed3(look_at);
        config.distortion = distortion.map(Param::Fixed);
        let camera = PinholeCamera::from_config(&config);
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let points: Vec<Vec3> = (0..200)
            .map(|_| {
                // Points in front of the camera, inside the field of view.
                let depth = rng.random_range(0.4..2.5);
                let x = rng.random_range(-0.45..0.45) * depth;
                let y = rng.random_range(-0.35..0.35) * depth;
                let p_c = Vec3::new(x, y, depth);
                camera.rotation.transpose() * p_c + camera.position_m
            })
            .collect();
        let expected = opencv_projection(&camera, &points);
        for (p, (u, v)) in points.iter().zip(expected) {
            let (mu, mv) = camera.project(*p).expect("in front of the camera");
            assert!(
                (mu - u).abs() < 0.01 && (mv - v).abs() < 0.01,
                "{p:?}: ours ({mu:.4}, {mv:.4}), OpenCV ({u:.4}, {v:.4})"
            );
        }
    }
}

#[test]
fn sphere_area_follows_the_inverse_square_of_depth() {
    let config = CameraConfig {
        distortion: [Param::Fixed(0.0); 5],
        ..CameraConfig::default()
    };
    let camera = PinholeCamera::from_config(&config);
    let radius = 0.0125;
    for depth in [0.6, 0.9, 1.5] {
        let image = camera
            .project_sphere(Vec3::new(0.0, depth, 1.0), radius)
            .unwrap();
        // On the axis, the silhouette is a circle of image radius f R / sqrt(Z² − R²); the
        // 48-gon's area is (48/2π) sin(2π/48) of the circle's.
        let r_px = config.fx_px.value() * radius / (depth * depth - radius * radius).sqrt();
        let n = 48.0;
        let polygon_factor =
            n / (2.0 * std::f64::consts::PI) * (2.0 * std::f64::consts::PI / n).sin();
        let expected = std::f64::consts::PI * r_px * r_px * polygon_factor;
        // fx and fy differ slightly, so the disc is a slight ellipse.
        let aspect = config.fy_px.value() / config.fx_px.value();
        let expected = expected * aspect;
        assert!(
            (image.area_px2 - expected).abs() / expected < 1e-3,
            "depth {depth}: {} vs {expected}",
            image.area_px2
        );
    }
}

#[test]
fn rendered_payload_is_orange_where_the_ground_truth_says() {
    let scenario = Scenario::simple();
    let mut world = World::new(&scenario);
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let mut renderer = world.renderer().unwrap();
    let truth = world.payload_projection();
    assert!(truth.in_view);
    let frame = renderer.render(&world.scene(), 1.0, &mut rng).unwrap();
    assert_eq!((frame.cols(), frame.rows()), (640, 480));
    let pixel = frame
        .at_2d::<core::Vec3b>(truth.v_px.round() as i32, truth.u_px.round() as i32)
        .unwrap();
    let [b, g, r] = scenario.payloads[0].colour_bgr;
    let close = |a: u8, e: u8| (i32::from(a) - i32::from(e)).abs() <= 12;
    assert!(
        close(pixel[0], b) && close(pixel[1], g) && close(pixel[2], r),
        "payload pixel {pixel:?}"
    );
    let with_payload = frame.try_clone().unwrap();

    // Drawn area: per-pixel coverage (anti-aliased edges count in part), from a noise-free
    // render with and without the payload.
    let mut clean = Renderer::new(world.camera.clone(), 0.0, 0.0, &mut rng).unwrap();
    let drawn = clean
        .render(&world.scene(), 1.0, &mut rng)
        .unwrap()
        .try_clone()
        .unwrap();
    let mut scene = world.scene();
    scene.spheres.clear();
    let empty = clean
        .render(&scene, 1.0, &mut rng)
        .unwrap()
        .try_clone()
        .unwrap();
    let mut coverage = 0.0;
    for row in 0..drawn.rows() {
        for col in 0..drawn.cols() {
            let with = drawn.at_2d::<core::Vec3b>(row, col).unwrap()[2] as f64;
            let without = empty.at_2d::<core::Vec3b>(row, col).unwrap()[2] as f64;
            if (with - without).abs() > 0.5 {
                coverage += ((with - without) / (f64::from(r) - without)).clamp(0.0, 1.0);
            }
        }
    }
    let ratio = coverage / truth.area_px2;
    assert!(
        (0.97..1.03).contains(&ratio),
        "drawn area {coverage:.1} px² for a reported {:.1} px²",
        truth.area_px2
    );
    assert_eq!(with_payload.rows(), 480);
}

#[test]
fn payload_leaving_the_image_is_reported_out_of_view() {
    let scenario = Scenario::parse(
        "seed = 3\n[drone]\nstart_position_m = [2.0, 0.9, 1.35]\n",
        "t",
    )
    .unwrap();
    let world = World::new(&scenario);
    assert!(!world.payload_projection().in_view);
}

#[test]
fn compressing_around_the_payload_gives_the_pixels_of_a_compressed_frame() {
    // The renderer compresses a block-aligned crop around the coloured bodies; JPEG codes
    // blocks independently, so near the payload the pixels must be those of the whole frame
    // compressed at the same quality.
    // No sensor noise: the renderers' noise banks come from OpenCV's own generator, which
    // two renderers do not share.
    let text = "seed = 6\n[camera]\nnoise_std = 0.0\njpeg_quality = 85\n";
    let scenario = Scenario::parse(text, "jpeg").unwrap();
    let plain_scenario = Scenario::parse("seed = 6\n[camera]\nnoise_std = 0.0\n", "plain").unwrap();
    let mut world = World::new(&scenario);
    let mut plain_world = World::new(&plain_scenario);
    let mut cropped = world.renderer().unwrap();
    let mut plain = plain_world.renderer().unwrap();
    let scene = world.scene();
    let ours = cropped
        .render(&scene, 1.0, &mut ChaCha8Rng::seed_from_u64(2))
        .unwrap()
        .try_clone()
        .unwrap();
    let raw = plain
        .render(&scene, 1.0, &mut ChaCha8Rng::seed_from_u64(2))
        .unwrap()
        .try_clone()
        .unwrap();
    let mut bytes = Vector::<u8>::new();
    let params = Vector::<i32>::from_slice(&[opencv::imgcodecs::IMWRITE_JPEG_QUALITY, 85]);
    opencv::imgcodecs::imencode(".jpg", &raw, &mut bytes, &params).unwrap();
    let whole = opencv::imgcodecs::imdecode(&bytes, opencv::imgcodecs::IMREAD_COLOR).unwrap();
    let truth = world.payload_projection();
    assert!(truth.in_view);
    let (mut worst, mut changed) = (0i32, 0usize);
    // The payload and two blocks around it.
    let r = truth.area_px2.sqrt() as i32 + 16;
    for y in (truth.v_px as i32 - r)..=(truth.v_px as i32 + r) {
        for x in (truth.u_px as i32 - r)..=(truth.u_px as i32 + r) {
            let a = ours.at_2d::<core::Vec3b>(y, x).unwrap();
            let b = whole.at_2d::<core::Vec3b>(y, x).unwrap();
            let c = raw.at_2d::<core::Vec3b>(y, x).unwrap();
            for ch in 0..3 {
                worst = worst.max((i32::from(a[ch]) - i32::from(b[ch])).abs());
                changed += usize::from(a[ch] != c[ch]);
            }
        }
    }
    assert!(
        changed > 100,
        "compression changed only {changed} values near the payload"
    );
    assert!(
        worst <= 1,
        "near the payload the crop differs from the whole frame by {worst}"
    );
}

/// `sim/camera`'s quaternion is the camera's own rotation: it takes the optical axis to the
/// direction the camera looks at, and every camera-frame point to where the camera model
/// says it is (a viewer draws the frustum from it).
#[test]
fn the_published_orientation_is_the_cameras_rotation() {
    let config = CameraConfig {
        position_m: fixed3([0.3, -0.2, 1.2]),
        look_at_m: fixed3([0.0, 1.0, 1.0]),
        ..CameraConfig::default()
    };
    let camera = PinholeCamera::from_config(&config);
    let message = camera.message();
    let [x, y, z, w] = message.orientation_xyzw;
    let q = nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(w, x, y, z));
    let forward = q * Vec3::new(0.0, 0.0, 1.0);
    let expected = (Vec3::new(0.0, 1.0, 1.0) - Vec3::new(0.3, -0.2, 1.2)).normalize();
    assert!(
        (forward - expected).norm() < 1e-12,
        "{forward:?} vs {expected:?}"
    );
    for p_c in [Vec3::new(0.1, -0.2, 1.5), Vec3::new(-0.4, 0.3, 0.7)] {
        let by_matrix = camera.rotation.transpose() * p_c;
        assert!((q * p_c - by_matrix).norm() < 1e-12);
    }
    assert_eq!(message.position_m, [0.3, -0.2, 1.2]);
    assert_eq!(
        (message.width_px, message.fx_px),
        (camera.width_px, camera.fx_px)
    );
    skyhook_msgs::Validate::validate(&message).unwrap();
}
