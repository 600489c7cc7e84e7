//! The physics of Skyhook's simulated lab, with no bus and no node: a Tello-like quadcopter
//! with a cable-suspended payload, its onboard velocity loop, an external pinhole camera, and
//! the episode around them. The `sim` node runs it on the bus; the planner's oracle and the
//! offline flights (PID tuning, training data) run it in process.
//!
//! - [`dynamics`]: the hybrid taut/slack drone–cable–payload system, integrated with RK4.
//! - [`inner_loop`]: the drone's onboard velocity loop (lag, delay, limits, drift).
//! - [`world`]: one episode: flight states, magnet pick-up, release, payloads.
//! - [`camera`]: OpenCV's pinhole model and the frame renderer.
//! - [`scenario`]: the TOML scenario files, validated before anything starts.
//! - [`unit_draws`]: ranges drawn once per drone or camera rather than per flight.
//! - [`offline`]: flights in process, without the bus, one control period at a time.

pub mod camera;
pub mod dynamics;
pub mod inner_loop;
pub mod offline;
pub mod scenario;
pub mod unit_draws;
pub mod world;

/// A vector in the world frame (x right as the camera sees it, y away from it, z up).
pub type Vec3 = nalgebra::Vector3<f64>;
