//! `skyhook train` and `skyhook model eval`.

use std::path::Path;

use anyhow::Context;
use indicatif::{ProgressBar, ProgressStyle};
use skyhook_model::eval::LatentChoice;
use skyhook_model::inference::{Budget, InferenceOptions, TestTransition};
use skyhook_model::{Dataset, DynamicsModel, ModelConfig, Posterior, TrainConfig};

/// Trains a model and writes its checkpoint, with a progress bar of epoch, train and holdout
/// loss.
pub fn train(
    data: &Path,
    out: &Path,
    config: &ModelConfig,
    options: &TrainConfig,
) -> anyhow::Result<()> {
    let dataset = Dataset::load_dir(data)
        .with_context(|| format!("loading the dataset {}", data.display()))?;
    println!(
        "{} transitions in {} tasks ({}), {} model: {} members of {}x{}, history {}",
        dataset.transitions(),
        dataset.tasks.len(),
        dataset
            .tasks
            .iter()
            .map(|t| format!("{} {}", t.label.name, t.steps.len()))
            .collect::<Vec<_>>()
            .join(", "),
        config.variant,
        config.members,
        config.hidden_layers,
        config.hidden_width,
        config.history_steps
    );
    let bar = ProgressBar::new(options.max_epochs as u64);
    bar.set_style(
        ProgressStyle::with_template("{elapsed_precise} [{bar:30}] epoch {pos}/{len} {msg}")
            .expect("valid template")
            .progress_chars("=> "),
    );
    let model = skyhook_model::train(&dataset, config, options, |r| {
        bar.set_position(r.epoch as u64);
        bar.set_message(format!(
            "train {:.4}  holdout {:.4}  best {:.4}  {:.0} transitions/s",
            r.train_loss, r.holdout_nll, r.best_holdout_nll, r.transitions_per_s
        ));
    })?;
    bar.finish();
    model
        .save(out)
        .with_context(|| format!("writing {}", out.display()))?;
    let t = &model.training;
    println!(
        "stopped after {} epochs; best holdout NLL {:.4} at epoch {}; wrote {}",
        t.epochs_run,
        t.best_holdout_nll,
        t.best_epoch,
        out.display()
    );
    for task in &model.tasks {
        if let Some(q) = &task.posterior {
            println!(
                "  q({}) = N({}, σ {})",
                task.name,
                fmt_vec(&q.mean),
                fmt_vec(&q.std)
            );
        }
    }
    Ok(())
}

fn fmt_vec(v: &[f64]) -> String {
    let parts: Vec<String> = v.iter().map(|x| format!("{x:+.3}")).collect();
    format!("[{}]", parts.join(", "))
}

/// Prints one-step and `horizon`-step prediction error per task and, for a latent model, each
/// task's posterior: the one learned in training, or for a task the model has not seen, one
/// inferred from the task's first `adapt_transitions` transitions.
pub fn eval(
    model_path: &Path,
    data: &Path,
    horizon: usize,
    adapt_transitions: usize,
    test_time: bool,
) -> anyhow::Result<()> {
    anyhow::ensure!(horizon >= 1, "--horizon must be at least 1");
    let model = DynamicsModel::load(model_path)?;
    let dataset = Dataset::load_dir(data)
        .with_context(|| format!("loading the dataset {}", data.display()))?;
    println!(
        "{} model ({} members of {}x{}, history {}), trained on {}",
        model.variant(),
        model.config.members,
        model.config.hidden_layers,
        model.config.hidden_width,
        model.config.history_steps,
        model
            .tasks
            .iter()
            .map(|t| t.name.as_str())
            .collect::<Vec<_>>()
            .join(", ")
    );
    println!("errors are RMS, in training-state standard deviations, averaged over (u, v, area)");
    for task in &dataset.tasks {
        let single = Dataset {
            control_period_s: dataset.control_period_s,
            tasks: vec![task.clone()],
        };
        let known = model
            .tasks
            .iter()
            .find(|t| t.name == task.label.name)
            .and_then(|t| t.posterior.clone());
        // Held-out flights of a training task are still new flights: with `test_time` their
        // posterior is inferred from their own first transitions, as the adapter would.
        let known = known.filter(|_| !test_time);
        let (choice, note) = match (model.latent_dim(), known) {
            (0, _) => (LatentChoice::TaskPosterior, String::new()),
            (_, Some(q)) => (
                LatentChoice::TaskPosterior,
                format!(
                    "  training posterior N({}, σ {})",
                    fmt_vec(&q.mean),
                    fmt_vec(&q.std)
                ),
            ),
            (dz, None) => {
                let n = adapt_transitions.min(task.steps.len());
                let test: Vec<TestTransition> = (0..n)
                    .map(|i| TestTransition::from_steps(&task.steps, i, model.config.history_steps))
                    .collect();
                let outcome = model.infer_posterior(
                    &model.test_time_data(&test)?,
                    &Posterior::prior(dz),
                    Budget::Steps(500),
                    &InferenceOptions::default(),
                )?;
                let q = outcome.posterior;
                let note = format!(
                    "  test-time posterior from its first {n} transitions N({}, σ {})",
                    fmt_vec(&q.mean),
                    fmt_vec(&q.std)
                );
                (LatentChoice::Fixed(q), note)
            }
        };
        let e = &model.prediction_error(&single, horizon, &choice)?[0];
        println!(
            "{:>14}: {:>6} starts  1-step {:.4}  {horizon}-step {:.4}{note}",
            e.task,
            e.rows,
            e.rmse_by_horizon[0],
            e.rmse_by_horizon[horizon - 1]
        );
        let channels = |v: &[f64; 3], digits: usize| {
            format!(
                "u {:.digits$}  v {:.digits$}  area {:.digits$}",
                v[0], v[1], v[2]
            )
        };
        println!(
            "{:>14}  per channel: 1-step {}; {horizon}-step {}",
            "",
            channels(&e.rmse_first_by_channel, 3),
            channels(&e.rmse_last_by_channel, 3)
        );
        println!(
            "{:>14}  calibration, 1-step: error / predictive σ RMS {}; within 2σ {}",
            "",
            channels(&e.z_rms_by_channel, 2),
            channels(&e.within_2_std_by_channel, 3)
        );
    }
    Ok(())
}
