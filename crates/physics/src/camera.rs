//! The fixed external camera: OpenCV's pinhole model with radial-tangential distortion, and a
//! renderer that draws the scene into BGR frames.
//!
//! Projection (camera z forward, x right, y down; `R`, `C` the camera's rotation and centre):
//!   p_c = R (p − C) = (X, Y, Z),  x = X/Z,  y = Y/Z,  r² = x² + y²
//!   x' = x(1 + k1 r² + k2 r⁴ + k3 r⁶) + 2 p1 x y + p2 (r² + 2x²)
//!   y' = y(1 + k1 r² + k2 r⁴ + k3 r⁶) + p1 (r² + 2y²) + 2 p2 x y
//!   u = fx x' + cx,  v = fy y' + cy
//! A sphere is drawn as the projection of its silhouette (the circle where the tangent cone from
//! the camera touches it), so its drawn area is the area ground truth reports.

use nalgebra::{Matrix3, Rotation3, UnitQuaternion};
use opencv::core::{self, Mat, Point, Scalar, Vector, CV_8UC3};
use opencv::prelude::*;
use rand::Rng;
use rand_distr::StandardNormal;

use skyhook_msgs::{Header, PayloadProjection, PayloadState, SimCamera};

use crate::scenario::CameraConfig;
use crate::Vec3;

/// Points on a sphere's silhouette used to draw and measure it.
const SILHOUETTE_POINTS: usize = 48;
/// Fractional bits of the sub-pixel coordinates given to OpenCV's drawing calls.
const SUBPIXEL_SHIFT: i32 = 4;
const SUBPIXEL_SCALE: f64 = (1 << SUBPIXEL_SHIFT) as f64;

#[derive(Debug, Clone, PartialEq)]
pub struct PinholeCamera {
    pub width_px: u32,
    pub height_px: u32,
    pub fx_px: f64,
    pub fy_px: f64,
    pub cx_px: f64,
    pub cy_px: f64,
    /// k1, k2, p1, p2, k3.
    pub distortion: [f64; 5],
    /// World → camera rotation.
    pub rotation: Matrix3<f64>,
    pub position_m: Vec3,
    /// Normalised radius beyond which the distortion polynomial folds back; points beyond it
    /// are treated as outside the lens's field.
    max_undistorted_radius: f64,
}

/// Where a sphere lands in the image.
#[derive(Debug, Clone, PartialEq)]
pub struct SphereImage {
    /// Projection of the sphere's centre.
    pub centre_px: (f64, f64),
    /// The projected silhouette, in order around it.
    pub outline_px: Vec<(f64, f64)>,
    pub area_px2: f64,
    /// Distance along the optical axis.
    pub depth_m: f64,
}

impl PinholeCamera {
    /// The camera a configuration describes, at its nominal values (draw the configuration
    /// first, with [`CameraConfig::drawn`], for an episode's camera).
    pub fn from_config(c: &CameraConfig) -> Self {
        let position = Vec3::from(c.position_m.map(|p| p.value()));
        let forward = (Vec3::from(c.look_at_m.map(|p| p.value())) - position).normalize();
        let world_up = Vec3::new(0.0, 0.0, 1.0);
        let right = forward.cross(&world_up).normalize();
        let down = forward.cross(&right);
        let rotation =
            Matrix3::from_rows(&[right.transpose(), down.transpose(), forward.transpose()]);
        let mut camera = Self {
            width_px: c.width_px,
            height_px: c.height_px,
            fx_px: c.fx_px.value(),
            fy_px: c.fy_px.value(),
            cx_px: c.cx_px.value(),
            cy_px: c.cy_px.value(),
            distortion: c.distortion.map(|k| k.value()),
            rotation,
            position_m: position,
            max_undistorted_radius: f64::INFINITY,
        };
        camera.max_undistorted_radius = camera.monotonic_radius_limit();
        camera
    }

    /// Largest r (up to 3) over which the radial distortion r·(1 + k1 r² + k2 r⁴ + k3 r⁶)
    /// still grows with r.
    fn monotonic_radius_limit(&self) -> f64 {
        let [k1, k2, _, _, k3] = self.distortion;
        let mut r = 0.0;
        while r < 3.0 {
            let r2 = r * r;
            let slope = 1.0 + 3.0 * k1 * r2 + 5.0 * k2 * r2 * r2 + 7.0 * k3 * r2 * r2 * r2;
            if slope <= 0.0 {
                return r;
            }
            r += 0.001;
        }
        f64::INFINITY
    }

    /// The camera's orientation as a unit quaternion `[x, y, z, w]` taking camera-frame
    /// vectors (x right, y down, z forward) to the world frame.
    pub fn orientation_xyzw(&self) -> [f64; 4] {
        let world_from_camera = Rotation3::from_matrix_unchecked(self.rotation.transpose());
        let q = UnitQuaternion::from_rotation_matrix(&world_from_camera);
        [q.i, q.j, q.k, q.w]
    }

    /// Where the camera is and what it sees, as published on `sim/camera`.
    pub fn message(&self) -> SimCamera {
        SimCamera {
            header: Header::default(),
            width_px: self.width_px,
            height_px: self.height_px,
            fx_px: self.fx_px,
            fy_px: self.fy_px,
            cx_px: self.cx_px,
            cy_px: self.cy_px,
            position_m: self.position_m.into(),
            orientation_xyzw: self.orientation_xyzw(),
        }
    }

    pub fn to_camera_frame(&self, world_m: Vec3) -> Vec3 {
        self.rotation * (world_m - self.position_m)
    }

    /// Pixel coordinates of a point given in the camera frame; `None` behind the camera or
    /// beyond the lens's usable field.
    pub fn project_camera_point(&self, p: Vec3) -> Option<(f64, f64)> {
        if p.z <= 1e-9 {
            return None;
        }
        let (x, y) = (p.x / p.z, p.y / p.z);
        let r2 = x * x + y * y;
        if r2.sqrt() > self.max_undistorted_radius {
            return None;
        }
        let [k1, k2, p1, p2, k3] = self.distortion;
        let radial = 1.0 + k1 * r2 + k2 * r2 * r2 + k3 * r2 * r2 * r2;
        let xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x);
        let yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y;
        Some((self.fx_px * xd + self.cx_px, self.fy_px * yd + self.cy_px))
    }

    pub fn project(&self, world_m: Vec3) -> Option<(f64, f64)> {
        self.project_camera_point(self.to_camera_frame(world_m))
    }

    pub fn contains(&self, (u, v): (f64, f64)) -> bool {
        u >= 0.0 && v >= 0.0 && u < f64::from(self.width_px) && v < f64::from(self.height_px)
    }

    /// The image of a sphere of `radius_m` centred at `centre_m`.
    /// A ball's image as the tracker reports it: centre and area, and the paper's state
    /// (u/W, v/H, area/(W·H)); not in view when its centre is outside the image.
    pub fn payload_projection(&self, centre_m: Vec3, radius_m: f64) -> PayloadProjection {
        let w = f64::from(self.width_px);
        let h = f64::from(self.height_px);
        match self.project_sphere(centre_m, radius_m) {
            Some(img) if self.contains(img.centre_px) => PayloadProjection {
                in_view: true,
                u_px: img.centre_px.0,
                v_px: img.centre_px.1,
                area_px2: img.area_px2,
                state: PayloadState {
                    u_frac: img.centre_px.0 / w,
                    v_frac: img.centre_px.1 / h,
                    area_frac: img.area_px2 / (w * h),
                },
            },
            _ => PayloadProjection::default(),
        }
    }

    pub fn project_sphere(&self, centre_m: Vec3, radius_m: f64) -> Option<SphereImage> {
        let c = self.to_camera_frame(centre_m);
        let d = c.norm();
        if d <= radius_m * 1.001 || c.z <= radius_m {
            return None;
        }
        let centre_px = self.project_camera_point(c)?;
        // Silhouette circle: centre c (1 − R²/d²), radius R √(1 − R²/d²), normal to c.
        let axis = c / d;
        let shrink = 1.0 - (radius_m / d).powi(2);
        let circle_centre = c * shrink;
        let circle_radius = radius_m * shrink.sqrt();
        let helper = if axis.x.abs() < 0.9 {
            Vec3::new(1.0, 0.0, 0.0)
        } else {
            Vec3::new(0.0, 1.0, 0.0)
        };
        let e1 = axis.cross(&helper).normalize();
        let e2 = axis.cross(&e1);
        let mut outline_px = Vec::with_capacity(SILHOUETTE_POINTS);
        for i in 0..SILHOUETTE_POINTS {
            let phi = std::f64::consts::TAU * i as f64 / SILHOUETTE_POINTS as f64;
            let p = circle_centre + (e1 * phi.cos() + e2 * phi.sin()) * circle_radius;
            outline_px.push(self.project_camera_point(p)?);
        }
        let area_px2 = polygon_area(&outline_px);
        Some(SphereImage {
            centre_px,
            outline_px,
            area_px2,
            depth_m: c.z,
        })
    }
}

/// Shoelace area of a simple polygon.
pub fn polygon_area(points: &[(f64, f64)]) -> f64 {
    let n = points.len();
    let mut twice = 0.0;
    for i in 0..n {
        let (x0, y0) = points[i];
        let (x1, y1) = points[(i + 1) % n];
        twice += x0 * y1 - x1 * y0;
    }
    twice.abs() / 2.0
}

fn scalar(bgr: [u8; 3]) -> Scalar {
    Scalar::new(f64::from(bgr[0]), f64::from(bgr[1]), f64::from(bgr[2]), 0.0)
}

fn subpixel(points: &[(f64, f64)]) -> Vector<Point> {
    points
        .iter()
        .map(|&(u, v)| {
            Point::new(
                (u * SUBPIXEL_SCALE).round() as i32,
                (v * SUBPIXEL_SCALE).round() as i32,
            )
        })
        .collect()
}

/// Supersampling factor per axis of the coverage masks.
const SUPERSAMPLING: i32 = 4;
const MOTION_BLUR_SAMPLES: usize = 6;

/// Fraction (0–255) of each pixel of `roi` that `outline` covers, by rendering it at
/// [`SUPERSAMPLING`]× and averaging down, so edges are anti-aliased without growing the shape.
fn coverage_mask(outline: &[(f64, f64)], roi: core::Rect) -> opencv::Result<Mat> {
    let s = f64::from(SUPERSAMPLING);
    let mut big = Mat::new_rows_cols_with_default(
        roi.height * SUPERSAMPLING,
        roi.width * SUPERSAMPLING,
        core::CV_8UC1,
        Scalar::all(0.0),
    )?;
    // Pixel j of the frame spans [j − ½, j + ½]; its sub-pixels' centres sit at integer
    // coordinates of the big mask.
    let scaled: Vec<(f64, f64)> = outline
        .iter()
        .map(|&(u, v)| {
            (
                (u - f64::from(roi.x) + 0.5) * s - 0.5,
                (v - f64::from(roi.y) + 0.5) * s - 0.5,
            )
        })
        .collect();
    let polygon: Vector<Vector<Point>> = std::iter::once(subpixel(&scaled)).collect();
    opencv::imgproc::fill_poly(
        &mut big,
        &polygon,
        Scalar::all(255.0),
        opencv::imgproc::LINE_8,
        SUBPIXEL_SHIFT,
        Point::new(0, 0),
    )?;
    let mut small = Mat::default();
    opencv::imgproc::resize(
        &big,
        &mut small,
        core::Size::new(roi.width, roi.height),
        0.0,
        0.0,
        opencv::imgproc::INTER_AREA,
    )?;
    Ok(small)
}

/// A sphere to draw this frame.
#[derive(Debug, Clone)]
pub struct SphereSprite {
    pub centre_m: Vec3,
    pub radius_m: f64,
    pub colour_bgr: [u8; 3],
    /// World velocity, for motion blur.
    pub velocity_mps: Vec3,
}

/// Everything drawn in one frame.
#[derive(Debug, Clone)]
pub struct Scene {
    pub drone_position_m: Vec3,
    /// Tether from the drone's belly to its end, when there is a drone.
    pub tether_end_m: Option<Vec3>,
    pub spheres: Vec<SphereSprite>,
}

/// Colours of the scene's fixed parts.
const DRONE_BODY_BGR: [u8; 3] = [45, 45, 50];
const DRONE_ROTOR_BGR: [u8; 3] = [110, 110, 110];
const TETHER_BGR: [u8; 3] = [35, 35, 35];
/// Half-size of the Tello's body, metres (it is about 98 × 93 × 41 mm).
const DRONE_HALF_WIDTH_M: f64 = 0.049;
const DRONE_HALF_HEIGHT_M: f64 = 0.02;
/// Rows of extra noise so each frame can take its noise from a random offset.
const NOISE_MARGIN_ROWS: i32 = 64;
const NOISE_BANK_SIZE: usize = 4;

/// Renders BGR frames of a scene; reuses its buffers from frame to frame.
pub struct Renderer {
    camera: PinholeCamera,
    background: Mat,
    noise_bank: Vec<Mat>,
    noise_std: f64,
    exposure_time_s: f64,
    /// JPEG quality of the camera's compressed stream, if it compresses.
    jpeg_quality: Option<u8>,
    jpeg_buffer: core::Vector<u8>,
    frame: Mat,
}

impl Renderer {
    pub fn new(
        camera: PinholeCamera,
        noise_std: f64,
        exposure_time_s: f64,
        rng: &mut impl Rng,
    ) -> opencv::Result<Self> {
        let background = textured_background(camera.width_px as i32, camera.height_px as i32, rng)?;
        let mut noise_bank = Vec::new();
        if noise_std > 0.0 {
            for _ in 0..NOISE_BANK_SIZE {
                let mut noise = Mat::new_rows_cols_with_default(
                    camera.height_px as i32 + NOISE_MARGIN_ROWS,
                    camera.width_px as i32,
                    core::CV_16SC3,
                    Scalar::all(0.0),
                )?;
                core::randn(&mut noise, &Scalar::all(0.0), &Scalar::all(noise_std))?;
                noise_bank.push(noise);
            }
        }
        Ok(Self {
            frame: background.try_clone()?,
            camera,
            background,
            noise_bank,
            noise_std,
            exposure_time_s,
            jpeg_quality: None,
            jpeg_buffer: core::Vector::new(),
        })
    }

    /// Frames pass through JPEG at `quality` before they are returned, as a webcam's MJPEG
    /// stream does: blocking and ringing at the payload's edge, colour subsampling.
    pub fn with_jpeg_quality(mut self, quality: Option<u8>) -> Self {
        self.jpeg_quality = quality;
        self
    }

    pub fn camera(&self) -> &PinholeCamera {
        &self.camera
    }

    /// Draws `scene` with exposure `gain` and returns the frame (valid until the next call).
    pub fn render(&mut self, scene: &Scene, gain: f64, rng: &mut impl Rng) -> opencv::Result<&Mat> {
        self.background.copy_to(&mut self.frame)?;

        // Painter's order: farthest first.
        let mut spheres: Vec<(f64, &SphereSprite, SphereImage)> = scene
            .spheres
            .iter()
            .filter_map(|s| {
                self.camera
                    .project_sphere(s.centre_m, s.radius_m)
                    .map(|img| (img.depth_m, s, img))
            })
            .collect();
        spheres.sort_by(|a, b| b.0.total_cmp(&a.0));
        let drone_depth = self.camera.to_camera_frame(scene.drone_position_m).z;

        // Where the coloured bodies are drawn, blur included: the part of the frame the
        // camera's compression is applied to (see `compress`).
        let mut coloured: Option<(f64, f64, f64, f64)> = None;
        for (_, sprite, image) in &spheres {
            let blur = self.motion_blur_px(sprite);
            let reach = 0.5 * blur.0.hypot(blur.1);
            for &(u, v) in &image.outline_px {
                let b = coloured.get_or_insert((u, v, u, v));
                *b = (
                    b.0.min(u - reach),
                    b.1.min(v - reach),
                    b.2.max(u + reach),
                    b.3.max(v + reach),
                );
            }
        }

        let mut drone_drawn = false;
        for (depth, sprite, image) in &spheres {
            if !drone_drawn && *depth <= drone_depth {
                self.draw_drone(scene)?;
                drone_drawn = true;
            }
            self.draw_sphere(sprite, image)?;
        }
        if !drone_drawn {
            self.draw_drone(scene)?;
        }

        if (gain - 1.0).abs() > 1e-6 {
            let mut scaled = Mat::default();
            self.frame.convert_to(&mut scaled, -1, gain, 0.0)?;
            self.frame = scaled;
        }
        if self.noise_std > 0.0 && !self.noise_bank.is_empty() {
            let pick = rng.random_range(0..self.noise_bank.len());
            let offset = rng.random_range(0..NOISE_MARGIN_ROWS);
            let rows = self.camera.height_px as i32;
            let noise =
                self.noise_bank[pick].row_range(&core::Range::new(offset, offset + rows)?)?;
            let mut noisy = Mat::default();
            // Signed noise added with saturation back into bytes.
            core::add(
                &self.frame,
                &noise,
                &mut noisy,
                &core::no_array(),
                core::CV_8U,
            )?;
            self.frame = noisy;
        }
        if let (Some(quality), Some(region)) = (self.jpeg_quality, coloured) {
            self.compress(quality, region)?;
        }
        Ok(&self.frame)
    }

    /// The camera's JPEG compression, applied around the coloured bodies (`region`: their
    /// bounding box in pixels). JPEG codes each 8×8 block (16×16 with 4:2:0 colour) on its
    /// own, so a crop on that grid, with a margin of a few blocks for the decoder's colour
    /// upsampling, decodes to the same pixels there as the whole frame would; the rest of the
    /// frame, plain background the tracker never keeps, is left as rendered. One crop instead
    /// of the whole frame costs a tenth of the time.
    fn compress(&mut self, quality: u8, region: (f64, f64, f64, f64)) -> opencv::Result<()> {
        const BLOCK: i32 = 16;
        const MARGIN: i32 = 2 * BLOCK;
        let (cols, rows) = (self.frame.cols(), self.frame.rows());
        let down = |x: f64| ((x.floor() as i32 - MARGIN).div_euclid(BLOCK) * BLOCK).max(0);
        let up = |x: f64, limit: i32| {
            ((x.ceil() as i32 + MARGIN + BLOCK - 1).div_euclid(BLOCK) * BLOCK).min(limit)
        };
        let (x0, y0) = (down(region.0), down(region.1));
        let (x1, y1) = (up(region.2, cols), up(region.3, rows));
        if x1 <= x0 || y1 <= y0 {
            return Ok(());
        }
        let rect = core::Rect::new(x0, y0, x1 - x0, y1 - y0);
        let crop = Mat::roi(&self.frame, rect)?.try_clone()?;
        let params = core::Vector::<i32>::from_slice(&[
            opencv::imgcodecs::IMWRITE_JPEG_QUALITY,
            i32::from(quality),
        ]);
        opencv::imgcodecs::imencode(".jpg", &crop, &mut self.jpeg_buffer, &params)?;
        let decoded =
            opencv::imgcodecs::imdecode(&self.jpeg_buffer, opencv::imgcodecs::IMREAD_COLOR)?;
        let mut target = Mat::roi_mut(&mut self.frame, rect)?;
        decoded.copy_to(&mut target)
    }

    fn draw_sphere(&mut self, sprite: &SphereSprite, image: &SphereImage) -> opencv::Result<()> {
        let blur_px = self.motion_blur_px(sprite);
        // Motion blur: the coverage is averaged over several instants of the exposure.
        let samples = if blur_px.0.hypot(blur_px.1) < 0.5 {
            1
        } else {
            MOTION_BLUR_SAMPLES
        };
        let outlines: Vec<Vec<(f64, f64)>> = (0..samples)
            .map(|i| {
                let f = if samples == 1 {
                    0.0
                } else {
                    i as f64 / (samples - 1) as f64 - 0.5
                };
                image
                    .outline_px
                    .iter()
                    .map(|&(u, v)| (u + blur_px.0 * f, v + blur_px.1 * f))
                    .collect()
            })
            .collect();
        let (mut u0, mut v0, mut u1, mut v1) = (f64::MAX, f64::MAX, f64::MIN, f64::MIN);
        for &(u, v) in outlines.iter().flatten() {
            u0 = u0.min(u);
            v0 = v0.min(v);
            u1 = u1.max(u);
            v1 = v1.max(v);
        }
        let x0 = (u0.floor() as i32 - 1).max(0);
        let y0 = (v0.floor() as i32 - 1).max(0);
        let x1 = (u1.ceil() as i32 + 2).min(self.frame.cols());
        let y1 = (v1.ceil() as i32 + 2).min(self.frame.rows());
        if x1 <= x0 || y1 <= y0 {
            return Ok(());
        }
        let roi = core::Rect::new(x0, y0, x1 - x0, y1 - y0);
        let mut coverage = vec![0.0f32; (roi.width * roi.height) as usize];
        for outline in &outlines {
            let mask = coverage_mask(outline, roi)?;
            for (row, chunk) in coverage.chunks_mut(roi.width as usize).enumerate() {
                for (col, c) in chunk.iter_mut().enumerate() {
                    *c += f32::from(*mask.at_2d::<u8>(row as i32, col as i32)?)
                        / (255.0 * samples as f32);
                }
            }
        }
        let colour = sprite.colour_bgr.map(f32::from);
        for row in 0..roi.height {
            for col in 0..roi.width {
                let a = coverage[(row * roi.width + col) as usize];
                if a <= 0.0 {
                    continue;
                }
                let px = self.frame.at_2d_mut::<core::Vec3b>(y0 + row, x0 + col)?;
                for ch in 0..3 {
                    let mixed = f32::from(px[ch]) * (1.0 - a) + colour[ch] * a;
                    px[ch] = mixed.round().clamp(0.0, 255.0) as u8;
                }
            }
        }
        Ok(())
    }

    /// Image-space displacement of a sprite over the exposure.
    fn motion_blur_px(&self, sprite: &SphereSprite) -> (f64, f64) {
        if self.exposure_time_s <= 0.0 {
            return (0.0, 0.0);
        }
        let half = sprite.velocity_mps * (self.exposure_time_s / 2.0);
        match (
            self.camera.project(sprite.centre_m - half),
            self.camera.project(sprite.centre_m + half),
        ) {
            (Some(a), Some(b)) => (b.0 - a.0, b.1 - a.1),
            _ => (0.0, 0.0),
        }
    }

    fn draw_drone(&mut self, scene: &Scene) -> opencv::Result<()> {
        let p = scene.drone_position_m;
        if let Some(end) = scene.tether_end_m {
            let belly = p - Vec3::new(0.0, 0.0, DRONE_HALF_HEIGHT_M);
            if let (Some(a), Some(b)) = (self.camera.project(belly), self.camera.project(end)) {
                if a.0.abs().max(a.1.abs()).max(b.0.abs()).max(b.1.abs()) < 1e5 {
                    opencv::imgproc::line(
                        &mut self.frame,
                        Point::new((a.0 * SUBPIXEL_SCALE) as i32, (a.1 * SUBPIXEL_SCALE) as i32),
                        Point::new((b.0 * SUBPIXEL_SCALE) as i32, (b.1 * SUBPIXEL_SCALE) as i32),
                        scalar(TETHER_BGR),
                        1,
                        opencv::imgproc::LINE_AA,
                        SUBPIXEL_SHIFT,
                    )?;
                }
            }
        }
        // Front face of the body, as the camera sees it.
        let corners = [
            Vec3::new(-DRONE_HALF_WIDTH_M, 0.0, -DRONE_HALF_HEIGHT_M),
            Vec3::new(DRONE_HALF_WIDTH_M, 0.0, -DRONE_HALF_HEIGHT_M),
            Vec3::new(DRONE_HALF_WIDTH_M, 0.0, DRONE_HALF_HEIGHT_M),
            Vec3::new(-DRONE_HALF_WIDTH_M, 0.0, DRONE_HALF_HEIGHT_M),
        ];
        let projected: Option<Vec<(f64, f64)>> =
            corners.iter().map(|c| self.camera.project(p + c)).collect();
        let Some(face) = projected else {
            return Ok(());
        };
        if face.iter().any(|(u, v)| u.abs() > 1e5 || v.abs() > 1e5) {
            return Ok(());
        }
        let polygon: Vector<Vector<Point>> = std::iter::once(subpixel(&face)).collect();
        opencv::imgproc::fill_poly(
            &mut self.frame,
            &polygon,
            scalar(DRONE_BODY_BGR),
            opencv::imgproc::LINE_AA,
            SUBPIXEL_SHIFT,
            Point::new(0, 0),
        )?;
        // Rotor guards at the four corners of the top.
        for dx in [-DRONE_HALF_WIDTH_M, DRONE_HALF_WIDTH_M] {
            let hub = p + Vec3::new(dx, 0.0, DRONE_HALF_HEIGHT_M);
            let rim = hub + Vec3::new(0.03, 0.0, 0.0);
            if let (Some(h), Some(r)) = (self.camera.project(hub), self.camera.project(rim)) {
                let half_width = (r.0 - h.0).abs();
                if half_width < 1e4 && self.camera.contains(h) {
                    opencv::imgproc::ellipse(
                        &mut self.frame,
                        Point::new(h.0 as i32, h.1 as i32),
                        core::Size::new(
                            half_width.max(1.0) as i32,
                            (half_width / 5.0).max(1.0) as i32,
                        ),
                        0.0,
                        0.0,
                        360.0,
                        scalar(DRONE_ROTOR_BGR),
                        -1,
                        opencv::imgproc::LINE_AA,
                        0,
                    )?;
                }
            }
        }
        Ok(())
    }
}

/// A lab wall: a soft vertical gradient, a tile grid, and low-contrast blotches, in blue-grey
/// tones far from the payload's orange.
fn textured_background(width: i32, height: i32, rng: &mut impl Rng) -> opencv::Result<Mat> {
    let mut bg = Mat::new_rows_cols_with_default(height, width, CV_8UC3, Scalar::all(0.0))?;
    for row in 0..height {
        let shade = 175.0 - 35.0 * f64::from(row) / f64::from(height);
        opencv::imgproc::line(
            &mut bg,
            Point::new(0, row),
            Point::new(width - 1, row),
            Scalar::new(shade + 12.0, shade + 4.0, shade - 6.0, 0.0),
            1,
            opencv::imgproc::LINE_8,
            0,
        )?;
    }
    for _ in 0..40 {
        let centre = Point::new(rng.random_range(0..width), rng.random_range(0..height));
        let radius = rng.random_range(10..60);
        let delta: f64 = rng.sample::<f64, _>(StandardNormal) * 8.0;
        let base = 150.0 + delta;
        opencv::imgproc::circle(
            &mut bg,
            centre,
            radius,
            Scalar::new(base + 10.0, base + 3.0, base - 5.0, 0.0),
            -1,
            opencv::imgproc::LINE_AA,
            0,
        )?;
    }
    let mut blurred = Mat::default();
    opencv::imgproc::gaussian_blur_def(&bg, &mut blurred, core::Size::new(31, 31), 0.0)?;
    let grid = Scalar::new(120.0, 115.0, 108.0, 0.0);
    for x in (0..width).step_by(80) {
        opencv::imgproc::line(
            &mut blurred,
            Point::new(x, 0),
            Point::new(x, height - 1),
            grid,
            1,
            opencv::imgproc::LINE_8,
            0,
        )?;
    }
    for y in (0..height).step_by(80) {
        opencv::imgproc::line(
            &mut blurred,
            Point::new(0, y),
            Point::new(width - 1, y),
            grid,
            1,
            opencv::imgproc::LINE_8,
            0,
        )?;
    }
    Ok(blurred)
}
