//! CEM over a learned model whose dynamics are known by construction: a model trained on an
//! integrator (the payload moves by `GAIN · a · dt` per step) must plan toward the goal, stay
//! within the bounds, and plan the same way from the same seed.

use std::sync::{Arc, OnceLock};

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use skyhook_model::{
    train, Dataset, DynamicsModel, ModelConfig, Recording, TaskLabel, TrainConfig, Variant,
};
use skyhook_msgs::PayloadState;
use skyhook_planner::mpc::{CemConfig, CemPlanner};

/// Image fractions per (m/s · s) on u and v; area fraction per (m/s · s) on the third axis.
const GAIN: [f64; 3] = [0.4, 0.4, 0.0004];
const DT_S: f64 = 0.25;

fn integrator_model() -> Arc<DynamicsModel> {
    static MODEL: OnceLock<Arc<DynamicsModel>> = OnceLock::new();
    MODEL
        .get_or_init(|| {
            let mut rng = ChaCha8Rng::seed_from_u64(1);
            let mut recording = Recording::new(TaskLabel::for_cable(0.2), DT_S, "integrator");
            let mut s = [0.5, 0.5, 0.0008];
            for tick in 0..1500u64 {
                let a = [
                    rng.random_range(-0.8..0.8),
                    rng.random_range(-0.8..0.8),
                    rng.random_range(-0.8..0.8),
                ];
                let mut next = s;
                for d in 0..3 {
                    next[d] += GAIN[d] * a[d] * DT_S;
                }
                // Keep the walk in the image: start again at the centre when it leaves.
                if !(0.1..0.9).contains(&next[0])
                    || !(0.1..0.9).contains(&next[1])
                    || !(0.0002..0.002).contains(&next[2])
                {
                    next = [0.5, 0.5, 0.0008];
                    s = next;
                    continue;
                }
                recording.push_transition(tick, s, a, next);
                s = next;
            }
            let data =
                Dataset::from_recordings(vec![("integrator.npz".into(), recording)]).unwrap();
            let config = ModelConfig {
                members: 2,
                hidden_width: 32,
                hidden_layers: 2,
                ..ModelConfig::paper(Variant::Mbrl)
            };
            let options = TrainConfig {
                batch_size: 64,
                max_epochs: 60,
                steps_per_epoch: Some(40),
                ..TrainConfig::default()
            };
            Arc::new(train(&data, &config, &options, |_| {}).unwrap())
        })
        .clone()
}

fn cem() -> CemConfig {
    CemConfig {
        particles: 4,
        ..CemConfig::default()
    }
}

/// One plan of a new planner over `model` (no dynamics variable) with [`cem`]'s settings.
fn fresh_plan(
    model: &Arc<DynamicsModel>,
    start: &PayloadState,
    goals: &[PayloadState],
    seed: u64,
) -> skyhook_planner::mpc::Plan {
    CemPlanner::new(model.clone(), cem())
        .unwrap()
        .plan(
            start,
            &[],
            goals,
            &skyhook_model::Posterior::prior(0),
            &mut ChaCha8Rng::seed_from_u64(seed),
        )
        .unwrap()
}

fn state(u: f64, v: f64, area: f64) -> PayloadState {
    PayloadState::from_array([u, v, area])
}

#[test]
fn cem_plans_toward_the_goal_within_the_bounds() {
    let model = integrator_model();
    let mut planner = CemPlanner::new(model.clone(), cem()).unwrap();
    let start = state(0.5, 0.5, 0.0008);
    // Goals 0.1 to the right and 0.1 up each step (u + 0.1 per step needs 1 m/s: beyond
    // the 0.8 bound, so the best plan saturates there), area unchanged.
    let goals: Vec<PayloadState> = (1..=5)
        .map(|k| state(0.5 + 0.1 * k as f64, 0.5 - 0.1 * k as f64, 0.0008))
        .collect();
    let prior = skyhook_model::Posterior::prior(0);
    let plan = planner
        .plan(
            &start,
            &[],
            &goals,
            &prior,
            &mut ChaCha8Rng::seed_from_u64(2),
        )
        .unwrap();
    let a = plan.action;
    assert!(
        a.x_mps > 0.5 && a.x_mps <= 0.8,
        "toward +u at the bound: {a:?}"
    );
    assert!(
        a.y_mps < -0.5 && a.y_mps >= -0.8,
        "toward −v at the bound: {a:?}"
    );
    assert!(a.z_mps.abs() < 0.4, "no reason to change the area: {a:?}");
    for step in &plan.sequence {
        assert!(step.iter().all(|v| v.abs() <= 0.8 + 1e-12));
    }

    // A goal reachable exactly: 0.05 to the right per step is 0.5 m/s.
    let goals: Vec<PayloadState> = (1..=5)
        .map(|k| state(0.5 + 0.05 * k as f64, 0.5, 0.0008))
        .collect();
    let mut planner = CemPlanner::new(model, cem()).unwrap();
    let plan = planner
        .plan(
            &start,
            &[],
            &goals,
            &prior,
            &mut ChaCha8Rng::seed_from_u64(3),
        )
        .unwrap();
    assert!(
        (plan.action.x_mps - 0.5).abs() < 0.2 && plan.action.y_mps.abs() < 0.2,
        "about 0.5 m/s along x: {:?}",
        plan.action
    );
}

#[test]
fn the_same_seed_gives_the_same_plan_and_the_warm_start_carries_over() {
    let model = integrator_model();
    let start = state(0.4, 0.6, 0.0008);
    let goals: Vec<PayloadState> = (1..=5).map(|_| state(0.5, 0.5, 0.0008)).collect();
    let prior = skyhook_model::Posterior::prior(0);
    let plan_with = |seed| fresh_plan(&model, &start, &goals, seed);
    assert_eq!(plan_with(5), plan_with(5));
    assert_ne!(plan_with(5).sequence, plan_with(6).sequence);

    // The next tick starts from this tick's solution shifted by one step: with a single
    // iteration and almost no spread, the plan is that shifted sequence.
    let mut p = CemPlanner::new(model.clone(), cem()).unwrap();
    let first = p
        .plan(
            &start,
            &[],
            &goals,
            &prior,
            &mut ChaCha8Rng::seed_from_u64(8),
        )
        .unwrap();
    let mut narrow = CemPlanner::new(
        model.clone(),
        CemConfig {
            iterations: 1,
            initial_std_mps: 1e-9,
            ..cem()
        },
    )
    .unwrap();
    let plan_from_seed_9 = |p: &mut CemPlanner| {
        p.plan(
            &start,
            &[],
            &goals,
            &prior,
            &mut ChaCha8Rng::seed_from_u64(9),
        )
        .unwrap()
    };
    let cold = plan_from_seed_9(&mut narrow);
    assert!(
        cold.sequence.iter().flatten().all(|v| v.abs() < 1e-6),
        "no warm start: the zero sequence, {:?}",
        cold.sequence
    );
    narrow.warm_start_from(&first.sequence);
    let warm = plan_from_seed_9(&mut narrow);
    for t in 0..4 {
        for k in 0..3 {
            assert!((warm.sequence[t][k] - first.sequence[t + 1][k]).abs() < 1e-6);
        }
    }
    assert!(
        warm.sequence[4].iter().all(|v| v.abs() < 1e-6),
        "the new last step starts at zero: {:?}",
        warm.sequence[4]
    );
}

#[test]
fn bad_settings_are_refused_with_the_reason() {
    let model = integrator_model();
    let err = |config: CemConfig| match CemPlanner::new(model.clone(), config) {
        Ok(_) => panic!("accepted"),
        Err(e) => e.to_string(),
    };
    assert!(err(CemConfig {
        particles: 3,
        ..cem()
    })
    .contains("multiple of the ensemble's 2 members"));
    assert!(err(CemConfig {
        elites: 60,
        ..cem()
    })
    .contains("elites"));
    assert!(err(CemConfig {
        horizon: 0,
        ..cem()
    })
    .contains("horizon"));
    assert!(err(CemConfig {
        action_bound_mps: f64::NAN,
        ..cem()
    })
    .contains("bound"));
    let mut p = CemPlanner::new(model, cem()).unwrap();
    let e = p
        .plan(
            &state(0.5, 0.5, 0.0008),
            &[],
            &[state(0.5, 0.5, 0.0008)],
            &skyhook_model::Posterior::prior(0),
            &mut ChaCha8Rng::seed_from_u64(1),
        )
        .unwrap_err();
    assert!(e.to_string().contains("1 goals for a horizon of 5"), "{e}");
}

#[test]
fn both_kernels_choose_the_same_plan() {
    let mut portable = (*integrator_model()).clone();
    portable
        .set_kernel(skyhook_model::Kernel::Portable)
        .unwrap();
    let detected = integrator_model();
    assert_eq!(detected.kernel(), skyhook_model::Kernel::detect());
    let goals: Vec<PayloadState> = (1..=5).map(|_| state(0.5, 0.5, 0.0008)).collect();
    let portable = Arc::new(portable);
    for seed in 0..5 {
        let start = state(0.3 + 0.08 * seed as f64, 0.6, 0.0008);
        let (a, b) = (
            fresh_plan(&detected, &start, &goals, seed),
            fresh_plan(&portable, &start, &goals, seed),
        );
        // The kernels differ in summation order only (f32, 1e-6 relative per product): the
        // same candidates must rank the same, so the elite means agree to that order too.
        for (x, y) in a.sequence.iter().flatten().zip(b.sequence.iter().flatten()) {
            assert!(
                (x - y).abs() <= 1e-4,
                "seed {seed}: {:?} vs {:?}",
                a.sequence,
                b.sequence
            );
        }
        assert!(
            (a.predicted_cost - b.predicted_cost).abs() <= 1e-4 * a.predicted_cost.abs(),
            "seed {seed}: cost {} vs {}",
            a.predicted_cost,
            b.predicted_cost
        );
    }
}

/// A plan's `predicted` path is the ensemble's mean prediction of its chosen sequence: each
/// member follows its own mean from the start (kept in the image), averaged over members;
/// recomputed here one step at a time with the model's plain `predict`.
#[test]
fn the_predicted_path_is_the_ensembles_mean_prediction_of_the_chosen_sequence() {
    let model = integrator_model();
    let start = state(0.45, 0.55, 0.0008);
    let goals: Vec<PayloadState> = (1..=5)
        .map(|k| state(0.45 + 0.04 * k as f64, 0.55, 0.0008))
        .collect();
    let plan = fresh_plan(&model, &start, &goals, 4);
    assert_eq!(plan.predicted.len(), plan.sequence.len());
    let members = model.config.members;
    let mut per_member = vec![start.to_array(); members];
    for (k, action) in plan.sequence.iter().enumerate() {
        let mut mean = [0.0; 3];
        for (m, s) in per_member.iter_mut().enumerate() {
            let row = [s[0], s[1], s[2], action[0], action[1], action[2]];
            let p = model.predict(&row, &[]).unwrap();
            for (s, delta) in s.iter_mut().zip(p.mean(m, 0)) {
                *s += delta;
            }
            s[0] = s[0].clamp(0.0, 1.0);
            s[1] = s[1].clamp(0.0, 1.0);
            s[2] = s[2].max(0.0);
            for (mean, s) in mean.iter_mut().zip(s.iter()) {
                *mean += s / members as f64;
            }
        }
        let got = plan.predicted[k].to_array();
        for d in 0..3 {
            // The planner's rollout and `predict` run the same f32 network by different
            // paths (a folded first layer): they agree to f32 rounding.
            assert!(
                (got[d] - mean[d]).abs() <= 1e-5 * (1.0 + mean[d].abs()),
                "step {k} dim {d}: {} vs {}",
                got[d],
                mean[d]
            );
        }
    }
}
