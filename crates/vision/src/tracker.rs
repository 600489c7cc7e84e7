//! The payload tracker: the authors' colour-blob pipeline on OpenCV.
//!
//! Gaussian blur → HSV → in-range mask (hue ranges may wrap around red) → morphological
//! opening → external contours → convex hull → the largest hull whose area is plausible.
//! The blob's centre is the hull's centroid and its size the hull's area in square pixels,
//! as in the authors' `external_camera.py`.

use opencv::core::{self, Mat, Point, Scalar, Size, Vector};
use opencv::imgproc;
use opencv::prelude::*;
use serde::Deserialize;

/// A band of HSV values (OpenCV scale: hue 0–180, saturation and value 0–255).
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HsvRange {
    pub low: [u8; 3],
    pub high: [u8; 3],
}

#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrackerConfig {
    /// Colour bands of the payload; a pixel in any band counts.
    pub colour_ranges: Vec<HsvRange>,
    /// Side of the Gaussian blur kernel, pixels (odd).
    pub blur_px: i32,
    /// Side of the opening's structuring element, pixels (odd; 1 disables it).
    pub open_px: i32,
    /// Smallest and largest hull area accepted, square pixels.
    pub min_area_px2: f64,
    pub max_area_px2: f64,
}

impl Default for TrackerConfig {
    fn default() -> Self {
        Self {
            // Orange: the authors' band (1..10, 120.., 100..), widened a little in hue.
            colour_ranges: vec![HsvRange {
                low: [0, 120, 100],
                high: [12, 255, 255],
            }],
            blur_px: 5,
            open_px: 3,
            min_area_px2: 12.0,
            max_area_px2: 40_000.0,
        }
    }
}

/// A payload candidate in one frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Blob {
    pub u_px: f64,
    pub v_px: f64,
    pub area_px2: f64,
}

#[derive(Debug, thiserror::Error)]
pub enum TrackError {
    #[error("empty frame")]
    Empty,
    #[error("expected an 8-bit 3-channel BGR frame, got OpenCV type {0}")]
    WrongType(i32),
    #[error(transparent)]
    Frame(#[from] skyhook_frames::FrameError),
    #[error(transparent)]
    OpenCv(#[from] opencv::Error),
}

/// Refuses what the tracker cannot read: an empty frame, or one that is not 8-bit BGR.
fn check_frame(bgr: &Mat) -> Result<(), TrackError> {
    if bgr.empty() {
        return Err(TrackError::Empty);
    }
    if bgr.typ() != core::CV_8UC3 {
        return Err(TrackError::WrongType(bgr.typ()));
    }
    Ok(())
}

pub struct Tracker {
    config: TrackerConfig,
    kernel: Mat,
    // Buffers reused across frames.
    blurred: Mat,
    hsv: Mat,
    mask: Mat,
    band: Mat,
    opened: Mat,
}

impl Tracker {
    pub fn new(config: TrackerConfig) -> Result<Self, TrackError> {
        let side = config.open_px.max(1);
        let kernel =
            imgproc::get_structuring_element_def(imgproc::MORPH_ELLIPSE, Size::new(side, side))?;
        Ok(Self {
            config,
            kernel,
            blurred: Mat::default(),
            hsv: Mat::default(),
            mask: Mat::default(),
            band: Mat::default(),
            opened: Mat::default(),
        })
    }

    pub fn config(&self) -> &TrackerConfig {
        &self.config
    }

    /// The largest plausible payload blob in a BGR frame, if any.
    pub fn detect(&mut self, bgr: &Mat) -> Result<Option<Blob>, TrackError> {
        check_frame(bgr)?;
        let k = self.config.blur_px.max(1) | 1;
        imgproc::gaussian_blur_def(bgr, &mut self.blurred, Size::new(k, k), 0.0)?;
        imgproc::cvt_color_def(&self.blurred, &mut self.hsv, imgproc::COLOR_BGR2HSV)?;
        let hsv = std::mem::take(&mut self.hsv);
        let found = self.find_in_hsv(&hsv);
        self.hsv = hsv;
        found
    }

    /// As [`Tracker::detect`] on the frame `primary` has just detected in, reusing its blurred
    /// HSV image when both blur alike (a second colour in the same frame then costs its mask
    /// and contours only).
    pub fn detect_after(
        &mut self,
        primary: &Tracker,
        bgr: &Mat,
    ) -> Result<Option<Blob>, TrackError> {
        // A frame the primary refused left it an HSV image of an earlier frame.
        check_frame(bgr)?;
        let shared = primary.config.blur_px.max(1) | 1 == self.config.blur_px.max(1) | 1
            && !primary.hsv.empty()
            && primary.hsv.size()? == bgr.size()?;
        if shared {
            self.find_in_hsv(&primary.hsv)
        } else {
            self.detect(bgr)
        }
    }

    fn find_in_hsv(&mut self, hsv: &Mat) -> Result<Option<Blob>, TrackError> {
        for (i, band) in self.config.colour_ranges.iter().enumerate() {
            let lo = Scalar::new(
                band.low[0].into(),
                band.low[1].into(),
                band.low[2].into(),
                0.0,
            );
            let hi = Scalar::new(
                band.high[0].into(),
                band.high[1].into(),
                band.high[2].into(),
                0.0,
            );
            if i == 0 {
                core::in_range(hsv, &lo, &hi, &mut self.mask)?;
            } else {
                core::in_range(hsv, &lo, &hi, &mut self.band)?;
                let mut union = Mat::default();
                core::bitwise_or_def(&self.mask, &self.band, &mut union)?;
                self.mask = union;
            }
        }
        let mask = if self.config.open_px > 1 {
            imgproc::morphology_ex_def(
                &self.mask,
                &mut self.opened,
                imgproc::MORPH_OPEN,
                &self.kernel,
            )?;
            &self.opened
        } else {
            &self.mask
        };
        let mut contours = Vector::<Vector<Point>>::new();
        imgproc::find_contours_def(
            mask,
            &mut contours,
            imgproc::RETR_EXTERNAL,
            imgproc::CHAIN_APPROX_SIMPLE,
        )?;
        let mut best: Option<Blob> = None;
        for contour in contours.iter() {
            let mut hull = Vector::<Point>::new();
            imgproc::convex_hull_def(&contour, &mut hull)?;
            // The hull runs through the centres of the boundary pixels, half a pixel inside
            // the blob's edge; half its perimeter restores the area the blob covers.
            let area = imgproc::contour_area_def(&hull)? + imgproc::arc_length(&hull, true)? / 2.0;
            if area < self.config.min_area_px2 || area > self.config.max_area_px2 {
                continue;
            }
            if best.is_some_and(|b| b.area_px2 >= area) {
                continue;
            }
            let m = imgproc::moments_def(&hull)?;
            if m.m00.abs() > f64::EPSILON {
                best = Some(Blob {
                    u_px: m.m10 / m.m00,
                    v_px: m.m01 / m.m00,
                    area_px2: area,
                });
            }
        }
        Ok(best)
    }
}
