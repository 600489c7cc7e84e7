//! CEM over the simulator's own physics as a tick's controller: it plans from the sim's exact
//! state (`sim/truth`) and hovers on a tick whose truth did not come. Experiments only.

use anyhow::Context;
use skyhook_msgs::Velocity3;

use super::control::{goals_ahead, tick_rng, Control, ControlOutput, TickInput};
use crate::mpc::CemConfig;
use crate::oracle::OraclePlanner;

pub struct Oracle {
    planner: OraclePlanner,
    seed: u64,
}

impl Oracle {
    pub fn new(
        scenario: &skyhook_physics::scenario::Scenario,
        cem: &CemConfig,
        seed: u64,
    ) -> anyhow::Result<Self> {
        Ok(Self {
            planner: OraclePlanner::new(scenario, cem.clone())
                .map_err(anyhow::Error::msg)
                .context("setting up the oracle")?,
            seed,
        })
    }
}

impl Control for Oracle {
    fn command(&mut self, input: &TickInput) -> ControlOutput {
        let goals = goals_ahead(input.follower, self.planner.config().horizon);
        let mut rng = tick_rng(self.seed, input.tick);
        let plan = match input.truth {
            Some(truth) => self.planner.plan(truth, &goals, &mut rng),
            None => Err("no simulator truth for this tick".to_owned()),
        };
        match plan {
            Ok(plan) => ControlOutput::planned(input, goals, plan),
            Err(e) => {
                tracing::error!(tick = input.tick, "oracle planning failed, hovering: {e}");
                self.planner.reset();
                ControlOutput::toward_goal(input, Velocity3::ZERO)
            }
        }
    }

    fn forget_plan(&mut self) {
        self.planner.reset();
    }

    fn needs_truth(&self) -> bool {
        true
    }
}
