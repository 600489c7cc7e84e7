//! Skyhook's messages as Foxglove's well-known types: the camera image (JPEG), what was seen
//! on it, the simulated world in 3-D, and events as log lines.

use foxglove::messages::{
    line_primitive, log, points_annotation, CircleAnnotation, Color, CompressedImage,
    CubePrimitive, ImageAnnotations, LinePrimitive, Log, Point2, Point3, PointsAnnotation, Pose,
    Quaternion, SceneEntity, SceneUpdate, SpherePrimitive, TextAnnotation, Timestamp, Vector3,
};
use opencv::core::{Vector, VectorToVec};
use skyhook_msgs::{
    CameraFrame, PayloadObservation, PayloadState, PlanPreview, Reference, SimCamera,
    SimGroundTruth, Stamp,
};

use crate::views::pixels;

/// The frame the 3-D scene is drawn in: the simulator's world (x right as the camera sees
/// it, y away from the camera, z up), metres.
pub const WORLD_FRAME: &str = "world";
/// The image's frame id (the camera's optical frame).
pub const CAMERA_FRAME: &str = "camera";

/// A drone's size for the 3-D view (the Tello: 98 × 92.5 × 41 mm).
const DRONE_SIZE_M: [f64; 3] = [0.098, 0.0925, 0.041];
/// The payload's drawn diameter (the authors' payloads are a few centimetres across).
const PAYLOAD_DIAMETER_M: f64 = 0.05;

/// A wall-clock stamp as Foxglove's timestamp.
pub fn timestamp_of_ns(unix_ns: u64) -> Timestamp {
    // Foxglove's seconds are 32 bits: a stamp past 2106 is held at the last second.
    let sec = u32::try_from(unix_ns / 1_000_000_000).unwrap_or(u32::MAX);
    Timestamp::new(sec, (unix_ns % 1_000_000_000) as u32)
}

fn timestamp(stamp: &Stamp) -> Timestamp {
    timestamp_of_ns(stamp.wall_time_ns)
}

fn color(r: f64, g: f64, b: f64, a: f64) -> Option<Color> {
    Some(Color { r, g, b, a })
}

/// Why a frame could not be made into an image.
#[derive(Debug, thiserror::Error)]
pub enum ImageError {
    #[error("the camera frame does not fit a Mat: {0}")]
    Frame(#[from] skyhook_frames::FrameError),
    #[error("JPEG encoding failed: {0}")]
    Encode(#[from] opencv::Error),
    #[error("JPEG encoding produced nothing")]
    Empty,
}

/// The frame as a JPEG of `quality` (1–100), stamped with the frame's own stamp.
pub fn compressed_image(frame: &CameraFrame, quality: i32) -> Result<CompressedImage, ImageError> {
    let mat = skyhook_frames::frame_to_mat(frame)?;
    let mut jpeg = Vector::<u8>::new();
    let params = Vector::<i32>::from_slice(&[opencv::imgcodecs::IMWRITE_JPEG_QUALITY, quality]);
    if !opencv::imgcodecs::imencode(".jpg", &mat, &mut jpeg, &params)? {
        return Err(ImageError::Empty);
    }
    Ok(CompressedImage {
        timestamp: Some(timestamp(&frame.header.stamp)),
        frame_id: CAMERA_FRAME.into(),
        data: jpeg.to_vec().into(),
        format: "jpeg".into(),
    })
}

/// What is drawn over the image for one observation: the detection (a green circle of the
/// blob's area, or a red cross-out when nothing was found), the reference path in blue, and
/// the tick. Stamped with the observed frame's stamp, so it lands on that frame.
pub fn annotations(
    observation: &PayloadObservation,
    reference: Option<&Reference>,
) -> ImageAnnotations {
    let at = Some(timestamp(&observation.frame_stamp));
    let (w, h) = (
        f64::from(observation.image_width),
        f64::from(observation.image_height),
    );
    let mut circles = Vec::new();
    let mut points = Vec::new();
    if observation.valid {
        let diameter = 2.0 * (observation.area_px2 / std::f64::consts::PI).sqrt();
        circles.push(CircleAnnotation {
            timestamp: at,
            position: Some(Point2 {
                x: observation.u_px,
                y: observation.v_px,
            }),
            diameter: diameter.max(4.0),
            thickness: 2.0,
            fill_color: color(0.0, 1.0, 0.0, 0.15),
            outline_color: color(0.0, 1.0, 0.0, 1.0),
            metadata: Vec::new(),
        });
    }
    if let Some(r) = reference {
        let path: Vec<Point2> = r
            .waypoints
            .iter()
            .map(|p| Point2 {
                x: p.u_frac * w,
                y: p.v_frac * h,
            })
            .collect();
        points.push(points_annotation(
            at,
            points_annotation::Type::LineStrip,
            path.clone(),
            color(0.2, 0.5, 1.0, 0.8),
            1.5,
        ));
        points.push(points_annotation(
            at,
            points_annotation::Type::Points,
            path,
            color(0.2, 0.5, 1.0, 1.0),
            4.0,
        ));
    }
    let label = if observation.valid {
        format!(
            "tick {}  ({:.0}, {:.0}) px",
            observation.tick, observation.u_px, observation.v_px
        )
    } else {
        format!("tick {}  no payload found", observation.tick)
    };
    let texts = vec![TextAnnotation {
        timestamp: at,
        position: Some(Point2 { x: 8.0, y: 20.0 }),
        text: label,
        font_size: 14.0,
        text_color: color(1.0, 1.0, 1.0, 1.0),
        background_color: color(0.0, 0.0, 0.0, 0.5),
        metadata: Vec::new(),
    }];
    ImageAnnotations {
        timestamp: at,
        circles,
        points,
        texts,
        metadata: Vec::new(),
    }
}

fn points_annotation(
    at: Option<Timestamp>,
    kind: points_annotation::Type,
    points: Vec<Point2>,
    outline: Option<Color>,
    thickness: f64,
) -> PointsAnnotation {
    PointsAnnotation {
        timestamp: at,
        r#type: kind as i32,
        points,
        outline_color: outline,
        outline_colors: Vec::new(),
        fill_color: None,
        thickness,
        metadata: Vec::new(),
    }
}

/// What the planner decided at a tick, drawn over the frame it planned from (`size` is the
/// image's, px): the goals of its horizon in orange (this tick's goal ringed), and the
/// payload path its controller predicts in magenta, from the observed payload on. Stamped
/// with that frame's stamp, so it lands on it.
pub fn plan_annotations(plan: &PlanPreview, size: (u32, u32)) -> ImageAnnotations {
    let at = Some(timestamp(&plan.frame_stamp));
    let to_px = |s: &PayloadState| {
        let (x, y) = pixels(s, size);
        Point2 { x, y }
    };
    let goals: Vec<Point2> = plan.goals.iter().map(to_px).collect();
    let orange = color(1.0, 0.6, 0.0, 1.0);
    let mut points = vec![
        points_annotation(
            at,
            points_annotation::Type::LineStrip,
            goals.clone(),
            color(1.0, 0.6, 0.0, 0.6),
            1.0,
        ),
        points_annotation(at, points_annotation::Type::Points, goals, orange, 5.0),
    ];
    if !plan.predicted.is_empty() {
        let path: Vec<Point2> = std::iter::once(&plan.state)
            .chain(&plan.predicted)
            .map(to_px)
            .collect();
        let magenta = color(1.0, 0.2, 0.9, 1.0);
        points.push(points_annotation(
            at,
            points_annotation::Type::LineStrip,
            path.clone(),
            magenta,
            2.0,
        ));
        points.push(points_annotation(
            at,
            points_annotation::Type::Points,
            path,
            magenta,
            4.0,
        ));
    }
    let circles = vec![CircleAnnotation {
        timestamp: at,
        position: Some(to_px(&plan.goals[0])),
        diameter: 14.0,
        thickness: 2.0,
        fill_color: None,
        outline_color: orange,
        metadata: Vec::new(),
    }];
    ImageAnnotations {
        timestamp: at,
        circles,
        points,
        texts: Vec::new(),
        metadata: Vec::new(),
    }
}

fn vector(p: [f64; 3]) -> Option<Vector3> {
    Some(Vector3 {
        x: p[0],
        y: p[1],
        z: p[2],
    })
}

fn pose_at(p: [f64; 3]) -> Option<Pose> {
    Some(Pose {
        position: vector(p),
        orientation: Some(Quaternion {
            x: 0.0,
            y: 0.0,
            z: 0.0,
            w: 1.0,
        }),
    })
}

fn point(p: [f64; 3]) -> Point3 {
    Point3 {
        x: p[0],
        y: p[1],
        z: p[2],
    }
}

/// Rotates `v` by the unit quaternion `[x, y, z, w]`.
fn rotate(q: [f64; 4], v: [f64; 3]) -> [f64; 3] {
    let [x, y, z, w] = q;
    // v + 2 r × (r × v + w v), r = (x, y, z).
    let cross = |a: [f64; 3], b: [f64; 3]| {
        [
            a[1] * b[2] - a[2] * b[1],
            a[2] * b[0] - a[0] * b[2],
            a[0] * b[1] - a[1] * b[0],
        ]
    };
    let r = [x, y, z];
    let c = cross(r, v);
    let t = cross(r, [c[0] + w * v[0], c[1] + w * v[1], c[2] + w * v[2]]);
    [v[0] + 2.0 * t[0], v[1] + 2.0 * t[1], v[2] + 2.0 * t[2]]
}

/// Where the frustum's far rectangle is drawn when no payload gives a depth, metres.
const FRUSTUM_DEPTH_M: f64 = 1.0;

/// The camera's frustum as world-frame line segments: the four rays from the optical centre
/// to the image's corners at `depth_m` along the optical axis, and the rectangle there (the
/// pinhole model, the lens's distortion left out).
pub fn frustum_segments(camera: &SimCamera, depth_m: f64) -> Vec<[f64; 3]> {
    let (w, h) = (f64::from(camera.width_px), f64::from(camera.height_px));
    let corner = |u: f64, v: f64| {
        let ray = [
            (u - camera.cx_px) / camera.fx_px * depth_m,
            (v - camera.cy_px) / camera.fy_px * depth_m,
            depth_m,
        ];
        let r = rotate(camera.orientation_xyzw, ray);
        [
            camera.position_m[0] + r[0],
            camera.position_m[1] + r[1],
            camera.position_m[2] + r[2],
        ]
    };
    let corners = [
        corner(0.0, 0.0),
        corner(w, 0.0),
        corner(w, h),
        corner(0.0, h),
    ];
    let mut segments = Vec::with_capacity(16);
    for (i, c) in corners.iter().enumerate() {
        segments.extend([camera.position_m, *c, *c, corners[(i + 1) % 4]]);
    }
    segments
}

/// Distance of `p` in front of the camera along its optical axis, metres.
fn depth_along_axis(camera: &SimCamera, p: [f64; 3]) -> f64 {
    let axis = rotate(camera.orientation_xyzw, [0.0, 0.0, 1.0]);
    (0..3)
        .map(|i| (p[i] - camera.position_m[i]) * axis[i])
        .sum()
}

/// The simulated drone, its cable and its payload in the world frame, and the camera's
/// frustum where the camera is known (its far rectangle at the payload's depth). The cable is
/// drawn white when taut, grey when slack; the payload orange while attached, grey once
/// released.
pub fn scene(truth: &SimGroundTruth, camera: Option<&SimCamera>) -> SceneUpdate {
    let at = Some(timestamp(&truth.header.stamp));
    let entity = |id: &str| SceneEntity {
        timestamp: at,
        frame_id: WORLD_FRAME.into(),
        id: id.into(),
        lifetime: None,
        frame_locked: false,
        metadata: Vec::new(),
        arrows: Vec::new(),
        cubes: Vec::new(),
        spheres: Vec::new(),
        cylinders: Vec::new(),
        lines: Vec::new(),
        triangles: Vec::new(),
        texts: Vec::new(),
        models: Vec::new(),
    };
    let mut drone = entity("drone");
    drone.cubes.push(CubePrimitive {
        pose: pose_at(truth.drone_position_m),
        size: vector(DRONE_SIZE_M),
        color: color(0.2, 0.2, 0.25, 1.0),
    });
    let mut cable = entity("cable");
    let grey = if truth.cable_taut { 1.0 } else { 0.55 };
    cable.lines.push(LinePrimitive {
        r#type: line_primitive::Type::LineStrip as i32,
        pose: pose_at([0.0; 3]),
        thickness: 2.0,
        scale_invariant: true,
        points: vec![
            point(truth.drone_position_m),
            point(truth.payload_position_m),
        ],
        color: color(grey, grey, grey, 1.0),
        colors: Vec::new(),
        indices: Vec::new(),
    });
    let mut payload = entity("payload");
    payload.spheres.push(SpherePrimitive {
        pose: pose_at(truth.payload_position_m),
        size: vector([PAYLOAD_DIAMETER_M; 3]),
        color: if truth.payload_attached {
            color(1.0, 0.55, 0.0, 1.0)
        } else {
            color(0.5, 0.5, 0.5, 1.0)
        },
    });
    let mut entities = vec![drone, cable, payload];
    if let Some(camera) = camera {
        let depth = depth_along_axis(camera, truth.payload_position_m);
        let depth = if depth.is_finite() && depth > 0.05 {
            depth
        } else {
            FRUSTUM_DEPTH_M
        };
        let mut frustum = entity("camera");
        frustum.lines.push(LinePrimitive {
            r#type: line_primitive::Type::LineList as i32,
            pose: pose_at([0.0; 3]),
            thickness: 1.0,
            scale_invariant: true,
            points: frustum_segments(camera, depth)
                .into_iter()
                .map(point)
                .collect(),
            color: color(0.3, 0.8, 1.0, 0.8),
            colors: Vec::new(),
            indices: Vec::new(),
        });
        entities.push(frustum);
    }
    SceneUpdate {
        deletions: Vec::new(),
        entities,
    }
}

/// How serious an event line is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Severity {
    Info,
    Warning,
}

/// An event (a phase, a flight command, a node coming or going) as a log line; `name` says
/// where it came from (`phase`, `sim/phase`, `bus`).
pub fn event(unix_ns: u64, severity: Severity, name: &str, message: String) -> Log {
    Log {
        timestamp: Some(timestamp_of_ns(unix_ns)),
        level: match severity {
            Severity::Info => log::Level::Info,
            Severity::Warning => log::Level::Warning,
        } as i32,
        message,
        name: name.into(),
        file: String::new(),
        line: 0,
    }
}

/// The bytes of a JPEG's image, decoded back (tests, and anyone checking an export).
pub fn decode_jpeg(jpeg: &[u8]) -> Result<opencv::core::Mat, opencv::Error> {
    let buffer = Vector::<u8>::from_slice(jpeg);
    opencv::imgcodecs::imdecode(&buffer, opencv::imgcodecs::IMREAD_COLOR)
}

#[cfg(test)]
mod tests {
    use super::*;
    use opencv::core::MatTraitConst;
    use skyhook_msgs::{Header, PayloadState, PixelEncoding, ReferenceStatus};

    fn frame(width: u32, height: u32) -> CameraFrame {
        CameraFrame {
            header: Header::default(),
            tick: 3,
            width,
            height,
            encoding: PixelEncoding::Bgr8,
            stride_bytes: width * 3,
            data: (0..width * height * 3).map(|i| (i % 251) as u8).collect(),
        }
    }

    #[test]
    fn a_frame_becomes_a_jpeg_of_its_size() {
        let image = compressed_image(&frame(64, 48), 80).unwrap();
        assert_eq!(image.format, "jpeg");
        assert_eq!(
            &image.data[..2],
            &[0xFF, 0xD8],
            "JPEG start-of-image marker"
        );
        let back = decode_jpeg(&image.data).unwrap();
        assert_eq!((back.cols(), back.rows()), (64, 48));
    }

    #[test]
    fn a_frame_whose_bytes_do_not_fit_is_refused() {
        let mut bad = frame(64, 48);
        bad.data.truncate(100);
        assert!(matches!(
            compressed_image(&bad, 80),
            Err(ImageError::Frame(_))
        ));
    }

    #[test]
    fn the_detection_is_drawn_where_vision_saw_it_and_the_reference_in_pixels() {
        let observation = PayloadObservation {
            header: Header::default(),
            tick: 7,
            frame_seq: 7,
            frame_stamp: Stamp {
                wall_time_ns: 1_500_000_123,
                sim_time_ns: 0,
            },
            valid: true,
            state: PayloadState::default(),
            u_px: 321.5,
            v_px: 100.25,
            area_px2: std::f64::consts::PI * 100.0,
            image_width: 640,
            image_height: 480,
        };
        let reference = Reference {
            header: Header::default(),
            path_name: "line".into(),
            start_tick: 0,
            waypoints: vec![PayloadState {
                u_frac: 0.5,
                v_frac: 0.25,
                area_frac: 0.0,
            }],
            status: ReferenceStatus::Following,
        };
        let a = annotations(&observation, Some(&reference));
        let circle = &a.circles[0];
        let p = circle.position.as_ref().unwrap();
        assert_eq!((p.x, p.y), (321.5, 100.25));
        assert!(
            (circle.diameter - 20.0).abs() < 1e-9,
            "a disc of 100π px² is 20 px across"
        );
        assert_eq!(circle.timestamp.unwrap(), Timestamp::new(1, 500_000_123));
        assert_eq!(
            (a.points[0].points[0].x, a.points[0].points[0].y),
            (320.0, 120.0)
        );
        let invalid = PayloadObservation {
            valid: false,
            ..observation
        };
        assert!(annotations(&invalid, None).circles.is_empty());
    }

    /// The frustum's far corners, taken back into the camera by the inverse rotation and
    /// projected with the intrinsics, land on the image's corners at the depth asked for.
    #[test]
    fn the_frustum_reaches_the_images_corners() {
        // Looking along world +y from 1.5 m behind the origin (camera x = world x, camera
        // y = world −z, camera z = world y), then turned 0.3 rad about world x.
        let tilt = 0.3_f64;
        let base = [-0.5_f64.sqrt(), 0.0, 0.0, 0.5_f64.sqrt()];
        let extra = [(tilt / 2.0).sin(), 0.0, 0.0, (tilt / 2.0).cos()];
        let q = {
            let ([ax, ay, az, aw], [bx, by, bz, bw]) = (extra, base);
            [
                aw * bx + ax * bw + ay * bz - az * by,
                aw * by - ax * bz + ay * bw + az * bx,
                aw * bz + ax * by - ay * bx + az * bw,
                aw * bw - ax * bx - ay * by - az * bz,
            ]
        };
        let camera = SimCamera {
            header: skyhook_msgs::Header::default(),
            width_px: 640,
            height_px: 480,
            fx_px: 500.0,
            fy_px: 510.0,
            cx_px: 322.0,
            cy_px: 236.0,
            position_m: [0.2, -1.5, 1.0],
            orientation_xyzw: q,
        };
        let inverse = [-q[0], -q[1], -q[2], q[3]];
        let segments = frustum_segments(&camera, 2.0);
        assert_eq!(segments.len(), 16);
        let corners = [(0.0, 0.0), (640.0, 0.0), (640.0, 480.0), (0.0, 480.0)];
        for (k, (u, v)) in corners.into_iter().enumerate() {
            assert_eq!(
                segments[4 * k],
                camera.position_m,
                "each ray starts at the centre"
            );
            let far = segments[4 * k + 1];
            let rel = [0, 1, 2].map(|i| far[i] - camera.position_m[i]);
            let p = rotate(inverse, rel);
            assert!((p[2] - 2.0).abs() < 1e-9, "depth {}", p[2]);
            let (pu, pv) = (
                camera.fx_px * p[0] / p[2] + camera.cx_px,
                camera.fy_px * p[1] / p[2] + camera.cy_px,
            );
            assert!(
                (pu - u).abs() < 1e-6 && (pv - v).abs() < 1e-6,
                "({pu}, {pv}) vs ({u}, {v})"
            );
            assert_eq!(
                segments[4 * k + 3],
                segments[(4 * k + 5) % 16],
                "the rectangle closes"
            );
        }
        // The optical axis is world +y turned 0.3 rad about world x (toward +z), and the
        // image's down is the world's down turned with it.
        let axis = rotate(q, [0.0, 0.0, 1.0]);
        assert!((axis[1] - tilt.cos()).abs() < 1e-12 && (axis[2] - tilt.sin()).abs() < 1e-12);
        let down = rotate(q, [0.0, 1.0, 0.0]);
        assert!((down[1] - tilt.sin()).abs() < 1e-12 && (down[2] + tilt.cos()).abs() < 1e-12);
    }

    #[test]
    fn a_plan_is_drawn_in_pixels_and_its_tracking_error_is_against_the_previous_goal() {
        let s = |u, v| PayloadState {
            u_frac: u,
            v_frac: v,
            area_frac: 0.001,
        };
        let plan = |tick, state, goal| PlanPreview {
            header: skyhook_msgs::Header::default(),
            tick,
            frame_stamp: Stamp {
                wall_time_ns: 2_000_000_007,
                sim_time_ns: 0,
            },
            state,
            goals: vec![goal, s(0.6, 0.5)],
            predicted: vec![s(0.55, 0.5), s(0.6, 0.45)],
        };
        let first = plan(4, s(0.5, 0.5), s(0.5, 0.25));
        let a = plan_annotations(&first, (640, 480));
        assert_eq!(a.timestamp.unwrap(), Timestamp::new(2, 7));
        let path = &a.points[2].points;
        let drawn: Vec<(f64, f64)> = path.iter().map(|p| (p.x, p.y)).collect();
        assert_eq!(drawn, [(320.0, 240.0), (352.0, 240.0), (384.0, 216.0)]);
        let goal = a.circles[0].position.as_ref().unwrap();
        assert_eq!((goal.x, goal.y), (320.0, 120.0));
        // The next tick's payload, 3 px right and 4 px below the goal aimed at: 5 px off.
        let second = plan(
            5,
            s((320.0 + 3.0) / 640.0, (120.0 + 4.0) / 480.0),
            s(0.7, 0.5),
        );
        let view = crate::views::PlanView::of(&second, Some(&first), (640, 480));
        assert!((view.tracking_error_px.unwrap() - 5.0).abs() < 1e-9);
        let after_a_gap = plan(7, s(0.5, 0.5), s(0.5, 0.5));
        let view = crate::views::PlanView::of(&after_a_gap, Some(&second), (640, 480));
        assert_eq!(view.tracking_error_px, None, "tick 6 did not plan");
        // Without a prediction, no path and no predicted error.
        let pid = PlanPreview {
            predicted: Vec::new(),
            ..first
        };
        assert_eq!(plan_annotations(&pid, (640, 480)).points.len(), 2);
        assert_eq!(
            crate::views::PlanView::of(&pid, None, (640, 480)).predicted_error_px,
            None
        );
    }
}
