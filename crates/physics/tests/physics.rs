//! The simulator against the physics it claims: pendulum periods, energy, the velocity loop's
//! time constant, slack/taut switching, pick-up and release, determinism.

use std::f64::consts::PI;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use skyhook_msgs::FlightAction;
use skyhook_physics::dynamics::{BodyParams, CableSystem, DroneDrive};
use skyhook_physics::inner_loop::{
    AxisResponse, HeightHoldGains, InnerLoop, InnerLoopParams, VerticalHold,
};
use skyhook_physics::scenario::Scenario;
use skyhook_physics::world::{World, WorldEvent};
use skyhook_physics::Vec3;

const G: f64 = 9.81;
const DT: f64 = 1e-3;
const DRONE_KG: f64 = 0.080;
const BOB_KG: f64 = 0.017;

fn bodies(cable_length_m: f64, bob_kg: f64) -> BodyParams {
    BodyParams {
        gravity_mps2: G,
        drone_mass_kg: DRONE_KG,
        drone_drag_n_per_mps: 0.0,
        cable_length_m,
        magnet_mass_kg: bob_kg,
        swing_damping_n_per_mps: 0.0,
        bob_drag_n_per_mps: 0.0,
        bob_radius_m: 0.005,
    }
}

fn quiet_loop() -> InnerLoop {
    let response = AxisResponse {
        time_constant_s: 0.2,
        transport_delay_s: 0.1,
        speed_per_rc_unit_mps: 0.01,
    };
    InnerLoop::new(InnerLoopParams {
        horizontal: response,
        vertical: response,
        max_horizontal_accel_mps2: 3.5,
        max_vertical_accel_mps2: 2.5,
        vertical_hold: VerticalHold::VelocityIntegral {
            integral_gain_per_s2: 6.0,
        },
        drift_std_mps: 0.0,
        drift_correlation_s: 1.0,
        velocity_noise_std_mps: 0.0,
        thrust_margin_fraction_of_g: 0.5,
    })
}

fn system(cable_length_m: f64, drive: DroneDrive) -> CableSystem {
    CableSystem::hanging(
        bodies(cable_length_m, BOB_KG),
        drive,
        quiet_loop(),
        Vec3::new(0.0, 1.0, 1.5),
    )
}

/// Runs `seconds` and returns the mean period of the swing (bob x relative to the drone),
/// from linearly interpolated upward zero crossings.
fn swing_period_s(sys: &mut CableSystem, seconds: f64) -> f64 {
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let steps = (seconds / DT) as usize;
    let mut crossings = Vec::new();
    let mut previous = sys.bob_position_m().x - sys.drone_position_m().x;
    for i in 1..=steps {
        sys.step(i as f64 * DT, DT, &mut rng);
        let x = sys.bob_position_m().x - sys.drone_position_m().x;
        if previous < 0.0 && x >= 0.0 {
            let fraction = previous / (previous - x);
            crossings.push((i as f64 - 1.0 + fraction) * DT);
        }
        previous = x;
    }
    assert!(crossings.len() >= 5, "only {} swings", crossings.len());
    (crossings[crossings.len() - 1] - crossings[0]) / (crossings.len() - 1) as f64
}

fn assert_within(measured: f64, expected: f64, tolerance: f64, what: &str) {
    let error = (measured - expected).abs() / expected;
    eprintln!("{what}: measured {measured:.6} expected {expected:.6}");
    assert!(
        error < tolerance,
        "{what}: measured {measured:.5}, expected {expected:.5} (error {:.3}%, allowed {:.1}%)",
        error * 100.0,
        tolerance * 100.0
    );
}

#[test]
fn pinned_drone_swings_with_the_simple_pendulum_period() {
    for l in [0.18, 0.30] {
        let mut sys = system(
            l,
            DroneDrive::Kinematic {
                acceleration_mps2: Vec3::zeros(),
            },
        );
        sys.set_swing_angle(2f64.to_radians());
        let period = swing_period_s(&mut sys, 20.0);
        assert_within(period, 2.0 * PI * (l / G).sqrt(), 0.01, &format!("l = {l}"));
    }
}

fn free_thrust() -> DroneDrive {
    DroneDrive::Thrust {
        force_n: Vec3::new(0.0, 0.0, (DRONE_KG + BOB_KG) * G),
    }
}

#[test]
fn free_drone_swings_with_the_two_body_period() {
    for l in [0.18, 0.30] {
        let mut sys = system(l, free_thrust());
        sys.set_swing_angle(2f64.to_radians());
        let period = swing_period_s(&mut sys, 20.0);
        let expected = 2.0 * PI * (DRONE_KG * l / (G * (DRONE_KG + BOB_KG))).sqrt();
        assert_within(period, expected, 0.02, &format!("l = {l}"));
    }
}

#[test]
fn velocity_loop_period_lies_between_pinned_and_free() {
    for l in [0.18, 0.30] {
        let mut sys = system(l, DroneDrive::VelocityLoop);
        sys.inner_loop.trim_for_load(DRONE_KG, BOB_KG, G);
        sys.set_swing_angle(2f64.to_radians());
        let period = swing_period_s(&mut sys, 20.0);
        let pinned = 2.0 * PI * (l / G).sqrt();
        let free = 2.0 * PI * (DRONE_KG * l / (G * (DRONE_KG + BOB_KG))).sqrt();
        assert!(
            free < period && period < pinned,
            "l = {l}: {free:.4} < {period:.4} < {pinned:.4} does not hold"
        );
    }
}

fn energy_drift_fraction(mut sys: CableSystem, angle_rad: f64, seconds: f64) -> f64 {
    sys.set_swing_angle(angle_rad);
    let l = sys.params.cable_length_m;
    let swing_energy = sys.bob_mass_kg() * G * l * (1.0 - angle_rad.cos());
    let e0 = sys.mechanical_energy_j();
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let mut worst: f64 = 0.0;
    for i in 1..=(seconds / DT) as usize {
        sys.step(i as f64 * DT, DT, &mut rng);
        worst = worst.max((sys.mechanical_energy_j() - e0).abs());
    }
    worst / swing_energy
}

#[test]
fn undamped_swing_keeps_its_energy_for_a_minute() {
    let pinned = system(
        0.24,
        DroneDrive::Kinematic {
            acceleration_mps2: Vec3::zeros(),
        },
    );
    let drift = energy_drift_fraction(pinned, 10f64.to_radians(), 60.0);
    assert!(
        drift < 0.01,
        "pinned: energy drifted {:.4}% of the swing energy",
        drift * 100.0
    );
    let free = system(0.24, free_thrust());
    let drift = energy_drift_fraction(free, 10f64.to_radians(), 60.0);
    assert!(
        drift < 0.01,
        "free: energy drifted {:.4}% of the swing energy",
        drift * 100.0
    );
}

#[test]
fn velocity_step_is_tracked_with_the_configured_time_constant() {
    // A near-massless tether end, so the swing does not push back on the drone.
    let mut sys = CableSystem::hanging(
        bodies(0.24, 1e-4),
        DroneDrive::VelocityLoop,
        quiet_loop(),
        Vec3::new(0.0, 1.0, 1.5),
    );
    let tau = sys.inner_loop.params.horizontal.time_constant_s;
    let delay = sys.inner_loop.params.horizontal.transport_delay_s;
    let step_mps = 0.5;
    sys.inner_loop.command(0.0, Vec3::new(step_mps, 0.0, 0.0));
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let mut reached_at = None;
    let mut previous = 0.0;
    for i in 1..=3000 {
        let t = i as f64 * DT;
        sys.step(t, DT, &mut rng);
        let v = sys.drone_velocity_mps().x;
        if t < delay - DT {
            assert!(v.abs() < 1e-9, "moved at {t} s, before the {delay} s delay");
        }
        let target = step_mps * (1.0 - (-1.0f64).exp());
        if reached_at.is_none() && v >= target {
            let fraction = (target - previous) / (v - previous);
            reached_at = Some(t - DT + fraction * DT);
        }
        previous = v;
    }
    let measured_tau = reached_at.expect("reached 63 %") - delay;
    assert_within(measured_tau, tau, 0.05, "time constant");
    assert!(
        (sys.drone_velocity_mps().x - step_mps).abs() < 1e-3,
        "settles on the command"
    );
}

#[test]
fn cable_goes_slack_only_when_the_drone_falls_faster_than_gravity() {
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let mut slower = system(
        0.24,
        DroneDrive::Kinematic {
            acceleration_mps2: Vec3::new(0.0, 0.0, -0.9 * G),
        },
    );
    for i in 1..=200 {
        slower.step(i as f64 * DT, DT, &mut rng);
        assert!(
            slower.is_taut(),
            "slack at step {i} while accelerating down at 0.9 g"
        );
    }
    let expected_tension = BOB_KG * (G - 0.9 * G);
    assert!(
        (slower.tension_n() - expected_tension).abs() < 1e-6 * G,
        "tension {}",
        slower.tension_n()
    );

    let mut faster = system(
        0.24,
        DroneDrive::Kinematic {
            acceleration_mps2: Vec3::new(0.0, 0.0, -1.1 * G),
        },
    );
    faster.step(DT, DT, &mut rng);
    assert!(!faster.is_taut(), "taut while accelerating down at 1.1 g");
    for i in 2..=100 {
        faster.step(i as f64 * DT, DT, &mut rng);
    }
    let gap = 0.24 - (faster.bob_position_m() - faster.drone_position_m()).norm();
    assert!(
        gap > 0.0,
        "the drone falls toward the bob, the cable shortens"
    );

    // Stop the drone: the bob keeps falling at g until the cable snaps taut, inelastically.
    faster.drive = DroneDrive::Kinematic {
        acceleration_mps2: Vec3::zeros(),
    };
    let drone_v = faster.drone_velocity_mps();
    let mut snapped = false;
    for i in 101..=2000 {
        faster.step(i as f64 * DT, DT, &mut rng);
        if faster.is_taut() {
            snapped = true;
            break;
        }
    }
    assert!(snapped, "the cable never went taut again");
    let relative = faster.bob_velocity_mps() - drone_v;
    let along = (faster.bob_position_m() - faster.drone_position_m()).normalize();
    assert!(
        relative.dot(&along).abs() < 1e-9,
        "separating speed left after the snap: {}",
        relative.dot(&along)
    );
}

fn scenario(text: &str) -> Scenario {
    Scenario::parse(text, "test").unwrap()
}

#[test]
fn magnet_picks_up_a_resting_payload_and_release_drops_it() {
    let mut world = World::new(&scenario(
        "seed = 4
         [drone]
         start_position_m = [0.0, 0.9, 0.40]
         drift_std_mps = 0.0
         velocity_noise_std_mps = 0.0
         [[payloads]]
         attached = false
         position_m = [0.0, 0.9, 0.0125]",
    ));
    assert_eq!(world.attached_payload(), None);
    // Descend until the magnet touches the payload.
    world.command_velocity(Vec3::new(0.0, 0.0, -0.3));
    let mut attached = false;
    for _ in 0..3000 {
        if world.step() == Some(WorldEvent::PayloadAttached(0)) {
            attached = true;
            break;
        }
    }
    assert!(
        attached,
        "never picked up; bob at {:?}",
        world.system().bob_position_m()
    );
    world.command_velocity(Vec3::new(0.0, 0.0, 0.3));
    world.advance_to(world.time_s() + 2.0);
    assert!(world.payloads()[0].position_m.z > 0.1, "carried up");
    assert_eq!(
        world.flight_action(FlightAction::ReleasePayload),
        Some(WorldEvent::PayloadDetached(0))
    );
    world.advance_to(world.time_s() + 2.0);
    let p = &world.payloads()[0];
    assert!(
        (p.position_m.z - p.radius_m).abs() < 1e-9,
        "rests on the floor: {:?}",
        p.position_m
    );
}

#[test]
fn pickup_scenario_tracks_the_magnet_and_hangs_the_payload_beneath_it() {
    // The package's directory at run time (a reused test binary may come from another clone).
    let package = std::env::var_os("CARGO_MANIFEST_DIR")
        .map(std::path::PathBuf::from)
        .unwrap_or_else(|| env!("CARGO_MANIFEST_DIR").into());
    let mut scenario = Scenario::load(&package.join("../../deploy/scenarios/pickup.toml")).unwrap();
    scenario.drone.drift_std_mps = 0.0.into();
    scenario.drone.velocity_noise_std_mps = 0.0.into();
    let mut world = World::new(&scenario);
    let r_magnet = scenario.cable.magnet_radius_m;
    let r_payload = world.payloads()[0].radius_m;
    let magnet_seen = |w: &World| {
        let truth = w.ground_truth(0);
        let p = Vec3::from(truth.payload_position_m);
        (p - w.magnet_position_m()).norm() < 1e-12
    };
    assert!(magnet_seen(&world), "the magnet is the tracked body");
    // Fly the drone so that the magnet comes down onto the payload: a proportional velocity
    // command on the true positions, as a perfect controller would.
    let target = world.payloads()[0].position_m + Vec3::new(0.0, 0.0, r_payload + r_magnet);
    let mut attached_at = None;
    for step in 0..20_000 {
        if step % 10 == 0 {
            let error = target - world.magnet_position_m();
            world.command_velocity(error * 1.5);
        }
        if world.step() == Some(WorldEvent::PayloadAttached(0)) {
            attached_at = Some(world.time_s());
            break;
        }
    }
    assert!(
        attached_at.is_some(),
        "never picked up; magnet at {:?}",
        world.magnet_position_m()
    );
    world.command_velocity(Vec3::new(0.0, 0.0, 0.2));
    world.advance_to(world.time_s() + 1.0);
    assert!(magnet_seen(&world), "still the magnet once carrying");
    let below = world.magnet_position_m() - world.payloads()[0].position_m;
    assert!(
        (below - Vec3::new(0.0, 0.0, r_magnet + r_payload)).norm() < 1e-12,
        "the payload hangs just beneath the magnet: {below:?}"
    );
    let scene = world.scene();
    let colours: Vec<[u8; 3]> = scene.spheres.iter().map(|s| s.colour_bgr).collect();
    assert!(
        colours.contains(&scenario.cable.magnet_colour_bgr),
        "magnet drawn"
    );
    assert!(
        colours.contains(&scenario.payloads[0].colour_bgr),
        "payload drawn"
    );
    let height_m = world.payloads()[0].position_m.z;
    world.flight_action(FlightAction::ReleasePayload);
    // Free fall from rest relative to the (slowly climbing) magnet: sqrt(2 h / g), plus the
    // climb speed's small head start upward.
    let fall_s = (2.0 * height_m / G).sqrt();
    world.advance_to(world.time_s() + fall_s + 0.1);
    let p = &world.payloads()[0];
    assert!((p.position_m.z - p.radius_m).abs() < 1e-9, "on the floor");
    assert!(
        magnet_seen(&world),
        "the magnet stays tracked after the drop"
    );
}

#[test]
fn same_seed_same_flight_other_seed_other_flight() {
    let run = |seed: u64| {
        let mut world = World::new(&scenario(&format!(
            "seed = {seed}\n[drone]\ntransport_delay_s = {{ min = 0.05, max = 0.15 }}\n"
        )));
        let mut trace = Vec::new();
        for k in 0..20 {
            let t = k as f64 * 0.25;
            world.command_velocity(Vec3::new(0.3 * (t * 1.3).sin(), 0.0, 0.2 * (t * 0.7).cos()));
            world.advance_to(t + 0.25);
            trace.push((
                world.system().drone_position_m(),
                world.system().bob_position_m(),
            ));
        }
        trace
    };
    assert_eq!(run(7), run(7));
    assert_ne!(run(7), run(8));
}

#[test]
fn takeoff_and_land() {
    let mut world = World::new(&scenario(
        "seed = 2\n[drone]\nstart_flying = false\nstart_position_m = [0.0, 0.9, 0.0]\n",
    ));
    assert!(!world.is_flying());
    world.command_velocity(Vec3::new(0.5, 0.0, 0.0));
    world.advance_to(1.0);
    assert!(
        world.system().drone_position_m().z < 1e-6,
        "rc ignored while landed"
    );
    world.flight_action(FlightAction::Takeoff);
    world.advance_to(6.0);
    let z = world.system().drone_position_m().z;
    assert!(z > 0.8 && z < 1.1, "took off to {z}");
    world.flight_action(FlightAction::Land);
    world.advance_to(12.0);
    assert!(world.system().drone_position_m().z < 0.01);
    assert!(!world.is_flying());
}

#[test]
fn steady_wind_tilts_the_payload_to_the_drag_over_weight_angle() {
    let mut params = bodies(0.24, BOB_KG);
    params.bob_drag_n_per_mps = 0.01;
    params.swing_damping_n_per_mps = 0.01;
    let mut sys = CableSystem::hanging(
        params,
        DroneDrive::Kinematic {
            acceleration_mps2: Vec3::zeros(),
        },
        quiet_loop(),
        Vec3::new(0.0, 1.0, 1.5),
    );
    let wind_mps = 2.0;
    sys.wind = skyhook_physics::dynamics::Wind::new(Vec3::new(wind_mps, 0.0, 0.0), 0.0, 1.0);
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    for i in 1..=30_000 {
        sys.step(i as f64 * DT, DT, &mut rng);
    }
    let r = sys.bob_position_m() - sys.drone_position_m();
    let angle = r.x.atan2(-r.z);
    // At rest in the wind, drag on the payload balances the cable's horizontal pull.
    let expected = (0.01 * wind_mps / (BOB_KG * G)).atan();
    assert_within(angle, expected, 0.02, "wind angle");
}

#[test]
fn every_range_is_drawn_per_episode_from_the_seed() {
    let text = |seed: u64| {
        format!(
            "seed = {seed}
             [camera]
             fx_px = {{ min = 500.0, max = 600.0 }}
             position_m = [{{ min = -0.1, max = 0.1 }}, 0.0, 1.0]
             [cable]
             length_m = {{ min = 0.18, max = 0.30 }}
             [[payloads]]
             attached = false
             position_m = [{{ min = -0.2, max = 0.2 }}, 0.9, 0.0125]"
        )
    };
    let draw = |seed| {
        let w = World::new(&Scenario::parse(&text(seed), "ranges").unwrap());
        (
            w.params.camera.fx_px.value(),
            w.camera.position_m.x,
            w.params.bodies.cable_length_m,
            w.payloads()[0].position_m.x,
        )
    };
    let a = draw(1);
    assert_eq!(a, draw(1), "the same seed draws the same episode");
    assert!(
        (500.0..=600.0).contains(&a.0)
            && (-0.1..=0.1).contains(&a.1)
            && (0.18..=0.30).contains(&a.2)
            && (-0.2..=0.2).contains(&a.3),
        "{a:?}"
    );
    let others: Vec<_> = (2..6).map(draw).collect();
    assert!(
        others
            .iter()
            .all(|o| o.0 != a.0 && o.2 != a.2 && o.3 != a.3),
        "other seeds draw other values"
    );
}

/// A loop with the realistic lab's shape: slower, later and stronger horizontally than
/// vertically (`deploy/scenarios/realistic.toml`'s central values).
fn realistic_loop() -> InnerLoop {
    InnerLoop::new(InnerLoopParams {
        horizontal: AxisResponse {
            time_constant_s: 0.75,
            transport_delay_s: 0.35,
            speed_per_rc_unit_mps: 0.016,
        },
        vertical: AxisResponse {
            time_constant_s: 0.2,
            transport_delay_s: 0.3,
            speed_per_rc_unit_mps: 0.005,
        },
        max_horizontal_accel_mps2: 3.5,
        max_vertical_accel_mps2: 2.5,
        vertical_hold: VerticalHold::Height(HeightHoldGains {
            position_gain_per_s: 2.0,
            velocity_gain_per_s: 6.8,
            velocity_integral_gain_per_s2: 4.1,
            reaction_delay_s: 0.05,
        }),
        drift_std_mps: 0.0,
        drift_correlation_s: 1.0,
        velocity_noise_std_mps: 0.0,
        thrust_margin_fraction_of_g: 0.5,
    })
}

#[test]
fn each_axis_answers_with_its_own_dead_time_lag_and_gain() {
    let mut sys = CableSystem::hanging(
        bodies(0.24, 1e-4),
        DroneDrive::VelocityLoop,
        realistic_loop(),
        Vec3::new(0.0, 1.0, 1.5),
    );
    // Trimmed for the tether end's weight and settled, so the drone holds its height until
    // the climb.
    sys.inner_loop.trim_for_load(DRONE_KG, 1e-4, G);
    sys.inner_loop.engage_height_hold(1.5, 0.0);
    let p = sys.inner_loop.params.clone();
    // A bus command of 0.25 m/s on x and z: rc 25 on each stick.
    let command_mps = 0.25;
    sys.inner_loop
        .command(0.0, Vec3::new(command_mps, 0.0, command_mps));
    let target_x = command_mps * p.horizontal.command_gain();
    let target_z = command_mps * p.vertical.command_gain();
    // The height hold flies the commanded climb as its reference model does, a first-order
    // lag of the vertical τ (what the fitted stick response measures): with no disturbance
    // its feedback has nothing to correct. t is counted from the dead time.
    let tau = p.vertical.time_constant_s;
    let vertical = |t: f64| target_z * (1.0 - (-t / tau).exp());
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let mut reached_x = None;
    let mut previous_x = 0.0;
    for i in 1..=6000 {
        let t = i as f64 * DT;
        sys.step(t, DT, &mut rng);
        let v = sys.drone_velocity_mps();
        if t < p.horizontal.transport_delay_s - DT {
            assert!(v.x.abs() < 1e-9, "x moved at {t} s, before its dead time");
        }
        if t < p.vertical.transport_delay_s - DT {
            assert!(v.z.abs() < 1e-9, "z moved at {t} s, before its dead time");
        } else if t > p.vertical.transport_delay_s + DT {
            let expected = vertical(t - p.vertical.transport_delay_s);
            assert!(
                (v.z - expected).abs() < 0.01 * target_z,
                "z at {t:.3} s: {:.5} m/s, the closed form {expected:.5}",
                v.z
            );
        }
        let threshold = target_x * (1.0 - (-1.0f64).exp());
        if reached_x.is_none() && v.x >= threshold {
            let fraction = (threshold - previous_x) / (v.x - previous_x);
            reached_x = Some(t - DT + fraction * DT);
        }
        previous_x = v.x;
    }
    let measured_tau = reached_x.expect("x reached 63 %") - p.horizontal.transport_delay_s;
    assert_within(
        measured_tau,
        p.horizontal.time_constant_s,
        0.02,
        "horizontal time constant",
    );
    // Settled at the rc's speed: 25 units at 0.016 m/s per unit on x, 0.005 on z.
    let v = sys.drone_velocity_mps();
    assert!((v.x - 25.0 * 0.016).abs() < 1e-3, "x settles at {:.4}", v.x);
    assert!((v.z - 25.0 * 0.005).abs() < 1e-3, "z settles at {:.4}", v.z);
}

#[test]
fn a_camera_with_latency_shows_the_scene_as_it_was() {
    let world_with = |latency: &str| {
        World::new(&scenario(&format!(
            "seed = 3\n[camera]\nlatency_s = {latency}\nlatency_jitter_s = 0.02\n"
        )))
    };
    let mut world = world_with("0.08");
    // The projection at every physics instant while the drone moves.
    let mut seen = Vec::new();
    world.command_velocity(Vec3::new(0.4, 0.0, 0.2));
    for _ in 0..600 {
        world.step();
        seen.push((world.time_s(), world.payload_projection()));
    }
    let now = world.time_s();
    for lag in [0.0, 0.03, 0.08, 0.1] {
        let t = now - lag;
        let (_, expected) = seen
            .iter()
            .rev()
            .find(|(s, _)| *s <= t + 1e-9)
            .expect("kept");
        assert_eq!(
            world.payload_projection_at(t),
            *expected,
            "the projection {lag} s ago"
        );
        let scene = world.scene_at(t);
        let shown = world.camera.project(scene.spheres[0].centre_m).unwrap();
        assert!(
            (shown.0 - expected.u_px).abs() < 1e-9 && (shown.1 - expected.v_px).abs() < 1e-9,
            "the scene {lag} s ago"
        );
    }
    // The moving payload is somewhere else now than 0.1 s ago.
    assert_ne!(
        world.payload_projection_at(now - 0.1),
        world.payload_projection()
    );
    // A frame's latency is the episode's latency plus its share of the jitter.
    assert!((world.frame_latency_s(0.0) - 0.08).abs() < 1e-12);
    assert!((world.frame_latency_s(1.0) - 0.10).abs() < 1e-12);
    // Without latency the camera shows the present.
    let mut instant = world_with("0.0");
    instant.command_velocity(Vec3::new(0.4, 0.0, 0.0));
    instant.advance_to(1.0);
    assert!((instant.frame_latency_s(0.5) - 0.01).abs() < 1e-12);
    let camera_free = World::new(&scenario("seed = 3\n"));
    assert_eq!(
        camera_free.payload_projection_at(-1.0),
        camera_free.payload_projection()
    );
}

#[test]
fn parameters_added_later_leave_older_scenarios_episodes_alone() {
    // A scenario with ranges drawn before the vertical loop and the camera latency existed:
    // its draws must not change when those are left out.
    let text = "seed = 5\n[drone]\ntransport_delay_s = { min = 0.05, max = 0.15 }\n\
                [cable]\nlength_m = { min = 0.18, max = 0.30 }\n";
    let a = World::new(&scenario(text));
    let b = World::new(&scenario(
        "seed = 5\n[drone]\ntransport_delay_s = { min = 0.05, max = 0.15 }\n\
         vertical_transport_delay_s = { min = 0.2, max = 0.4 }\n\
         [cable]\nlength_m = { min = 0.18, max = 0.30 }\n\
         [camera]\nlatency_s = { min = 0.03, max = 0.13 }\n",
    ));
    assert_eq!(
        a.params.inner_loop.horizontal, b.params.inner_loop.horizontal,
        "the horizontal draws are unchanged"
    );
    assert_eq!(
        a.params.bodies, b.params.bodies,
        "the cable draw is unchanged"
    );
    assert_eq!(
        a.params.inner_loop.vertical, a.params.inner_loop.horizontal,
        "left out, the vertical loop is the horizontal one"
    );
    let v = b.params.inner_loop.vertical.transport_delay_s;
    assert!((0.2..=0.4).contains(&v), "drawn from its range: {v}");
}

#[test]
fn the_newest_ranges_leave_the_older_draws_alone() {
    // The acceleration limits, the velocity noise, the height hold, the JPEG quality and the
    // command latency came last: drawn from a stream of their own, they leave every other
    // draw of a seed where it was.
    let older = "seed = 11\n[drone]\ntransport_delay_s = { min = 0.05, max = 0.15 }\n\
                 vertical_transport_delay_s = { min = 0.2, max = 0.4 }\n\
                 [cable]\nlength_m = { min = 0.18, max = 0.30 }\n\
                 [camera]\nlatency_s = { min = 0.03, max = 0.13 }\n";
    let newer = format!(
        "{}\n[physics]\ncommand_latency_s = {{ min = 0.05, max = 0.13 }}\n",
        older.replace(
            "[cable]",
            "max_horizontal_accel_mps2 = { min = 1.5, max = 4.0 }\n\
             velocity_noise_std_mps = { min = 0.0, max = 0.004 }\n\
             [drone.height_hold]\nposition_gain_per_s = 2.0\nvelocity_gain_per_s = 6.8\n\
             velocity_integral_gain_per_s2 = 4.1\nvelocity_gains_scale = { min = 0.85, max = 2.0 }\n\
             reaction_delay_s = { min = 0.03, max = 0.08 }\n[cable]",
        )
    );
    let a = World::new(&scenario(older));
    let b = World::new(&scenario(&newer));
    assert_eq!(
        a.params.inner_loop.horizontal,
        b.params.inner_loop.horizontal
    );
    assert_eq!(a.params.inner_loop.vertical, b.params.inner_loop.vertical);
    assert_eq!(a.params.bodies, b.params.bodies);
    assert_eq!(a.params.camera.latency_s, b.params.camera.latency_s);
    assert_eq!(a.params.command_latency_s, 0.0);
    let latency = b.params.command_latency_s;
    assert!(
        (0.05..=0.13).contains(&latency),
        "drawn from its range: {latency}"
    );
    assert!(matches!(
        b.params.inner_loop.vertical_hold,
        VerticalHold::Height(g) if (0.85 * 6.8..=2.0 * 6.8).contains(&g.velocity_gain_per_s)
    ));
}

#[test]
fn each_tick_draws_its_command_latency_log_normal_about_the_flights_median() {
    let lab = |seed: u64, log_std: f64| {
        scenario(&format!(
            "seed = {seed}\n[physics]\ncommand_latency_s = 0.08\n\
             command_latency_tick_log_std = {log_std}\n"
        ))
    };
    let ticks = 4000;
    let draws = |seed: u64, log_std: f64| -> Vec<f64> {
        let mut world = World::new(&lab(seed, log_std));
        (0..ticks).map(|_| world.next_command_latency_s()).collect()
    };
    let log_std = 0.22;
    let latencies = draws(5, log_std);
    let mut logs: Vec<f64> = latencies.iter().map(|l| (l / 0.08).ln()).collect();
    logs.sort_by(f64::total_cmp);
    let n = ticks as f64;
    // The sample median of a normal has a standard error of √(π/2)·σ/√n, the sample standard
    // deviation σ/√(2n): each is allowed four of them.
    let median = logs[ticks / 2];
    let median_tolerance = 4.0 * (std::f64::consts::PI / 2.0).sqrt() * log_std / n.sqrt();
    assert!(
        median.abs() < median_tolerance,
        "ln(median / 0.08) = {median:.4}, allowed ±{median_tolerance:.4}"
    );
    let mean = logs.iter().sum::<f64>() / n;
    let sd = (logs.iter().map(|l| (l - mean).powi(2)).sum::<f64>() / (n - 1.0)).sqrt();
    let sd_tolerance = 4.0 * log_std / (2.0 * n).sqrt();
    assert!(
        (sd - log_std).abs() < sd_tolerance,
        "sd of ln(latency) {sd:.4} against {log_std}, allowed ±{sd_tolerance:.4}"
    );
    // The flights of one seed see the same ticks' latencies (methods compared on a seed fly
    // the same draws); another seed sees others.
    assert_eq!(latencies, draws(5, log_std));
    assert_ne!(latencies, draws(6, log_std));
    // Without a spread every tick takes the median.
    assert!(draws(5, 0.0).iter().all(|&l| l == 0.08));
    // However wide the spread, a command acts within its tick (0.25 s, less a physics step).
    let mut wide = World::new(&scenario(
        "seed = 5\n[physics]\ncommand_latency_s = 0.2\ncommand_latency_tick_log_std = 1.0\n",
    ));
    let longest = (0..ticks)
        .map(|_| wide.next_command_latency_s())
        .fold(0.0, f64::max);
    assert!(longest <= 0.249 + 1e-12, "a latency of {longest} s");
}

/// The spread over `seeds` of what `pick` reads from each flight's drawn parameters.
fn spread_over_flights(
    lab: &Scenario,
    seeds: std::ops::Range<u64>,
    pick: impl Fn(&skyhook_physics::world::EpisodeParams) -> f64,
) -> f64 {
    let values: Vec<f64> = seeds
        .map(|seed| {
            let mut s = lab.clone();
            s.seed = seed;
            pick(&World::new(&s).params)
        })
        .collect();
    let (lo, hi) = values
        .iter()
        .fold((f64::MAX, f64::MIN), |(a, b), &v| (a.min(v), b.max(v)));
    hi - lo
}

#[test]
fn the_flights_of_one_drone_share_its_response_and_drones_differ() {
    let lab = Scenario::realistic();
    let dead_time =
        |p: &skyhook_physics::world::EpisodeParams| p.inner_loop.horizontal.transport_delay_s;
    let response = |p: &skyhook_physics::world::EpisodeParams| {
        p.inner_loop.horizontal.transport_delay_s + p.inner_loop.horizontal.time_constant_s
    };
    let gain =
        |p: &skyhook_physics::world::EpisodeParams| p.inner_loop.horizontal.speed_per_rc_unit_mps;
    let camera = |p: &skyhook_physics::world::EpisodeParams| p.camera.latency_s.value();
    let thrust =
        |p: &skyhook_physics::world::EpisodeParams| p.inner_loop.thrust_margin_fraction_of_g;
    // Twenty flights of drone 0: each per-drone value moves only within its flight jitter
    // (realistic.toml: dead time ±0.02 s, θ+τ ±0.03 s, gain ±0.0003 per rc unit), the
    // vertical loop and the webcam not at all; the battery's thrust still varies per flight.
    assert!(spread_over_flights(&lab, 1..21, dead_time) <= 0.04 + 1e-12);
    assert!(spread_over_flights(&lab, 1..21, response) <= 0.06 + 1e-12);
    assert!(spread_over_flights(&lab, 1..21, gain) <= 0.0006 + 1e-12);
    assert_eq!(spread_over_flights(&lab, 1..21, camera), 0.0);
    assert_eq!(
        spread_over_flights(&lab, 1..21, |p| p.inner_loop.vertical.transport_delay_s),
        0.0
    );
    assert!(
        spread_over_flights(&lab, 1..21, thrust) > 0.1,
        "per flight: 0.5-0.75 g"
    );
    // Twenty drones, one flight each: the dead time spans most of its 0.22-0.35 s range
    // (the expected range of 20 uniform draws is 19/21 of it, 0.118 s; below 0.08 s has
    // probability under 1e-6).
    let drones = |drone_seed: u64| {
        let text = Scenario::layered_toml(
            skyhook_physics::scenario::REALISTIC_TOML,
            &format!("drone_seed = {drone_seed}"),
        )
        .unwrap();
        let drone = Scenario::parse(&text, "realistic, another drone").unwrap();
        assert_eq!(drone.drone_seed, drone_seed);
        World::new(&drone)
            .params
            .inner_loop
            .horizontal
            .transport_delay_s
    };
    let delays: Vec<f64> = (0..20).map(drones).collect();
    let spread = delays.iter().cloned().fold(f64::MIN, f64::max)
        - delays.iter().cloned().fold(f64::MAX, f64::min);
    assert!(spread > 0.08, "drones' dead times {delays:?}");
    // The check above catches a lab that draws the drone per flight again: with every
    // drone's range drawn per flight, twenty flights spread far past the jitter.
    let per_flight = Scenario::parse_every_unit(
        skyhook_physics::scenario::REALISTIC_TOML,
        "realistic, every drone",
    )
    .unwrap();
    assert!(spread_over_flights(&per_flight, 1..21, dead_time) > 0.08);
}
