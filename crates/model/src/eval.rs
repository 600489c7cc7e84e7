//! Prediction error: one step and k steps ahead, feeding predictions back in, with the
//! recorded actions, per task.

use serde::Serialize;

use crate::dataset::{Dataset, Step, Task, STATE_DIM};
use crate::features::history_of;
use crate::model::{DynamicsModel, Posterior, Prediction};
use crate::ModelError;

/// Where z comes from when evaluating.
#[derive(Debug, Clone)]
pub enum LatentChoice {
    /// Each task's own meta-training posterior mean (latent) — how well the model fits.
    TaskPosterior,
    /// One posterior for every task (e.g. the prior, or a test-time estimate).
    Fixed(Posterior),
}

#[derive(Debug, Clone, Serialize)]
pub struct TaskError {
    pub task: String,
    /// Start rows evaluated.
    pub rows: usize,
    /// Root mean square of the error at each horizon 1..=k, in units of the training state
    /// standard deviation, averaged over the three state dimensions.
    pub rmse_by_horizon: Vec<f64>,
    /// The same per channel (u, v, area): one step ahead, and at the last horizon.
    pub rmse_first_by_channel: [f64; STATE_DIM],
    pub rmse_last_by_channel: [f64; STATE_DIM],
    /// One step ahead, per channel: the RMS of the error over the ensemble's predictive
    /// standard deviation (members' mixture: aleatoric and epistemic). 1 is calibrated, above
    /// is overconfident.
    pub z_rms_by_channel: [f64; STATE_DIM],
    /// One step ahead, per channel: the fraction of next states within two predictive
    /// standard deviations (0.954 for a calibrated Gaussian).
    pub within_2_std_by_channel: [f64; STATE_DIM],
}

impl DynamicsModel {
    /// Rolls the model out `horizon` steps from every row of each task that has `horizon`
    /// consecutive recorded steps, with the members' mean prediction fed back (the authors'
    /// rollout), and compares with what happened.
    pub fn prediction_error(
        &self,
        dataset: &Dataset,
        horizon: usize,
        latent: &LatentChoice,
    ) -> Result<Vec<TaskError>, ModelError> {
        let mut out = Vec::new();
        for (k, task) in dataset.tasks.iter().enumerate() {
            let z = self.evaluation_latent(task, latent)?;
            let known = if self.layout().known_z {
                Some(crate::features::known_z(dataset, k)?)
            } else {
                None
            };
            out.push(self.task_prediction_error(task, horizon, &z, known)?);
        }
        Ok(out)
    }

    /// The z that `task` is evaluated at (the posterior's mean), empty for a model without a
    /// latent.
    fn evaluation_latent(
        &self,
        task: &Task,
        latent: &LatentChoice,
    ) -> Result<Vec<f32>, ModelError> {
        if self.layout().latent_dim == 0 {
            return Ok(Vec::new());
        }
        let p = match latent {
            LatentChoice::Fixed(p) => p.clone(),
            LatentChoice::TaskPosterior => self
                .tasks
                .iter()
                .find(|t| t.name == task.label.name)
                .and_then(|t| t.posterior.clone())
                .ok_or_else(|| {
                    ModelError::Data(format!(
                        "task {:?} was not in this model's training set; give a posterior",
                        task.label.name
                    ))
                })?,
        };
        Ok(p.mean.iter().map(|v| *v as f32).collect())
    }

    /// One task's errors: the model rolled out from each of its starts at once, latent `z`
    /// and known dynamics variable `known` on every row.
    fn task_prediction_error(
        &self,
        task: &Task,
        horizon: usize,
        z: &[f32],
        known: Option<f64>,
    ) -> Result<TaskError, ModelError> {
        let layout = self.layout();
        let m = self.config.members;
        let state_std: Vec<f64> = self.input_norm.std[..STATE_DIM].to_vec();
        let steps = &task.steps;
        let starts = rollout_starts(steps, horizon);
        let n = starts.len();
        let mut states: Vec<[f64; STATE_DIM]> = starts.iter().map(|&i| steps[i].state).collect();
        let mut histories: Vec<Vec<([f64; 3], [f64; 3])>> = starts
            .iter()
            .map(|&i| history_of(steps, i, layout.history_steps))
            .collect();
        let latent_rows: Vec<f32> = (0..m * n).flat_map(|_| z.iter().copied()).collect();
        let mut sums = ErrorSums::new(horizon);
        let mut observed = Vec::with_capacity(n * layout.observed_dim());
        for j in 0..horizon {
            observed.clear();
            for (r, &i) in starts.iter().enumerate() {
                layout.observed_row(
                    states[r],
                    steps[i + j].action,
                    &histories[r],
                    known,
                    &mut observed,
                );
            }
            if n == 0 {
                break;
            }
            let pred = self.predict(&observed, &latent_rows)?;
            for (r, &i) in starts.iter().enumerate() {
                let delta = pred.ensemble_mean(r);
                let action = steps[i + j].action;
                histories[r].insert(0, (states[r], action));
                histories[r].truncate(layout.history_steps);
                let truth = steps[i + j].next_state;
                if j == 0 {
                    sums.add_calibration(&pred, m, r, states[r], delta, truth);
                }
                for c in 0..STATE_DIM {
                    states[r][c] += delta[c];
                }
                sums.add_errors(j, states[r], truth, &state_std);
            }
        }
        Ok(sums.task_error(task.label.name.clone(), n))
    }
}

/// The rows of `steps` that start `horizon` consecutive ticks of one segment.
fn rollout_starts(steps: &[Step], horizon: usize) -> Vec<usize> {
    (0..steps.len())
        .filter(|&i| {
            i + horizon <= steps.len()
                && (1..horizon).all(|j| {
                    steps[i + j].segment == steps[i].segment
                        && steps[i + j].tick == steps[i].tick + j as u64
                })
        })
        .collect()
}

/// A task's squared errors summed over its rollouts, and its one-step calibration sums.
struct ErrorSums {
    /// At each horizon, over the channels; errors in training state standard deviations.
    by_horizon: Vec<f64>,
    first_by_channel: [f64; STATE_DIM],
    last_by_channel: [f64; STATE_DIM],
    /// Squared one-step errors over the predictive standard deviation.
    z_by_channel: [f64; STATE_DIM],
    /// One-step errors within two predictive standard deviations, counted.
    within_2_std_by_channel: [usize; STATE_DIM],
}

impl ErrorSums {
    fn new(horizon: usize) -> Self {
        Self {
            by_horizon: vec![0.0; horizon],
            first_by_channel: [0.0; STATE_DIM],
            last_by_channel: [0.0; STATE_DIM],
            z_by_channel: [0.0; STATE_DIM],
            within_2_std_by_channel: [0; STATE_DIM],
        }
    }

    /// Adds row `r`'s one-step error against the `members`' mixture: `state` is where the row
    /// starts, `delta` the members' mean change, `truth` the recorded next state.
    fn add_calibration(
        &mut self,
        pred: &Prediction,
        members: usize,
        r: usize,
        state: [f64; STATE_DIM],
        delta: [f64; STATE_DIM],
        truth: [f64; STATE_DIM],
    ) {
        // The mixture's variance: E[σ² + μ²] − (E μ)² over the members.
        for c in 0..STATE_DIM {
            let second: f64 = (0..members)
                .map(|k| pred.variance(k, r)[c] + pred.mean(k, r)[c].powi(2))
                .sum::<f64>()
                / members as f64;
            let std = (second - delta[c].powi(2)).max(1e-30).sqrt();
            let z = (state[c] + delta[c] - truth[c]) / std;
            self.z_by_channel[c] += z * z;
            self.within_2_std_by_channel[c] += usize::from(z.abs() <= 2.0);
        }
    }

    /// Adds the error of `predicted` against `truth` at horizon step `j` (0-based).
    fn add_errors(
        &mut self,
        j: usize,
        predicted: [f64; STATE_DIM],
        truth: [f64; STATE_DIM],
        state_std: &[f64],
    ) {
        let horizon = self.by_horizon.len();
        for c in 0..STATE_DIM {
            let e = (predicted[c] - truth[c]) / state_std[c];
            self.by_horizon[j] += e * e;
            if j == 0 {
                self.first_by_channel[c] += e * e;
            }
            if j + 1 == horizon {
                self.last_by_channel[c] += e * e;
            }
        }
    }

    /// The root mean squares over `rows` start rows.
    fn task_error(self, task: String, rows: usize) -> TaskError {
        let per_row = |v: [f64; STATE_DIM]| v.map(|s| (s / rows.max(1) as f64).sqrt());
        TaskError {
            task,
            rows,
            rmse_by_horizon: self
                .by_horizon
                .iter()
                .map(|s| (s / (rows.max(1) * STATE_DIM) as f64).sqrt())
                .collect(),
            rmse_first_by_channel: per_row(self.first_by_channel),
            rmse_last_by_channel: per_row(self.last_by_channel),
            z_rms_by_channel: per_row(self.z_by_channel),
            within_2_std_by_channel: self
                .within_2_std_by_channel
                .map(|w| w as f64 / rows.max(1) as f64),
        }
    }
}
