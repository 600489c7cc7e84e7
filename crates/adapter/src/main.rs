//! `skyhook-adapter`: online adaptation node.

use std::sync::Arc;
use std::time::Duration;

use anyhow::Context;
use clap::Parser;
use skyhook_adapter::command_line::AdapterArgs;
use skyhook_adapter::AdapterOptions;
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
struct Cli {
    #[command(flatten)]
    bus: BusArgs,
    #[command(flatten)]
    node: AdapterArgs,
}

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    init_tracing();
    let Cli { bus, node: args } = Cli::parse();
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
    let bus = Bus::open(&bus, "adapter", ClockRole::Follower)
        .await
        .context("joining the bus")?;
    skyhook_adapter::run(bus, model, options, shutdown_signal()).await
}
