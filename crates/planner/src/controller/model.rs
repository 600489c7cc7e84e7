//! CEM over a learned model as a tick's controller (`latent`, `known`, `mbrl`, `history`):
//! z from the adapter's newest posterior (the prior until one comes) or held fixed, one random
//! stream per tick, and a hover when planning fails.

use anyhow::Context;
use skyhook_model::Posterior;
use skyhook_msgs::Velocity3;

use super::config::{LatentSource, ModelControl};
use super::control::{goals_ahead, tick_rng, Control, ControlOutput, TickInput};
use crate::mpc::CemPlanner;

pub struct ModelPredictive {
    cem: CemPlanner,
    latent: LatentSource,
    seed: u64,
}

impl ModelPredictive {
    pub fn new(control: &ModelControl) -> anyhow::Result<Self> {
        let dz = control.model.dynamics_variable_dim();
        if let LatentSource::Fixed(p) = &control.latent {
            anyhow::ensure!(
                dz == 0 || p.dim() == dz,
                "a fixed posterior of dimension {} for a model whose z has {dz}",
                p.dim()
            );
        }
        Ok(Self {
            cem: CemPlanner::new(control.model.clone(), control.cem.clone())
                .context("setting up the CEM planner")?,
            latent: control.latent.clone(),
            seed: control.seed,
        })
    }

    fn dz(&self) -> usize {
        self.cem.model().dynamics_variable_dim()
    }

    /// The posterior it plans with now: the fixed one, or the adapter's newest (the prior
    /// until one came); none for a model without a dynamics variable.
    fn posterior(&self, adapter: Option<&Posterior>) -> Option<Posterior> {
        let dz = self.dz();
        (dz > 0).then(|| match &self.latent {
            LatentSource::Fixed(p) => p.clone(),
            LatentSource::Adapter => adapter.cloned().unwrap_or_else(|| Posterior::prior(dz)),
        })
    }
}

impl Control for ModelPredictive {
    fn command(&mut self, input: &TickInput) -> ControlOutput {
        let posterior = self.posterior(input.posterior);
        let goals = goals_ahead(input.follower, self.cem.config().horizon);
        let mut rng = tick_rng(self.seed, input.tick);
        let prior = Posterior::prior(0);
        let plan = self.cem.plan(
            &input.state,
            input.history,
            &goals,
            posterior.as_ref().unwrap_or(&prior),
            &mut rng,
        );
        let mut output = match plan {
            Ok(plan) => ControlOutput::planned(input, goals, plan),
            Err(e) => {
                tracing::error!(tick = input.tick, "planning failed, hovering: {e}");
                self.cem.reset();
                ControlOutput::toward_goal(input, Velocity3::ZERO)
            }
        };
        output.posterior = posterior;
        output
    }

    fn forget_plan(&mut self) {
        self.cem.reset();
    }

    fn dynamics_variable_dim(&self) -> Option<usize> {
        Some(self.dz())
    }

    fn follows_adapter(&self) -> bool {
        self.latent == LatentSource::Adapter && self.dz() > 0
    }

    fn history_steps(&self) -> usize {
        self.cem.model().config.history_steps
    }
}
