//! The probabilistic ensemble as one burn module: every layer is a batched matrix product
//! over the members (`[members, rows, in] × [members, in, out]`), never a loop over models.
//! Each member outputs a diagonal Gaussian over the standardised state change, its
//! log-variance kept between soft bounds (PETS: `max - softplus(max - raw)`, then
//! `min + softplus(· - min)`).

use burn::module::{Module, Param};
use burn::prelude::*;
use burn::tensor::activation::{silu, softplus};
use burn::tensor::TensorData;
use rand::Rng;
use rand_distr::{Distribution as _, Normal};

use crate::spec::ModelConfig;

/// One batched layer: weight `[members, in, out]`, bias `[members, 1, out]`.
#[derive(Module, Debug)]
pub struct EnsembleLinear {
    pub weight: Param<Tensor<3>>,
    pub bias: Param<Tensor<3>>,
}

impl EnsembleLinear {
    /// PETS' initialisation: weights from N(0, (1 / (2 √in))²) truncated at two standard
    /// deviations, zero bias. Drawn from `rng` so a seed fixes the model.
    fn new(members: usize, d_in: usize, d_out: usize, rng: &mut impl Rng, device: &Device) -> Self {
        let std = 1.0 / (2.0 * (d_in as f64).sqrt());
        let normal = Normal::new(0.0, std).expect("positive std");
        let values: Vec<f32> = (0..members * d_in * d_out)
            .map(|_| loop {
                let w: f64 = normal.sample(rng);
                if w.abs() <= 2.0 * std {
                    break w as f32;
                }
            })
            .collect();
        Self {
            weight: Param::from_tensor(Tensor::from_data(
                TensorData::new(values, [members, d_in, d_out]),
                device,
            )),
            bias: Param::from_tensor(Tensor::zeros([members, 1, d_out], device)),
        }
    }

    pub fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        x.matmul(self.weight.val()) + self.bias.val()
    }
}

#[derive(Module, Debug)]
pub struct EnsembleNet {
    pub layers: Vec<EnsembleLinear>,
    /// `[members, 1, state_dim]`.
    pub max_logvar: Param<Tensor<3>>,
    pub min_logvar: Param<Tensor<3>>,
}

impl EnsembleNet {
    pub fn new(
        config: &ModelConfig,
        input_dim: usize,
        output_dim: usize,
        rng: &mut impl Rng,
        device: &Device,
    ) -> Self {
        let m = config.members;
        let mut layers = Vec::with_capacity(config.hidden_layers + 1);
        let mut d = input_dim;
        for _ in 0..config.hidden_layers {
            layers.push(EnsembleLinear::new(m, d, config.hidden_width, rng, device));
            d = config.hidden_width;
        }
        layers.push(EnsembleLinear::new(m, d, 2 * output_dim, rng, device));
        let bound = |v: f64| {
            let p = Param::from_tensor(Tensor::full([m, 1, output_dim], v, device));
            if config.learn_logvar_bounds {
                p
            } else {
                p.set_require_grad(false)
            }
        };
        Self {
            layers,
            max_logvar: bound(config.max_logvar_init),
            min_logvar: bound(config.min_logvar_init),
        }
    }

    pub fn members(&self) -> usize {
        self.layers[0].weight.dims()[0]
    }

    /// `x`: `[members, rows, input_dim]` → (mean, log-variance), each `[members, rows, out]`.
    pub fn forward(&self, x: Tensor<3>) -> (Tensor<3>, Tensor<3>) {
        let last = self.layers.len() - 1;
        let mut h = x;
        for layer in &self.layers[..last] {
            h = silu(layer.forward(h));
        }
        let out = self.layers[last].forward(h);
        let d = out.dims()[2] / 2;
        let mean = out.clone().narrow(2, 0, d);
        let raw = out.narrow(2, d, d);
        let max = self.max_logvar.val();
        let min = self.min_logvar.val();
        let logvar = max.clone() - softplus(max - raw, 1.0);
        let logvar = min.clone() + softplus(logvar - min, 1.0);
        (mean, logvar)
    }

    /// PETS' penalty that keeps learnable bounds tight: 0.01 (Σ max − Σ min).
    pub fn bound_penalty(&self) -> Tensor<1> {
        (self.max_logvar.val().sum() - self.min_logvar.val().sum()) * 0.01
    }

    /// Σ_l decay_l · ½‖W_l‖², PETS' per-layer weight decay (decays listed input to output;
    /// the last entry repeats for deeper nets).
    pub fn weight_decay(&self, decays: &[f64]) -> Option<Tensor<1>> {
        let mut total: Option<Tensor<1>> = None;
        for (i, layer) in self.layers.iter().enumerate() {
            let &decay = decays.get(i).or(decays.last())?;
            if decay == 0.0 {
                continue;
            }
            let term = layer.weight.val().powi_scalar(2).sum() * (0.5 * decay);
            total = Some(match total {
                Some(t) => t + term,
                None => term,
            });
        }
        total
    }

    /// Every weight as f32, in a fixed order: for checks that θ did not change.
    pub fn flat_parameters(&self) -> Vec<f32> {
        let mut out = Vec::new();
        for layer in &self.layers {
            for p in [&layer.weight, &layer.bias] {
                out.extend(p.val().into_data().iter::<f32>());
            }
        }
        for p in [&self.max_logvar, &self.min_logvar] {
            out.extend(p.val().into_data().iter::<f32>());
        }
        out
    }
}

/// Gaussian negative log-likelihood per row, summed over output dimensions, without the
/// constant: ½ Σ_d [(μ − y)² e^{−lv} + lv]. Shapes `[members, rows, d]` → `[members, rows]`.
pub fn gaussian_nll(mean: Tensor<3>, logvar: Tensor<3>, target: Tensor<3>) -> Tensor<2> {
    let err = mean - target;
    let inv_var = logvar.clone().neg().exp();
    ((err.clone() * err * inv_var + logvar).sum_dim(2) * 0.5).squeeze_dim(2)
}
