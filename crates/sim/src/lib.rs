//! Skyhook's simulated drone on the bus: the `sim` node, which runs the lab's physics
//! (`skyhook-physics`) in wall-clock or lockstep simulation time, and a Tello SDK peer.
//!
//! - [`node`]: the `sim` node on the bus, in wall-clock or lockstep simulation time.
//! - [`tello_peer`]: the drone as a Tello SDK 2.0 peer on UDP, for testing the bridge.

pub mod command_line;
pub mod node;
pub mod tello_peer;
