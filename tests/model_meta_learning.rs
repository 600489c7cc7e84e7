//! The acceptance checks on simulated flights with 18 cm and 30 cm cables, with small
//! models so they run in seconds: task posteriors separate, a known or latent dynamics
//! variable predicts better than plain MBRL, test-time inference on a new flight lands near
//! the right task, and θ is untouched by it.

mod model_flights;

use std::sync::OnceLock;

use skyhook_model::eval::LatentChoice;
use skyhook_model::inference::{Budget, InferenceOptions, TestTransition};
use skyhook_model::{train, Dataset, DynamicsModel, ModelConfig, Posterior, TrainConfig, Variant};

fn small(variant: Variant) -> ModelConfig {
    let paper = ModelConfig::paper(variant);
    ModelConfig {
        members: 3,
        hidden_width: 64,
        hidden_layers: 3,
        history_steps: match variant {
            Variant::Known | Variant::Latent => SMALL_DATA_HISTORY,
            _ => paper.history_steps,
        },
        ..paper
    }
}

/// Past steps the known and latent models see on these 3 minutes per cable. The default (8)
/// separates the tasks at full size (docs/RESULTS.md), but on this little data the network
/// reads the cable from the long history itself and z separates less (task means +0.54 and
/// −0.74, σ 0.55, measured); two steps keep what is tested here, the meta-learning, visible.
const SMALL_DATA_HISTORY: usize = 2;

fn options() -> TrainConfig {
    TrainConfig {
        batch_size: 64,
        max_epochs: 100,
        steps_per_epoch: Some(40),
        ..TrainConfig::default()
    }
}

/// Three minutes of random-pilot flight per cable (≈ 715 transitions each).
fn data() -> &'static Dataset {
    static DATA: OnceLock<Dataset> = OnceLock::new();
    DATA.get_or_init(|| {
        model_flights::dataset(vec![
            model_flights::sim_recording(0.18, 3.0, 1),
            model_flights::sim_recording(0.30, 3.0, 2),
        ])
    })
}

fn trained(variant: Variant) -> DynamicsModel {
    train(data(), &small(variant), &options(), |_| {}).expect("training succeeds")
}

fn five_step_errors(model: &DynamicsModel) -> Vec<f64> {
    model
        .prediction_error(data(), 5, &LatentChoice::TaskPosterior)
        .unwrap()
        .iter()
        .map(|e| e.rmse_by_horizon[4])
        .collect()
}

/// Twenty transitions of a new 30 cm flight (another seed, so another drift and noise).
fn new_30cm_flight(model: &DynamicsModel) -> Vec<TestTransition> {
    let flight = model_flights::sim_recording(0.30, 0.5, 7);
    let history = model.config.history_steps;
    (10..30)
        .map(|i| TestTransition::from_steps(&flight.steps, i, history))
        .collect()
}

/// 300 test-time steps from the prior on [`new_30cm_flight`].
fn infer_on_a_new_30cm_flight(
    model: &DynamicsModel,
) -> (
    skyhook_model::inference::TestTimeData,
    skyhook_model::inference::InferenceOutcome,
) {
    let d_test = model.test_time_data(&new_30cm_flight(model)).unwrap();
    let outcome = model
        .infer_posterior(
            &d_test,
            &Posterior::prior(1),
            Budget::Steps(300),
            &InferenceOptions::default(),
        )
        .unwrap();
    (d_test, outcome)
}

#[test]
fn a_latent_model_separates_the_tasks_and_infers_a_new_flight() {
    let model = trained(Variant::Latent);
    let q: Vec<&Posterior> = model
        .tasks
        .iter()
        .map(|t| t.posterior.as_ref().unwrap())
        .collect();
    let (q18, q30) = (q[0], q[1]);
    assert_eq!(model.tasks[0].name, "cable-0.18m");
    let gap = (q18.mean[0] - q30.mean[0]).abs();
    assert!(
        gap > 2.0 * (q18.std[0] + q30.std[0]),
        "posteriors overlap: 18 cm {q18:?}, 30 cm {q30:?}"
    );

    let before = model.parameters();
    let (d_test, outcome) = infer_on_a_new_30cm_flight(&model);
    assert_eq!(
        before,
        model.parameters(),
        "θ changed during test-time inference"
    );
    assert_eq!(outcome.steps, 300);
    let mu = outcome.posterior.mean[0];
    assert!(
        (mu - q30.mean[0]).abs() < (mu - q18.mean[0]).abs(),
        "test-time μ {mu} is nearer the 18 cm task ({}) than the 30 cm one ({})",
        q18.mean[0],
        q30.mean[0]
    );
    // Twenty transitions identify the task: the 18 cm task's mean lies outside the posterior's
    // two-standard-deviation interval (the prior's, σ = 1, covers both tasks).
    let sigma = outcome.posterior.std[0];
    assert!(
        (mu - q18.mean[0]).abs() > 2.0 * sigma,
        "the posterior N({mu:.2}, {sigma:.2}²) does not exclude the 18 cm task ({:.2})",
        q18.mean[0]
    );

    // Anytime: until a deadline, at least one step, starting from the last posterior.
    let deadline = std::time::Instant::now() + std::time::Duration::from_millis(20);
    let more = model
        .infer_posterior(
            &d_test,
            &outcome.posterior,
            Budget::Until(deadline),
            &InferenceOptions::default(),
        )
        .unwrap();
    assert!(more.steps >= 1 && more.discarded_steps == 0, "{more:?}");
    assert!(std::time::Instant::now() >= deadline);
    assert_eq!(before, model.parameters());
}

/// A floor on the task posteriors' σ holds through meta-training: every σ ends at or above
/// it, where the run without one (the same data and seed) ends with a σ below it. Ignoring the
/// floor would give exactly the unfloored run's σ, half the floor, and fail.
#[test]
fn a_floor_on_the_posteriors_std_holds_through_meta_training() {
    let smallest_std = |m: &DynamicsModel| {
        m.tasks
            .iter()
            .flat_map(|t| t.posterior.as_ref().unwrap().std.clone())
            .fold(f64::INFINITY, f64::min)
    };
    let with_floor = |floor: f64| {
        let options = TrainConfig {
            min_posterior_std: Some(floor),
            ..options()
        };
        train(data(), &small(Variant::Latent), &options, |_| {})
    };
    let free = smallest_std(&trained(Variant::Latent));
    let floor = 2.0 * free;
    let floored = with_floor(floor).unwrap();
    // σ is exp(log σ) of an f32 parameter projected to ln(floor): equal to the floor to f32's
    // rounding.
    let kept = smallest_std(&floored);
    println!("smallest σ {free:.4} without a floor, {kept:.4} with {floor:.4}");
    assert!(
        kept >= floor * (1.0 - 1e-6),
        "σ {kept} below the floor {floor}"
    );
    assert_eq!(
        floored.training.options.as_ref().unwrap().min_posterior_std,
        Some(floor),
        "the checkpoint records the floor"
    );
    for bad in [0.0, -0.1, f64::NAN] {
        let err = with_floor(bad).unwrap_err().to_string();
        assert!(err.contains("smallest standard deviation"), "{bad}: {err}");
    }
}

#[test]
fn known_and_latent_dynamics_variables_predict_better_than_plain_mbrl() {
    let mbrl = five_step_errors(&trained(Variant::Mbrl));
    for variant in [Variant::Known, Variant::Latent] {
        let errors = five_step_errors(&trained(variant));
        for (task, (e, base)) in ["18 cm", "30 cm"].iter().zip(errors.iter().zip(&mbrl)) {
            assert!(
                e < base,
                "{variant} on {task}: 5-step error {e:.3} σ, plain MBRL {base:.3} σ"
            );
        }
    }
}

#[test]
fn a_checkpoint_round_trips_and_refuses_the_wrong_variant_or_version() {
    let model = trained(Variant::Known);
    let dir = std::env::temp_dir().join(format!("skyhook-checkpoint-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("known.skm");
    model.save(&path).unwrap();

    let loaded = DynamicsModel::load_expecting(&path, Variant::Known).unwrap();
    assert_eq!(loaded.parameters(), model.parameters());
    assert_eq!(loaded.input_norm, model.input_norm);
    assert_eq!(loaded.tasks, model.tasks);
    let (a, b) = (
        model
            .prediction_error(data(), 3, &LatentChoice::TaskPosterior)
            .unwrap(),
        loaded
            .prediction_error(data(), 3, &LatentChoice::TaskPosterior)
            .unwrap(),
    );
    assert_eq!(a[0].rmse_by_horizon, b[0].rmse_by_horizon);

    let err = DynamicsModel::load_expecting(&path, Variant::Latent)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("`known` model") && err.contains("`latent`"),
        "{err}"
    );

    let bytes = std::fs::read(&path).unwrap();
    let text = String::from_utf8_lossy(&bytes).into_owned();
    let at = text
        .find("\"schema_version\": 1")
        .expect("manifest has a version");
    let mut other = bytes.clone();
    other[at + "\"schema_version\": ".len()] = b'9';
    let future = dir.join("future.skm");
    std::fs::write(&future, &other).unwrap();
    let err = DynamicsModel::load(&future).unwrap_err().to_string();
    assert!(err.contains("schema version 9"), "{err}");

    let cut = dir.join("cut.skm");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
    let err = DynamicsModel::load(&cut).unwrap_err().to_string();
    assert!(err.contains("cut.skm"), "{err}");

    let err = DynamicsModel::load(&dir.join("missing.skm"))
        .unwrap_err()
        .to_string();
    assert!(err.contains("missing.skm"), "{err}");
    std::fs::write(dir.join("junk.skm"), b"hello").unwrap();
    let err = DynamicsModel::load(&dir.join("junk.skm"))
        .unwrap_err()
        .to_string();
    assert!(err.contains("not a Skyhook model"), "{err}");
}

#[test]
fn a_known_model_refuses_tasks_without_a_cable_length() {
    let mut recording = model_flights::sim_recording(0.18, 0.2, 3);
    recording.task.cable_length_m = None;
    recording.task.name = "unlabelled".into();
    let err = train(
        &model_flights::dataset(vec![recording]),
        &small(Variant::Known),
        &options(),
        |_| {},
    )
    .unwrap_err()
    .to_string();
    assert!(
        err.contains("unlabelled") && err.contains("cable length"),
        "{err}"
    );
}

#[test]
fn a_known_model_infers_the_cable_of_a_new_flight_like_a_latent_one() {
    // The paper: z known at training time, unknown at test time, inferred the same way.
    let model = trained(Variant::Known);
    assert_eq!(model.dynamics_variable_dim(), 1);
    let (z18, z30) = (
        model.known_z_for_cable(0.18).unwrap(),
        model.known_z_for_cable(0.30).unwrap(),
    );
    assert!((model.cable_for_known_z(z30).unwrap() - 0.30).abs() < 1e-12);
    let (d_test, outcome) = infer_on_a_new_30cm_flight(&model);
    let z = outcome.posterior.mean[0];
    assert!(
        (z - z30).abs() < (z - z18).abs(),
        "inferred z {z:.2} (a {:.3} m cable) is nearer 18 cm (z {z18:.2}) than 30 cm (z {z30:.2})",
        model.cable_for_known_z(z).unwrap()
    );
    // The ELBO estimate prefers the inferred posterior to the prior on this data.
    let elbo_prior = model
        .test_time_elbo(&d_test, &Posterior::prior(1), 4, 1)
        .unwrap();
    let elbo_inferred = model
        .test_time_elbo(&d_test, &outcome.posterior, 4, 1)
        .unwrap();
    assert!(
        elbo_inferred > elbo_prior,
        "{elbo_inferred} vs {elbo_prior}"
    );
    // A model without a dynamics variable has nothing to infer.
    let mbrl = trained(Variant::Mbrl);
    let err = mbrl
        .infer_posterior(
            &mbrl.test_time_data(&new_30cm_flight(&mbrl)).unwrap(),
            &Posterior::prior(1),
            Budget::Steps(1),
            &InferenceOptions::default(),
        )
        .unwrap_err();
    assert!(err.to_string().contains("mbrl"), "{err}");
}
