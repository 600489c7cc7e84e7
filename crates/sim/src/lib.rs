//! Skyhook's simulated drone: a Tello-like quadcopter with a cable-suspended payload, an
//! external pinhole camera, the simulation clock and a Tello SDK peer.
//!
//! - [`dynamics`]: the hybrid taut/slack drone–cable–payload system, integrated with RK4.
//! - [`inner_loop`]: the drone's onboard velocity loop (lag, delay, limits, drift).
//! - [`world`]: one episode: flight states, magnet pick-up, release, payloads.
//! - [`camera`]: OpenCV's pinhole model and the frame renderer.
//! - [`scenario`]: the TOML scenario files, validated before anything starts.
//! - [`tello_peer`]: the drone as a Tello SDK 2.0 peer on UDP, for testing the bridge.
//! - [`node`]: the `sim` node on the bus, in wall-clock or lockstep simulation time.

pub mod camera;
pub mod dynamics;
pub mod inner_loop;
pub mod node;
pub mod offline;
pub mod scenario;
pub mod tello_peer;
pub mod world;

/// A vector in the world frame (x right as the camera sees it, y away from it, z up).
pub type Vec3 = nalgebra::Vector3<f64>;
