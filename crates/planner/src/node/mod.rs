//! The planner's control loop.
//!
//! Every tick: take the freshest observation; if it is valid and younger than
//! `stale_after`, command toward the reference, otherwise hover (zero velocity). On the wall
//! clock, observations that stop arriving for `silence_after` (vision or its camera gone)
//! bring a hover command at once, between ticks. Commands are
//! clamped by the controller and carry a time-to-live. Once s_{t+1} is seen, the transition
//! (s_t, a_t, s_{t+1}) goes out for the adapter and for data collection.
//!
//! In simulation time a tick starts with the sim's clock message for tick k; the observation
//! of the frame taken at t_k is awaited (vision handles frames in order), and the command is
//! stamped with t_k and tick k so the sim can proceed.
//!
//! With a mission ([`crate::mission`]) the planner follows its legs instead of one reference,
//! hears the phase events, and sends a leg's action (a release) before the tick's velocity.

mod io;
mod loops;
pub mod options;
pub mod tick;

pub use crate::controller::Horizon;
pub use loops::run;
pub use options::{Failsafe, FailsafeAction, PlannerOptions, ReferenceSpec, RETURN_LIMIT};
pub use tick::{Decision, Planner};
