//! The plan audit: its physics shows the payload as the camera does, it changes nothing the
//! planner does, and auditing the oracle finds the oracle's own expectation (the same physics
//! from the same delay line: no optimism, no model error at lag zero).

use skyhook_physics::scenario::{Param, Scenario};
use skyhook_physics::world::World;
use skyhook_physics::Vec3;
use skyhook_planner::audit::{read_audit, AuditSettings};
use skyhook_planner::controller::Controller;
use skyhook_planner::mpc::CemConfig;
use skyhook_planner::node::{Planner, PlannerOptions, ReferenceSpec};
use skyhook_planner::oracle::OraclePlanner;
use skyhook_planner::reference::PathShape;

const CAMERA_LATENCY_S: f64 = 0.1;

/// The simple lab without the noise the oracle leaves out, a 30 cm cable and a camera that
/// shows the scene 0.1 s late.
fn quiet_late_camera() -> Scenario {
    let mut s = Scenario::simple();
    s.drone.drift_std_mps = Param::Fixed(0.0);
    s.drone.velocity_noise_std_mps = Param::Fixed(0.0);
    s.wind.gust_std_mps = Param::Fixed(0.0);
    s.cable.length_m = Param::Fixed(0.30);
    s.camera.latency_s = Param::Fixed(CAMERA_LATENCY_S);
    s.camera.latency_jitter_s = Param::Fixed(0.0);
    s
}

fn px(a: skyhook_msgs::PayloadState, b: skyhook_msgs::PayloadState) -> f64 {
    ((a.u_frac - b.u_frac) * 640.0).hypot((a.v_frac - b.v_frac) * 480.0)
}

#[test]
fn the_observed_rollout_shows_the_payload_a_camera_latency_before_each_step() {
    let scenario = quiet_late_camera();
    let mut world = World::new(&scenario);
    let period = 1.0 / scenario.physics.control_rate_hz;
    let t0 = world.time_s() + 4.0;
    world.advance_to(t0);
    let oracle = OraclePlanner::new(&scenario, CemConfig::default()).unwrap();
    assert!((oracle.observation_lag_s() - CAMERA_LATENCY_S).abs() < 1e-12);
    let actions = [
        [0.4, 0.0, 0.0],
        [0.4, -0.2, 0.1],
        [0.0, 0.0, 0.0],
        [-0.4, 0.2, 0.0],
    ];
    let truth = world.ground_truth(0);
    let observed = oracle.rollout_observed(&truth, &actions);
    let at_ticks = oracle.rollout(&truth, &actions);
    let mut largest_lag_px: f64 = 0.0;
    for (k, a) in actions.iter().enumerate() {
        world.command_velocity(Vec3::from(*a));
        let end_s = t0 + (k + 1) as f64 * period;
        world.advance_to(end_s);
        let seen = world.payload_projection_at(end_s - CAMERA_LATENCY_S);
        assert!(seen.in_view);
        let o = observed[k].expect("in view");
        // Within a pixel (as the oracle's rollout: the height hold's integrator is all it
        // does not see), plus the half physics step the sample may sit off the instant.
        assert!(
            px(o, seen.state) < 1.0,
            "step {k}: observed rollout {o:?}, the camera {:?}",
            seen.state
        );
        largest_lag_px = largest_lag_px.max(px(o, at_ticks[k].expect("in view")));
    }
    // The payload moves: sampled at the ticks instead, the rollout would be off by pixels.
    assert!(
        largest_lag_px > 3.0,
        "the payload moved only {largest_lag_px:.2} px in {CAMERA_LATENCY_S} s: the test \
         cannot tell a lagged rollout from one at the ticks"
    );
}

fn oracle_planner(scenario: &Scenario, audit_out: Option<std::path::PathBuf>) -> Planner {
    let cem = CemConfig {
        samples: 16,
        elites: 4,
        iterations: 2,
        ..CemConfig::default()
    };
    Planner::new(PlannerOptions {
        controller: Controller::Oracle {
            scenario: Box::new(scenario.clone()),
            cem: cem.clone(),
            seed: 3,
        },
        reference: ReferenceSpec::path(PathShape::Circle, true),
        audit: audit_out.map(|out| AuditSettings {
            scenario: Box::new(scenario.clone()),
            cem,
            seed: 3,
            out,
        }),
        ..PlannerOptions::default()
    })
    .unwrap()
}

#[test]
fn the_audit_changes_no_command_and_finds_the_oracle_as_it_expected() {
    let scenario = quiet_late_camera();
    let out = std::env::temp_dir().join(format!("skyhook-audit-{}.jsonl", std::process::id()));
    let mut audited = oracle_planner(&scenario, Some(out.clone()));
    let mut plain = oracle_planner(&scenario, None);
    assert!(audited.needs_truth());
    let mut world = World::new(&scenario);
    let period = 1.0 / scenario.physics.control_rate_hz;
    let mut t = world.time_s() + 4.0;
    world.advance_to(t);
    let ticks = 6;
    for tick in 0..ticks {
        let truth = world.ground_truth(tick);
        let state = world.payload_projection_at(t - CAMERA_LATENCY_S).state;
        let mut velocity = None;
        for planner in [&mut audited, &mut plain] {
            planner.set_truth(Some(truth.clone()));
            let v = planner.decide(tick, Some(state)).velocity;
            if let Some(other) = velocity {
                assert_eq!(
                    v, other,
                    "tick {tick}: the audited planner commanded otherwise"
                );
            }
            velocity = Some(v);
        }
        let v = velocity.unwrap();
        world.command_velocity(Vec3::new(v.x_mps, v.y_mps, v.z_mps));
        t += period;
        world.advance_to(t);
    }
    drop(audited);
    let lines = read_audit(&out).unwrap();
    std::fs::remove_file(&out).ok();
    assert_eq!(lines.len(), ticks as usize, "one line per planned tick");
    for line in &lines {
        // The oracle's expectation is the physics from the delay line of the commands sent:
        // the audit's replay of its sequence from the same truth is the same path.
        assert!(
            (line.physics_cost - line.expected_cost).abs() < 1e-9,
            "tick {}: physics {} against the oracle's own {}",
            line.tick,
            line.physics_cost,
            line.expected_cost
        );
        assert!(line.oracle_cost.is_finite() && line.oracle_larger_budget_cost.is_finite());
        assert_eq!(line.physics_observed.len(), line.predicted.len());
    }
}
