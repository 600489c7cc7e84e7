//! Model-predictive control with the cross-entropy method over the learned ensemble (the
//! paper's eq. mpc, with PETS' trajectory sampling).
//!
//! Each control tick: candidate action sequences of `horizon` steps are drawn from a diagonal
//! Gaussian (warm-started from the previous tick's solution shifted by one step), clipped to
//! the action bounds, and scored by propagating `particles` particles per candidate through
//! the ensemble. Particle `p` stays with member `p mod members` for the whole horizon (PETS'
//! TS∞) and carries its own draw of z from the current posterior; the next state is sampled
//! from that member's Gaussian. Particles' z and noise draws are shared by every candidate of
//! a tick (common random numbers), so candidates are compared on the same futures. The cost
//! of a candidate is the mean over its particles of the summed distance of the predicted
//! payload state to the next `horizon` reference points. After each iteration the Gaussian is
//! refitted to the `elites` best candidates; the command is the first step of the final mean.
//!
//! Kept elites (iCEM, Pinneri et al. 2020; `keep_elites`, on by default): each iteration's
//! elites are scored again in the next iteration in place of as many fresh samples, the
//! refitted mean in the last, and the last elites, shifted by a step, open the next tick. The
//! paper's sample count is unchanged (50 scored per iteration); what changes is that a good
//! sequence once found survives the refit. At the paper's budget this is what lets the planner
//! damp the payload's swing (docs/RESULTS.md, "Kept elites").
//!
//! Where this follows PETS rather than the authors' code (which starts from uniform samples
//! without a warm start, re-draws z at every model call, averages members and returns the best
//! elite): warm start, TS∞ particles with z fixed per particle, and the elite mean, as the
//! issue and PETS specify (`solution = "best_candidate"` gives the authors' choice).
//! docs/ARCHITECTURE.md lists the differences.

use std::sync::Arc;

use rand::Rng;
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};
use skyhook_model::{DynamicsModel, ModelError, Posterior, Rollout};
use skyhook_msgs::{HistoryStep, PayloadState, Velocity3};

use crate::reference::weighted_l1;

/// How far a predicted state is from a reference point.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum TrackingCost {
    /// The authors' cost: L1 over (u, v, area) weighted by 1/std of their data.
    WeightedL1,
    /// Euclidean distance in the image, pixels (area ignored).
    Pixels { width_px: f64, height_px: f64 },
}

impl TrackingCost {
    /// The cost of a step with the payload out of view: more than any in-view distance (the
    /// weighted L1 across the whole image is about 14; the image diagonal 800 px).
    pub fn out_of_view(&self) -> f64 {
        match *self {
            TrackingCost::WeightedL1 => 50.0,
            TrackingCost::Pixels {
                width_px,
                height_px,
            } => 2.0 * width_px.hypot(height_px),
        }
    }

    pub fn of(&self, state: &PayloadState, goal: &PayloadState) -> f64 {
        match *self {
            TrackingCost::WeightedL1 => weighted_l1(state, goal),
            TrackingCost::Pixels {
                width_px,
                height_px,
            } => ((state.u_frac - goal.u_frac) * width_px)
                .hypot((state.v_frac - goal.v_frac) * height_px),
        }
    }
}

/// The cross-entropy method's settings. Defaults are the paper's (horizon 5, 50 samples,
/// 10 elites, 3 iterations), PETS' (20 particles, initial std a quarter of the action range,
/// the elite mean) and iCEM's kept elites (docs/RESULTS.md measured why: at this budget plain
/// CEM could not damp the swing, and its trials often never reached the path's start).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CemConfig {
    pub horizon: usize,
    pub samples: usize,
    pub elites: usize,
    pub iterations: usize,
    /// Particles per candidate; a multiple of the ensemble's members.
    pub particles: usize,
    /// Every axis of every command is clipped to ±this.
    pub action_bound_mps: f64,
    /// Standard deviation of the first iteration's samples, per axis.
    pub initial_std_mps: f64,
    pub cost: TrackingCost,
    /// Sample each particle's next state from its member's Gaussian (PETS); off propagates
    /// the member's mean.
    pub sample_next_state: bool,
    /// Carry each iteration's elites into the next iteration's population (the last ones,
    /// shifted by a step, into the next tick's first) and the refitted mean into the last
    /// iteration, in place of fresh samples (iCEM, Pinneri et al. 2020): the sample count
    /// stays the paper's, but a good sequence once found is not lost to the refit.
    pub keep_elites: bool,
    /// What the tick's command is taken from.
    pub solution: CemSolution,
}

/// Which sequence a plan returns (and warm-starts the next tick from).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CemSolution {
    /// The mean of the last iteration's elites (PETS).
    EliteMean,
    /// The lowest-cost candidate scored in the last iteration (the authors' code, iCEM).
    BestCandidate,
}

impl Default for CemConfig {
    fn default() -> Self {
        Self {
            horizon: 5,
            samples: 50,
            elites: 10,
            iterations: 3,
            particles: 20,
            action_bound_mps: 0.8,
            initial_std_mps: 0.4,
            cost: TrackingCost::WeightedL1,
            sample_next_state: true,
            keep_elites: true,
            solution: CemSolution::EliteMean,
        }
    }
}

/// Longest CEM horizon, in control steps.
pub const MAX_CEM_HORIZON: usize = 64;
/// Most candidate sequences per iteration.
pub const MAX_CEM_SAMPLES: usize = 10_000;
/// Most CEM iterations per plan.
pub const MAX_CEM_ITERATIONS: usize = 100;
/// Most particles per candidate.
pub const MAX_CEM_PARTICLES: usize = 1_000;

impl CemConfig {
    /// Checks the settings against an ensemble of `members`.
    pub fn check(&self, members: usize) -> Result<(), String> {
        if self.horizon == 0 || self.samples == 0 || self.iterations == 0 {
            return Err("CEM horizon, samples and iterations must be at least 1".into());
        }
        // Bounded, so a settings file cannot ask for an unbounded allocation per plan.
        if self.horizon > MAX_CEM_HORIZON
            || self.samples > MAX_CEM_SAMPLES
            || self.iterations > MAX_CEM_ITERATIONS
            || self.particles > MAX_CEM_PARTICLES
        {
            return Err(format!(
                "CEM settings beyond the limits: horizon {} (<= {MAX_CEM_HORIZON}), samples {} \
                 (<= {MAX_CEM_SAMPLES}), iterations {} (<= {MAX_CEM_ITERATIONS}), particles {} \
                 (<= {MAX_CEM_PARTICLES})",
                self.horizon, self.samples, self.iterations, self.particles
            ));
        }
        if self.elites == 0 || self.elites > self.samples {
            return Err(format!(
                "CEM elites must be within 1..={} (the samples), got {}",
                self.samples, self.elites
            ));
        }
        if self.particles == 0 || !self.particles.is_multiple_of(members) {
            return Err(format!(
                "CEM particles ({}) must be a positive multiple of the ensemble's {members} members",
                self.particles
            ));
        }
        if !(self.action_bound_mps.is_finite() && self.action_bound_mps > 0.0) {
            return Err(format!(
                "the action bound must be positive, got {} m/s",
                self.action_bound_mps
            ));
        }
        if !(self.initial_std_mps.is_finite() && self.initial_std_mps > 0.0) {
            return Err(format!(
                "the initial std must be positive, got {} m/s",
                self.initial_std_mps
            ));
        }
        Ok(())
    }
}

/// One tick's solution.
#[derive(Debug, Clone, PartialEq)]
pub struct Plan {
    pub action: Velocity3,
    /// The lowest mean predicted cost of any candidate scored, in the cost's units summed
    /// over the horizon.
    pub predicted_cost: f64,
    /// The final mean, one `[x, y, z]` m/s per horizon step.
    pub sequence: Vec<[f64; 3]>,
    /// Where the planner's model expects `sequence` to take the payload: `predicted[k]` is
    /// the state `k + 1` steps ahead (for people watching, never acted on). Empty where the
    /// planner gives none; see [`CemPlanner::plan`] and the oracle's `plan`.
    pub predicted: Vec<PayloadState>,
}

/// CEM over one learned model, keeping the warm start between ticks.
pub struct CemPlanner {
    model: Arc<DynamicsModel>,
    config: CemConfig,
    warm_start: Option<WarmStart>,
    /// Buffers kept from plan to plan.
    rollout: Rollout,
    /// The mean prediction of the chosen sequence, one row per member (kept apart from
    /// `rollout`, whose work split is sized for the candidates' rows).
    preview: Rollout,
    particle_z: Vec<f32>,
    z: Vec<f32>,
    noise: Vec<f64>,
    start_row: Vec<f64>,
}

const STATE: usize = 3;
const ACTION: usize = 3;

impl CemPlanner {
    pub fn new(model: Arc<DynamicsModel>, config: CemConfig) -> Result<Self, ModelError> {
        config
            .check(model.config.members)
            .map_err(ModelError::Config)?;
        let expected = (STATE + ACTION) * (1 + model.config.history_steps);
        if model.conditioning_dim() != expected {
            return Err(ModelError::Shape(format!(
                "the planner expects {expected} conditioning columns, the model has {}",
                model.conditioning_dim()
            )));
        }
        Ok(Self {
            model,
            config,
            warm_start: None,
            rollout: Rollout::new(),
            preview: Rollout::new(),
            particle_z: Vec::new(),
            z: Vec::new(),
            noise: Vec::new(),
            start_row: Vec::new(),
        })
    }

    pub fn config(&self) -> &CemConfig {
        &self.config
    }

    pub fn model(&self) -> &DynamicsModel {
        &self.model
    }

    /// Starts the next plan from `sequence` shifted by one step, as if this planner had
    /// produced it (e.g. another planner's solution).
    pub fn warm_start_from(&mut self, sequence: &[[f64; 3]]) {
        self.warm_start = Some(WarmStart::from_sequence(sequence));
    }

    /// Forgets the warm start (after a hover, a new reference).
    pub fn reset(&mut self) {
        self.warm_start = None;
    }

    /// Plans from `state` with earlier steps `history` (most recent first) toward `goals`
    /// (one per horizon step: the reference points the next states should reach), with z
    /// drawn from `posterior` (ignored by models without a dynamics variable). The plan's
    /// `predicted` path is the ensemble's mean prediction of the chosen sequence: each member
    /// follows its own mean with z at the posterior mean, averaged over members; it draws
    /// nothing from `rng`, so it changes no plan.
    pub fn plan(
        &mut self,
        state: &PayloadState,
        history: &[HistoryStep],
        goals: &[PayloadState],
        posterior: &Posterior,
        rng: &mut impl Rng,
    ) -> Result<Plan, ModelError> {
        self.check_inputs(goals, posterior)?;
        self.draw_particles(posterior, rng);
        self.fill_start_row(state, history);
        let c = &self.config;
        let (h, n) = (c.horizon, c.samples);
        let model = &*self.model;
        let members = model.config.members;
        let per_member = c.particles / members;
        let rows = n * per_member;

        let (rollout, z, noise, start_row) =
            (&mut self.rollout, &*self.z, &*self.noise, &*self.start_row);
        let score = |candidates: &[[f64; 3]], cost: &mut [f64]| -> Result<(), ModelError> {
            // Every (member, candidate, particle) row starts at the current state.
            rollout.begin(model, start_row, rows, z, h)?;
            for (t, goal) in goals.iter().enumerate() {
                for m in 0..members {
                    for cand in 0..n {
                        let a = candidates[cand * h + t];
                        for k in 0..per_member {
                            rollout.set_action(m, cand * per_member + k, a);
                        }
                    }
                }
                rollout.predict(model)?;
                for m in 0..members {
                    for (cand, cand_cost) in cost.iter_mut().enumerate() {
                        for k in 0..per_member {
                            let r = cand * per_member + k;
                            let now = rollout.state(m, r);
                            let delta = rollout.mean(m, r);
                            let var = rollout.variance(m, r);
                            let eps = &noise[((m * per_member + k) * h + t) * STATE..][..STATE];
                            let next = next_state(now, delta, |d| var[d].sqrt() * eps[d]);
                            *cand_cost += c.cost.of(&PayloadState::from_array(next), goal)
                                / c.particles as f64;
                            rollout.set_next_state(m, r, next);
                        }
                    }
                }
                rollout.end_step();
            }
            Ok(())
        };
        let mut plan = optimise(c, &mut self.warm_start, rng, score)?;
        plan.predicted = self.mean_path(&plan.sequence, posterior)?;
        Ok(plan)
    }

    /// A horizon's worth of goals, and a posterior of the model's z dimension.
    fn check_inputs(
        &self,
        goals: &[PayloadState],
        posterior: &Posterior,
    ) -> Result<(), ModelError> {
        let h = self.config.horizon;
        if goals.len() != h {
            return Err(ModelError::Shape(format!(
                "{} goals for a horizon of {h}",
                goals.len()
            )));
        }
        let dz = self.model.dynamics_variable_dim();
        if dz > 0 && posterior.dim() != dz {
            return Err(ModelError::Shape(format!(
                "a posterior of dimension {} for a model whose z has {dz}",
                posterior.dim()
            )));
        }
        Ok(())
    }

    /// The draws shared by every candidate: z per particle (repeated for each candidate), then
    /// state noise per particle and step, in that order from `rng`.
    fn draw_particles(&mut self, posterior: &Posterior, rng: &mut impl Rng) {
        let c = &self.config;
        let (h, n) = (c.horizon, c.samples);
        let members = self.model.config.members;
        let per_member = c.particles / members;
        let dz = self.model.dynamics_variable_dim();
        let particle_z = &mut self.particle_z;
        particle_z.clear();
        particle_z.extend((0..members * per_member * dz).map(|i| {
            let j = i % dz;
            let e: f64 = rng.sample(StandardNormal);
            (posterior.mean[j] + posterior.std[j] * e) as f32
        }));
        let z = &mut self.z;
        z.clear();
        for m in 0..members {
            for _ in 0..n {
                let at = m * per_member * dz;
                z.extend_from_slice(&particle_z[at..at + per_member * dz]);
            }
        }
        let noise = &mut self.noise;
        noise.clear();
        noise.extend((0..members * per_member * h * STATE).map(|_| {
            if c.sample_next_state {
                rng.sample(StandardNormal)
            } else {
                0.0
            }
        }));
    }

    /// The starting history, padded as in training (oldest state, zero action).
    fn fill_start_row(&mut self, state: &PayloadState, history: &[HistoryStep]) {
        let model = &*self.model;
        let start_row = &mut self.start_row;
        start_row.clear();
        model.layout().observed_row(
            state.to_array(),
            [0.0; ACTION],
            &history
                .iter()
                .map(|s| (s.state.to_array(), s.action.to_array()))
                .collect::<Vec<_>>(),
            None,
            start_row,
        );
        start_row.truncate(model.conditioning_dim());
    }

    /// The ensemble's mean prediction of `sequence` from the start row of the last plan.
    fn mean_path(
        &mut self,
        sequence: &[[f64; 3]],
        posterior: &Posterior,
    ) -> Result<Vec<PayloadState>, ModelError> {
        let model = &*self.model;
        let members = model.config.members;
        let dz = model.dynamics_variable_dim();
        let z: Vec<f32> = (0..members)
            .flat_map(|_| posterior.mean.iter().take(dz).map(|&m| m as f32))
            .collect();
        let rollout = &mut self.preview;
        rollout.begin(model, &self.start_row, 1, &z, sequence.len())?;
        let mut path = Vec::with_capacity(sequence.len());
        for action in sequence {
            for m in 0..members {
                rollout.set_action(m, 0, *action);
            }
            rollout.predict(model)?;
            let mut sum = [0.0; STATE];
            for m in 0..members {
                let next = next_state(rollout.state(m, 0), rollout.mean(m, 0), |_| 0.0);
                rollout.set_next_state(m, 0, next);
                for d in 0..STATE {
                    sum[d] += next[d];
                }
            }
            rollout.end_step();
            path.push(PayloadState::from_array(sum.map(|v| v / members as f64)));
        }
        Ok(path)
    }
}

/// A predicted next state: `now` plus the predicted change `delta` plus `spread(d)` (a
/// sampled deviation, or 0 for the mean), kept in the image as the authors clip their
/// predictions to the observation limits.
fn next_state(now: [f64; 3], delta: &[f64], spread: impl Fn(usize) -> f64) -> [f64; 3] {
    let mut next = [0.0; STATE];
    for d in 0..STATE {
        next[d] = now[d] + delta[d] + spread(d);
    }
    next[0] = next[0].clamp(0.0, 1.0);
    next[1] = next[1].clamp(0.0, 1.0);
    next[2] = next[2].max(0.0);
    next
}

/// What one tick's CEM leaves for the next: its solution and (with `keep_elites`) its last
/// elites, each shifted by one step when the next tick starts.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct WarmStart {
    sequence: Vec<[f64; 3]>,
    /// Candidate-major, `horizon` steps each.
    elites: Vec<[f64; 3]>,
}

impl WarmStart {
    /// Starts from `sequence` alone (e.g. another planner's solution).
    pub fn from_sequence(sequence: &[[f64; 3]]) -> Self {
        Self {
            sequence: sequence.to_vec(),
            elites: Vec::new(),
        }
    }

    /// `steps` (a multiple of `h`) shifted one step earlier per sequence, the freed last step
    /// zero (the hover).
    fn shifted(steps: &[[f64; 3]], h: usize) -> Vec<[f64; 3]> {
        steps
            .chunks_exact(h)
            .flat_map(|seq| seq[1..].iter().copied().chain(std::iter::once([0.0; 3])))
            .collect()
    }
}

/// Draws every candidate step from the per-step Gaussian `N(mean[t], std[t])`, clamped to
/// `±bound` (candidate-major: step `t` of each sequence of `mean.len()` steps).
fn sample(
    candidates: &mut [[f64; 3]],
    mean: &[[f64; 3]],
    std: &[[f64; 3]],
    bound: f64,
    rng: &mut impl Rng,
) {
    let h = mean.len();
    for (i, a) in candidates.iter_mut().enumerate() {
        let t = i % h;
        for k in 0..ACTION {
            let e: f64 = rng.sample(StandardNormal);
            a[k] = (mean[t][k] + std[t][k] * e).clamp(-bound, bound);
        }
    }
}

/// Overwrites the last candidates with the kept elites and, when `with_mean`, the last one
/// with the (clamped) mean: fresh samples first, then the kept elites, then the mean.
fn keep_elites_among(
    candidates: &mut [[f64; 3]],
    kept: &[[f64; 3]],
    mean: &[[f64; 3]],
    bound: f64,
    with_mean: bool,
) {
    let h = mean.len();
    let mut at = candidates.len();
    if with_mean {
        at -= h;
        for (slot, m) in candidates[at..at + h].iter_mut().zip(mean) {
            *slot = m.map(|v| v.clamp(-bound, bound));
        }
    }
    let room = at.min(kept.len());
    candidates[at - room..at].copy_from_slice(&kept[kept.len() - room..]);
}

/// Refits the per-step Gaussian to the elite candidates: each step's mean and sample standard
/// deviation (zero for a single elite).
fn refit(mean: &mut [[f64; 3]], std: &mut [[f64; 3]], candidates: &[[f64; 3]], elites: &[usize]) {
    let h = mean.len();
    let count = elites.len();
    for t in 0..h {
        for k in 0..ACTION {
            let values = elites.iter().map(|e| candidates[e * h + t][k]);
            let mu = values.clone().sum::<f64>() / count as f64;
            let var = if count > 1 {
                values.map(|v| (v - mu) * (v - mu)).sum::<f64>() / (count - 1) as f64
            } else {
                0.0
            };
            mean[t][k] = mu;
            std[t][k] = var.sqrt();
        }
    }
}

/// The cross-entropy method over action sequences, whatever scores them: `score` gets the
/// candidates (`samples × horizon` steps, candidate-major) and adds each candidate's cost
/// into its slot (zeroed before each call). `warm_start` holds the previous tick's solution
/// (and elites), shifted by one step to start this one, and receives this one's.
pub fn optimise<E>(
    c: &CemConfig,
    warm_start: &mut Option<WarmStart>,
    rng: &mut impl Rng,
    mut score: impl FnMut(&[[f64; 3]], &mut [f64]) -> Result<(), E>,
) -> Result<Plan, E> {
    let (h, n) = (c.horizon, c.samples);
    let bound = c.action_bound_mps;
    let (mut mean, mut kept) = match warm_start.take() {
        Some(prev) if prev.sequence.len() == h && prev.elites.len() % h == 0 => (
            WarmStart::shifted(&prev.sequence, h),
            WarmStart::shifted(&prev.elites, h),
        ),
        _ => (vec![[0.0; 3]; h], Vec::new()),
    };
    if !c.keep_elites {
        kept.clear();
    }
    let mut std = vec![[c.initial_std_mps; 3]; h];
    let mut candidates = vec![[0.0f64; 3]; n * h];
    let mut cost = vec![0.0f64; n];
    let mut best_cost = f64::INFINITY;
    // The last iteration's lowest-cost candidate (set there: there is at least one).
    let mut best_sequence: Vec<[f64; 3]> = Vec::new();
    for iteration in 0..c.iterations {
        let last = iteration + 1 == c.iterations;
        sample(&mut candidates, &mean, &std, bound, rng);
        if c.keep_elites {
            keep_elites_among(&mut candidates, &kept, &mean, bound, last && n > 1);
        }
        cost.iter_mut().for_each(|v| *v = 0.0);
        score(&candidates, &mut cost)?;
        let mut order: Vec<usize> = (0..n).collect();
        order.sort_by(|a, b| cost[*a].total_cmp(&cost[*b]));
        best_cost = best_cost.min(cost[order[0]]);
        let elites = &order[..c.elites];
        if last {
            best_sequence = candidates[order[0] * h..(order[0] + 1) * h].to_vec();
        }
        if c.keep_elites {
            kept.clear();
            for e in elites {
                kept.extend_from_slice(&candidates[e * h..(e + 1) * h]);
            }
        }
        refit(&mut mean, &mut std, &candidates, elites);
    }
    let solution = match c.solution {
        CemSolution::EliteMean => mean,
        CemSolution::BestCandidate => best_sequence,
    };
    let first = solution[0].map(|v| v.clamp(-bound, bound));
    *warm_start = Some(WarmStart {
        sequence: solution.clone(),
        elites: kept,
    });
    Ok(Plan {
        action: Velocity3 {
            x_mps: first[0],
            y_mps: first[1],
            z_mps: first[2],
        },
        predicted_cost: best_cost,
        sequence: solution,
        predicted: Vec::new(),
    })
}
