//! The `vision` node: camera frames in, payload observations out.
//!
//! - [`tracker`]: the OpenCV colour-blob detector.
//! - [`gating`]: the authors' temporal gating (stable after N frames, jump gate, hold).
//! - [`source`]: frames from the bus or from OpenCV's `VideoCapture`, reopened when they drop.
//! - [`annotate`]: debug frames with the track drawn on them.
//! - [`calibrate`]: HSV ranges for a new payload colour from a picture of it.
//! - [`phase`]: pick-up and release decided from the magnet's and the cargo's blobs.
//! - [`node`]: the bus loop, one observation per frame, timestamps carried through.

pub mod annotate;
pub mod calibrate;
pub mod command_line;
pub mod gating;
pub mod node;
pub mod phase;
pub mod tracker;
