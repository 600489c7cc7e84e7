//! A trained dynamics model: the network, its normalisation and what it was trained on, with
//! prediction for planning and evaluation.

use burn::prelude::*;
use serde::{Deserialize, Serialize};

use crate::dataset::STATE_DIM;
use crate::frozen::FrozenEnsemble;
use crate::net::EnsembleNet;
use crate::normalize::Standardizer;
use crate::spec::{InputLayout, ModelConfig, Variant};
use crate::ModelError;

/// A diagonal Gaussian over z.
#[derive(Serialize, Deserialize, Debug, Clone, PartialEq)]
pub struct Posterior {
    pub mean: Vec<f64>,
    pub std: Vec<f64>,
}

impl Posterior {
    /// The prior N(0, I).
    pub fn prior(dim: usize) -> Self {
        Self {
            mean: vec![0.0; dim],
            std: vec![1.0; dim],
        }
    }

    pub fn dim(&self) -> usize {
        self.mean.len()
    }

    pub fn variance(&self) -> Vec<f64> {
        self.std.iter().map(|s| s * s).collect()
    }

    /// KL(self || N(0, I)), nats.
    pub fn kl_to_prior(&self) -> f64 {
        self.mean
            .iter()
            .zip(&self.std)
            .map(|(m, s)| 0.5 * (s * s + m * m - 1.0) - s.ln())
            .sum()
    }
}

/// One training task as the model remembers it.
#[derive(Serialize, Deserialize, Debug, Clone, PartialEq)]
pub struct TaskSummary {
    pub name: String,
    pub cable_length_m: Option<f64>,
    pub transitions: usize,
    /// q_φk learned in meta-training (latent variant only).
    pub posterior: Option<Posterior>,
}

/// How training went.
#[derive(Serialize, Deserialize, Debug, Clone, PartialEq)]
pub struct TrainingSummary {
    pub train_transitions: usize,
    pub holdout_transitions: usize,
    pub epochs_run: usize,
    pub best_epoch: usize,
    /// Per-transition Gaussian NLL on the holdout set (standardised units, no constant).
    pub best_holdout_nll: f64,
    pub seed: u64,
}

pub struct DynamicsModel {
    pub config: ModelConfig,
    pub input_norm: Standardizer,
    pub target_norm: Standardizer,
    pub tasks: Vec<TaskSummary>,
    pub training: TrainingSummary,
    pub control_period_s: f64,
    pub(crate) net: EnsembleNet,
    pub(crate) frozen: FrozenEnsemble,
}

impl std::fmt::Debug for DynamicsModel {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("DynamicsModel")
            .field("config", &self.config)
            .field("tasks", &self.tasks)
            .field("training", &self.training)
            .finish_non_exhaustive()
    }
}

/// Ensemble predictions of the state change, in state units: `[member][row][dim]`.
#[derive(Debug, Clone)]
pub struct Prediction {
    pub members: usize,
    pub rows: usize,
    pub mean: Vec<f64>,
    pub variance: Vec<f64>,
}

impl Prediction {
    pub fn mean(&self, member: usize, row: usize) -> &[f64] {
        let i = (member * self.rows + row) * STATE_DIM;
        &self.mean[i..i + STATE_DIM]
    }

    /// The members' average mean for `row` (the authors' rollout).
    pub fn ensemble_mean(&self, row: usize) -> [f64; STATE_DIM] {
        let mut out = [0.0; STATE_DIM];
        for m in 0..self.members {
            for (o, v) in out.iter_mut().zip(self.mean(m, row)) {
                *o += v / self.members as f64;
            }
        }
        out
    }
}

impl DynamicsModel {
    pub fn variant(&self) -> Variant {
        self.config.variant
    }

    pub fn layout(&self) -> InputLayout {
        self.config.layout()
    }

    pub fn latent_dim(&self) -> usize {
        self.layout().latent_dim
    }

    /// Every weight, for checking that nothing changed them.
    pub fn parameters(&self) -> Vec<f32> {
        self.net.flat_parameters()
    }

    /// The standardised network input, `[members][rows][input_dim]`, for observed rows and
    /// per-member, per-row latents.
    pub fn input_rows(&self, observed: &[f64], latent: &[f32]) -> Vec<f32> {
        let layout = self.layout();
        let od = layout.observed_dim();
        let rows = observed.len() / od;
        let m = self.config.members;
        let mut x = Vec::with_capacity(m * rows * layout.input_dim());
        for member in 0..m {
            for r in 0..rows {
                self.input_norm
                    .apply(&observed[r * od..(r + 1) * od], &mut x);
                if layout.latent_dim > 0 {
                    let at = (member * rows + r) * layout.latent_dim;
                    x.extend_from_slice(&latent[at..at + layout.latent_dim]);
                }
            }
        }
        x
    }

    /// Predicts the state change for each row, every member seeing the same observed input,
    /// member `m` row `r` with latent `latent[(m · rows + r) · dz ..]`.
    pub fn predict(&self, observed: &[f64], latent: &[f32]) -> Result<Prediction, ModelError> {
        let layout = self.layout();
        let od = layout.observed_dim();
        if !observed.len().is_multiple_of(od) {
            return Err(ModelError::Shape(format!(
                "{} observed values is not a whole number of {od}-column rows",
                observed.len()
            )));
        }
        let rows = observed.len() / od;
        let m = self.config.members;
        if latent.len() != m * rows * layout.latent_dim {
            return Err(ModelError::Shape(format!(
                "{} latent values for {m} members × {rows} rows × {} dims",
                latent.len(),
                layout.latent_dim
            )));
        }
        let x = self.input_rows(observed, latent);
        let (mean, logvar) = self.frozen.forward(&x, rows);
        let mut out_mean = Vec::with_capacity(mean.len());
        let mut out_var = Vec::with_capacity(mean.len());
        for (i, (mu, lv)) in mean.iter().zip(&logvar).enumerate() {
            let d = i % STATE_DIM;
            let s = self.target_norm.std[d];
            out_mean.push(self.target_norm.invert(d, *mu as f64));
            out_var.push((*lv as f64).exp() * s * s);
        }
        Ok(Prediction {
            members: m,
            rows,
            mean: out_mean,
            variance: out_var,
        })
    }
}

impl DynamicsModel {
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn from_parts(
        config: ModelConfig,
        input_norm: Standardizer,
        target_norm: Standardizer,
        tasks: Vec<TaskSummary>,
        training: TrainingSummary,
        control_period_s: f64,
        net: EnsembleNet,
    ) -> Self {
        let net = net.to_device(&Device::flex());
        Self {
            config,
            input_norm,
            target_norm,
            tasks,
            training,
            control_period_s,
            frozen: FrozenEnsemble::from_net(&net),
            net,
        }
    }
}
