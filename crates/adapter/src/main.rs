//! `skyhook-adapter`: online adaptation node.

use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use anyhow::Context;
use clap::Parser;
use skyhook_adapter::{AdapterOptions, AfterFlush, StartFrom};
use skyhook_bus::{init_tracing, shutdown_signal, Bus, BusArgs, ClockRole};
use skyhook_model::inference::InferenceOptions;
use skyhook_model::DynamicsModel;

/// Keeps the current flight's transitions (skyhook/<drone>/transition, flushed on
/// skyhook/<drone>/phase), infers the posterior over the dynamics variable from them with the
/// model's weights frozen, and publishes it on skyhook/<drone>/posterior. On the wall clock it
/// runs as many gradient steps as fit between publications; in simulation time a fixed number
/// per transition. Without --model it publishes the prior N(0, I).
#[derive(Parser, Debug)]
#[command(version)]
struct Args {
    #[command(flatten)]
    bus: BusArgs,
    /// Checkpoint of a latent- or known-variable model (`skyhook train --out`).
    #[arg(long)]
    model: Option<PathBuf>,
    /// Dimension of the prior published without a model.
    #[arg(long, default_value_t = 1)]
    latent_dim: usize,
    /// Keep only the newest N transitions.
    #[arg(long)]
    window: Option<usize>,
    /// Posterior publishing rate in wall-clock mode (one inference round per publication).
    #[arg(long, default_value_t = 4.0)]
    rate_hz: f64,
    /// Transitions per gradient step (a random minibatch); 0 uses all of them.
    #[arg(long, default_value_t = 16)]
    batch: usize,
    /// Adam's learning rate on (μ, log σ).
    #[arg(long, default_value_t = 1e-2)]
    learning_rate: f64,
    /// Weight of KL(q || N(0, I)) against the data's log-likelihood.
    #[arg(long, default_value_t = 1.0)]
    kl_weight: f64,
    /// Simulation time: gradient steps after each transition.
    #[arg(long, default_value_t = 20)]
    steps_per_transition: usize,
    /// Discard a round that lowers the ELBO by more than this many nats per transition.
    #[arg(long, default_value_t = 1.0)]
    divergence_nats: f64,
    /// Where inference starts again after a phase event: prior (N(0, I)) or keep (the last
    /// posterior).
    #[arg(long, default_value = "prior")]
    after_flush: AfterFlush,
    /// Transitions after a phase event left out of D_test: the change's own transient (the
    /// drone settling under a new load), which no training flight has.
    #[arg(long, default_value_t = skyhook_adapter::DEFAULT_SETTLE_TRANSITIONS)]
    settle_transitions: u64,
    /// Where inference starts on a flight or after a phase event: prior (N(0, I), the
    /// paper's) or best-task (an ablation: after 4 transitions, the prior or a training task's
    /// posterior, σ at least 0.3, whichever explains them best).
    #[arg(long, default_value = "prior")]
    start: StartFrom,
    #[arg(long, default_value_t = 0)]
    seed: u64,
}

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    init_tracing();
    let args = Args::parse();
    anyhow::ensure!(
        (1..=skyhook_msgs::MAX_LATENT_DIM).contains(&args.latent_dim),
        "--latent-dim must be within 1..={}",
        skyhook_msgs::MAX_LATENT_DIM
    );
    anyhow::ensure!(
        args.rate_hz.is_finite() && (0.1..=1000.0).contains(&args.rate_hz),
        "--rate-hz must be within 0.1..=1000"
    );
    anyhow::ensure!(
        args.learning_rate.is_finite() && args.learning_rate > 0.0,
        "--learning-rate must be positive"
    );
    anyhow::ensure!(
        args.kl_weight.is_finite() && args.kl_weight >= 0.0,
        "--kl-weight must be zero or positive"
    );
    anyhow::ensure!(
        args.divergence_nats.is_finite() && args.divergence_nats > 0.0,
        "--divergence-nats must be positive"
    );
    let model = match &args.model {
        Some(path) => Some(Arc::new(
            DynamicsModel::load(path).context("loading the model")?,
        )),
        None => None,
    };
    let options = AdapterOptions {
        latent_dim: args.latent_dim,
        window: args.window,
        publish_period: Duration::from_secs_f64(1.0 / args.rate_hz),
        inference: InferenceOptions {
            learning_rate: args.learning_rate,
            kl_weight: args.kl_weight,
            batch_size: (args.batch > 0).then_some(args.batch),
            seed: args.seed,
        },
        steps_per_transition: args.steps_per_transition,
        divergence_nats: args.divergence_nats,
        after_flush: args.after_flush,
        settle_transitions: args.settle_transitions,
        start: args.start,
    };
    let bus = Bus::open(&args.bus, "adapter", ClockRole::Follower)
        .await
        .context("joining the bus")?;
    skyhook_adapter::run(bus, model, options, shutdown_signal()).await
}
