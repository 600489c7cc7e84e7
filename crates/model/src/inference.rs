//! Test-time inference (the paper's eq. latent): gradient steps on the ELBO of the current
//! flight's transitions over φ_test = (μ, log σ) only, θ frozen.
//!
//! The model is only borrowed immutably and the gradient is taken through its frozen f32 copy
//! ([`crate::frozen`]), so θ cannot change; a test checks it bit for bit. Adam runs on φ
//! alone; a step whose loss or gradient is not finite is undone.

use std::time::Instant;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};

use crate::dataset::{Step, ACTION_DIM, STATE_DIM};
use crate::model::{DynamicsModel, Posterior};
use crate::ModelError;

/// ½ ln 2π per output dimension: the Gaussian constant left out of the training loss.
const HALF_LN_2PI: f64 = 0.918_938_533_204_672_8;

/// One transition of the test flight, with the steps before it (most recent first).
#[derive(Debug, Clone, PartialEq)]
pub struct TestTransition {
    pub state: [f64; STATE_DIM],
    pub action: [f64; ACTION_DIM],
    pub next_state: [f64; STATE_DIM],
    pub history: Vec<([f64; STATE_DIM], [f64; ACTION_DIM])>,
}

impl From<&skyhook_msgs::Transition> for TestTransition {
    fn from(t: &skyhook_msgs::Transition) -> Self {
        Self {
            state: t.state.to_array(),
            action: t.action.to_array(),
            next_state: t.next_state.to_array(),
            history: t
                .history
                .iter()
                .map(|h| (h.state.to_array(), h.action.to_array()))
                .collect(),
        }
    }
}

impl TestTransition {
    /// Step `i` of a recording, its history taken from the steps before it.
    pub fn from_steps(steps: &[Step], i: usize, history_steps: usize) -> Self {
        let s = &steps[i];
        Self {
            state: s.state,
            action: s.action,
            next_state: s.next_state,
            history: crate::features::history_of(steps, i, history_steps),
        }
    }
}

/// How long to run.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Budget {
    /// Exactly this many gradient steps (reproducible; simulation time).
    Steps(usize),
    /// As many steps as fit before the deadline, at least one (anytime; wall clock).
    Until(Instant),
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct InferenceOptions {
    pub learning_rate: f64,
    /// Weight of the KL term (1 = the paper's ELBO).
    pub kl_weight: f64,
    /// Transitions per step, drawn at random (the authors use 16); `None` = all of them.
    pub batch_size: Option<usize>,
    pub seed: u64,
}

impl Default for InferenceOptions {
    fn default() -> Self {
        Self {
            learning_rate: 1e-2,
            kl_weight: 1.0,
            batch_size: None,
            seed: 0,
        }
    }
}

/// What a run of test-time inference produced.
#[derive(Debug, Clone, PartialEq)]
pub struct InferenceOutcome {
    pub posterior: Posterior,
    pub steps: usize,
    /// Steps whose loss was not finite: undone, the last good posterior kept.
    pub discarded_steps: usize,
    /// Monte-Carlo estimate of the ELBO per transition at the last good step, nats, in
    /// standardised target units.
    pub elbo_per_transition: f64,
}

/// D_test standardised, ready for many inference runs.
pub struct TestTimeData {
    /// `[rows][observed_dim]`.
    observed: Vec<f32>,
    /// `[rows][STATE_DIM]`.
    targets: Vec<f32>,
    observed_dim: usize,
    rows: usize,
}

impl TestTimeData {
    pub fn len(&self) -> usize {
        self.rows
    }
    pub fn is_empty(&self) -> bool {
        self.rows == 0
    }
}

/// Adam (Kingma & Ba) on a handful of parameters.
struct Adam {
    lr: f64,
    m: Vec<f64>,
    v: Vec<f64>,
    t: i32,
}

impl Adam {
    const BETA1: f64 = 0.9;
    const BETA2: f64 = 0.999;
    const EPS: f64 = 1e-8;

    fn new(lr: f64, n: usize) -> Self {
        Self {
            lr,
            m: vec![0.0; n],
            v: vec![0.0; n],
            t: 0,
        }
    }

    fn step(&mut self, params: &mut [f64], grads: &[f64]) {
        self.t += 1;
        let (c1, c2) = (
            1.0 - Self::BETA1.powi(self.t),
            1.0 - Self::BETA2.powi(self.t),
        );
        for i in 0..params.len() {
            self.m[i] = Self::BETA1 * self.m[i] + (1.0 - Self::BETA1) * grads[i];
            self.v[i] = Self::BETA2 * self.v[i] + (1.0 - Self::BETA2) * grads[i] * grads[i];
            params[i] -= self.lr * (self.m[i] / c1) / ((self.v[i] / c2).sqrt() + Self::EPS);
        }
    }
}

impl DynamicsModel {
    /// Standardises `transitions` for inference.
    pub fn test_time_data(
        &self,
        transitions: &[TestTransition],
    ) -> Result<TestTimeData, ModelError> {
        let layout = self.layout();
        let mut observed_raw = Vec::new();
        let mut observed = Vec::with_capacity(transitions.len() * layout.observed_dim());
        let mut targets = Vec::with_capacity(transitions.len() * STATE_DIM);
        for (i, t) in transitions.iter().enumerate() {
            let finite = t
                .state
                .iter()
                .chain(&t.action)
                .chain(&t.next_state)
                .all(|v| v.is_finite())
                && t.history
                    .iter()
                    .all(|(s, a)| s.iter().chain(a).all(|v| v.is_finite()));
            if !finite {
                return Err(ModelError::Data(format!(
                    "test transition {i} has a non-finite value"
                )));
            }
            observed_raw.clear();
            layout.observed_row(t.state, t.action, &t.history, None, &mut observed_raw);
            // The known variant's z column (NaN here) is what inference infers.
            observed_raw.truncate(self.conditioning_dim());
            self.standardise_conditioning(&observed_raw, &mut observed);
            let delta: Vec<f64> = (0..STATE_DIM)
                .map(|c| t.next_state[c] - t.state[c])
                .collect();
            self.target_norm.apply(&delta, &mut targets);
        }
        Ok(TestTimeData {
            observed,
            targets,
            observed_dim: self.conditioning_dim(),
            rows: transitions.len(),
        })
    }

    /// Runs test-time inference from `start` (the prior, or the last posterior) and returns
    /// the posterior. The model is only read: θ cannot change.
    pub fn infer_posterior(
        &self,
        data: &TestTimeData,
        start: &Posterior,
        budget: Budget,
        options: &InferenceOptions,
    ) -> Result<InferenceOutcome, ModelError> {
        let dz = self.check_inference_inputs(data, start)?;
        if data.is_empty() {
            return Ok(InferenceOutcome {
                posterior: start.clone(),
                steps: 0,
                discarded_steps: 0,
                elbo_per_transition: 0.0,
            });
        }
        let net = &self.frozen;
        let m = net.members();
        let od = data.observed_dim;
        let n = data.rows;
        let kl_scale = options.kl_weight / n as f64;
        // φ = (μ, log σ), flattened.
        let mut phi: Vec<f64> = start
            .mean
            .iter()
            .copied()
            .chain(start.std.iter().map(|s| s.ln()))
            .collect();
        let mut adam = Adam::new(options.learning_rate, 2 * dz);
        let mut rng = ChaCha8Rng::seed_from_u64(options.seed);
        let batch_rows = options.batch_size.unwrap_or(n).clamp(1, n);
        let mut good = (phi.clone(), 0.0f64);
        let (mut steps, mut discarded) = (0usize, 0usize);
        let mut batch = ElboBatch::new(m, batch_rows, od, dz);
        loop {
            match budget {
                Budget::Steps(limit) if steps + discarded >= limit => break,
                Budget::Until(deadline) if steps + discarded > 0 && Instant::now() >= deadline => {
                    break
                }
                _ => {}
            }
            batch.draw(data, &phi, m, &mut rng);
            let (nll, gz) = net.nll_with_input_grad(&batch.x, batch_rows, &batch.targets, od);
            let (kl, grad) = kl_and_gradient(&phi, dz, &gz, &batch.eps, m * batch_rows, kl_scale);
            let loss = nll + kl_scale * kl;
            if !loss.is_finite() || grad.iter().any(|g| !g.is_finite()) {
                // Undo: back to the last good posterior with a fresh optimiser.
                discarded += 1;
                phi.clone_from(&good.0);
                adam = Adam::new(options.learning_rate, 2 * dz);
                continue;
            }
            good = (
                phi.clone(),
                -(nll + STATE_DIM as f64 * HALF_LN_2PI) - kl / n as f64,
            );
            adam.step(&mut phi, &grad);
            steps += 1;
        }
        let finite = phi.iter().all(|v| v.is_finite());
        let phi = if finite { phi } else { good.0 };
        Ok(InferenceOutcome {
            posterior: Posterior {
                mean: phi[..dz].to_vec(),
                std: phi[dz..].iter().map(|l| l.exp()).collect(),
            },
            steps,
            discarded_steps: discarded,
            elbo_per_transition: good.1,
        })
    }

    /// Refuses inference this model cannot run: without a dynamics variable, from a starting
    /// posterior of another dimension or with a σ that is not positive, or on data prepared
    /// for another model. Returns the dynamics variable's dimension.
    fn check_inference_inputs(
        &self,
        data: &TestTimeData,
        start: &Posterior,
    ) -> Result<usize, ModelError> {
        let dz = self.dynamics_variable_dim();
        if dz == 0 {
            return Err(ModelError::Config(format!(
                "test-time inference needs a model with a dynamics variable (latent or known); this one is {}",
                self.variant()
            )));
        }
        if start.dim() != dz
            || start.std.iter().chain(&start.mean).any(|s| !s.is_finite())
            || start.std.iter().any(|s| *s <= 0.0)
        {
            return Err(ModelError::Shape(format!(
                "starting posterior has dimension {} (mean {:?}, std {:?}); the model's latent has {dz}",
                start.dim(),
                start.mean,
                start.std
            )));
        }
        if data.observed_dim != self.conditioning_dim() {
            return Err(ModelError::Shape(
                "test-time data was prepared for another model".into(),
            ));
        }
        Ok(dz)
    }

    /// A Monte-Carlo estimate of the test-time ELBO per transition (nats) of `posterior` on
    /// `data`: every member, every row, `samples` draws of z each, from `seed`. Forward passes
    /// only; the same seed gives the same draws, so two posteriors compared with one seed are
    /// compared on common random numbers.
    pub fn test_time_elbo(
        &self,
        data: &TestTimeData,
        posterior: &Posterior,
        samples: usize,
        seed: u64,
    ) -> Result<f64, ModelError> {
        let dz = self.dynamics_variable_dim();
        if dz == 0 || posterior.dim() != dz || data.observed_dim != self.conditioning_dim() {
            return Err(ModelError::Shape(format!(
                "an ELBO needs a model with a dynamics variable, a posterior of its dimension ({dz}, got {}) and data prepared for it",
                posterior.dim()
            )));
        }
        if data.is_empty() || samples == 0 {
            return Ok(0.0);
        }
        let (m, od, n) = (self.frozen.members(), data.observed_dim, data.rows);
        let d_in = od + dz;
        let rows = n * samples;
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut x = Vec::with_capacity(m * rows * d_in);
        for _ in 0..m {
            for _ in 0..samples {
                for r in 0..n {
                    x.extend_from_slice(&data.observed[r * od..(r + 1) * od]);
                    for j in 0..dz {
                        let e: f64 = rng.sample(StandardNormal);
                        x.push((posterior.mean[j] + posterior.std[j] * e) as f32);
                    }
                }
            }
        }
        let (mean, logvar) = self.frozen.forward(&x, rows);
        let mut nll = 0.0f64;
        for (i, (mu, lv)) in mean.iter().zip(&logvar).enumerate() {
            let row = (i / STATE_DIM) % rows;
            let target = data.targets[(row % n) * STATE_DIM + i % STATE_DIM];
            let err = f64::from(mu - target);
            let lv = f64::from(*lv);
            nll += 0.5 * (err * err * (-lv).exp() + lv) + HALF_LN_2PI;
        }
        let nll_per_transition = nll / (m * rows) as f64;
        Ok(-nll_per_transition - posterior.kl_to_prior() / n as f64)
    }
}

/// One mini-batch of the ELBO's Monte-Carlo estimate, its buffers kept from step to step: the
/// rows drawn, their targets, the standard normal draws and the network input with each
/// member's z reparameterised from φ.
struct ElboBatch {
    /// Rows of the test-time data, one per batch entry.
    rows: Vec<usize>,
    /// `[batch][STATE_DIM]`.
    targets: Vec<f32>,
    /// `[members][batch][dz]`.
    eps: Vec<f32>,
    /// `[members][batch][observed_dim + dz]`.
    x: Vec<f32>,
    /// The dimension of z.
    dz: usize,
}

impl ElboBatch {
    /// Buffers for `batch` rows of every member; the rows start as `0..batch`.
    fn new(members: usize, batch: usize, observed_dim: usize, dz: usize) -> Self {
        Self {
            rows: (0..batch).collect(),
            targets: vec![0.0f32; batch * STATE_DIM],
            eps: vec![0.0f32; members * batch * dz],
            x: vec![0.0f32; members * batch * (observed_dim + dz)],
            dz,
        }
    }

    /// Draws the batch from `rng`, its rows (kept when the batch is every row) and then the
    /// noise, and lays out the input at φ = (μ, log σ).
    fn draw(&mut self, data: &TestTimeData, phi: &[f64], members: usize, rng: &mut ChaCha8Rng) {
        let (od, n) = (data.observed_dim, data.rows);
        let batch = self.rows.len();
        let dz = self.dz;
        let d_in = od + dz;
        if batch < n {
            self.rows
                .iter_mut()
                .for_each(|r| *r = rng.random_range(0..n));
        }
        for (b, &r) in self.rows.iter().enumerate() {
            self.targets[b * STATE_DIM..(b + 1) * STATE_DIM]
                .copy_from_slice(&data.targets[r * STATE_DIM..(r + 1) * STATE_DIM]);
        }
        self.eps
            .iter_mut()
            .for_each(|e| *e = rng.sample::<f32, _>(StandardNormal));
        for mm in 0..members {
            for (b, &r) in self.rows.iter().enumerate() {
                let at = (mm * batch + b) * d_in;
                self.x[at..at + od].copy_from_slice(&data.observed[r * od..(r + 1) * od]);
                for j in 0..dz {
                    let e = self.eps[(mm * batch + b) * dz + j];
                    self.x[at + od + j] = (phi[j] + phi[dz + j].exp() * f64::from(e)) as f32;
                }
            }
        }
    }
}

/// KL(q_φ || N(0, I)) and the gradient with respect to φ = (μ, log σ), z of dimension `dz`, of the loss
/// `nll + kl_scale · KL`, from the gradient `gz` of the NLL with respect to each of the
/// `samples` reparameterised z (drawn with noise `eps`).
fn kl_and_gradient(
    phi: &[f64],
    dz: usize,
    gz: &[f32],
    eps: &[f32],
    samples: usize,
    kl_scale: f64,
) -> (f64, Vec<f64>) {
    let mut grad = vec![0.0f64; 2 * dz];
    let mut kl = 0.0;
    for j in 0..dz {
        let (mu, sigma) = (phi[j], phi[dz + j].exp());
        kl += 0.5 * (sigma * sigma + mu * mu - 1.0) - phi[dz + j];
        grad[j] = kl_scale * mu;
        grad[dz + j] = kl_scale * (sigma * sigma - 1.0);
        for i in 0..samples {
            let g = f64::from(gz[i * dz + j]);
            grad[j] += g;
            grad[dz + j] += g * sigma * f64::from(eps[i * dz + j]);
        }
    }
    (kl, grad)
}
