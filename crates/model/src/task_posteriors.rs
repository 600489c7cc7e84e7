//! The per-task variational parameters of meta-training, q_φk, one diagonal Gaussian over z
//! per training task: their KL to the prior, reparameterised draws, and the posteriors a
//! checkpoint keeps.

use burn::module::{Module, Param};
use burn::prelude::*;
use burn::tensor::{Int, TensorData};
use rand::Rng;
use rand_distr::StandardNormal;

use crate::model::Posterior;

/// Per-task variational parameters q_φk = N(mu_k, diag(exp(log_sigma_k))²).
#[derive(Module, Debug)]
pub struct TaskPosteriors {
    pub mu: Param<Tensor<2>>,
    pub log_sigma: Param<Tensor<2>>,
}

impl TaskPosteriors {
    pub(crate) fn new(tasks: usize, dim: usize, device: &Device) -> Self {
        Self {
            mu: Param::from_tensor(Tensor::zeros([tasks, dim], device)),
            log_sigma: Param::from_tensor(Tensor::zeros([tasks, dim], device)),
        }
    }

    /// The same posteriors with every σ raised to at least `floor` (a projection after an
    /// optimiser step: the means and the larger σ are untouched). The projected log σ is a
    /// fresh leaf of the same parameter, so the optimiser's state for it carries on.
    pub(crate) fn with_std_at_least(self, floor: f64) -> Self {
        let ln_floor = floor.ln() as f32;
        Self {
            mu: self.mu,
            log_sigma: self.log_sigma.map(|t| {
                let (device, shape) = (t.device(), t.dims());
                let values: Vec<f32> = t
                    .into_data()
                    .iter::<f32>()
                    .map(|v| v.max(ln_floor))
                    .collect();
                Tensor::from_data(TensorData::new(values, shape), &device).require_grad()
            }),
        }
    }

    /// A reparameterised draw of z for each of `task`'s rows from its task's posterior,
    /// `[rows, dim]`.
    pub(crate) fn sample(
        &self,
        task: Tensor<1, Int>,
        rng: &mut impl Rng,
        device: &Device,
    ) -> Tensor<2> {
        let mu = self.mu.val().select(0, task.clone());
        let [n, dz] = mu.dims();
        let sigma = self.log_sigma.val().select(0, task).exp();
        mu + sigma * standard_normal(n * dz, [n, dz], rng, device)
    }

    /// Σ_k KL(q_k || N(0, I)).
    pub(crate) fn kl(&self) -> Tensor<1> {
        kl_to_standard_normal(self.mu.val(), self.log_sigma.val())
    }

    pub(crate) fn posteriors(&self) -> Vec<Posterior> {
        let [k, d] = self.mu.dims();
        let mu: Vec<f32> = self.mu.val().into_data().iter::<f32>().collect();
        let ls: Vec<f32> = self.log_sigma.val().into_data().iter::<f32>().collect();
        (0..k)
            .map(|i| Posterior {
                mean: mu[i * d..(i + 1) * d].iter().map(|v| *v as f64).collect(),
                std: ls[i * d..(i + 1) * d]
                    .iter()
                    .map(|v| (*v as f64).exp())
                    .collect(),
            })
            .collect()
    }
}

/// Σ KL(N(mu, e^{2 ls}) || N(0, 1)) over every entry.
fn kl_to_standard_normal(mu: Tensor<2>, log_sigma: Tensor<2>) -> Tensor<1> {
    let var = (log_sigma.clone() * 2.0).exp();
    ((var + mu.powi_scalar(2) - 1.0) * 0.5 - log_sigma).sum()
}

fn standard_normal(n: usize, shape: [usize; 2], rng: &mut impl Rng, device: &Device) -> Tensor<2> {
    let eps: Vec<f32> = (0..n)
        .map(|_| rng.sample::<f32, _>(StandardNormal))
        .collect();
    Tensor::from_data(TensorData::new(eps, shape), device)
}
