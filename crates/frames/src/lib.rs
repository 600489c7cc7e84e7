//! Camera frames between the bus and OpenCV. The one place that knows how a
//! [`CameraFrame`]'s bytes map onto a `Mat`, and where frames are captured from
//! ([`capture`]: a webcam, a file, a stream; shared by vision and the Tello bridge).

pub mod capture;

use opencv::core::{Mat, Range, CV_8UC3};
use opencv::prelude::*;
use skyhook_msgs::{CameraFrame, Header, PixelEncoding};

#[derive(Debug, thiserror::Error)]
pub enum FrameError {
    #[error("frames are {0:?}; only Bgr8 is handled")]
    Encoding(PixelEncoding),
    #[error("expected an 8-bit 3-channel BGR image, got OpenCV type {0}")]
    MatType(i32),
    #[error(transparent)]
    OpenCv(#[from] opencv::Error),
}

/// An OpenCV copy of a BGR bus frame (rows of `stride_bytes`, cropped to `width`).
pub fn frame_to_mat(frame: &CameraFrame) -> Result<Mat, FrameError> {
    if frame.encoding != PixelEncoding::Bgr8 {
        return Err(FrameError::Encoding(frame.encoding));
    }
    // Crop each row's padding as bytes first: a stride need not be a whole number of pixels.
    let bytes =
        Mat::new_rows_cols_with_data(frame.height as i32, frame.stride_bytes as i32, &frame.data)?;
    let row_bytes = bytes
        .col_range(&Range::new(0, frame.width as i32 * 3)?)?
        .try_clone()?;
    Ok(row_bytes.reshape(3, frame.height as i32)?.try_clone()?)
}

/// A bus frame holding a copy of a BGR image, with a default header (the publisher numbers
/// and stamps it).
pub fn mat_to_frame(mat: &Mat, tick: u64) -> Result<CameraFrame, FrameError> {
    if mat.typ() != CV_8UC3 {
        return Err(FrameError::MatType(mat.typ()));
    }
    let data = if mat.is_continuous() {
        mat.data_bytes()?.to_vec()
    } else {
        mat.try_clone()?.data_bytes()?.to_vec()
    };
    Ok(CameraFrame {
        header: Header::default(),
        tick,
        width: mat.cols() as u32,
        height: mat.rows() as u32,
        encoding: PixelEncoding::Bgr8,
        stride_bytes: mat.cols() as u32 * 3,
        data,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use opencv::core::{Scalar, Vec3b};

    #[test]
    fn round_trip_keeps_every_pixel() {
        let mut mat = Mat::new_rows_cols_with_default(3, 4, CV_8UC3, Scalar::all(0.0)).unwrap();
        *mat.at_2d_mut::<Vec3b>(2, 3).unwrap() = Vec3b::from([1, 2, 3]);
        let frame = mat_to_frame(&mat, 7).unwrap();
        assert_eq!(
            (
                frame.width,
                frame.height,
                frame.stride_bytes,
                frame.data.len()
            ),
            (4, 3, 12, 36)
        );
        let back = frame_to_mat(&frame).unwrap();
        assert_eq!(*back.at_2d::<Vec3b>(2, 3).unwrap(), Vec3b::from([1, 2, 3]));
    }

    #[test]
    fn padded_rows_are_cropped_to_the_width() {
        let frame = CameraFrame {
            header: Header::default(),
            tick: 0,
            width: 2,
            height: 2,
            encoding: PixelEncoding::Bgr8,
            stride_bytes: 8,
            data: vec![9, 9, 9, 8, 8, 8, 0, 0, 7, 7, 7, 6, 6, 6, 0, 0],
        };
        let mat = frame_to_mat(&frame).unwrap();
        assert_eq!((mat.cols(), mat.rows()), (2, 2));
        assert_eq!(*mat.at_2d::<Vec3b>(1, 1).unwrap(), Vec3b::from([6, 6, 6]));
    }

    #[test]
    fn other_encodings_and_types_are_refused() {
        let frame = CameraFrame {
            header: Header::default(),
            tick: 0,
            width: 4,
            height: 2,
            encoding: PixelEncoding::Mono8,
            stride_bytes: 4,
            data: vec![0; 8],
        };
        assert!(matches!(
            frame_to_mat(&frame),
            Err(FrameError::Encoding(PixelEncoding::Mono8))
        ));
        let grey =
            Mat::new_rows_cols_with_default(2, 2, opencv::core::CV_8UC1, Scalar::all(0.0)).unwrap();
        assert!(matches!(
            mat_to_frame(&grey, 0),
            Err(FrameError::MatType(_))
        ));
    }
}
