//! How a model is trained: the options of one training run and where it runs. Kept apart
//! from the training itself so that a checkpoint can record them without importing it.

use burn::prelude::*;
use serde::{Deserialize, Serialize};

use crate::ModelError;

/// Where training runs. The trained model is always brought back to the CPU: prediction,
/// inference and checkpoints do not depend on where it was trained.
#[derive(Serialize, Deserialize, Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum TrainDevice {
    /// burn's `flex` backend on the CPU's cores.
    #[default]
    Cpu,
    /// The n-th discrete GPU through burn's wgpu backend; needs the cargo feature `gpu` (and a
    /// Vulkan, Metal or DX12 driver at run time).
    Gpu(usize),
}

impl TrainDevice {
    pub fn device(self) -> Result<Device, ModelError> {
        match self {
            TrainDevice::Cpu => Ok(Device::flex()),
            #[cfg(feature = "gpu")]
            TrainDevice::Gpu(index) => Ok(Device::wgpu(burn::tensor::DeviceKind::DiscreteGpu(
                index,
            ))),
            #[cfg(not(feature = "gpu"))]
            TrainDevice::Gpu(_) => Err(ModelError::Config(
                "this build has no GPU backend: build with the cargo feature `gpu` (e.g. `cargo build --features skyhook-cli/gpu`)".into(),
            )),
        }
    }
}

impl std::str::FromStr for TrainDevice {
    type Err = String;
    /// `cpu`, `gpu` (the first discrete GPU) or `gpu:N`.
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "cpu" => Ok(TrainDevice::Cpu),
            "gpu" => Ok(TrainDevice::Gpu(0)),
            _ => s
                .strip_prefix("gpu:")
                .and_then(|i| i.parse().ok())
                .map(TrainDevice::Gpu)
                .ok_or_else(|| format!("unknown device {s:?}: expected cpu, gpu or gpu:N")),
        }
    }
}

impl std::fmt::Display for TrainDevice {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            TrainDevice::Cpu => f.write_str("cpu"),
            TrainDevice::Gpu(i) => write!(f, "gpu:{i}"),
        }
    }
}

#[derive(Serialize, Deserialize, Debug, Clone, PartialEq)]
#[serde(default)]
pub struct TrainConfig {
    /// Rows per member per step (each member draws its own bootstrap batch).
    pub batch_size: usize,
    pub learning_rate: f64,
    /// Adam step size for the per-task variational parameters.
    pub latent_learning_rate: f64,
    /// Weight of KL(q_φk || N(0, I)) against the data term (1 = the paper's ELBO).
    pub kl_weight: f64,
    /// Smallest standard deviation a task posterior may take in meta-training, per dimension
    /// (`None`: unbounded, the paper's). With a floor the network is trained on a band of z
    /// around each task rather than near a point (the paper's "distribution with full
    /// support"); the floor is kept by projecting log σ after each step.
    pub min_posterior_std: Option<f64>,
    pub holdout_fraction: f64,
    pub max_epochs: usize,
    /// Epochs without a holdout improvement of `min_improvement_nats` before stopping.
    pub patience: usize,
    /// Improvement of the holdout NLL (nats per transition) that resets the patience. An
    /// absolute threshold: the NLL's sign and scale depend on the data's units.
    pub min_improvement_nats: f64,
    /// PETS' per-layer L2 weights, input to output (the last repeats for deeper nets).
    pub weight_decays: Vec<f64>,
    /// Steps per epoch; `None` = one pass's worth (train rows / batch size).
    pub steps_per_epoch: Option<usize>,
    /// Control steps each training example is rolled out, the model's own predictions fed
    /// back (`crate::multi_step`); 1 is the paper's one-step loss. The holdout NLL that picks
    /// the model and stops training stays one step ahead.
    pub rollout_steps: usize,
    pub seed: u64,
    pub device: TrainDevice,
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            batch_size: 256,
            learning_rate: 1e-3,
            latent_learning_rate: 1e-3,
            kl_weight: 1.0,
            min_posterior_std: None,
            holdout_fraction: 0.05,
            max_epochs: 300,
            patience: 12,
            min_improvement_nats: 0.005,
            weight_decays: vec![2.5e-5, 5e-5, 7.5e-5, 7.5e-5, 1e-4],
            steps_per_epoch: None,
            rollout_steps: 1,
            seed: 0,
            device: TrainDevice::Cpu,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn options_missing_a_field_load_with_the_fields_default() {
        // A checkpoint's recorded options from a version with fewer fields: the container
        // default fills what is missing instead of refusing the checkpoint.
        let mut json = serde_json::to_value(TrainConfig {
            kl_weight: 150.0,
            ..TrainConfig::default()
        })
        .unwrap();
        json.as_object_mut().unwrap().remove("patience");
        let back: TrainConfig = serde_json::from_value(json).unwrap();
        assert_eq!(back.kl_weight, 150.0);
        assert_eq!(back.patience, TrainConfig::default().patience);
    }
}
