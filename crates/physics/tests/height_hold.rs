//! The realistic lab's height hold against what is known of a Tello's response to a load
//! (`../shared/research/tello-height-hold-under-load.md`, docs/REALISM.md): a 15 g payload
//! that attaches while the drone hovers makes it dip 4–15 cm, and it is back within 2 cm of
//! its height after 1.5–4 s, with no lasting offset. Each corner of the scenario's ranges is
//! flown; the first wave's climb-rate loop, flown the same way, must fail the same check (it
//! sinks for good).

use skyhook_physics::scenario::{HeightHoldConfig, Param, PayloadConfig, Scenario};
use skyhook_physics::world::{World, WorldEvent};

/// The research note's best-supported ranges for a 15 g step on an 80 g Tello.
const DIP_M: (f64, f64) = (0.04, 0.15);
const BACK_WITHIN_M: f64 = 0.02;
const BACK_AFTER_S: (f64, f64) = (1.5, 4.0);
/// What is left once the hold has settled: the note's "0–2 cm, i.e. sensor noise".
const LASTING_OFFSET_M: f64 = 0.02;
const PAYLOAD_KG: f64 = 0.015;
const FLIGHT_S: f64 = 15.0;

#[derive(Debug)]
struct Response {
    dip_m: f64,
    /// When the drone was last more than 2 cm from the height it hovered at.
    back_after_s: f64,
    offset_m: f64,
}

/// The realistic lab with every drone it can draw: its per-drone ranges kept as ranges, so the
/// corners are the lab's, not one drone's.
fn every_drone() -> Scenario {
    Scenario::parse_every_unit(
        skyhook_physics::scenario::REALISTIC_TOML,
        "realistic, every drone",
    )
    .expect("the realistic lab parses")
}

fn bounds(p: &Param) -> (f64, f64) {
    match *p {
        Param::Fixed(v) => (v, v),
        Param::Range { min, max } => (min, max),
    }
}

/// The realistic lab, drift and noise off, a 15 g payload resting where the magnet hangs:
/// it attaches on the first step, at hover.
fn attach_at_hover(scenario: Scenario) -> Response {
    attach_load_at_hover(scenario, PAYLOAD_KG)
}

/// [`attach_at_hover`] with a payload of `payload_kg`.
fn attach_load_at_hover(mut scenario: Scenario, payload_kg: f64) -> Response {
    scenario.drone.drift_std_mps = Param::Fixed(0.0);
    scenario.drone.velocity_noise_std_mps = Param::Fixed(0.0);
    let start = scenario.drone.start_position_m.map(|p| p.value());
    let length_m = 0.30;
    let (magnet_r, payload_r) = (scenario.cable.magnet_radius_m, 0.0125);
    scenario.cable.length_m = Param::Fixed(length_m);
    scenario.payloads = vec![PayloadConfig {
        mass_kg: Param::Fixed(payload_kg),
        radius_m: Param::Fixed(payload_r),
        attached: false,
        position_m: [
            Param::Fixed(start[0]),
            Param::Fixed(start[1]),
            Param::Fixed(start[2] - length_m - magnet_r - payload_r),
        ],
        colour_bgr: [60, 170, 40],
        hangs_below_magnet: true,
    }];
    let mut world = World::new(&scenario);
    let hover_z = world.system().drone_position_m().z;
    assert_eq!(
        world.step(),
        Some(WorldEvent::PayloadAttached(0)),
        "the payload attaches at once"
    );
    let (mut dip_m, mut back_after_s) = (0.0f64, 0.0);
    while world.time_s() < FLIGHT_S {
        world.step();
        let below = hover_z - world.system().drone_position_m().z;
        dip_m = dip_m.max(below);
        if below.abs() > BACK_WITHIN_M {
            back_after_s = world.time_s();
        }
    }
    Response {
        dip_m,
        back_after_s,
        offset_m: hover_z - world.system().drone_position_m().z,
    }
}

/// Whether a response is what the research supports.
fn judge(r: &Response) -> Result<(), String> {
    let mut wrong = Vec::new();
    if !(DIP_M.0..=DIP_M.1).contains(&r.dip_m) {
        wrong.push(format!(
            "dips {:.1} cm, not {:.0}-{:.0}",
            r.dip_m * 100.0,
            DIP_M.0 * 100.0,
            DIP_M.1 * 100.0
        ));
    }
    if !(BACK_AFTER_S.0..=BACK_AFTER_S.1).contains(&r.back_after_s) {
        wrong.push(format!(
            "back within 2 cm after {:.2} s, not {}-{} s",
            r.back_after_s, BACK_AFTER_S.0, BACK_AFTER_S.1
        ));
    }
    if r.offset_m.abs() > LASTING_OFFSET_M {
        wrong.push(format!(
            "{:.1} cm off after {FLIGHT_S} s",
            r.offset_m * 100.0
        ));
    }
    if wrong.is_empty() {
        Ok(())
    } else {
        Err(wrong.join("; "))
    }
}

#[test]
fn a_load_attached_at_hover_dips_and_recovers_at_every_corner_of_the_lab() {
    let lab = every_drone();
    let hold = lab
        .drone
        .height_hold
        .clone()
        .expect("the realistic lab holds height");
    let tau = bounds(lab.drone.vertical_time_constant_s.as_ref().unwrap());
    let accel = bounds(&lab.drone.max_vertical_accel_mps2);
    let scale = bounds(&hold.velocity_gains_scale);
    let delay = bounds(&hold.reaction_delay_s);
    let thrust = bounds(&lab.drone.thrust_beyond_hover_fraction_of_g);
    let mut corners = Vec::new();
    for tau_s in [tau.0, tau.1] {
        for accel_mps2 in [accel.0, accel.1] {
            for scale in [scale.0, scale.1] {
                for delay_s in [delay.0, delay.1] {
                    for thrust_g in [thrust.0, thrust.1] {
                        corners.push((tau_s, accel_mps2, scale, delay_s, thrust_g));
                    }
                }
            }
        }
    }
    let mut failures = Vec::new();
    for (tau_s, accel_mps2, scale, delay_s, thrust_g) in corners {
        let mut s = lab.clone();
        s.drone.vertical_time_constant_s = Some(Param::Fixed(tau_s));
        s.drone.max_vertical_accel_mps2 = Param::Fixed(accel_mps2);
        s.drone.thrust_beyond_hover_fraction_of_g = Param::Fixed(thrust_g);
        s.drone.height_hold = Some(HeightHoldConfig {
            velocity_gains_scale: Param::Fixed(scale),
            reaction_delay_s: Param::Fixed(delay_s),
            ..hold.clone()
        });
        let r = attach_at_hover(s);
        println!(
            "τ {tau_s} s, limit {accel_mps2} m/s², scale {scale}, delay {delay_s} s, \
             thrust {thrust_g} g: dip {:.1} cm, back within 2 cm after {:.2} s, \
             offset {:.2} cm",
            r.dip_m * 100.0,
            r.back_after_s,
            r.offset_m * 100.0
        );
        if let Err(why) = judge(&r) {
            failures.push(format!(
                "τ {tau_s}, limit {accel_mps2}, scale {scale}, delay {delay_s}, \
                 thrust {thrust_g}: {why}"
            ));
        }
    }
    assert!(failures.is_empty(), "{failures:#?}");
}

/// The thrust beyond hover bounds the load the hold can carry: 50 g on the 80 g drone needs
/// 0.625 g of it, so at the range's low end (0.5 g) the drone sinks until the load rests on the
/// floor, at its high end (0.75 g) it dips and comes back.
#[test]
fn a_load_heavier_than_the_thrust_beyond_hover_brings_the_drone_down() {
    let lab = Scenario::realistic();
    let (low_g, high_g) = bounds(&lab.drone.thrust_beyond_hover_fraction_of_g);
    let heavy_kg = 0.050;
    let needed_g = heavy_kg / lab.drone.mass_kg.value();
    assert!(
        low_g < needed_g && needed_g < high_g,
        "{low_g} {needed_g} {high_g}"
    );
    let with = |thrust_g: f64| {
        let mut s = lab.clone();
        s.drone.thrust_beyond_hover_fraction_of_g = Param::Fixed(thrust_g);
        attach_load_at_hover(s, heavy_kg)
    };
    let weak = with(low_g);
    let strong = with(high_g);
    println!("thrust {low_g} g: {weak:?}; thrust {high_g} g: {strong:?}");
    // Short of thrust, the drone keeps sinking until the load rests on the floor (about 1 m
    // down): far more than the hold's whole dip range, and still there at the end.
    assert!(weak.offset_m > 0.5, "{weak:?}");
    assert!(strong.offset_m.abs() < LASTING_OFFSET_M, "{strong:?}");
}

#[test]
fn the_first_waves_climb_rate_loop_sinks_for_good_and_fails_the_same_check() {
    let mut s = Scenario::realistic();
    s.drone.height_hold = None;
    s.drone.vertical_integral_gain_per_s2 = Param::Fixed(6.0);
    let r = attach_at_hover(s);
    println!(
        "climb-rate loop: dip {:.1} cm, offset {:.1} cm after {FLIGHT_S} s",
        r.dip_m * 100.0,
        r.offset_m * 100.0
    );
    let why = judge(&r).expect_err("the check catches a loop that holds no height");
    assert!(why.contains("off after"), "{why}");
    // It sinks, and stays sunk: the lasting offset is most of the dip.
    assert!(r.offset_m > 0.8 * r.dip_m, "{r:?}");
}

#[test]
fn a_commanded_climb_moves_the_held_height_and_a_zero_stick_holds_it() {
    let mut s = Scenario::realistic();
    s.drone.drift_std_mps = Param::Fixed(0.0);
    s.drone.velocity_noise_std_mps = Param::Fixed(0.0);
    s.seed = 7;
    let mut world = World::new(&s);
    let z0 = world.system().drone_position_m().z;
    // One second of a 0.25 m/s climb command, then the stick at zero.
    world.command_velocity(skyhook_physics::Vec3::new(0.0, 0.0, 0.25));
    world.advance_to(1.0);
    world.command_velocity(skyhook_physics::Vec3::zeros());
    world.advance_to(8.0);
    let climbed = world.system().drone_position_m().z - z0;
    let setpoint = world.system().inner_loop.height_setpoint_m().unwrap() - z0;
    // The reference model integrates the commanded climb: 0.25 m/s for 1 s times the episode's
    // m/s flown per commanded m/s.
    let gain = world.params.inner_loop.vertical.command_gain();
    assert!(
        // To a physics step (1 ms) of the pulse's length.
        (setpoint - 0.25 * gain).abs() < 0.25 * gain * 1e-3 + 1e-9,
        "set-point {setpoint} m"
    );
    assert!((climbed - setpoint).abs() < 1e-3, "climbed {climbed} m");
    world.advance_to(14.0);
    let held = world.system().drone_position_m().z - z0;
    assert!((held - climbed).abs() < 1e-4, "held {held} m");
}

/// The thrust beyond hover bounds everything the vertical axis asks at once, not each part
/// alone: with a load that takes most of it for the trim, a full-stick climb gets only what is
/// left. The bound is Newton's: the motors give the drone of mass m at most (1 + margin) m g,
/// so the centre of mass of drone and load (M with the load) rises at most at
/// (margin m − (M − m)) g / M; drag, the cable and the swing's damping are internal or act
/// against the climb. Clamping the trim, the climb and the corrections one by one instead lets
/// the drone climb at the stick's full acceleration, far past it.
#[test]
fn the_thrust_beyond_hover_bounds_a_climb_with_a_load_trimmed_for() {
    let mut s = Scenario::realistic();
    s.drone.drift_std_mps = Param::Fixed(0.0);
    s.drone.velocity_noise_std_mps = Param::Fixed(0.0);
    s.wind.gust_std_mps = Param::Fixed(0.0);
    s.wind.mean_mps = [Param::Fixed(0.0), Param::Fixed(0.0), Param::Fixed(0.0)];
    let margin_g = 0.5;
    s.drone.thrust_beyond_hover_fraction_of_g = Param::Fixed(margin_g);
    s.drone.max_vertical_accel_mps2 = Param::Fixed(3.0);
    s.seed = 3;
    let start = s.drone.start_position_m.map(|p| p.value());
    s.payloads = vec![PayloadConfig {
        mass_kg: Param::Fixed(0.037),
        radius_m: Param::Fixed(0.0125),
        attached: true,
        position_m: start.map(Param::Fixed),
        colour_bgr: [60, 170, 40],
        hangs_below_magnet: true,
    }];
    let mut world = World::new(&s);
    let g = world.params.bodies.gravity_mps2;
    let drone_kg = world.params.bodies.drone_mass_kg;
    let load_kg = world.system().bob_mass_kg();
    let total_kg = drone_kg + load_kg;
    let com_z = |w: &World| {
        let sys = w.system();
        (drone_kg * sys.drone_position_m().z + load_kg * sys.bob_position_m().z) / total_kg
    };
    let com_climb = |w: &World| {
        let sys = w.system();
        (drone_kg * sys.drone_velocity_mps().z + load_kg * sys.bob_velocity_mps().z) / total_kg
    };
    // Trimmed for the load, the drone holds its height.
    world.advance_to(3.0);
    let (z0, v0) = (com_z(&world), com_climb(&world));
    assert!(v0.abs() < 1e-3, "settled at hover: {v0} m/s");
    let left_mps2 = (margin_g * drone_kg - load_kg) * g / total_kg;
    assert!(
        left_mps2 > 0.0 && left_mps2 < 0.05 * 3.0,
        "the load leaves {left_mps2} m/s²"
    );
    world.command_velocity(skyhook_physics::Vec3::new(0.0, 0.0, 1.0));
    let climb_s = 1.0;
    world.advance_to(3.0 + climb_s);
    let climbed_m = com_z(&world) - z0;
    let bound_m = v0.abs() * climb_s + 0.5 * left_mps2 * climb_s * climb_s;
    println!("climbed {climbed_m:.4} m in {climb_s} s; Newton's bound {bound_m:.4} m");
    assert!(climbed_m > 0.0, "it climbs: {climbed_m} m");
    // The integration's own error is far below a millimetre over a second at 1 ms steps.
    assert!(climbed_m <= bound_m + 1e-3, "climbed {climbed_m} m");
}
