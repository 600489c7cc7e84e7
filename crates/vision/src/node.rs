//! One observation per camera frame, on `skyhook/<drone>/state`.

use anyhow::Context;
use opencv::core::Mat;
use opencv::prelude::*;
use skyhook_bus::{Bus, Delivery};
use skyhook_msgs::keys::{CAMERA_FRAME, STATE};
use skyhook_msgs::{CameraFrame, Header, PayloadObservation, PayloadState, PixelEncoding};

use crate::tracker::{Blob, TrackError, Tracker};

/// Views a frame's bytes as an OpenCV matrix (BGR only) without copying.
pub fn frame_as_mat(frame: &CameraFrame) -> Result<Mat, TrackError> {
    if frame.encoding != PixelEncoding::Bgr8 {
        return Err(TrackError::WrongType(opencv::core::CV_8UC1));
    }
    // Rows of `stride_bytes` bytes, seen as 3-channel pixels, cropped to the image width.
    let bytes =
        Mat::new_rows_cols_with_data(frame.height as i32, frame.stride_bytes as i32, &frame.data)
            .map_err(TrackError::OpenCv)?;
    let mat = bytes
        .reshape(3, frame.height as i32)
        .map_err(TrackError::OpenCv)?;
    let cols = opencv::core::Range::new(0, frame.width as i32).map_err(TrackError::OpenCv)?;
    let view = mat.col_range(&cols).map_err(TrackError::OpenCv)?;
    view.try_clone().map_err(TrackError::OpenCv)
}

/// The observation of one frame: the blob if there is one, invalid otherwise.
pub fn observe(frame: &CameraFrame, blob: Option<Blob>) -> PayloadObservation {
    let (w, h) = (f64::from(frame.width), f64::from(frame.height));
    let (valid, u_px, v_px, area_px2) = match blob {
        Some(b) => (true, b.u_px, b.v_px, b.area_px2),
        None => (false, 0.0, 0.0, 0.0),
    };
    PayloadObservation {
        header: Header::default(),
        tick: frame.tick,
        frame_seq: frame.header.seq,
        frame_stamp: frame.header.stamp,
        valid,
        state: PayloadState {
            u_frac: u_px / w,
            v_frac: v_px / h,
            area_frac: area_px2 / (w * h),
        },
        u_px,
        v_px,
        area_px2,
        image_width: frame.width,
        image_height: frame.height,
    }
}

/// Tracks every frame on the camera key until `shutdown`.
pub async fn run(
    bus: Bus,
    mut tracker: Tracker,
    shutdown: impl std::future::Future<Output = ()>,
) -> anyhow::Result<()> {
    let mut frames = bus
        .subscriber(CAMERA_FRAME, Delivery::Fifo { capacity: 64 })
        .await
        .context("subscribing to camera frames")?;
    let state = bus.publisher(STATE).await?;
    let clock = bus.clock().clone();
    tokio::pin!(shutdown);
    let mut tracked = 0u64;
    let mut untrackable = 0u64;
    loop {
        let frame = tokio::select! {
            f = frames.recv() => match f { Some(f) => f.message, None => break },
            _ = &mut shutdown => break,
        };
        let blob = match frame_as_mat(&frame).and_then(|mat| tracker.detect(&mat)) {
            Ok(blob) => blob,
            Err(e) => {
                untrackable += 1;
                // The first, then every 100th: a broken source must not flood the log.
                if untrackable % 100 == 1 {
                    tracing::warn!(
                        frame = frame.header.seq,
                        untrackable,
                        "cannot track this frame: {e}"
                    );
                }
                None
            }
        };
        let observation = observe(&frame, blob);
        // In simulation time the observation belongs to the frame's instant; in wall-clock
        // mode it is stamped when it was made (its age is frame_stamp's).
        let stamp = match clock.mode() {
            skyhook_bus::ClockMode::Sim => skyhook_msgs::Stamp {
                wall_time_ns: skyhook_bus::unix_time_ns(),
                sim_time_ns: frame.header.stamp.sim_time_ns,
            },
            skyhook_bus::ClockMode::Wall => clock.stamp(),
        };
        state.publish_stamped(observation, stamp).await?;
        tracked += 1;
        if tracked.is_multiple_of(300) {
            tracing::info!(
                tracked,
                rejected = frames.stats().rejected(),
                dropped = frames.stats().overflowed(),
                "frames tracked"
            );
        }
    }
    bus.close().await;
    Ok(())
}
