//! The `tello-bridge` node: the bus on one side, a DJI Tello's SDK 2.0 (UDP text protocol) on
//! the other, on the same keys as the `sim` node.
//!
//! - [`sdk`]: the UDP client, a timeout on every reply.
//! - [`state`]: the state string parser.
//! - [`envelope`]: speed cap, height floor and ceiling, m/s → rc.
//! - [`video`]: the camera's H.264 stream, relayed to the decoder with per-frame latency.
//! - [`bridge`]: the loop and its safety rules.

pub mod bridge;
pub mod envelope;
pub mod sdk;
pub mod state;
pub mod video;

pub use bridge::{run, BridgeOptions};
