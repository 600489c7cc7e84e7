//! The `vision` node: camera frames in, payload observations out.
//!
//! - [`tracker`]: the OpenCV colour-blob tracker.
//! - [`node`]: the bus loop, one observation per frame, timestamps carried through.

pub mod node;
pub mod tracker;
