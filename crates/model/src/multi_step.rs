//! Multi-step training (an ablation; the paper trains one step ahead): from a
//! recorded start the model is rolled out `steps` control steps on the recorded actions, each
//! member's own mean prediction fed back as the state and into the history slots, as the
//! planner's rollouts feed them ([`crate::rollout`]). The loss is the mean over the steps of
//! each step's Gaussian NLL of what was recorded next given where the model thinks the payload
//! is: step j's target is s_{t+j+1} − ŝ_{t+j}. Gradients run back through the predictions.
//! Step 0 is the paper's one-step loss, so one step is the paper's training exactly.
//!
//! The plan audits say why it may matter: the models are 2-4 times further off five steps
//! ahead than one, and CEM picks the sequences whose five-step predictions flatter them.

use burn::prelude::*;
use burn::tensor::{Int, TensorData};
use rand::Rng;

use crate::dataset::{Dataset, STATE_DIM};
use crate::features::Design;
use crate::net::{gaussian_nll, EnsembleNet};
use crate::normalize::Standardizer;
use crate::task_posteriors::TaskPosteriors;

/// Columns of one (state, action) slot of the input.
const SLOT: usize = STATE_DIM + crate::dataset::ACTION_DIM;

/// Whether each row of `dataset`'s design (in [`crate::features::design`]'s order) is
/// followed by the next step of the same flight: the same task, segment and the next tick.
pub fn continues(dataset: &Dataset) -> Vec<bool> {
    let mut out = Vec::with_capacity(dataset.transitions());
    for task in &dataset.tasks {
        for (i, step) in task.steps.iter().enumerate() {
            out.push(
                task.steps
                    .get(i + 1)
                    .is_some_and(|next| next.segment == step.segment && next.tick == step.tick + 1),
            );
        }
    }
    out
}

/// Every row of a design on one device, with what a rollout needs beside the network input.
pub(crate) struct Chains {
    /// Standardised observed columns, `[rows, observed_dim]`, in the design's order.
    observed: Tensor<2>,
    /// Raw s_t and s_{t+1}, `[rows, 3]`.
    state: Tensor<2>,
    next_state: Tensor<2>,
    task: Tensor<1, Int>,
    /// Rows that begin `steps` consecutive steps of one flight, all of them training rows.
    pub starts: Vec<usize>,
    pub steps: usize,
    history_steps: usize,
    /// Per slot (the current step, then each history step) the standardiser's mean and std of
    /// its three state columns, `[1, 1, 3]`.
    slot_mean: Vec<Tensor<3>>,
    slot_std: Vec<Tensor<3>>,
    target_mean: Tensor<3>,
    target_std: Tensor<3>,
}

fn row_vector(values: &[f64], device: &Device) -> Tensor<3> {
    let v: Vec<f32> = values.iter().map(|x| *x as f32).collect();
    Tensor::from_data(TensorData::new(v, [1, 1, values.len()]), device)
}

impl Chains {
    /// `design` is the whole dataset's (every row, in order); `continues` its rows' flags;
    /// `is_train` which rows are training rows (a chain never reads a holdout row).
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        design: &Design,
        continues: &[bool],
        is_train: &[bool],
        steps: usize,
        history_steps: usize,
        input: &Standardizer,
        target: &Standardizer,
        device: &Device,
    ) -> Self {
        let rows = design.rows();
        let od = design.observed_dim;
        let mut observed = Vec::with_capacity(rows * od);
        let mut state = Vec::with_capacity(rows * STATE_DIM);
        let mut next_state = Vec::with_capacity(rows * STATE_DIM);
        for i in 0..rows {
            let row = design.observed_row(i);
            input.apply(row, &mut observed);
            for (s, d) in row[..STATE_DIM].iter().zip(design.delta_row(i)) {
                state.push(*s as f32);
                next_state.push((s + d) as f32);
            }
        }
        let starts = (0..rows)
            .filter(|&i| {
                i + steps <= rows
                    && (i..i + steps).all(|r| is_train[r])
                    && (i..i + steps - 1).all(|r| continues[r])
            })
            .collect();
        let slot_stat = |stat: &[f64], slot: usize| {
            row_vector(&stat[slot * SLOT..slot * SLOT + STATE_DIM], device)
        };
        Self {
            observed: Tensor::from_data(TensorData::new(observed, [rows, od]), device),
            state: Tensor::from_data(TensorData::new(state, [rows, STATE_DIM]), device),
            next_state: Tensor::from_data(TensorData::new(next_state, [rows, STATE_DIM]), device),
            task: Tensor::from_data(
                TensorData::new(
                    design.task.iter().map(|t| *t as i64).collect::<Vec<_>>(),
                    [rows],
                ),
                device,
            ),
            starts,
            steps,
            history_steps,
            slot_mean: (0..=history_steps)
                .map(|s| slot_stat(&input.mean, s))
                .collect(),
            slot_std: (0..=history_steps)
                .map(|s| slot_stat(&input.std, s))
                .collect(),
            target_mean: row_vector(&target.mean, device),
            target_std: row_vector(&target.std, device),
        }
    }

    /// The network input of rollout step `j` from the recorded step's standardised observed
    /// columns `[members, rows, observed_dim]` and the predictions so far (`predicted[k]` is
    /// ŝ at step k + 1, raw): slot 0 holds step j's state, slot s the state s steps before
    /// it, predicted when that step is one of the rollout's and recorded before it; actions
    /// (and a known z) are the recorded ones; z last.
    fn input(
        &self,
        j: usize,
        observed: Tensor<3>,
        predicted: &[Tensor<3>],
        z: Option<&Tensor<3>>,
    ) -> Tensor<3> {
        let od = observed.dims()[2];
        let slots_end = SLOT * (1 + self.history_steps);
        let mut pieces = Vec::with_capacity(2 * (1 + self.history_steps) + 2);
        for slot in 0..=self.history_steps {
            pieces.push(if slot < j {
                (predicted[j - slot - 1].clone() - self.slot_mean[slot].clone())
                    / self.slot_std[slot].clone()
            } else {
                observed.clone().narrow(2, slot * SLOT, STATE_DIM)
            });
            pieces.push(
                observed
                    .clone()
                    .narrow(2, slot * SLOT + STATE_DIM, SLOT - STATE_DIM),
            );
        }
        if od > slots_end {
            pieces.push(observed.narrow(2, slots_end, od - slots_end));
        }
        if let Some(z) = z {
            pieces.push(z.clone());
        }
        Tensor::cat(pieces, 2)
    }

    fn rows(&self, starts: &[usize], offset: usize, device: &Device) -> Tensor<1, Int> {
        let idx: Vec<i64> = starts.iter().map(|i| (i + offset) as i64).collect();
        Tensor::from_data(TensorData::new(idx, [starts.len()]), device)
    }

    /// The mean over the rollout's steps of each step's NLL per transition, for chains
    /// beginning at `starts` (member-major, `members × per_member`), z drawn once per chain
    /// from its task's posterior when `posteriors` is given.
    pub fn loss(
        &self,
        net: &EnsembleNet,
        posteriors: Option<&TaskPosteriors>,
        starts: &[usize],
        members: usize,
        per_member: usize,
        rng: &mut impl Rng,
    ) -> Tensor<1> {
        let device = &self.observed.device();
        let shape = |t: Tensor<2>| {
            let cols = t.dims()[1];
            t.reshape([members, per_member, cols])
        };
        let first = self.rows(starts, 0, device);
        let z = posteriors
            .map(|q| shape(q.sample(self.task.clone().select(0, first.clone()), rng, device)));
        // ŝ_{t+k} for k = 1..: each member's own mean prediction.
        let mut predicted: Vec<Tensor<3>> = Vec::with_capacity(self.steps);
        let mut total: Option<Tensor<1>> = None;
        for j in 0..self.steps {
            let rows = self.rows(starts, j, device);
            let observed = shape(self.observed.clone().select(0, rows.clone()));
            let (mean, logvar) = net.forward(self.input(j, observed, &predicted, z.as_ref()));
            let here = if j == 0 {
                shape(self.state.clone().select(0, rows.clone()))
            } else {
                predicted[j - 1].clone()
            };
            let next = shape(self.next_state.clone().select(0, rows));
            let target = (next - here.clone() - self.target_mean.clone()) / self.target_std.clone();
            let nll = gaussian_nll(mean.clone(), logvar, target).mean();
            total = Some(match total {
                Some(t) => t + nll,
                None => nll,
            });
            if j + 1 < self.steps {
                predicted.push(here + mean * self.target_std.clone() + self.target_mean.clone());
            }
        }
        total.expect("at least one step") / self.steps as f64
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dataset::{Recording, TaskLabel};
    use crate::features::design;
    use crate::spec::{ModelConfig, Variant};
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    const HISTORY: usize = 2;

    /// One task of 30 ticks with a gap after tick 11 (a new segment).
    fn dataset() -> Dataset {
        let mut r = Recording::new(TaskLabel::for_cable(0.18), 0.25, "test");
        let state = |t: u64| {
            let x = t as f64;
            [
                0.5 + 0.1 * (0.3 * x).sin(),
                0.4 + 0.05 * (0.2 * x).cos(),
                0.001 + 1e-5 * x,
            ]
        };
        for t in (0..12).chain(14..32) {
            let action = [0.1 * (t as f64).sin(), 0.05, -0.02 * t as f64];
            r.push_transition(t, state(t), action, state(t + 1));
        }
        Dataset::from_recordings(vec![("test.npz".into(), r)]).unwrap()
    }

    fn config() -> ModelConfig {
        ModelConfig {
            history_steps: HISTORY,
            members: 2,
            hidden_width: 8,
            hidden_layers: 1,
            ..ModelConfig::paper(Variant::History)
        }
    }

    struct Fixture {
        design: Design,
        input: Standardizer,
        target: Standardizer,
        net: EnsembleNet,
        device: Device,
    }

    fn fixture() -> Fixture {
        let data = dataset();
        let layout = config().layout();
        let design = design(&data, &layout).unwrap();
        let input = Standardizer::fit(&design.observed, layout.observed_dim());
        let target = Standardizer::fit(&design.deltas, STATE_DIM);
        let device = Device::flex();
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let net = EnsembleNet::new(&config(), layout.input_dim(), STATE_DIM, &mut rng, &device);
        Fixture {
            design,
            input,
            target,
            net,
            device,
        }
    }

    fn chains(f: &Fixture, steps: usize, is_train: &[bool]) -> Chains {
        Chains::new(
            &f.design,
            &continues(&dataset()),
            is_train,
            steps,
            HISTORY,
            &f.input,
            &f.target,
            &f.device,
        )
    }

    fn values(t: Tensor<3>) -> Vec<f32> {
        t.into_data().iter::<f32>().collect()
    }

    #[test]
    fn rollouts_start_only_where_their_steps_follow_in_one_flight_and_train() {
        let f = fixture();
        let mut is_train = vec![true; f.design.rows()];
        is_train[20] = false;
        let c = chains(&f, 3, &is_train);
        // Rows 0-11 are ticks 0-11, rows 12-29 ticks 14-31: a chain of 3 neither crosses the
        // gap (starts 10, 11), nor reads the holdout row 20 (starts 18-20), nor runs off the
        // end (28, 29).
        let expected: Vec<usize> = (0..10).chain(12..18).chain(21..28).collect();
        assert_eq!(c.starts, expected);
    }

    #[test]
    fn one_step_is_the_papers_loss() {
        let f = fixture();
        let is_train = vec![true; f.design.rows()];
        let c = chains(&f, 1, &is_train);
        let starts = [0, 5, 9, 14, 20, 29];
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let loss = c.loss(&f.net, None, &starts, 2, 3, &mut rng);
        // The paper's: the recorded rows' standardised inputs against their standardised
        // state changes.
        let (mut x, mut y) = (Vec::new(), Vec::new());
        for &r in &starts {
            f.input.apply(f.design.observed_row(r), &mut x);
            f.target.apply(f.design.delta_row(r), &mut y);
        }
        let od = f.design.observed_dim;
        let x = Tensor::<3>::from_data(TensorData::new(x, [2, 3, od]), &f.device);
        let y = Tensor::<3>::from_data(TensorData::new(y, [2, 3, STATE_DIM]), &f.device);
        let (mean, logvar) = f.net.forward(x);
        let paper = gaussian_nll(mean, logvar, y).mean();
        let (a, b) = (
            loss.into_data().iter::<f32>().next().unwrap(),
            paper.into_data().iter::<f32>().next().unwrap(),
        );
        // f32 arithmetic on the same numbers in another order: a few ulps of values near 1.
        assert!((a - b).abs() <= 1e-5 * b.abs().max(1.0), "{a} against {b}");
    }

    #[test]
    fn a_rollout_step_reads_its_predictions_in_the_state_and_history_slots() {
        let f = fixture();
        let is_train = vec![true; f.design.rows()];
        let c = chains(&f, 3, &is_train);
        let od = f.design.observed_dim;
        let mut recorded = Vec::new();
        f.input.apply(f.design.observed_row(4), &mut recorded);
        let observed =
            Tensor::<3>::from_data(TensorData::new(recorded.clone(), [1, 1, od]), &f.device);
        let raw =
            |s: [f32; 3]| Tensor::<3>::from_data(TensorData::new(s.to_vec(), [1, 1, 3]), &f.device);
        let p1 = [0.61f32, 0.33, 0.0012];
        let p2 = [0.66f32, 0.31, 0.0013];
        let predicted = [raw(p1), raw(p2)];
        let standardised = |s: [f32; 3], slot: usize| -> Vec<f32> {
            (0..3)
                .map(|d| {
                    let col = slot * SLOT + d;
                    ((s[d] as f64 - f.input.mean[col]) / f.input.std[col]) as f32
                })
                .collect()
        };
        let close = |a: &[f32], b: &[f32]| {
            a.iter()
                .zip(b)
                .all(|(x, y)| (x - y).abs() <= 1e-4 * y.abs().max(1.0))
        };
        for (j, predicted_slots) in [(0, 0), (1, 1), (2, 2)] {
            let x = values(c.input(j, observed.clone(), &predicted[..j], None));
            assert_eq!(x.len(), od);
            for slot in 0..=HISTORY {
                let state = &x[slot * SLOT..slot * SLOT + 3];
                let want = if slot < predicted_slots {
                    // Slot s at step j: the prediction for step j − s.
                    standardised([p1, p2][j - slot - 1], slot)
                } else {
                    recorded[slot * SLOT..slot * SLOT + 3].to_vec()
                };
                assert!(
                    close(state, &want),
                    "step {j} slot {slot}: {state:?} against {want:?}"
                );
                // Actions are always the recorded ones.
                assert_eq!(
                    &x[slot * SLOT + 3..slot * SLOT + 6],
                    &recorded[slot * SLOT + 3..slot * SLOT + 6]
                );
            }
        }
    }
}
