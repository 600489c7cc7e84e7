//! The plan audit, for experiments only: where a learned controller's gap to the oracle is.
//!
//! Every tick the controller plans, the sequence it chose is replayed on the simulator's own
//! physics from its exact state (`sim/truth`), noise off, as the oracle scores its candidates;
//! and the oracle plans from the same state at the controller's CEM budget and at a larger
//! one. One JSON line per tick ([`PlanAuditLine`]) then says
//!
//! - how far the controller's model strays from the physics along its own plan, step by step
//!   (its `predicted` path against `physics_observed`, both as the camera shows the payload);
//! - what its plan costs on the physics (`physics_cost`) against what its model expected
//!   (`expected_cost`): a model that flatters the sequences CEM picks is exploited;
//! - what the oracle's plans cost from the same state (`oracle_cost`, and
//!   `oracle_larger_budget_cost`): the controller's plan against what the same CEM finds
//!   with a perfect model from the same start (the oracles warm-start from the controller's
//!   last plan, as its own CEM does), and how much a larger budget finds beyond it.
//!
//! The audit changes nothing the controller does: its oracles draw from their own random
//! streams, and the delay line they replay holds the commands really sent.

use std::io::Write;
use std::path::{Path, PathBuf};

use rand::SeedableRng;
use serde::{Deserialize, Serialize};
use skyhook_msgs::{PayloadState, SimGroundTruth, Velocity3};
use skyhook_physics::scenario::Scenario;

use crate::controller::Horizon;
use crate::mpc::{CemConfig, TrackingCost};
use crate::oracle::OraclePlanner;

/// How many times the controller's samples (and elites) the larger budget's CEM scores.
pub const LARGER_BUDGET_FACTOR: usize = 4;

/// What the audit needs: the episode the sim flies, the controller's CEM settings, where to
/// write.
#[derive(Debug, Clone)]
pub struct AuditSettings {
    /// The sim's scenario with its seed and cable (as the oracle controller is given them).
    pub scenario: Box<Scenario>,
    /// The controller's CEM settings: the oracle's same budget, and its cost.
    pub cem: CemConfig,
    /// Seeds the oracles' sampling (with the tick), apart from the controller's.
    pub seed: u64,
    /// The JSON-lines file written, one line per audited tick.
    pub out: PathBuf,
}

/// One audited tick. States are `[u_frac, v_frac, area_frac]`; costs are the CEM's cost
/// summed over the horizon (out of view costing as the planner scores it).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PlanAuditLine {
    pub tick: u64,
    /// The observed state the controller planned from.
    pub state: [f64; 3],
    /// The horizon's goals: `goals[k]` for the state `k + 1` steps ahead.
    pub goals: Vec<[f64; 3]>,
    /// The controller's expectation of its sequence: `predicted[k]` the state `k + 1` steps
    /// ahead, as its model predicts the observation then.
    pub predicted: Vec<[f64; 3]>,
    /// What the physics makes of the same sequence from the truth, as the camera would show
    /// it at each step (`None`: out of view).
    pub physics_observed: Vec<Option<[f64; 3]>>,
    /// The cost every cost of the line is in (the CEM's; a line without it was scored with
    /// the CEM's default).
    #[serde(default = "default_cost")]
    pub cost: TrackingCost,
    /// The controller's predicted path scored against the goals.
    pub expected_cost: f64,
    /// The controller's sequence flown on the physics from the truth, scored as the oracle
    /// scores its candidates: the states at the ticks. (`physics_observed` scored the same
    /// way, [`horizon_cost`], is the like of `expected_cost`: the camera's view, a latency
    /// behind the ticks.)
    pub physics_cost: f64,
    /// The oracle's plan from the same truth, at the controller's budget, on the physics.
    pub oracle_cost: f64,
    /// The same at [`LARGER_BUDGET_FACTOR`] times the samples and elites.
    pub oracle_larger_budget_cost: f64,
}

fn default_cost() -> TrackingCost {
    CemConfig::default().cost
}

/// A horizon's states scored against its goals with `cost`, a state out of view (`None`) at
/// the cost's out-of-view price.
pub fn horizon_cost(
    cost: &TrackingCost,
    states: impl IntoIterator<Item = Option<PayloadState>>,
    goals: &[PayloadState],
) -> f64 {
    states
        .into_iter()
        .zip(goals)
        .map(|(s, g)| match s {
            Some(s) => cost.of(&s, g),
            None => cost.out_of_view(),
        })
        .sum()
}

/// Why the audit could not start or write.
#[derive(Debug, thiserror::Error)]
pub enum AuditError {
    #[error("setting up the audit's oracle: {0}")]
    Oracle(String),
    #[error("creating the audit file {path}: {source}")]
    Create {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("writing the audit file {path}: {source}")]
    Write {
        path: PathBuf,
        source: std::io::Error,
    },
}

/// The audit of one flight: two oracles of the episode and the file it writes.
pub struct PlanAuditor {
    same_budget: OraclePlanner,
    larger_budget: OraclePlanner,
    cost: TrackingCost,
    seed: u64,
    path: PathBuf,
    out: std::io::LineWriter<std::fs::File>,
}

impl PlanAuditor {
    pub fn create(settings: &AuditSettings) -> Result<Self, AuditError> {
        let larger = larger_budget(&settings.cem);
        let same_budget = OraclePlanner::new(&settings.scenario, settings.cem.clone())
            .map_err(AuditError::Oracle)?;
        let larger_budget =
            OraclePlanner::new(&settings.scenario, larger).map_err(AuditError::Oracle)?;
        let file = std::fs::File::create(&settings.out).map_err(|source| AuditError::Create {
            path: settings.out.clone(),
            source,
        })?;
        Ok(Self {
            same_budget,
            larger_budget,
            cost: settings.cem.cost,
            seed: settings.seed,
            path: settings.out.clone(),
            // A line reaches the file as it is written: a flight's nodes are stopped, not
            // asked to finish.
            out: std::io::LineWriter::new(file),
        })
    }

    /// Audits one tick: `horizon` is what the controller planned (none on a hover tick,
    /// and an empty sequence for controllers without a plan), `sent` the velocity the drone
    /// was sent. Without the tick's truth nothing is audited, but the command still joins
    /// the oracles' delay line.
    pub fn tick(
        &mut self,
        tick: u64,
        truth: Option<&SimGroundTruth>,
        horizon: Option<&Horizon>,
        sent: Velocity3,
    ) -> Result<Option<PlanAuditLine>, AuditError> {
        let line = match (truth, horizon) {
            (Some(truth), Some(h)) if !h.sequence.is_empty() => Some(self.audit(tick, truth, h)),
            _ => None,
        };
        for oracle in [&mut self.same_budget, &mut self.larger_budget] {
            oracle.commanded(sent);
            // The next tick's oracles start where the controller's CEM will: from this
            // tick's plan shifted by a step (cold after a tick without one).
            match horizon.filter(|h| !h.sequence.is_empty()) {
                Some(h) => oracle.warm_start_from(&h.sequence),
                None => oracle.forget_warm_start(),
            }
        }
        if let Some(line) = &line {
            let text = serde_json::to_string(line).expect("an audit line serialises");
            writeln!(self.out, "{text}").map_err(|source| AuditError::Write {
                path: self.path.clone(),
                source,
            })?;
        }
        Ok(line)
    }

    fn audit(&mut self, tick: u64, truth: &SimGroundTruth, h: &Horizon) -> PlanAuditLine {
        let cost = self.cost;
        let score = |states: &[Option<PayloadState>], goals: &[PayloadState]| -> f64 {
            horizon_cost(&cost, states.iter().copied(), goals)
        };
        let expected_cost = horizon_cost(&cost, h.predicted.iter().copied().map(Some), &h.goals);
        let physics_cost = score(&self.same_budget.rollout(truth, &h.sequence), &h.goals);
        let physics_observed = self
            .same_budget
            .rollout_observed(truth, &h.sequence)
            .into_iter()
            .map(|s| s.map(|s| s.to_array()))
            .collect();
        let oracle_cost = |oracle: &mut OraclePlanner, stream: u64| -> f64 {
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(
                (self.seed ^ stream).wrapping_add(tick.wrapping_mul(0x9e37_79b9_7f4a_7c15)),
            );
            match oracle.propose(truth, &h.goals, &mut rng) {
                Ok(plan) => score(&oracle.rollout(truth, &plan.sequence), &h.goals),
                Err(e) => {
                    tracing::warn!(tick, "the audit's oracle could not plan: {e}");
                    f64::NAN
                }
            }
        };
        let oracle = oracle_cost(&mut self.same_budget, 0x0a0d_17a0);
        let oracle_larger = oracle_cost(&mut self.larger_budget, 0x0a0d_17a1);
        PlanAuditLine {
            tick,
            state: h.state.to_array(),
            goals: h.goals.iter().map(|g| g.to_array()).collect(),
            predicted: h.predicted.iter().map(|p| p.to_array()).collect(),
            physics_observed,
            cost,
            expected_cost,
            physics_cost,
            oracle_cost: oracle,
            oracle_larger_budget_cost: oracle_larger,
        }
    }
}

/// `cem` with [`LARGER_BUDGET_FACTOR`] times its samples and elites, within CEM's limits.
pub fn larger_budget(cem: &CemConfig) -> CemConfig {
    let samples = (cem.samples * LARGER_BUDGET_FACTOR).min(crate::mpc::MAX_CEM_SAMPLES);
    CemConfig {
        samples,
        elites: (cem.elites * LARGER_BUDGET_FACTOR).min(samples),
        ..cem.clone()
    }
}

/// Reads an audit file back, naming the line that does not parse.
pub fn read_audit(path: &Path) -> anyhow::Result<Vec<PlanAuditLine>> {
    use anyhow::Context;
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("reading the plan audit {}", path.display()))?;
    text.lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(i, l)| {
            serde_json::from_str(l)
                .with_context(|| format!("{}: line {} is not an audit line", path.display(), i + 1))
        })
        .collect()
}
