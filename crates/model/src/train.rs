//! Meta-training: maximum likelihood for the plain, history and known variants, the ELBO
//! (the paper's eq. elbo) for the latent variant, with θ and every task's q_φk optimised
//! jointly by Adam. 95/5 train/holdout split; the model kept is the one with the best
//! holdout loss; training stops when the holdout loss has not improved for `patience` epochs.

use std::time::{Duration, Instant};

use burn::module::Module;
use burn::optim::{AdamConfig, GradientsParams};
use burn::prelude::*;
use burn::tensor::{Int, TensorData};
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::dataset::{Dataset, STATE_DIM};
use crate::features::{design, Design};
use crate::model::{DynamicsModel, TaskSummary, TrainingSummary};
use crate::multi_step::{continues, Chains};
use crate::net::{gaussian_nll, EnsembleNet};
use crate::normalize::Standardizer;
use crate::spec::{InputLayout, ModelConfig, Variant};
use crate::task_posteriors::TaskPosteriors;
use crate::ModelError;

pub use crate::train_options::{TrainConfig, TrainDevice};

/// One line of progress.
#[derive(Debug, Clone)]
pub struct EpochReport {
    pub epoch: usize,
    pub max_epochs: usize,
    /// Mean training loss over the epoch's steps (negative ELBO per transition for latent).
    pub train_loss: f64,
    /// Holdout NLL per transition (latent: at each task's posterior mean).
    pub holdout_nll: f64,
    pub best_holdout_nll: f64,
    pub improved: bool,
    pub elapsed: Duration,
    pub transitions_per_s: f64,
}

/// Standardised design tensors on one device.
pub(crate) struct Tensors {
    pub observed: Tensor<2>,
    pub targets: Tensor<2>,
    pub task: Tensor<1, Int>,
    pub rows: usize,
}

pub(crate) fn to_tensors(
    d: &Design,
    input: &Standardizer,
    target: &Standardizer,
    device: &Device,
) -> Tensors {
    let rows = d.rows();
    let mut obs = Vec::with_capacity(rows * d.observed_dim);
    let mut tgt = Vec::with_capacity(rows * STATE_DIM);
    for i in 0..rows {
        input.apply(d.observed_row(i), &mut obs);
        target.apply(d.delta_row(i), &mut tgt);
    }
    Tensors {
        observed: Tensor::from_data(TensorData::new(obs, [rows, d.observed_dim]), device),
        targets: Tensor::from_data(TensorData::new(tgt, [rows, STATE_DIM]), device),
        task: Tensor::from_data(
            TensorData::new(d.task.iter().map(|t| *t as i64).collect::<Vec<_>>(), [rows]),
            device,
        ),
        rows,
    }
}

/// Rows of the network input for `idx` (member-major, `members × per_member` entries):
/// standardised observed columns, then a reparameterised latent sample from each row's task
/// posterior when `posteriors` is given, or its mean when `sample` is false.
fn batch_input(
    t: &Tensors,
    idx: Tensor<1, Int>,
    members: usize,
    per_member: usize,
    posteriors: Option<(&TaskPosteriors, bool)>,
    rng: &mut impl Rng,
    device: &Device,
) -> (Tensor<3>, Tensor<3>) {
    let obs = t.observed.clone().select(0, idx.clone());
    let od = obs.dims()[1];
    let y = t
        .targets
        .clone()
        .select(0, idx.clone())
        .reshape([members, per_member, STATE_DIM]);
    let x = match posteriors {
        None => obs.reshape([members, per_member, od]),
        Some((q, sample)) => {
            let task = t.task.clone().select(0, idx);
            let z = if sample {
                q.sample(task, rng, device)
            } else {
                q.mu.val().select(0, task)
            };
            let dz = z.dims()[1];
            Tensor::cat(vec![obs, z], 1).reshape([members, per_member, od + dz])
        }
    };
    (x, y)
}

fn index_tensor(idx: &[usize], device: &Device) -> Tensor<1, Int> {
    Tensor::from_data(
        TensorData::new(
            idx.iter().map(|i| *i as i64).collect::<Vec<_>>(),
            [idx.len()],
        ),
        device,
    )
}

fn scalar(t: Tensor<1>) -> f64 {
    t.into_data().iter::<f32>().next().unwrap_or(f32::NAN) as f64
}

/// Holdout NLL per transition, averaged over members (latent: z at each task's mean).
fn holdout_nll(
    net: &EnsembleNet,
    posteriors: Option<&TaskPosteriors>,
    holdout: &Tensors,
    rng: &mut impl Rng,
    device: &Device,
) -> f64 {
    let m = net.members();
    let all: Vec<usize> = (0..m).flat_map(|_| 0..holdout.rows).collect();
    let (x, y) = batch_input(
        holdout,
        index_tensor(&all, device),
        m,
        holdout.rows,
        posteriors.map(|q| (q, false)),
        rng,
        device,
    );
    let (mean, logvar) = net.forward(x);
    scalar(gaussian_nll(mean, logvar, y).mean())
}

/// Splits each task's rows 95/5 (at least one holdout row per task with 2+ rows).
fn split(d: &Design, holdout_fraction: f64, rng: &mut impl Rng) -> (Vec<usize>, Vec<usize>) {
    let tasks = d.task.iter().max().map(|t| t + 1).unwrap_or(0);
    let (mut train, mut hold) = (Vec::new(), Vec::new());
    for k in 0..tasks {
        let mut rows: Vec<usize> = (0..d.rows()).filter(|i| d.task[*i] == k).collect();
        rows.shuffle(rng);
        let n_hold = if rows.len() >= 2 {
            ((rows.len() as f64 * holdout_fraction).round() as usize).clamp(1, rows.len() - 1)
        } else {
            0
        };
        hold.extend_from_slice(&rows[..n_hold]);
        train.extend_from_slice(&rows[n_hold..]);
    }
    (train, hold)
}

/// Trains a model of `config` on `dataset`, calling `on_epoch` after every epoch.
pub fn train(
    dataset: &Dataset,
    config: &ModelConfig,
    options: &TrainConfig,
    mut on_epoch: impl FnMut(&EpochReport),
) -> Result<DynamicsModel, ModelError> {
    check_training_inputs(dataset, config, options)?;
    let layout = config.layout();
    let mut rng = ChaCha8Rng::seed_from_u64(options.seed);
    let data = TrainingData::prepare(dataset, &layout, options, &mut rng)?;
    let device = &data.device;
    let mut net = EnsembleNet::new(config, layout.input_dim(), STATE_DIM, &mut rng, device);
    let latent = config.variant == Variant::Latent;
    let mut posteriors =
        latent.then(|| TaskPosteriors::new(dataset.tasks.len(), layout.latent_dim, device));
    let mut net_opt = AdamConfig::new().init();
    let mut q_opt = AdamConfig::new().init();

    let m = config.members;
    let b = options.batch_size;
    let steps = options
        .steps_per_epoch
        .unwrap_or((data.train.rows / b).max(1));
    let mut stopping = EarlyStopping::default();
    let mut epochs_run = 0;
    let started = Instant::now();
    for epoch in 1..=options.max_epochs {
        let epoch_start = Instant::now();
        let mut loss_sum = 0.0;
        for _ in 0..steps {
            let loss =
                data.batch_loss(&net, posteriors.as_ref(), m, b, options.kl_weight, &mut rng);
            let objective = training_objective(loss.clone(), &net, config, options);
            let loss_value = scalar(loss);
            if !loss_value.is_finite() {
                return Err(ModelError::Diverged(format!(
                    "training loss became {loss_value} in epoch {epoch}; try a lower learning rate"
                )));
            }
            loss_sum += loss_value;
            let mut grads = objective.backward();
            let net_grads = GradientsParams::from_module(&mut grads, &net);
            if let Some(q) = posteriors.take() {
                let q_grads = GradientsParams::from_module(&mut grads, &q);
                let q = q_opt.step(options.latent_learning_rate, q, q_grads);
                posteriors = Some(match options.min_posterior_std {
                    Some(floor) => q.with_std_at_least(floor),
                    None => q,
                });
            }
            net = net_opt.step(options.learning_rate, net, net_grads);
        }
        epochs_run = epoch;
        let train_loss = loss_sum / steps as f64;
        let hold = match &data.holdout {
            Some(h) => holdout_nll(&net, posteriors.as_ref(), h, &mut rng, device),
            None => train_loss,
        };
        let best_so_far = stopping.best_holdout_nll();
        let improved = stopping.record(
            hold,
            epoch,
            &net,
            posteriors.as_ref(),
            options.min_improvement_nats,
        );
        let elapsed = epoch_start.elapsed();
        on_epoch(&EpochReport {
            epoch,
            max_epochs: options.max_epochs,
            train_loss,
            holdout_nll: hold,
            best_holdout_nll: hold.min(best_so_far),
            improved,
            elapsed: started.elapsed(),
            transitions_per_s: (steps * m * b) as f64 / elapsed.as_secs_f64(),
        });
        if stopping.epochs_since_improvement >= options.patience {
            break;
        }
    }
    let best = stopping.best.expect("at least one epoch ran");
    Ok(trained_model(
        dataset, config, options, data, epochs_run, best,
    ))
}

/// Refuses options, configurations and datasets that training cannot run on.
fn check_training_inputs(
    dataset: &Dataset,
    config: &ModelConfig,
    options: &TrainConfig,
) -> Result<(), ModelError> {
    config.check().map_err(ModelError::Config)?;
    if options.batch_size == 0 || options.max_epochs == 0 {
        return Err(ModelError::Config(
            "batch size and max epochs must be positive".into(),
        ));
    }
    if !(0.0..0.5).contains(&options.holdout_fraction) {
        return Err(ModelError::Config(
            "holdout fraction must be within [0, 0.5)".into(),
        ));
    }
    if let Some(floor) = options
        .min_posterior_std
        .filter(|f| !(f.is_finite() && *f > 0.0))
    {
        return Err(ModelError::Config(format!(
            "the posteriors' smallest standard deviation must be positive and finite, not {floor}"
        )));
    }
    if options.rollout_steps == 0 {
        return Err(ModelError::Config(
            "the training rollout needs at least one step (1 = the paper's one-step loss)".into(),
        ));
    }
    if dataset.tasks.is_empty() {
        return Err(ModelError::Data("the dataset has no tasks".into()));
    }
    if let Some(t) = dataset.tasks.iter().find(|t| t.steps.is_empty()) {
        return Err(ModelError::Data(format!(
            "task {:?} has no transitions",
            t.label.name
        )));
    }
    Ok(())
}

/// The dataset as training reads it: its rows split into training and holdout rows,
/// standardisers fitted on the training rows, both sets as tensors on the training device,
/// and the training rows' rollouts where the loss is rolled out.
struct TrainingData {
    device: Device,
    input_norm: Standardizer,
    target_norm: Standardizer,
    train: Tensors,
    /// `None` where no row is held out: the training loss stands in for the holdout NLL.
    holdout: Option<Tensors>,
    /// Rollouts of `rollout_steps` training steps; `None` for the one-step loss.
    chains: Option<Chains>,
    train_transitions: usize,
    holdout_transitions: usize,
}

impl TrainingData {
    /// Splits the rows with draws from `rng` and puts both sets on `options.device`.
    fn prepare(
        dataset: &Dataset,
        layout: &InputLayout,
        options: &TrainConfig,
        rng: &mut ChaCha8Rng,
    ) -> Result<Self, ModelError> {
        let design = design(dataset, layout)?;
        let (train_rows, hold_rows) = split(&design, options.holdout_fraction, rng);
        let train_design = design.subset(&train_rows);
        let hold_design = design.subset(&hold_rows);
        let input_norm = Standardizer::fit(&train_design.observed, layout.observed_dim());
        let target_norm = Standardizer::fit(&train_design.deltas, STATE_DIM);

        let device = options.device.device()?.autodiff();
        let train = to_tensors(&train_design, &input_norm, &target_norm, &device);
        let holdout = (hold_design.rows() > 0)
            .then(|| to_tensors(&hold_design, &input_norm, &target_norm, &device));

        let chains = if options.rollout_steps > 1 {
            let mut is_train = vec![false; design.rows()];
            for &r in &train_rows {
                is_train[r] = true;
            }
            let chains = Chains::new(
                &design,
                &continues(dataset),
                &is_train,
                options.rollout_steps,
                layout.history_steps,
                &input_norm,
                &target_norm,
                &device,
            );
            if chains.starts.is_empty() {
                return Err(ModelError::Data(format!(
                    "no {} consecutive training steps of one flight to roll the model out on",
                    options.rollout_steps
                )));
            }
            Some(chains)
        } else {
            None
        };
        Ok(Self {
            device,
            input_norm,
            target_norm,
            train,
            holdout,
            chains,
            train_transitions: train_rows.len(),
            holdout_transitions: hold_rows.len(),
        })
    }

    /// The loss of one step on a fresh bootstrap batch, each member its own draw of `batch`
    /// rows (or of rollouts' starts): the NLL, rolled out where there are rollouts, plus the
    /// posteriors' KL at `kl_weight` per training row.
    fn batch_loss(
        &self,
        net: &EnsembleNet,
        posteriors: Option<&TaskPosteriors>,
        members: usize,
        batch: usize,
        kl_weight: f64,
        rng: &mut ChaCha8Rng,
    ) -> Tensor<1> {
        let (m, b) = (members, batch);
        let n_train = self.train.rows;
        let mut loss = match &self.chains {
            None => {
                let idx: Vec<usize> = (0..m * b).map(|_| rng.random_range(0..n_train)).collect();
                let (x, y) = batch_input(
                    &self.train,
                    index_tensor(&idx, &self.device),
                    m,
                    b,
                    posteriors.map(|q| (q, true)),
                    rng,
                    &self.device,
                );
                let (mean, logvar) = net.forward(x);
                gaussian_nll(mean, logvar, y).mean()
            }
            Some(c) => {
                let starts: Vec<usize> = (0..m * b)
                    .map(|_| c.starts[rng.random_range(0..c.starts.len())])
                    .collect();
                c.loss(net, posteriors, &starts, m, b, rng)
            }
        };
        if let Some(q) = posteriors {
            loss = loss + q.kl() * (kl_weight / n_train as f64);
        }
        loss
    }
}

/// What a step descends: the loss, plus PETS' weight decay and, where the log-variance bounds
/// are learned, their penalty.
fn training_objective(
    loss: Tensor<1>,
    net: &EnsembleNet,
    config: &ModelConfig,
    options: &TrainConfig,
) -> Tensor<1> {
    let mut objective = loss;
    if let Some(wd) = net.weight_decay(&options.weight_decays) {
        objective = objective + wd;
    }
    if config.learn_logvar_bounds {
        objective = objective + net.bound_penalty();
    }
    objective
}

/// The epoch with the lowest holdout NLL so far: its network and posteriors are the trained
/// model.
struct BestEpoch {
    holdout_nll: f64,
    epoch: usize,
    net: EnsembleNet,
    posteriors: Option<TaskPosteriors>,
}

/// The epoch with the lowest holdout NLL so far, and the epochs since the NLL last improved
/// by the minimum that counts: training stops when they reach the patience.
#[derive(Default)]
struct EarlyStopping {
    best: Option<BestEpoch>,
    epochs_since_improvement: usize,
}

impl EarlyStopping {
    /// The lowest holdout NLL so far, infinite before the first epoch.
    fn best_holdout_nll(&self) -> f64 {
        self.best
            .as_ref()
            .map(|b| b.holdout_nll)
            .unwrap_or(f64::INFINITY)
    }

    /// Records `epoch`'s holdout NLL, keeping its network and posteriors where it is the
    /// lowest yet, and returns whether it improved on the best by `min_improvement_nats`.
    fn record(
        &mut self,
        holdout_nll: f64,
        epoch: usize,
        net: &EnsembleNet,
        posteriors: Option<&TaskPosteriors>,
        min_improvement_nats: f64,
    ) -> bool {
        let best_so_far = self.best_holdout_nll();
        let improved = holdout_nll < best_so_far - min_improvement_nats;
        if holdout_nll < best_so_far {
            self.best = Some(BestEpoch {
                holdout_nll,
                epoch,
                net: net.clone(),
                posteriors: posteriors.cloned(),
            });
        }
        if improved {
            self.epochs_since_improvement = 0;
        } else {
            self.epochs_since_improvement += 1;
        }
        improved
    }
}

/// The model of the `best` epoch, with its tasks' summaries and how training went.
fn trained_model(
    dataset: &Dataset,
    config: &ModelConfig,
    options: &TrainConfig,
    data: TrainingData,
    epochs_run: usize,
    best: BestEpoch,
) -> DynamicsModel {
    let task_posteriors = best.posteriors.map(|q| q.valid().posteriors());
    let tasks = dataset
        .tasks
        .iter()
        .enumerate()
        .map(|(k, t)| TaskSummary {
            name: t.label.name.clone(),
            cable_length_m: t.label.cable_length_m,
            transitions: t.steps.len(),
            posterior: task_posteriors.as_ref().map(|p| p[k].clone()),
        })
        .collect();
    DynamicsModel::from_parts(
        config.clone(),
        data.input_norm,
        data.target_norm,
        tasks,
        TrainingSummary {
            train_transitions: data.train_transitions,
            holdout_transitions: data.holdout_transitions,
            epochs_run,
            best_epoch: best.epoch,
            best_holdout_nll: best.holdout_nll,
            seed: options.seed,
            options: Some(options.clone()),
        },
        dataset.control_period_s,
        best.net.valid(),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn devices_parse_and_a_build_without_cuda_says_so() {
        assert_eq!("cpu".parse::<TrainDevice>(), Ok(TrainDevice::Cpu));
        assert_eq!("gpu".parse::<TrainDevice>(), Ok(TrainDevice::Gpu(0)));
        assert_eq!("gpu:1".parse::<TrainDevice>(), Ok(TrainDevice::Gpu(1)));
        assert_eq!(TrainDevice::Gpu(1).to_string(), "gpu:1");
        let err = "cuda".parse::<TrainDevice>().unwrap_err();
        assert!(err.contains("\"cuda\""), "{err}");
        assert!("gpu:x".parse::<TrainDevice>().is_err());
        assert!(TrainDevice::Cpu.device().is_ok());
        #[cfg(not(feature = "gpu"))]
        {
            let err = TrainDevice::Gpu(0).device().unwrap_err().to_string();
            assert!(err.contains("feature `gpu`"), "{err}");
        }
    }
}
