//! The adapter's inference rounds on a small latent model: it moves off the prior with data,
//! resets on a flush, drops transitions from before the flush, and keeps the last good
//! posterior when a round is discarded.

use std::sync::{Arc, OnceLock};

use skyhook_adapter::{Adapter, AdapterOptions, AfterFlush, Round, StartFrom};
use skyhook_model::inference::Budget;
use skyhook_model::{train, Dataset, DynamicsModel, ModelConfig, TrainConfig, Variant};
use skyhook_msgs::{Header, HistoryStep, Phase, PhaseEvent, Transition, Velocity3};
use skyhook_physics::scenario::Scenario;
use skyhook_planner::random_pilot::PilotBounds;

fn model() -> Arc<DynamicsModel> {
    static MODEL: OnceLock<Arc<DynamicsModel>> = OnceLock::new();
    MODEL
        .get_or_init(|| {
            let scenario = Scenario::simple();
            let recordings = [(0.18, 1), (0.30, 2)]
                .iter()
                .map(|&(cable, seed)| {
                    let r = skyhook_planner::simulated::random_pilot_recording(
                        &scenario,
                        cable,
                        2.0,
                        seed,
                        PilotBounds::simple_lab(),
                    );
                    (format!("cable-{cable}.npz").into(), r)
                })
                .collect();
            let data = Dataset::from_recordings(recordings).unwrap();
            let config = ModelConfig {
                members: 2,
                hidden_width: 32,
                hidden_layers: 2,
                ..ModelConfig::paper(Variant::Latent)
            };
            let options = TrainConfig {
                batch_size: 64,
                max_epochs: 30,
                steps_per_epoch: Some(20),
                ..TrainConfig::default()
            };
            Arc::new(train(&data, &config, &options, |_| {}).unwrap())
        })
        .clone()
}

/// Transitions of a 30 cm random-pilot flight, as the planner would publish them.
fn flight(n: usize) -> Vec<Transition> {
    let r = skyhook_planner::simulated::random_pilot_recording(
        &Scenario::simple(),
        0.30,
        1.0,
        9,
        PilotBounds::simple_lab(),
    );
    let state = |s: [f64; 3]| skyhook_msgs::PayloadState::from_array(s);
    (0..n)
        .map(|i| {
            let s = &r.steps[i];
            Transition {
                header: Header::default(),
                tick: s.tick,
                state: state(s.state),
                action: Velocity3::from_array(s.action),
                next_state: state(s.next_state),
                history: skyhook_model::features::history_of(&r.steps, i, 2)
                    .into_iter()
                    .map(|(s, a)| HistoryStep {
                        state: state(s),
                        action: Velocity3::from_array(a),
                    })
                    .collect(),
            }
        })
        .collect()
}

#[test]
fn rounds_move_off_the_prior_and_a_flush_resets() {
    let mut adapter = Adapter::new(Some(model()), AdapterOptions::default()).unwrap();
    let data = flight(60);
    adapter.push(data[0].clone());
    assert_eq!(
        adapter.round(Budget::Steps(10), 1).unwrap(),
        Round::Idle,
        "one transition is not enough"
    );
    for t in &data[1..] {
        adapter.push(t.clone());
    }
    let round = adapter.round(Budget::Steps(300), 2).unwrap();
    assert!(
        matches!(round, Round::Accepted { steps: 300, .. }),
        "{round:?}"
    );
    let p = adapter.posterior().clone();
    assert!(p.std[0] < 0.9 && p.mean[0] != 0.0, "off the prior: {p:?}");
    let message = adapter.message();
    assert_eq!(message.transitions_used, 60);
    assert_eq!(message.steps, 300);
    assert_eq!(message.tick, data[59].tick);

    let flush_tick = data[59].tick + 1;
    adapter.flush(&PhaseEvent {
        header: Header::default(),
        tick: flush_tick,
        phase: Phase::PayloadDetached,
        confidence: 1.0,
        evidence: String::new(),
    });
    let message = adapter.message();
    assert_eq!(
        (message.mean.clone(), message.variance.clone()),
        (vec![0.0], vec![1.0])
    );
    assert_eq!((message.transitions_used, message.steps), (0, 0));
    assert_eq!(
        message.tick, data[59].tick,
        "the newest tick seen survives the flush"
    );
    // A late transition from before the flush is not taken in.
    adapter.push(data[10].clone());
    assert_eq!(adapter.transitions(), 0);
}

#[test]
fn a_discarded_round_keeps_the_last_good_posterior() {
    // No round can pass a negative divergence allowance: every one is discarded.
    let options = AdapterOptions {
        divergence_nats: -1e9,
        ..AdapterOptions::default()
    };
    let mut adapter = Adapter::new(Some(model()), options).unwrap();
    for t in flight(30) {
        adapter.push(t);
    }
    let round = adapter.round(Budget::Steps(50), 3).unwrap();
    assert!(
        matches!(round, Round::Discarded { ref reason } if reason.contains("ELBO fell")),
        "{round:?}"
    );
    assert_eq!(adapter.posterior(), &skyhook_model::Posterior::prior(1));
    assert_eq!(adapter.discarded_rounds, 1);
    assert_eq!(adapter.message().steps, 0);
}

#[test]
fn a_model_without_a_dynamics_variable_is_refused() {
    let scenario = Scenario::simple();
    let r = skyhook_planner::simulated::random_pilot_recording(
        &scenario,
        0.18,
        0.5,
        1,
        PilotBounds::simple_lab(),
    );
    let data = Dataset::from_recordings(vec![("a.npz".into(), r)]).unwrap();
    let config = ModelConfig {
        members: 1,
        hidden_width: 8,
        hidden_layers: 1,
        ..ModelConfig::paper(Variant::Mbrl)
    };
    let options = TrainConfig {
        max_epochs: 1,
        steps_per_epoch: Some(1),
        ..TrainConfig::default()
    };
    let mbrl = Arc::new(train(&data, &config, &options, |_| {}).unwrap());
    let err = Adapter::new(Some(mbrl), AdapterOptions::default())
        .err()
        .unwrap()
        .to_string();
    assert!(
        err.contains("latent or known") && err.contains("mbrl"),
        "{err}"
    );
    // Without a model it publishes the prior of the configured dimension.
    let adapter = Adapter::new(
        None,
        AdapterOptions {
            latent_dim: 3,
            ..AdapterOptions::default()
        },
    )
    .unwrap();
    assert_eq!(adapter.message().mean, vec![0.0; 3]);
}

#[test]
fn after_a_flush_the_settling_transitions_are_left_out_and_keep_starts_from_the_last_posterior() {
    let data = flight(60);
    let event = |tick| PhaseEvent {
        header: Header::default(),
        tick,
        phase: Phase::PayloadAttached,
        confidence: 1.0,
        evidence: String::new(),
    };
    let options = AdapterOptions {
        after_flush: AfterFlush::KeepPosterior,
        settle_transitions: 4,
        ..AdapterOptions::default()
    };
    let mut adapter = Adapter::new(Some(model()), options).unwrap();
    for t in &data[..30] {
        adapter.push(t.clone());
    }
    adapter.round(Budget::Steps(300), 2).unwrap();
    let learnt = adapter.posterior().clone();
    assert!(learnt.mean[0] != 0.0, "{learnt:?}");
    adapter.flush(&event(data[30].tick));
    assert_eq!(adapter.posterior(), &learnt, "kept across the flush");
    // The event's tick and the three after it settle; the fifth is the new phase's first.
    for t in &data[30..34] {
        adapter.push(t.clone());
    }
    assert_eq!(adapter.transitions(), 0, "the settling is left out");
    adapter.push(data[34].clone());
    assert_eq!(adapter.transitions(), 1);

    // A wall-clock detector's event (tick 0) settles from the next transition on.
    let mut adapter = Adapter::new(
        Some(model()),
        AdapterOptions {
            settle_transitions: 2,
            ..AdapterOptions::default()
        },
    )
    .unwrap();
    for t in &data[..10] {
        adapter.push(t.clone());
    }
    adapter.flush(&event(0));
    assert_eq!(adapter.posterior().mean, vec![0.0], "back to the prior");
    for t in &data[10..13] {
        adapter.push(t.clone());
    }
    assert_eq!(adapter.transitions(), 1, "two settled, the third taken");
}

#[test]
fn a_best_task_start_begins_at_the_training_task_the_flight_resembles() {
    // A model whose training tasks are the posterior a 30 cm flight's data lead to (300
    // steps from the prior) and one far on the other side of the prior (μ ∓3): of the three
    // starts, that posterior explains the flight best (its expected log-likelihood), so one
    // gradient step (Adam moves μ by at most its learning rate, 0.01) leaves μ within 0.01
    // of it; the paper's start leaves μ within 0.01 of the prior's 0.
    let data = flight(40);
    let mut learner = Adapter::new(Some(model()), AdapterOptions::default()).unwrap();
    for t in &data {
        learner.push(t.clone());
    }
    learner.round(Budget::Steps(300), 2).unwrap();
    let learnt = learner.posterior().clone();
    assert!(learnt.mean[0].abs() > 0.1, "off the prior: {learnt:?}");
    let mut tasks_model = (*model()).clone();
    tasks_model.tasks[0].posterior = Some(skyhook_model::Posterior {
        mean: vec![-3.0 * learnt.mean[0].signum()],
        std: vec![0.5],
    });
    tasks_model.tasks[1].posterior = Some(learnt.clone());
    let tasks_model = Arc::new(tasks_model);
    let first_round = |start| {
        let mut adapter = Adapter::new(
            Some(tasks_model.clone()),
            AdapterOptions {
                start,
                ..AdapterOptions::default()
            },
        )
        .unwrap();
        for t in &data {
            adapter.push(t.clone());
        }
        adapter.round(Budget::Steps(1), 4).unwrap();
        adapter.posterior().clone()
    };
    let best = first_round(StartFrom::BestTask);
    assert!(
        (best.mean[0] - learnt.mean[0]).abs() <= 0.0101,
        "{best:?} vs {learnt:?}"
    );
    // Its σ starts at least at the floor (one step moves log σ by at most 0.01).
    let floor = learnt.std[0].max(skyhook_adapter::TASK_START_MIN_STD);
    assert!(best.std[0] >= floor * (-0.0101f64).exp(), "{best:?}");
    let prior = first_round(StartFrom::Prior);
    assert!(prior.mean[0].abs() <= 0.0101, "{prior:?}");
}
