//! Which controller a planner runs, and with what: the configuration `skyhook-planner`'s
//! command line (or a test) builds, before anything is set up.

use std::sync::Arc;

use skyhook_model::{DynamicsModel, Posterior};

use crate::mpc::CemConfig;
use crate::pid::PidConfig;
use crate::random_pilot::PilotBounds;

/// What decides the velocity from the state, as configured.
#[derive(Debug, Clone)]
pub enum Controller {
    /// PID toward the reference path.
    Pid(PidConfig),
    /// The data-collection pilot: step noise kept in view (the reference is ignored). The
    /// seed and the node name seed its noise.
    Random { bounds: PilotBounds, seed: u64 },
    /// CEM model-predictive control over a learned model (the `latent`, `known`, `mbrl` and
    /// `history` controllers: which one is the model's variant).
    Model(ModelControl),
    /// CEM over the simulator's own physics, from its exact state (`sim/truth`), with the
    /// episode the scenario draws: experiments only.
    Oracle {
        scenario: Box<skyhook_physics::scenario::Scenario>,
        cem: CemConfig,
        seed: u64,
    },
}

/// Where a model controller's z comes from.
#[derive(Debug, Clone, PartialEq)]
pub enum LatentSource {
    /// The adapter's posterior on the bus (the prior until one arrives).
    Adapter,
    /// A fixed distribution: the prior held for comparison, or a known cable length.
    Fixed(Posterior),
}

/// A model controller's configuration.
#[derive(Clone)]
pub struct ModelControl {
    pub model: Arc<DynamicsModel>,
    pub cem: CemConfig,
    pub latent: LatentSource,
    /// Seeds CEM's sampling (with the tick), so a simulation-time episode is reproducible.
    pub seed: u64,
}

impl std::fmt::Debug for ModelControl {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ModelControl")
            .field("variant", &self.model.variant())
            .field("cem", &self.cem)
            .field("latent", &self.latent)
            .field("seed", &self.seed)
            .finish()
    }
}
