//! The `planner` node: a velocity command every control tick, from the freshest observation
//! and the reference path.
//!
//! - [`reference`]: the authors' circle, square and figure-8, waypoint files, live references
//!   and the time-indexed follower.
//! - [`mpc`]: the cross-entropy method over the learned ensemble (the `latent`, `known`,
//!   `mbrl` and `history` controllers).
//! - [`oracle`]: the same CEM over the simulator's own physics and true parameters, the
//!   limit a perfect model would reach (experiments only).
//! - [`audit`]: each plan replayed on the simulator's physics beside the oracle's, to find
//!   where a learned controller's gap to the oracle is (experiments only).
//! - [`pid`]: the PID baseline controller; [`pid_tuning`]: its gains, tuned on a held-out path.
//! - [`mission`]: tasks in legs (fly to the payload until attached, carry it to the goal and
//!   release it, fly back), flown by the planner on its control ticks.
//! - [`controller`]: the controllers a tick runs, behind one trait (model CEM, oracle, PID,
//!   the data-collection pilot), one file each.
//! - [`node`]: the bus loop in wall-clock and simulation time, with the hover safety rules.
//! - [`tick_timing`]: a wall-clock tick's plan time and frame-to-command latency, logged.
//! - [`step_noise`]: the authors' step noise on idle axes, for collecting training data.
//! - [`random_pilot`]: step noise on every axis, kept in view: the data-collection pilot.
//! - [`simulated`]: that pilot flying the simulator in process, for quick training data.

pub mod audit;
pub mod command_line;
pub mod controller;
pub mod mission;
pub mod mpc;
pub mod node;
pub mod oracle;
pub mod pid;
pub mod pid_tuning;
pub mod random_pilot;
pub mod reference;
pub mod simulated;
pub mod step_noise;
pub mod tick_timing;
