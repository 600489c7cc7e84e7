//! The `adapter` node: keeps the test-time data set D_test of the current flight and publishes
//! the posterior over the dynamics variable z.
//!
//! Not yet implemented: test-time inference. The learned model (issue 5) and online inference
//! (issue 6) are still to come, so this node publishes the prior N(0, I) with the size of
//! D_test behind it. It already keeps D_test the way the inference will use it: transitions
//! appended as they arrive, flushed on every phase event, optionally a sliding window.

use std::collections::VecDeque;
use std::time::Duration;

use skyhook_bus::{Bus, ClockMode, Delivery};
use skyhook_msgs::keys::{PHASE, POSTERIOR, TRANSITION};
use skyhook_msgs::{Header, LatentPosterior, Transition};

#[derive(Debug, Clone)]
pub struct AdapterOptions {
    pub latent_dim: usize,
    /// Keep at most this many transitions (a sliding window); `None` keeps all since the last flush.
    pub window: Option<usize>,
    /// Wall-clock mode: how often the posterior is published.
    pub publish_period: Duration,
}

impl Default for AdapterOptions {
    fn default() -> Self {
        Self {
            latent_dim: 1,
            window: None,
            publish_period: Duration::from_millis(250),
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
    pub fn newest_tick(&self) -> u64 {
        self.transitions.back().map(|t| t.tick).unwrap_or(0)
    }
}

/// The standard normal prior, reported with the data behind it.
pub fn prior(dim: usize, data: &TestTimeData) -> LatentPosterior {
    LatentPosterior {
        header: Header::default(),
        tick: data.newest_tick(),
        mean: vec![0.0; dim],
        variance: vec![1.0; dim],
        transitions_used: data.len() as u32,
        elbo: 0.0,
        steps: 0,
    }
}

pub async fn run(
    bus: Bus,
    options: AdapterOptions,
    shutdown: impl std::future::Future<Output = ()>,
) -> anyhow::Result<()> {
    let mut transitions = bus.subscriber(TRANSITION, Delivery::FIFO).await?;
    let mut phases = bus.subscriber(PHASE, Delivery::FIFO).await?;
    let posterior = bus.publisher(POSTERIOR).await?;
    let clock = bus.clock().clone();
    let mut data = TestTimeData::new(options.window);
    tracing::warn!("test-time inference is not implemented yet: publishing the prior N(0, I)");
    tokio::pin!(shutdown);
    let mut ticker = tokio::time::interval(options.publish_period);
    ticker.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    loop {
        tokio::select! {
            t = transitions.recv() => {
                let Some(t) = t else { break };
                data.push(t.message);
                // In simulation time the posterior follows each transition, so episodes are
                // reproducible; in wall-clock mode it goes out on the adapter's own schedule.
                if clock.mode() == ClockMode::Sim {
                    posterior.publish(prior(options.latent_dim, &data)).await?;
                }
            }
            p = phases.recv() => {
                let Some(p) = p else { break };
                tracing::info!(phase = ?p.message.phase, dropped = data.len(), "flushing the test-time data");
                data.flush();
                posterior.publish(prior(options.latent_dim, &data)).await?;
            }
            _ = ticker.tick(), if clock.mode() == ClockMode::Wall => {
                posterior.publish(prior(options.latent_dim, &data)).await?;
            }
            _ = &mut shutdown => break,
        }
    }
    bus.close().await;
    Ok(())
}
