//! The adapter node's options (`skyhook-adapter --help`): the struct its binary parses and
//! whoever starts one fills in ([`NodeArgs::to_args`](skyhook_bus::command_line::NodeArgs::to_args) writes its
//! command line).

use std::path::PathBuf;

use crate::{AfterFlush, StartFrom};

/// The adapter's own options (the bus's, [`skyhook_bus::node::BusArgs`], come beside them).
#[derive(clap::Args, serde::Serialize, Debug, Clone, PartialEq)]
pub struct AdapterArgs {
    /// Checkpoint of a latent- or known-variable model (`skyhook train --out`).
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// Dimension of the prior published without a model.
    #[arg(long, default_value_t = 1)]
    pub latent_dim: usize,
    /// Keep only the newest N transitions.
    #[arg(long)]
    pub window: Option<usize>,
    /// Posterior publishing rate in wall-clock mode (one inference round per publication).
    #[arg(long, default_value_t = 4.0)]
    pub rate_hz: f64,
    /// Transitions per gradient step (a random minibatch); 0 uses all of them.
    #[arg(long, default_value_t = 16)]
    pub batch: usize,
    /// Adam's learning rate on (μ, log σ).
    #[arg(long, default_value_t = 1e-2)]
    pub learning_rate: f64,
    /// Weight of KL(q || N(0, I)) against the data's log-likelihood.
    #[arg(long, default_value_t = 1.0)]
    pub kl_weight: f64,
    /// Simulation time: gradient steps after each transition.
    #[arg(long, default_value_t = 20)]
    pub steps_per_transition: usize,
    /// Discard a round that lowers the ELBO by more than this many nats per transition.
    #[arg(long, default_value_t = 1.0)]
    pub divergence_nats: f64,
    /// Where inference starts again after a phase event: prior (N(0, I)) or keep (the last
    /// posterior).
    #[arg(long, default_value = "prior")]
    #[serde(serialize_with = "skyhook_bus::command_line::as_text")]
    pub after_flush: AfterFlush,
    /// Transitions after a phase event left out of D_test: the change's own transient (the
    /// drone settling under a new load), which no training flight has.
    #[arg(long, default_value_t = crate::DEFAULT_SETTLE_TRANSITIONS)]
    pub settle_transitions: u64,
    /// Where inference starts on a flight or after a phase event: prior (N(0, I), the
    /// paper's) or best-task (an ablation: after 4 transitions, the prior or a training task's
    /// posterior, σ at least 0.3, whichever explains them best).
    #[arg(long, default_value = "prior")]
    #[serde(serialize_with = "skyhook_bus::command_line::as_text")]
    pub start: StartFrom,
    /// Seed of the minibatches and the reparameterised draws (with the tick).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
}

skyhook_bus::node_args!(AdapterArgs, "skyhook-adapter");

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_option_reads_back_as_written() {
        let args = AdapterArgs {
            model: Some("models/latent.skm".into()),
            latent_dim: 3,
            window: Some(40),
            rate_hz: 8.0,
            batch: 0,
            learning_rate: 5e-3,
            kl_weight: 0.5,
            steps_per_transition: 10,
            divergence_nats: 2.0,
            after_flush: AfterFlush::KeepPosterior,
            settle_transitions: 4,
            start: StartFrom::BestTask,
            seed: 9,
        };
        skyhook_bus::command_line::check_round_trip(&[args]).unwrap();
    }
}
