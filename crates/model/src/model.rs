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
    /// The options it was trained with (learning rates, KL weight, epochs, seed); `None` in
    /// checkpoints written before they were recorded.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub options: Option<crate::train_options::TrainConfig>,
}

#[derive(Clone)]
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

    pub fn variance(&self, member: usize, row: usize) -> &[f64] {
        let i = (member * self.rows + row) * STATE_DIM;
        &self.variance[i..i + STATE_DIM]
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

    /// Dimension of the dynamics variable z the network conditions on: the latent's, 1 for the
    /// known variant (its cable length, in standardised units, which test-time inference
    /// infers the same way as a latent), 0 for plain MBRL and history.
    pub fn dynamics_variable_dim(&self) -> usize {
        match self.variant() {
            Variant::Latent => self.config.latent_dim,
            Variant::Known => 1,
            Variant::Mbrl | Variant::History => 0,
        }
    }

    /// Input columns in front of z: the state, action and history, standardised by the model.
    pub fn conditioning_dim(&self) -> usize {
        let layout = self.layout();
        layout.observed_dim() - usize::from(layout.known_z)
    }

    /// The known variant's z for a cable length (metres): the standardised value it was trained
    /// on. `None` for other variants.
    pub fn known_z_for_cable(&self, cable_length_m: f64) -> Option<f64> {
        let c = self.layout().observed_dim() - 1;
        (self.variant() == Variant::Known)
            .then(|| (cable_length_m - self.input_norm.mean[c]) / self.input_norm.std[c])
    }

    /// The cable length (metres) a known-variant z stands for. `None` for other variants.
    pub fn cable_for_known_z(&self, z: f64) -> Option<f64> {
        let c = self.layout().observed_dim() - 1;
        (self.variant() == Variant::Known).then(|| self.input_norm.invert(c, z))
    }

    /// Standardises the conditioning columns of one row (`conditioning_dim` raw values).
    pub(crate) fn standardise_conditioning(&self, row: &[f64], out: &mut Vec<f32>) {
        debug_assert_eq!(row.len(), self.conditioning_dim());
        // The standardiser's first columns are the conditioning ones; `apply` stops at the
        // row's end.
        self.input_norm.apply(row, out);
    }

    /// One step of every member on its own rows, as the planner propagates particles: member
    /// `m`'s row `r` is conditioned on the raw columns
    /// `conditioning[(m · rows + r) · conditioning_dim ..]` (state, action, history) and on
    /// `z[(m · rows + r) · dynamics_variable_dim ..]` in model units. Returns the predicted
    /// state change per member and row.
    pub fn predict_per_member(
        &self,
        conditioning: &[f64],
        z: &[f32],
    ) -> Result<Prediction, ModelError> {
        let (cd, dz, m) = (
            self.conditioning_dim(),
            self.dynamics_variable_dim(),
            self.config.members,
        );
        if !conditioning.len().is_multiple_of(cd * m) {
            return Err(ModelError::Shape(format!(
                "{} conditioning values is not {m} members × whole {cd}-column rows",
                conditioning.len()
            )));
        }
        let rows = conditioning.len() / (cd * m);
        if z.len() != m * rows * dz {
            return Err(ModelError::Shape(format!(
                "{} dynamics-variable values for {m} members × {rows} rows × {dz} dims",
                z.len()
            )));
        }
        let mut x = Vec::with_capacity(m * rows * (cd + dz));
        for i in 0..m * rows {
            self.standardise_conditioning(&conditioning[i * cd..(i + 1) * cd], &mut x);
            x.extend_from_slice(&z[i * dz..(i + 1) * dz]);
        }
        let (mean, logvar) = self.frozen.forward(&x, rows);
        Ok(self.prediction_in_state_units(rows, &mean, &logvar))
    }

    fn prediction_in_state_units(&self, rows: usize, mean: &[f32], logvar: &[f32]) -> Prediction {
        let mut out_mean = Vec::with_capacity(mean.len());
        let mut out_var = Vec::with_capacity(mean.len());
        for (i, (mu, lv)) in mean.iter().zip(logvar).enumerate() {
            let d = i % STATE_DIM;
            let s = self.target_norm.std[d];
            out_mean.push(self.target_norm.invert(d, *mu as f64));
            out_var.push((*lv as f64).exp() * s * s);
        }
        Prediction {
            members: self.config.members,
            rows,
            mean: out_mean,
            variance: out_var,
        }
    }

    /// The kernel the forward passes run on.
    pub fn kernel(&self) -> crate::Kernel {
        self.frozen.kernel()
    }

    /// Runs the forward passes on `kernel`; an error names a kernel this CPU lacks.
    pub fn set_kernel(&mut self, kernel: crate::Kernel) -> Result<(), ModelError> {
        self.frozen.set_kernel(kernel).map_err(ModelError::Config)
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
        Ok(self.prediction_in_state_units(rows, &mean, &logvar))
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
