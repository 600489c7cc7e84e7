//! The `tello-bridge` node: the bus on one side, a DJI Tello's SDK 2.0 (UDP text protocol) on
//! the other, on the same keys as the `sim` node.
//!
//! - [`sdk`]: the UDP client, a timeout on every reply.
//! - [`state`]: the state string parser.
//! - [`sticks`]: m/s → rc, and the odometry the geofence is judged on (the envelope itself is
//!   `skyhook_bus::Envelope`, shared with the simulated drone).
//! - [`video`]: the camera's H.264 stream, relayed to the decoder with per-frame latency.
//! - [`bridge`]: the loop and its safety rules.

pub mod bridge;
pub mod command_line;
pub mod sdk;
pub mod state;
pub mod sticks;
pub mod video;

pub use bridge::{run, BridgeOptions};
