//! Skyhook's messages as Foxglove's well-known types: the camera image (JPEG), what was seen
//! on it, the simulated world in 3-D, and events as log lines.

use foxglove::messages::{
    line_primitive, log, points_annotation, CircleAnnotation, Color, CompressedImage,
    CubePrimitive, ImageAnnotations, LinePrimitive, Log, Point2, Point3, PointsAnnotation, Pose,
    Quaternion, SceneEntity, SceneUpdate, SpherePrimitive, TextAnnotation, Timestamp, Vector3,
};
use opencv::core::{Vector, VectorToVec};
use skyhook_msgs::{CameraFrame, PayloadObservation, Reference, SimGroundTruth, Stamp};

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
        points.push(PointsAnnotation {
            timestamp: at,
            r#type: points_annotation::Type::LineStrip as i32,
            points: path.clone(),
            outline_color: color(0.2, 0.5, 1.0, 0.8),
            outline_colors: Vec::new(),
            fill_color: None,
            thickness: 1.5,
            metadata: Vec::new(),
        });
        points.push(PointsAnnotation {
            timestamp: at,
            r#type: points_annotation::Type::Points as i32,
            points: path,
            outline_color: color(0.2, 0.5, 1.0, 1.0),
            outline_colors: Vec::new(),
            fill_color: None,
            thickness: 4.0,
            metadata: Vec::new(),
        });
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

/// The simulated drone, its cable and its payload in the world frame. The cable is drawn
/// white when taut, grey when slack; the payload orange while attached, grey once released.
pub fn scene(truth: &SimGroundTruth) -> SceneUpdate {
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
    SceneUpdate {
        deletions: Vec::new(),
        entities: vec![drone, cable, payload],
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
    use skyhook_msgs::{Header, PayloadState, PixelEncoding};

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
}
