//! Prediction error: one step and k steps ahead, feeding predictions back in, with the
//! recorded actions, per task.

use serde::Serialize;

use crate::dataset::{Dataset, STATE_DIM};
use crate::features::history_of;
use crate::model::{DynamicsModel, Posterior};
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
        let layout = self.layout();
        let m = self.config.members;
        let dz = layout.latent_dim;
        let state_std: Vec<f64> = self.input_norm.std[..STATE_DIM].to_vec();
        let mut out = Vec::new();
        for (k, task) in dataset.tasks.iter().enumerate() {
            let z: Vec<f32> = if dz > 0 {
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
                p.mean.iter().map(|v| *v as f32).collect()
            } else {
                Vec::new()
            };
            let known = if layout.known_z {
                Some(crate::features::known_z(dataset, k)?)
            } else {
                None
            };
            let steps = &task.steps;
            let starts: Vec<usize> = (0..steps.len())
                .filter(|&i| {
                    i + horizon <= steps.len()
                        && (1..horizon).all(|j| {
                            steps[i + j].segment == steps[i].segment
                                && steps[i + j].tick == steps[i].tick + j as u64
                        })
                })
                .collect();
            let n = starts.len();
            let mut states: Vec<[f64; STATE_DIM]> =
                starts.iter().map(|&i| steps[i].state).collect();
            let mut histories: Vec<Vec<([f64; 3], [f64; 3])>> = starts
                .iter()
                .map(|&i| history_of(steps, i, layout.history_steps))
                .collect();
            let latent_rows: Vec<f32> = (0..m * n).flat_map(|_| z.iter().copied()).collect();
            let mut sq = vec![0.0; horizon];
            let mut sq_first = [0.0; STATE_DIM];
            let mut sq_last = [0.0; STATE_DIM];
            let mut z_sq = [0.0; STATE_DIM];
            let mut within = [0usize; STATE_DIM];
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
                        // The mixture's variance: E[σ² + μ²] − (E μ)² over the members.
                        for c in 0..STATE_DIM {
                            let second: f64 = (0..m)
                                .map(|k| pred.variance(k, r)[c] + pred.mean(k, r)[c].powi(2))
                                .sum::<f64>()
                                / m as f64;
                            let std = (second - delta[c].powi(2)).max(1e-30).sqrt();
                            let z = (states[r][c] + delta[c] - truth[c]) / std;
                            z_sq[c] += z * z;
                            within[c] += usize::from(z.abs() <= 2.0);
                        }
                    }
                    for c in 0..STATE_DIM {
                        states[r][c] += delta[c];
                    }
                    for c in 0..STATE_DIM {
                        let e = (states[r][c] - truth[c]) / state_std[c];
                        sq[j] += e * e;
                        if j == 0 {
                            sq_first[c] += e * e;
                        }
                        if j + 1 == horizon {
                            sq_last[c] += e * e;
                        }
                    }
                }
            }
            let per_row = |v: [f64; STATE_DIM]| v.map(|s| (s / n.max(1) as f64).sqrt());
            out.push(TaskError {
                task: task.label.name.clone(),
                rows: n,
                rmse_by_horizon: sq
                    .iter()
                    .map(|s| (s / (n.max(1) * STATE_DIM) as f64).sqrt())
                    .collect(),
                rmse_first_by_channel: per_row(sq_first),
                rmse_last_by_channel: per_row(sq_last),
                z_rms_by_channel: per_row(z_sq),
                within_2_std_by_channel: within.map(|w| w as f64 / n.max(1) as f64),
            });
        }
        Ok(out)
    }
}
