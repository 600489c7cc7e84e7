//! Training is a pure function of its data, configuration and seed when burn's CPU backend runs
//! on one thread (its parallel reductions otherwise sum in an order that depends on the
//! scheduler): the experiments rely on this for "the same seeds give the same table".
//! (Checkpoint bytes differ between identical trainings: burn gives every parameter a random
//! id. What the model computes is compared instead.)

mod model_flights;

use skyhook_model::eval::LatentChoice;
use skyhook_model::{train, Dataset, ModelConfig, TrainConfig, Variant};

/// Per-epoch losses, the task posteriors and the model's 3-step prediction errors.
fn train_on_one_thread(data: &Dataset, seed: u64) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
    let config = ModelConfig {
        members: 2,
        hidden_width: 32,
        hidden_layers: 2,
        ..ModelConfig::paper(Variant::Latent)
    };
    let options = TrainConfig {
        batch_size: 32,
        max_epochs: 4,
        steps_per_epoch: Some(10),
        seed,
        ..TrainConfig::default()
    };
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .unwrap();
    let mut losses = Vec::new();
    let model =
        pool.install(|| train(data, &config, &options, |r| losses.push(r.train_loss)).unwrap());
    let posteriors = model
        .tasks
        .iter()
        .flat_map(|t| {
            let q = t.posterior.as_ref().unwrap();
            q.mean.iter().chain(&q.std).copied().collect::<Vec<_>>()
        })
        .collect();
    let errors = model
        .prediction_error(data, 3, &LatentChoice::TaskPosterior)
        .unwrap()
        .iter()
        .flat_map(|e| e.rmse_by_horizon.clone())
        .collect();
    (losses, posteriors, errors)
}

#[test]
fn one_thread_training_is_reproducible_and_the_seed_matters() {
    let data = model_flights::dataset(vec![
        model_flights::sim_recording(0.18, 0.5, 1),
        model_flights::sim_recording(0.30, 0.5, 2),
    ]);
    // Two trainings at once, as the experiments run them.
    let (a, b) = std::thread::scope(|s| {
        let a = s.spawn(|| train_on_one_thread(&data, 5));
        let b = s.spawn(|| train_on_one_thread(&data, 5));
        (a.join().unwrap(), b.join().unwrap())
    });
    assert_eq!(a, b, "same seed, different models");
    assert_ne!(train_on_one_thread(&data, 6), a, "the seed is not used");
}
