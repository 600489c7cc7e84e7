//! Annotated frames for people watching: the track drawn over the camera image.

use opencv::core::{Mat, Point, Scalar};
use opencv::imgproc;
use opencv::prelude::*;

use crate::gating::Gated;

/// A copy of `frame` with the gate's output drawn on it: green circle when tracked, yellow
/// when held, a red cross in the corner when invalid.
pub fn annotate(frame: &Mat, gated: &Gated) -> opencv::Result<Mat> {
    let mut out = frame.try_clone()?;
    match gated {
        Gated::Tracked(b) | Gated::Held(b) => {
            let colour = if matches!(gated, Gated::Tracked(_)) {
                Scalar::new(0.0, 220.0, 0.0, 0.0)
            } else {
                Scalar::new(0.0, 220.0, 220.0, 0.0)
            };
            let radius = (b.area_px2 / std::f64::consts::PI).sqrt().max(2.0) + 4.0;
            let centre = Point::new(b.u_px.round() as i32, b.v_px.round() as i32);
            imgproc::circle(
                &mut out,
                centre,
                radius.round() as i32,
                colour,
                2,
                imgproc::LINE_AA,
                0,
            )?;
            imgproc::put_text(
                &mut out,
                &format!("({:.0}, {:.0}) {:.0} px2", b.u_px, b.v_px, b.area_px2),
                Point::new(centre.x + radius as i32 + 4, centre.y),
                imgproc::FONT_HERSHEY_SIMPLEX,
                0.45,
                colour,
                1,
                imgproc::LINE_AA,
                false,
            )?;
        }
        Gated::Invalid => {
            let red = Scalar::new(0.0, 0.0, 230.0, 0.0);
            imgproc::line(
                &mut out,
                Point::new(10, 10),
                Point::new(30, 30),
                red,
                2,
                imgproc::LINE_AA,
                0,
            )?;
            imgproc::line(
                &mut out,
                Point::new(30, 10),
                Point::new(10, 30),
                red,
                2,
                imgproc::LINE_AA,
                0,
            )?;
            imgproc::put_text(
                &mut out,
                "no payload",
                Point::new(38, 26),
                imgproc::FONT_HERSHEY_SIMPLEX,
                0.5,
                red,
                1,
                imgproc::LINE_AA,
                false,
            )?;
        }
    }
    Ok(out)
}
