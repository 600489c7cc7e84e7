//! The experiments' training data and models.
//!
//! Training flights are flown in process ([`skyhook_planner::simulated`]): the same physics and
//! the same data-collection pilot as `skyhook collect`, with the camera's exact projection
//! standing in for vision (the evaluation flights go through vision). Each model trains on one
//! thread of its own, two at a time, so a seed gives the same model on any machine.

use std::path::{Path, PathBuf};

use anyhow::Context;
use indicatif::{MultiProgress, ProgressBar, ProgressStyle};
use skyhook_model::{Dataset, DynamicsModel, ModelConfig, Recording, TrainConfig, Variant};
use skyhook_sim::scenario::Scenario;

/// Minutes of random-pilot flight per cable length.
#[derive(Debug, Clone, serde::Serialize)]
pub struct DataPlan {
    pub flights: Vec<(f64, f64)>,
    pub seed: u64,
}

impl DataPlan {
    pub fn transitions(&self, control_period_s: f64) -> usize {
        self.flights
            .iter()
            .map(|&(_, minutes)| (minutes * 60.0 / control_period_s).round() as usize)
            .sum()
    }
}

/// Flies the plan's training flights, writes them to `dir` (one `.npz` per cable) and returns
/// the dataset.
pub fn collect(plan: &DataPlan, dir: &Path) -> anyhow::Result<Dataset> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let scenario = Scenario::default_scenario();
    let recordings: Vec<(PathBuf, Recording)> = plan
        .flights
        .iter()
        .enumerate()
        .map(|(i, &(cable, minutes))| {
            let seed = plan.seed * 100 + i as u64 + 1;
            let recording =
                skyhook_planner::simulated::random_pilot_recording(&scenario, cable, minutes, seed);
            let path = dir.join(format!("{}-seed{seed}.npz", recording.task.name));
            recording
                .save(&path)
                .with_context(|| format!("writing {}", path.display()))?;
            Ok((path, recording))
        })
        .collect::<anyhow::Result<_>>()?;
    Ok(Dataset::from_recordings(recordings)?)
}

/// One model to train.
#[derive(Debug, Clone)]
pub struct ModelJob {
    pub config: ModelConfig,
    pub options: TrainConfig,
    pub out: PathBuf,
}

/// Trains every job, `parallel` at a time, each on a one-thread pool; returns the checkpoints'
/// paths in the jobs' order.
pub fn train_all(
    dataset: &Dataset,
    jobs: &[ModelJob],
    parallel: usize,
) -> anyhow::Result<Vec<PathBuf>> {
    let bars = MultiProgress::new();
    let style = ProgressStyle::with_template("{prefix:>8} [{bar:25}] epoch {pos}/{len} {msg}")
        .expect("valid template")
        .progress_chars("=> ");
    let next = std::sync::atomic::AtomicUsize::new(0);
    let results: Vec<anyhow::Result<()>> = std::thread::scope(|s| {
        let workers: Vec<_> = (0..parallel.max(1))
            .map(|_| {
                s.spawn(|| -> Vec<anyhow::Result<()>> {
                    let mut out = Vec::new();
                    let pool = match rayon::ThreadPoolBuilder::new().num_threads(1).build() {
                        Ok(p) => p,
                        Err(e) => return vec![Err(e.into())],
                    };
                    loop {
                        let i = next.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
                        let Some(job) = jobs.get(i) else { break };
                        let bar = bars.add(ProgressBar::new(job.options.max_epochs as u64));
                        bar.set_style(style.clone());
                        bar.set_prefix(job.config.variant.to_string());
                        let trained = pool.install(|| {
                            skyhook_model::train(dataset, &job.config, &job.options, |r| {
                                if bar.is_hidden() && r.epoch % 10 == 0 {
                                    // No terminal (a log, CI): a line every ten epochs.
                                    println!(
                                        "{} epoch {}: holdout {:.3} (best {:.3})",
                                        job.config.variant,
                                        r.epoch,
                                        r.holdout_nll,
                                        r.best_holdout_nll
                                    );
                                }
                                bar.set_position(r.epoch as u64);
                                bar.set_message(format!(
                                    "holdout {:.3} (best {:.3})",
                                    r.holdout_nll, r.best_holdout_nll
                                ));
                            })
                        });
                        bar.finish();
                        out.push(
                            trained
                                .map_err(anyhow::Error::from)
                                .and_then(|m| {
                                    m.save(&job.out)
                                        .with_context(|| format!("writing {}", job.out.display()))
                                })
                                .with_context(|| format!("training {}", job.config.variant)),
                        );
                    }
                    out
                })
            })
            .collect();
        workers
            .into_iter()
            .flat_map(|w| w.join().expect("a training thread panicked"))
            .collect()
    });
    for r in results {
        r?;
    }
    Ok(jobs.iter().map(|j| j.out.clone()).collect())
}

/// Loads a checkpoint written by an earlier run if it was trained as `job` asks, so an
/// interrupted experiment does not retrain what it has.
pub fn reusable(job: &ModelJob) -> bool {
    match DynamicsModel::load(&job.out) {
        Ok(m) => m.config == job.config && m.training.seed == job.options.seed,
        Err(_) => false,
    }
}

/// The model sizes: the paper's, or a small one for quick runs.
pub fn model_config(variant: Variant, small: bool, latent_dim: usize) -> ModelConfig {
    let paper = ModelConfig::paper(variant);
    let config = if small {
        ModelConfig {
            hidden_width: 128,
            hidden_layers: 3,
            ..paper
        }
    } else {
        paper
    };
    ModelConfig {
        latent_dim,
        ..config
    }
}

pub fn train_config(small: bool, seed: u64) -> TrainConfig {
    if small {
        TrainConfig {
            batch_size: 64,
            max_epochs: 300,
            steps_per_epoch: Some(40),
            seed,
            ..TrainConfig::default()
        }
    } else {
        TrainConfig {
            max_epochs: 150,
            seed,
            ..TrainConfig::default()
        }
    }
}
