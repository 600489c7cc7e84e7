//! The `planner` node: a velocity command every control tick, from the freshest observation
//! and the reference path.
//!
//! - [`reference`]: the authors' circle, square and figure-8, and the time-indexed follower.
//! - [`pid`]: the PID baseline controller (the only controller so far; the model-predictive
//!   controllers arrive with the learned model).
//! - [`node`]: the bus loop in wall-clock and simulation time, with the hover safety rules.
//! - [`step_noise`]: the authors' step noise on idle axes, for collecting training data.
//! - [`random_pilot`]: step noise on every axis, kept in view: the data-collection pilot.

pub mod node;
pub mod pid;
pub mod random_pilot;
pub mod reference;
pub mod step_noise;
