//! The `adapter` node: keeps the test-time data set D_test of the current flight and infers the
//! posterior q(z_test) over the dynamics variable from it, with θ frozen (the paper's eq.
//! latent), publishing (μ, Σ) for the planner.
//!
//! - Wall clock: an anytime loop. Each round takes in the transitions and phase events that
//!   arrived, runs as many gradient steps as fit in one publishing period (minibatches of 16
//!   by default, as the authors' online trainer does) from the current posterior, and
//!   publishes the result, so the posterior goes out at the publishing rate (4 Hz by default)
//!   whether or not the planner is listening.
//! - Simulation time: after each transition, a fixed number of steps with a seed derived from
//!   the tick, then a publication, so an episode is reproducible. A transition seen again (the
//!   planner asking, after a lost message) is answered with the posterior as it stands.
//!
//! A round whose posterior is not finite, strays beyond [`MAX_ABS_MEAN`] or lowers the ELBO
//! by more than `divergence_nats` per transition (estimated for both posteriors on the same
//! draws) is discarded and the last good posterior kept. A phase event flushes D_test and
//! resets the posterior to the prior N(0, I) (or keeps it: [`AfterFlush`]), optionally leaving
//! out the transitions of the change's settling (`settle_transitions`). Without a model the
//! node publishes the prior.

pub mod command_line;

use std::collections::VecDeque;
use std::sync::Arc;
use std::time::{Duration, Instant};

use skyhook_bus::{Bus, ClockMode, Delivery, Publisher, TypedSubscriber};
use skyhook_model::inference::{Budget, InferenceOptions, TestTransition};
use skyhook_model::{DynamicsModel, Posterior};
use skyhook_msgs::keys::{PHASE, POSTERIOR, TRANSITION};
use skyhook_msgs::{Header, LatentPosterior, PhaseEvent, Transition};

/// A posterior mean further than this from the prior's (in prior standard deviations) is
/// taken for divergence: meta-training places tasks within a few units of the origin.
pub const MAX_ABS_MEAN: f64 = 10.0;

/// Transitions needed before inference starts (the authors' `train_min_buffer_size`).
pub const MIN_TRANSITIONS: usize = 2;

#[derive(Debug, Clone)]
pub struct AdapterOptions {
    /// Dimension of the prior published when there is no model.
    pub latent_dim: usize,
    /// Keep at most this many transitions (a sliding window); `None` keeps all since the last flush.
    pub window: Option<usize>,
    /// Wall-clock mode: length of one inference round, after which the posterior is published.
    pub publish_period: Duration,
    /// Learning rate, KL weight, minibatch and seed of the gradient steps.
    pub inference: InferenceOptions,
    /// Simulation-time mode: gradient steps after each transition.
    pub steps_per_transition: usize,
    /// A round that lowers the ELBO by more than this (nats per transition) is discarded.
    pub divergence_nats: f64,
    /// What a phase event leaves of the posterior.
    pub after_flush: AfterFlush,
    /// Transitions after a phase event that are not taken in: the change's own transient (a
    /// drone settling under a new load), which no training flight shows.
    pub settle_transitions: u64,
    /// Where inference starts on a new flight or phase.
    pub start: StartFrom,
}

/// Where test-time inference starts.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum StartFrom {
    /// The prior N(0, I), the paper's (section IV-C: "initialize q to be the prior").
    #[default]
    Prior,
    /// An ablation: once [`START_TRANSITIONS`] transitions are in, the prior or one
    /// of the training tasks' posteriors (their σ widened to at least [`TASK_START_MIN_STD`]),
    /// whichever explains them best (the expected log-likelihood under it); gradient steps on
    /// the test-time ELBO go on from there. It spares the posterior the walk from the prior to
    /// a task far from it, and uses only what the checkpoint stores. The choice leaves out the
    /// KL term: on 4 transitions it weighs a task start's distance from the prior 4 times a
    /// transition's likelihood, so the prior wins unless the data scream (measured: with the
    /// ELBO, 2 of 10 flights started from a task); the steps that follow weigh it as usual.
    BestTask,
}

impl std::fmt::Display for StartFrom {
    /// The name [`FromStr`](std::str::FromStr) reads.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Self::Prior => "prior",
            Self::BestTask => "best-task",
        })
    }
}

impl std::str::FromStr for StartFrom {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "prior" => Ok(Self::Prior),
            "best-task" => Ok(Self::BestTask),
            other => Err(format!("`{other}`: expected prior or best-task")),
        }
    }
}

/// Transitions [`StartFrom::BestTask`] waits for before it compares the starts: one second
/// of flight at 4 Hz.
pub const START_TRANSITIONS: usize = 4;

/// The least σ a training task's posterior starts with under [`StartFrom::BestTask`]: the
/// meta-trained ones are far narrower (σ 0.04-0.9), and a start that narrow would leave the
/// gradient steps no room to move from it.
pub const TASK_START_MIN_STD: f64 = 0.3;

/// Transitions left out after a phase event by default: 2 s at 4 Hz. Chosen by measurement
/// (the pick-up task, latent, 20 trials, docs/RESULTS.md): with none the posterior ran off
/// explaining the attach transient and 8 of 20 were delivered; leaving out 4 or 8 delivered 13
/// (every flight that kept the magnet in view), 8 releasing nearer the goal (2.6 cm against
/// 3.0); keeping the last posterior instead of the prior delivered 9.
pub const DEFAULT_SETTLE_TRANSITIONS: u64 = 8;

/// Where inference starts again after a phase event.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum AfterFlush {
    /// The prior N(0, I): the new phase is a new task.
    #[default]
    Prior,
    /// The last posterior: the new phase starts from what the old one had learnt.
    KeepPosterior,
}

impl std::fmt::Display for AfterFlush {
    /// The name [`FromStr`](std::str::FromStr) reads.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Self::Prior => "prior",
            Self::KeepPosterior => "keep",
        })
    }
}

impl std::str::FromStr for AfterFlush {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "prior" => Ok(Self::Prior),
            "keep" => Ok(Self::KeepPosterior),
            other => Err(format!("`{other}`: expected prior or keep")),
        }
    }
}

impl Default for AdapterOptions {
    fn default() -> Self {
        Self {
            latent_dim: 1,
            window: None,
            publish_period: Duration::from_millis(250),
            inference: InferenceOptions {
                batch_size: Some(16),
                ..InferenceOptions::default()
            },
            steps_per_transition: 20,
            divergence_nats: 1.0,
            after_flush: AfterFlush::Prior,
            settle_transitions: DEFAULT_SETTLE_TRANSITIONS,
            start: StartFrom::Prior,
        }
    }
}

/// The test-time data set of the current flight.
#[derive(Debug, Default)]
pub struct TestTimeData {
    transitions: VecDeque<Transition>,
    window: Option<usize>,
}

impl TestTimeData {
    pub fn new(window: Option<usize>) -> Self {
        Self {
            transitions: VecDeque::new(),
            window,
        }
    }
    pub fn push(&mut self, t: Transition) {
        self.transitions.push_back(t);
        if let Some(w) = self.window {
            while self.transitions.len() > w {
                self.transitions.pop_front();
            }
        }
    }
    pub fn flush(&mut self) {
        self.transitions.clear();
    }
    pub fn len(&self) -> usize {
        self.transitions.len()
    }
    pub fn is_empty(&self) -> bool {
        self.transitions.is_empty()
    }
    pub fn iter(&self) -> impl Iterator<Item = &Transition> {
        self.transitions.iter()
    }
}

/// What one inference round did.
#[derive(Debug, Clone, PartialEq)]
pub enum Round {
    /// Fewer than [`MIN_TRANSITIONS`] transitions, or no model: nothing to do.
    Idle,
    Accepted {
        steps: usize,
        elbo: f64,
    },
    /// The round's posterior was discarded; the last good one stands.
    Discarded {
        reason: String,
    },
}

/// Test-time inference over the current flight, independent of the bus.
pub struct Adapter {
    model: Option<Arc<DynamicsModel>>,
    options: AdapterOptions,
    data: TestTimeData,
    posterior: Posterior,
    elbo: f64,
    steps_since_reset: u64,
    /// Newest transition tick taken in (kept across flushes).
    newest_tick: u64,
    /// Transitions with a tick below this belong to a phase already flushed.
    flushed_before: u64,
    /// Transitions with a tick below this (and from `flushed_before`) are the settling after
    /// the last flush.
    settled_from: u64,
    pub discarded_rounds: u64,
    pub accepted_rounds: u64,
    /// The start of this flight or phase is still to be chosen ([`StartFrom`]).
    start_pending: bool,
}

/// The best start for inference on `data` among `current` and the model's training tasks'
/// posteriors (σ widened to [`TASK_START_MIN_STD`]), by the expected log-likelihood per
/// transition (the test-time ELBO with its KL term added back); `None` when `current` is best.
fn best_start(
    model: &DynamicsModel,
    data: &skyhook_model::inference::TestTimeData,
    current: &Posterior,
    seed: u64,
) -> anyhow::Result<Option<Posterior>> {
    // Several samples of z each: the comparison is between starts, not between draws.
    const SAMPLES: usize = 8;
    let check_seed = seed ^ 0x57a7;
    let rows = data.len().max(1) as f64;
    let log_likelihood = |q: &Posterior| -> anyhow::Result<f64> {
        Ok(model.test_time_elbo(data, q, SAMPLES, check_seed)? + q.kl_to_prior() / rows)
    };
    let mut best = (log_likelihood(current)?, None);
    for task in &model.tasks {
        let Some(q) = &task.posterior else { continue };
        if q.dim() != current.dim() {
            continue;
        }
        let start = Posterior {
            mean: q.mean.clone(),
            std: q.std.iter().map(|s| s.max(TASK_START_MIN_STD)).collect(),
        };
        let ll = log_likelihood(&start)?;
        if ll.is_finite() && ll > best.0 {
            tracing::info!(task = %task.name, log_likelihood = ll, over = best.0, "starting inference from a training task");
            best = (ll, Some(start));
        }
    }
    Ok(best.1)
}

impl Adapter {
    /// An adapter over `model` (latent or known variant), or publishing the prior without one.
    pub fn new(model: Option<Arc<DynamicsModel>>, options: AdapterOptions) -> anyhow::Result<Self> {
        let dim = match &model {
            Some(m) => {
                let dz = m.dynamics_variable_dim();
                anyhow::ensure!(
                    dz > 0,
                    "the adapter needs a model with a dynamics variable (latent or known); this one is {}",
                    m.variant()
                );
                dz
            }
            None => options.latent_dim,
        };
        Ok(Self {
            model,
            data: TestTimeData::new(options.window),
            options,
            posterior: Posterior::prior(dim),
            elbo: 0.0,
            steps_since_reset: 0,
            newest_tick: 0,
            flushed_before: 0,
            settled_from: 0,
            discarded_rounds: 0,
            accepted_rounds: 0,
            start_pending: true,
        })
    }

    pub fn posterior(&self) -> &Posterior {
        &self.posterior
    }

    pub fn transitions(&self) -> usize {
        self.data.len()
    }

    /// Takes in a transition; one from before the last flush, or of the settling after it,
    /// is dropped.
    pub fn push(&mut self, t: Transition) {
        if t.tick < self.flushed_before {
            tracing::debug!(tick = t.tick, "dropping a transition from before the flush");
            return;
        }
        self.newest_tick = self.newest_tick.max(t.tick);
        if t.tick < self.settled_from {
            tracing::debug!(
                tick = t.tick,
                "dropping a transition of the settling after a flush"
            );
            return;
        }
        self.data.push(t);
    }

    /// A phase event: forget D_test, start again from the prior (or the last posterior, as
    /// the options say), and leave out the settling transitions that follow.
    pub fn flush(&mut self, event: &PhaseEvent) {
        tracing::info!(
            phase = ?event.phase,
            tick = event.tick,
            dropped = self.data.len(),
            after = ?self.options.after_flush,
            settle = self.options.settle_transitions,
            "flushing the test-time data"
        );
        self.data.flush();
        self.flushed_before = event.tick;
        // The new phase's first transition: the event's tick, or the next one to come when
        // it is older (a wall-clock detector's events carry no control tick).
        let first = event.tick.max(self.newest_tick + 1);
        self.settled_from = first + self.options.settle_transitions;
        if self.options.after_flush == AfterFlush::Prior {
            self.posterior = Posterior::prior(self.posterior.dim());
        }
        self.elbo = 0.0;
        self.steps_since_reset = 0;
        self.start_pending = true;
    }

    /// One inference round from the current posterior.
    pub fn round(&mut self, budget: Budget, seed: u64) -> anyhow::Result<Round> {
        let Some(model) = &self.model else {
            return Ok(Round::Idle);
        };
        if self.data.len() < MIN_TRANSITIONS {
            return Ok(Round::Idle);
        }
        let transitions: Vec<TestTransition> = self.data.iter().map(TestTransition::from).collect();
        let data = model.test_time_data(&transitions)?;
        let options = InferenceOptions {
            seed,
            ..self.options.inference.clone()
        };
        if self.start_pending && self.data.len() >= START_TRANSITIONS {
            self.start_pending = false;
            if self.options.start == StartFrom::BestTask {
                if let Some(start) = best_start(model, &data, &self.posterior, seed)? {
                    self.posterior = start;
                }
            }
        }
        let outcome = model.infer_posterior(&data, &self.posterior, budget, &options)?;
        let candidate = outcome.posterior;
        let check_seed = seed ^ 0xe1b0;
        let before = model.test_time_elbo(&data, &self.posterior, 1, check_seed)?;
        let after = model.test_time_elbo(&data, &candidate, 1, check_seed)?;
        let reason = if !candidate
            .mean
            .iter()
            .chain(&candidate.std)
            .all(|v| v.is_finite())
            || !after.is_finite()
        {
            Some("a non-finite posterior or ELBO".to_owned())
        } else if let Some(m) = candidate.mean.iter().find(|m| m.abs() > MAX_ABS_MEAN) {
            Some(format!("a mean of {m:.2}, beyond ±{MAX_ABS_MEAN}"))
        } else if after < before - self.options.divergence_nats {
            Some(format!(
                "the ELBO fell from {before:.3} to {after:.3} nats per transition"
            ))
        } else {
            None
        };
        if let Some(reason) = reason {
            self.discarded_rounds += 1;
            tracing::warn!(%reason, "discarding an inference round; keeping the last good posterior");
            return Ok(Round::Discarded { reason });
        }
        self.posterior = candidate;
        self.elbo = after;
        self.steps_since_reset += outcome.steps as u64;
        self.accepted_rounds += 1;
        Ok(Round::Accepted {
            steps: outcome.steps,
            elbo: after,
        })
    }

    /// The current posterior as it goes on the bus.
    pub fn message(&self) -> LatentPosterior {
        LatentPosterior {
            header: Header::default(),
            tick: self.newest_tick,
            mean: self.posterior.mean.clone(),
            variance: self.posterior.variance(),
            transitions_used: self.data.len() as u32,
            elbo: self.elbo,
            steps: self.steps_since_reset,
        }
    }
}

/// Applies the pending phase events of ticks up to `through` (simulation time), in order.
fn flush_due(
    adapter: &mut Adapter,
    pending: &mut std::collections::VecDeque<PhaseEvent>,
    through: u64,
) {
    while pending.front().is_some_and(|p| p.tick <= through) {
        let p = pending.pop_front().expect("checked");
        adapter.flush(&p);
    }
}

pub async fn run(
    bus: Bus,
    model: Option<Arc<DynamicsModel>>,
    options: AdapterOptions,
    shutdown: impl std::future::Future<Output = ()>,
) -> anyhow::Result<()> {
    let mut inputs = Inputs {
        transitions: bus
            .subscriber(TRANSITION, Delivery::Fifo { capacity: 4096 })
            .await?,
        phases: bus.subscriber(PHASE, Delivery::FIFO).await?,
        publisher: bus.publisher(POSTERIOR).await?,
    };
    let mode = bus.clock().mode();
    let adapter = Adapter::new(model, options.clone())?;
    if adapter.model.is_none() {
        tracing::warn!("no model given (--model): publishing the prior N(0, I)");
    }
    inputs.publisher.publish(adapter.message()).await?;
    tokio::pin!(shutdown);
    let result = match mode {
        ClockMode::Sim => run_lockstep(adapter, &mut inputs, &options, shutdown).await,
        ClockMode::Wall => run_wall_clock(adapter, &mut inputs, &options, shutdown).await,
    };
    bus.close().await;
    result
}

/// What the adapter hears and says.
struct Inputs {
    transitions: TypedSubscriber<Transition>,
    phases: TypedSubscriber<PhaseEvent>,
    publisher: Publisher<LatentPosterior>,
}

/// Simulation time: a round of `steps_per_transition` gradient steps per transition, and its
/// posterior published before the next transition is taken.
async fn run_lockstep(
    mut adapter: Adapter,
    inputs: &mut Inputs,
    options: &AdapterOptions,
    mut shutdown: std::pin::Pin<&mut impl std::future::Future<Output = ()>>,
) -> anyhow::Result<()> {
    // Phase events are applied in tick order with the transitions, whichever arrives first:
    // one that happened during tick t's physics flushes after transition t-1 and before
    // transition t. A flush publishes nothing here: the planner waits for the posterior of
    // each transition, and an extra one would race it.
    let mut pending: std::collections::VecDeque<PhaseEvent> = Default::default();
    // The last transition again is the planner asking (its posterior was lost, or the
    // transition seemed to be): answer with the posterior as it stands, without another round
    // or a second copy of the data.
    let mut last_taken: Option<u64> = None;
    loop {
        tokio::select! {
            biased;
            _ = &mut shutdown => return Ok(()),
            p = inputs.phases.recv() => {
                let Some(p) = p else { return Ok(()) };
                pending.push_back(p.message);
                let through = adapter.newest_tick.saturating_add(1);
                flush_due(&mut adapter, &mut pending, through);
            }
            t = inputs.transitions.recv() => {
                let Some(t) = t else { return Ok(()) };
                let tick = t.message.tick;
                if last_taken == Some(tick) {
                    tracing::debug!(tick, "a transition seen before: publishing the posterior again");
                    publish(&inputs.publisher, &adapter).await?;
                    continue;
                }
                last_taken = Some(tick);
                flush_due(&mut adapter, &mut pending, tick);
                adapter.push(t.message);
                let seed = options.inference.seed ^ tick.wrapping_mul(0x9e37_79b9_7f4a_7c15);
                // Inference is CPU-bound: off the async threads.
                let steps = options.steps_per_transition;
                let (a, round) = tokio::task::spawn_blocking(move || {
                    let round = adapter.round(Budget::Steps(steps), seed);
                    (adapter, round)
                })
                .await?;
                adapter = a;
                report(&adapter, &round?);
                publish(&inputs.publisher, &adapter).await?;
                flush_due(&mut adapter, &mut pending, tick.saturating_add(1));
            }
        }
    }
}

/// Wall clock: as many gradient steps as fit in each publish period, on the data that came
/// meanwhile, and a posterior published after each round.
async fn run_wall_clock(
    mut adapter: Adapter,
    inputs: &mut Inputs,
    options: &AdapterOptions,
    mut shutdown: std::pin::Pin<&mut impl std::future::Future<Output = ()>>,
) -> anyhow::Result<()> {
    loop {
        let round_started = Instant::now();
        while let Some(p) = inputs.phases.try_recv() {
            adapter.flush(&p.message);
        }
        while let Some(t) = inputs.transitions.try_recv() {
            adapter.push(t.message);
        }
        let deadline = round_started + options.publish_period;
        let seed = options.inference.seed ^ adapter.steps_since_reset;
        let work = tokio::task::spawn_blocking(move || {
            let round = adapter.round(Budget::Until(deadline), seed);
            (adapter, round)
        });
        let (a, round) = tokio::select! {
            r = work => r?,
            _ = &mut shutdown => return Ok(()),
        };
        adapter = a;
        let round = round?;
        report(&adapter, &round);
        if round == Round::Idle {
            // Nothing to infer: wait out the period, or for data.
            tokio::select! {
                _ = tokio::time::sleep_until(deadline.into()) => {}
                _ = &mut shutdown => return Ok(()),
            }
        }
        publish(&inputs.publisher, &adapter).await?;
    }
}

async fn publish(publisher: &Publisher<LatentPosterior>, adapter: &Adapter) -> anyhow::Result<()> {
    publisher.publish(adapter.message()).await?;
    Ok(())
}

/// Accepted rounds between status lines in the log: every 5 s on the wall clock, every 20
/// transitions in simulation time.
const STATUS_EVERY_ROUNDS: u64 = 20;

fn report(adapter: &Adapter, round: &Round) {
    if let Round::Accepted { steps, elbo } = round {
        if adapter.accepted_rounds % STATUS_EVERY_ROUNDS == 1 {
            tracing::info!(
                transitions = adapter.transitions(),
                steps = adapter.steps_since_reset,
                round_steps = steps,
                "z ~ N({:.3?}, σ {:.3?}), ELBO {elbo:.3} nats per transition",
                adapter.posterior.mean,
                adapter.posterior.std,
            );
        }
    }
}
