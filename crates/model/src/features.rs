//! Design matrices: a dataset's steps turned into model inputs (observed part) and targets
//! (the state change), with each row's task.

use crate::dataset::{Dataset, Step, STATE_DIM};
use crate::spec::InputLayout;
use crate::ModelError;

/// Observed input columns and state-change targets of a set of rows, unstandardised.
#[derive(Debug, Clone, Default)]
pub struct Design {
    /// Row-major, `observed_dim` columns.
    pub observed: Vec<f64>,
    /// Row-major s_{t+1} - s_t.
    pub deltas: Vec<f64>,
    /// Index of each row's task in the dataset.
    pub task: Vec<usize>,
    pub observed_dim: usize,
}

impl Design {
    pub fn rows(&self) -> usize {
        self.task.len()
    }

    pub fn observed_row(&self, i: usize) -> &[f64] {
        &self.observed[i * self.observed_dim..(i + 1) * self.observed_dim]
    }

    pub fn delta_row(&self, i: usize) -> &[f64] {
        &self.deltas[i * STATE_DIM..(i + 1) * STATE_DIM]
    }

    /// The rows at `indices`, in that order.
    pub fn subset(&self, indices: &[usize]) -> Design {
        let mut out = Design {
            observed_dim: self.observed_dim,
            ..Design::default()
        };
        for &i in indices {
            out.observed.extend_from_slice(self.observed_row(i));
            out.deltas.extend_from_slice(self.delta_row(i));
            out.task.push(self.task[i]);
        }
        out
    }
}

/// Earlier steps of `steps[i]` in its segment, most recent first, as long as ticks are
/// consecutive.
pub fn history_of(steps: &[Step], i: usize, max: usize) -> Vec<([f64; 3], [f64; 3])> {
    let mut out = Vec::with_capacity(max);
    let mut j = i;
    while out.len() < max && j > 0 {
        let (prev, cur) = (&steps[j - 1], &steps[j]);
        if prev.segment != cur.segment || prev.tick + 1 != cur.tick {
            break;
        }
        out.push((prev.state, prev.action));
        j -= 1;
    }
    out
}

/// The known dynamics variable of a task: its cable length.
pub fn known_z(dataset: &Dataset, task: usize) -> Result<f64, ModelError> {
    dataset.tasks[task].label.cable_length_m.ok_or_else(|| {
        ModelError::Data(format!(
            "the known-variable model needs each task's cable length; task {:?} ({}) has none",
            dataset.tasks[task].label.name,
            dataset.tasks[task]
                .files
                .first()
                .map(|p| p.display().to_string())
                .unwrap_or_default()
        ))
    })
}

/// Builds the design matrix of every row of `dataset` for `layout`.
pub fn design(dataset: &Dataset, layout: &InputLayout) -> Result<Design, ModelError> {
    let mut d = Design {
        observed_dim: layout.observed_dim(),
        ..Design::default()
    };
    for (k, task) in dataset.tasks.iter().enumerate() {
        let z = if layout.known_z {
            Some(known_z(dataset, k)?)
        } else {
            None
        };
        for (i, step) in task.steps.iter().enumerate() {
            let history = history_of(&task.steps, i, layout.history_steps);
            layout.observed_row(step.state, step.action, &history, z, &mut d.observed);
            for c in 0..STATE_DIM {
                d.deltas.push(step.next_state[c] - step.state[c]);
            }
            d.task.push(k);
        }
    }
    Ok(d)
}
