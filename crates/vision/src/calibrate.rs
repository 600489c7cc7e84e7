//! Choosing HSV ranges for a new payload colour from a picture of it.

use opencv::core::{self, Mat, Rect, Scalar};
use opencv::imgproc;
use opencv::prelude::*;

use crate::tracker::HsvRange;

#[derive(Debug, thiserror::Error)]
pub enum CalibrationError {
    #[error("region {0:?} is empty or outside the {1}x{2} image")]
    OutsideImage(Rect, i32, i32),
    #[error("expected an 8-bit BGR image")]
    WrongType,
    #[error(transparent)]
    OpenCv(#[from] opencv::Error),
}

/// HSV ranges that select the pixels of `region`, and the share of the whole image they select
/// (a large share means the colour is not distinctive in this scene).
#[derive(Debug, Clone, PartialEq)]
pub struct Calibration {
    pub ranges: Vec<HsvRange>,
    pub region_selected_frac: f64,
    pub image_selected_frac: f64,
}

/// Margins added around the region's 2nd–98th percentiles.
const HUE_MARGIN: i32 = 3;
const SV_MARGIN: i32 = 30;

fn percentile(sorted: &[i32], p: f64) -> i32 {
    sorted[((sorted.len() - 1) as f64 * p).round() as usize]
}

pub fn calibrate(bgr: &Mat, region: Rect) -> Result<Calibration, CalibrationError> {
    if bgr.typ() != core::CV_8UC3 {
        return Err(CalibrationError::WrongType);
    }
    let (w, h) = (bgr.cols(), bgr.rows());
    if region.width <= 0
        || region.height <= 0
        || region.x < 0
        || region.y < 0
        || region.x + region.width > w
        || region.y + region.height > h
    {
        return Err(CalibrationError::OutsideImage(region, w, h));
    }
    let mut hsv = Mat::default();
    imgproc::cvt_color_def(bgr, &mut hsv, imgproc::COLOR_BGR2HSV)?;
    let ranges = ranges_of(&hsv, region)?;
    let selected = selected_by(&hsv, &ranges)?;
    let total = f64::from(core::count_non_zero(&selected)?);
    let inside = Mat::roi(&selected, region)?;
    let region_count = f64::from(core::count_non_zero(&inside)?);
    Ok(Calibration {
        ranges,
        region_selected_frac: region_count / f64::from(region.width * region.height),
        image_selected_frac: total / f64::from(w * h),
    })
}

/// The HSV ranges around `region`'s pixels of `hsv`: its 2nd–98th percentiles of hue (two
/// ranges where a red region straddles hue 0) and its 2nd percentiles of saturation and value,
/// each with a margin.
fn ranges_of(hsv: &Mat, region: Rect) -> Result<Vec<HsvRange>, CalibrationError> {
    let (mut hue, mut sat, mut val) = (Vec::new(), Vec::new(), Vec::new());
    for y in region.y..region.y + region.height {
        for x in region.x..region.x + region.width {
            let p = hsv.at_2d::<core::Vec3b>(y, x)?;
            hue.push(i32::from(p[0]));
            sat.push(i32::from(p[1]));
            val.push(i32::from(p[2]));
        }
    }
    // Hue is circular (0..180): a red region straddles 0, so measure it rotated by 90.
    let straddles = hue.iter().filter(|&&h| !(10..170).contains(&h)).count() * 2 > hue.len()
        && hue.iter().any(|&h| h >= 170);
    let rotated: Vec<i32> = hue
        .iter()
        .map(|&h| if straddles { (h + 90) % 180 } else { h })
        .collect();
    let mut sorted_h = rotated.clone();
    sorted_h.sort_unstable();
    sat.sort_unstable();
    val.sort_unstable();
    let (h_lo, h_hi) = (
        percentile(&sorted_h, 0.02) - HUE_MARGIN,
        percentile(&sorted_h, 0.98) + HUE_MARGIN,
    );
    let s_lo = (percentile(&sat, 0.02) - SV_MARGIN).clamp(0, 255);
    let v_lo = (percentile(&val, 0.02) - SV_MARGIN).clamp(0, 255);
    let unrotate = |h: i32| {
        if straddles {
            (h + 90).rem_euclid(180)
        } else {
            h
        }
    };
    let (lo, hi) = (unrotate(h_lo.max(0)), unrotate(h_hi.min(179)));
    let band = |l: i32, h: i32| HsvRange {
        low: [l as u8, s_lo as u8, v_lo as u8],
        high: [h as u8, 255, 255],
    };
    Ok(if lo <= hi {
        vec![band(lo, hi)]
    } else {
        vec![band(lo, 179), band(0, hi)]
    })
}

/// The pixels of `hsv` inside any of `ranges`.
fn selected_by(hsv: &Mat, ranges: &[HsvRange]) -> Result<Mat, CalibrationError> {
    let mut selected = Mat::default();
    for r in ranges {
        let mut mask = Mat::default();
        core::in_range(
            hsv,
            &Scalar::new(r.low[0].into(), r.low[1].into(), r.low[2].into(), 0.0),
            &Scalar::new(r.high[0].into(), r.high[1].into(), r.high[2].into(), 0.0),
            &mut mask,
        )?;
        if selected.empty() {
            selected = mask;
        } else {
            let mut union = Mat::default();
            core::bitwise_or_def(&selected, &mask, &mut union)?;
            selected = union;
        }
    }
    Ok(selected)
}
