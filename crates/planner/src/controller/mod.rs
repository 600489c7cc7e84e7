//! The controllers a tick can run, behind one trait: given the tick's fresh state, the
//! reference ahead and what the other nodes said, a velocity and the horizon it planned over.
//!
//! - [`model`]: CEM over a learned model (the `latent`, `known`, `mbrl` and `history`
//!   controllers: which one is the model's variant), z from the adapter or held fixed.
//! - [`oracle`]: CEM over the simulator's own physics from its exact state (experiments only).
//! - [`pid`]: the PID baseline toward this tick's goal.
//! - [`random`]: the data-collection pilot: step noise kept in view, the reference ignored.
//!
//! The node ([`crate::node`]) owns everything around them: the safety checks before (no fresh
//! observation: hover or the failsafe), the transition after, the mission's legs.
//!
//! [`config`] says which controller and with what; [`control`] is the trait and what passes
//! through it; each controller is a file of its own, and [`Controller::build`] makes one.

pub mod config;
pub mod control;
pub mod model;
pub mod oracle;
pub mod pid;
pub mod random;

pub use config::{Controller, LatentSource, ModelControl};
pub use control::{Control, ControlOutput, Horizon, TickInput};

impl Controller {
    /// The controller this configuration describes, ready to fly.
    pub fn build(&self) -> anyhow::Result<Box<dyn Control>> {
        Ok(match self {
            Controller::Pid(gains) => Box::new(pid::Pid::new(gains.clone())),
            Controller::Random { bounds, seed } => Box::new(random::Random::new(*bounds, *seed)),
            Controller::Model(control) => Box::new(model::ModelPredictive::new(control)?),
            Controller::Oracle {
                scenario,
                cem,
                seed,
            } => Box::new(oracle::Oracle::new(scenario, cem, *seed)?),
        })
    }
}
