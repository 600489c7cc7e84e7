//! Particles carried through the ensemble one control step at a time, as the planner scores
//! its candidate action sequences.
//!
//! Every row starts from the same real state and history; row `r` of member `m` then follows
//! its own actions and predicted states. At step `t` of the horizon, history slots `j ≥ t`
//! still hold the real past (slot `j` holds the start's slot `j − t`), the same in every row,
//! so their share of the first layer is computed once per step and folded into its bias; the
//! rows' products read only the state, the action, the `t` predicted slots and z (at `t = 0`,
//! 7 of the latent model's 55 input columns). The buffers are kept from plan to plan: once
//! grown, a plan allocates nothing here.

use crate::dataset::{ACTION_DIM, STATE_DIM};
use crate::frozen::{FirstLayer, ForwardScratch, WorkItem};
use crate::{DynamicsModel, ModelError};

/// Columns of one (state, action) step of the input.
const STEP: usize = STATE_DIM + ACTION_DIM;

/// Buffers of a rollout; see the module's documentation.
#[derive(Debug, Default)]
pub struct Rollout {
    members: usize,
    rows: usize,
    horizon: usize,
    step: usize,
    /// The raw conditioning row every rollout starts from.
    start: Vec<f64>,
    /// The standardised network input, `[members][rows][input_dim]`; a step keeps current
    /// only the columns it reads.
    input: Vec<f32>,
    /// Raw (state, action) of every row at every step, `[members · rows][horizon + 1][6]`.
    path: Vec<f64>,
    /// The real past's columns, standardised for their slots at the current step.
    shared_row: Vec<f32>,
    /// The first layer's bias with the real past folded in, `[members][width]`.
    first_bias: Vec<f32>,
    items: Vec<WorkItem>,
    scratch: Vec<ForwardScratch>,
    /// The step's prediction in state units, `[members][rows][3]`.
    mean: Vec<f64>,
    variance: Vec<f64>,
}

impl Rollout {
    pub fn new() -> Self {
        Self::default()
    }

    /// Starts `rows` rows per member at `start_row` (raw conditioning: state, zero action,
    /// history, as [`crate::spec::InputLayout::observed_row`] builds it), row `r` of member
    /// `m` conditioned on `z[(m · rows + r) · dz ..]` (model units), for up to `horizon`
    /// steps.
    pub fn begin(
        &mut self,
        model: &DynamicsModel,
        start_row: &[f64],
        rows: usize,
        z: &[f32],
        horizon: usize,
    ) -> Result<(), ModelError> {
        let (cd, dz, members) = (
            model.conditioning_dim(),
            model.dynamics_variable_dim(),
            model.config.members,
        );
        let d_in = cd + dz;
        if start_row.len() != cd {
            return Err(ModelError::Shape(format!(
                "a start row of {} values for {cd} conditioning columns",
                start_row.len()
            )));
        }
        if z.len() != members * rows * dz {
            return Err(ModelError::Shape(format!(
                "{} dynamics-variable values for {members} members × {rows} rows × {dz} dims",
                z.len()
            )));
        }
        if (self.members, self.rows) != (members, rows) || self.items.is_empty() {
            self.items = model.frozen.work_items(rows);
            self.scratch
                .resize_with(self.items.len(), ForwardScratch::default);
        }
        (self.members, self.rows, self.horizon, self.step) = (members, rows, horizon, 0);
        self.start.clear();
        self.start.extend_from_slice(start_row);
        self.input.resize(members * rows * d_in, 0.0);
        for (row, z) in self
            .input
            .chunks_exact_mut(d_in)
            .zip(z.chunks_exact(dz.max(1)))
        {
            row[cd..].copy_from_slice(&z[..dz]);
        }
        let span = (horizon + 1) * STEP;
        self.path.resize(members * rows * span, 0.0);
        for row in self.path.chunks_exact_mut(span) {
            row[..STATE_DIM].copy_from_slice(&start_row[..STATE_DIM]);
        }
        self.shared_row.resize(d_in, 0.0);
        self.first_bias
            .resize(members * model.frozen.first_layer_width(), 0.0);
        self.mean.resize(members * rows * STATE_DIM, 0.0);
        self.variance.resize(members * rows * STATE_DIM, 0.0);
        Ok(())
    }

    /// The step the next [`Self::predict`] makes (0 after [`Self::begin`]).
    pub fn step(&self) -> usize {
        self.step
    }

    fn at(&self, m: usize, r: usize, step: usize) -> usize {
        ((m * self.rows + r) * (self.horizon + 1) + step) * STEP
    }

    /// Row `r` of member `m`'s state at the current step.
    pub fn state(&self, m: usize, r: usize) -> [f64; STATE_DIM] {
        let i = self.at(m, r, self.step);
        [self.path[i], self.path[i + 1], self.path[i + 2]]
    }

    /// The action row `r` of member `m` takes at the current step.
    pub fn set_action(&mut self, m: usize, r: usize, action: [f64; ACTION_DIM]) {
        let i = self.at(m, r, self.step) + STATE_DIM;
        self.path[i..i + ACTION_DIM].copy_from_slice(&action);
    }

    /// Predicts every row's state change at the current step; read it with [`Self::mean`]
    /// and [`Self::variance`].
    pub fn predict(&mut self, model: &DynamicsModel) -> Result<(), ModelError> {
        if self.step >= self.horizon {
            return Err(ModelError::Shape(format!(
                "step {} of a rollout begun for {} steps",
                self.step, self.horizon
            )));
        }
        let (cd, dz) = (model.conditioning_dim(), model.dynamics_variable_dim());
        let (d_in, t) = (cd + dz, self.step);
        let history = model.config.history_steps;
        let norm = &model.input_norm;
        let standardise = |c: usize, v: f64| ((v - norm.mean[c]) / norm.std[c]) as f32;
        // The rows' own columns: (s_t, a_t), then slot j < t holds their step t − 1 − j.
        let predicted_slots = t.min(history);
        for i in 0..self.members * self.rows {
            let path = &self.path[i * (self.horizon + 1) * STEP..];
            let input = &mut self.input[i * d_in..(i + 1) * d_in];
            for c in 0..STEP {
                input[c] = standardise(c, path[t * STEP + c]);
            }
            for j in 0..predicted_slots {
                for c in 0..STEP {
                    let col = STEP * (1 + j) + c;
                    input[col] = standardise(col, path[(t - 1 - j) * STEP + c]);
                }
            }
        }
        // The real past: slot j ≥ t holds the start row's slot j − t, in every row.
        let own_end = STEP * (1 + predicted_slots);
        let columns = [0..own_end, cd..d_in];
        let first = if own_end < cd {
            for j in predicted_slots..history {
                for c in 0..STEP {
                    let col = STEP * (1 + j) + c;
                    let v = self.start[STEP * (1 + j - t) + c];
                    self.shared_row[col] = standardise(col, v);
                }
            }
            let width = model.frozen.first_layer_width();
            for (m, bias) in self.first_bias.chunks_exact_mut(width).enumerate() {
                model
                    .frozen
                    .fold_first_layer(m, &self.shared_row, own_end..cd, bias);
            }
            Some(FirstLayer {
                columns: &columns,
                bias: &self.first_bias,
            })
        } else {
            None
        };
        model.frozen.forward_items(
            &self.input,
            d_in,
            self.rows,
            first,
            &self.items,
            &mut self.scratch,
        );
        let stride = model.frozen.output_stride();
        for (item, s) in self.items.iter().zip(&self.scratch) {
            for (k, raw) in s.out.chunks_exact(stride).take(item.rows).enumerate() {
                let at = (item.member * self.rows + item.first_row + k) * STATE_DIM;
                for d in 0..STATE_DIM {
                    let (mu, lv) = model.frozen.read_output(item.member, raw, d);
                    let std = model.target_norm.std[d];
                    self.mean[at + d] = model.target_norm.invert(d, f64::from(mu));
                    self.variance[at + d] = f64::from(lv).exp() * std * std;
                }
            }
        }
        Ok(())
    }

    /// The predicted state change of row `r` of member `m` at the current step.
    pub fn mean(&self, m: usize, r: usize) -> &[f64] {
        let i = (m * self.rows + r) * STATE_DIM;
        &self.mean[i..i + STATE_DIM]
    }

    /// Its variance.
    pub fn variance(&self, m: usize, r: usize) -> &[f64] {
        let i = (m * self.rows + r) * STATE_DIM;
        &self.variance[i..i + STATE_DIM]
    }

    /// Row `r` of member `m`'s state at the next step.
    pub fn set_next_state(&mut self, m: usize, r: usize, state: [f64; STATE_DIM]) {
        let i = self.at(m, r, self.step + 1);
        self.path[i..i + STATE_DIM].copy_from_slice(&state);
    }

    /// Moves every row to the next step (after [`Self::set_next_state`] for each).
    pub fn end_step(&mut self) {
        self.step += 1;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::TrainingSummary;
    use crate::net::EnsembleNet;
    use crate::normalize::Standardizer;
    use crate::spec::{ModelConfig, Variant};
    use crate::Kernel;
    use burn::prelude::Device;
    use rand::{Rng, SeedableRng};

    /// A latent model with random weights and a different standardisation per column, so a
    /// value standardised for the wrong slot shows.
    fn small_model() -> DynamicsModel {
        let config = ModelConfig {
            members: 3,
            hidden_width: 24,
            hidden_layers: 3,
            history_steps: 4,
            ..ModelConfig::paper(Variant::Latent)
        };
        let layout = config.layout();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let net = EnsembleNet::new(&config, layout.input_dim(), 3, &mut rng, &Device::flex());
        let od = layout.observed_dim();
        let input_norm = Standardizer {
            mean: (0..od).map(|c| 0.1 * c as f64).collect(),
            std: (0..od).map(|c| 0.5 + 0.05 * c as f64).collect(),
        };
        let target_norm = Standardizer {
            mean: vec![0.01, -0.02, 0.0],
            std: vec![0.05, 0.04, 0.01],
        };
        let training = TrainingSummary {
            train_transitions: 0,
            holdout_transitions: 0,
            epochs_run: 0,
            best_epoch: 0,
            best_holdout_nll: 0.0,
            seed: 0,
            options: None,
        };
        DynamicsModel::from_parts(config, input_norm, target_norm, vec![], training, 0.25, net)
    }

    /// The rollout against the plain per-step prediction the planner made before it: raw
    /// rows shifted by hand, every column standardised and multiplied.
    #[test]
    fn a_rollout_predicts_what_whole_rows_predict_at_every_step() {
        for kernel in [Kernel::Avx2Fma, Kernel::Portable] {
            let mut model = small_model();
            if model.set_kernel(kernel).is_ok() {
                rollout_agrees(&model);
            }
        }
    }

    fn rollout_agrees(model: &DynamicsModel) {
        let (members, cd, dz) = (
            model.config.members,
            model.conditioning_dim(),
            model.dynamics_variable_dim(),
        );
        let hist = model.config.history_steps;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let history: Vec<([f64; 3], [f64; 3])> = (0..hist.saturating_sub(1))
            .map(|_| {
                (
                    [rng.random(), rng.random(), rng.random()],
                    [rng.random(), rng.random(), rng.random()],
                )
            })
            .collect();
        let mut start = Vec::new();
        model
            .layout()
            .observed_row([0.5, 0.4, 0.02], [0.0; 3], &history, None, &mut start);
        start.truncate(cd);
        let rows = 13;
        let horizon = hist + 2;
        let z: Vec<f32> = (0..members * rows * dz)
            .map(|_| rng.random_range(-1.0..1.0))
            .collect();
        let mut rollout = Rollout::new();
        rollout.begin(model, &start, rows, &z, horizon).unwrap();
        let mut whole = vec![0.0; members * rows * cd];
        for row in whole.chunks_exact_mut(cd) {
            row.copy_from_slice(&start);
        }
        for t in 0..horizon {
            for m in 0..members {
                for r in 0..rows {
                    let a = [rng.random_range(-0.8..0.8), 0.1 * t as f64, -0.2];
                    rollout.set_action(m, r, a);
                    let at = (m * rows + r) * cd;
                    whole[at + 3..at + 6].copy_from_slice(&a);
                }
            }
            rollout.predict(model).unwrap();
            let want = model.predict_per_member(&whole, &z).unwrap();
            for m in 0..members {
                for r in 0..rows {
                    for d in 0..3 {
                        let (got, exp) = (rollout.mean(m, r)[d], want.mean(m, r)[d]);
                        assert!(
                            (got - exp).abs() <= 1e-5 * (1.0 + exp.abs()),
                            "step {t} member {m} row {r} dim {d}: {got} vs {exp}"
                        );
                        let (got, exp) = (rollout.variance(m, r)[d], want.variance(m, r)[d]);
                        assert!((got - exp).abs() <= 1e-4 * exp, "variance {got} vs {exp}");
                    }
                    let at = (m * rows + r) * cd;
                    let row = &mut whole[at..at + cd];
                    let next = [
                        row[0] + rollout.mean(m, r)[0],
                        row[1] + rollout.mean(m, r)[1],
                        row[2] + rollout.mean(m, r)[2],
                    ];
                    row.copy_within(0..STEP * hist, STEP);
                    row[..3].copy_from_slice(&next);
                    rollout.set_next_state(m, r, next);
                }
            }
            rollout.end_step();
        }
        assert!(rollout.predict(model).is_err(), "a step past the horizon");
    }
}
