//! Sim flights for the model's tests: the random pilot flying the simulator in process.

use rand::SeedableRng;
use skyhook_model::{Dataset, Recording, TaskLabel};
use skyhook_planner::random_pilot::{PilotBounds, RandomPilot};
use skyhook_sim::scenario::{Param, Scenario};

/// `minutes` of random-pilot flight with a `cable_length_m` cable, from `seed`.
pub fn sim_recording(cable_length_m: f64, minutes: f64, seed: u64) -> Recording {
    let mut scenario = Scenario::default_scenario();
    scenario.seed = seed;
    scenario.cable.length_m = Param::Fixed(cable_length_m);
    let period_s = 1.0 / scenario.physics.control_rate_hz;
    let ticks = (minutes * 60.0 / period_s).round() as u64;
    let mut pilot = RandomPilot::new(PilotBounds::default());
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ 0x5eed);
    let flight = skyhook_sim::offline::fly(&scenario, ticks, |_, state| match state {
        Some(s) => pilot.command(s, &mut rng),
        None => skyhook_msgs::Velocity3::ZERO,
    });
    let mut recording = Recording::new(
        TaskLabel::for_cable(cable_length_m),
        period_s,
        "test: offline sim flight",
    );
    for (tick, s, a, next) in skyhook_sim::offline::transitions(&flight) {
        recording.push_transition(tick, s.to_array(), a.to_array(), next.to_array());
    }
    recording
}

pub fn dataset(recordings: Vec<Recording>) -> Dataset {
    Dataset::from_recordings(
        recordings
            .into_iter()
            .enumerate()
            .map(|(i, r)| (format!("memory-{i}.npz").into(), r))
            .collect(),
    )
    .expect("valid recordings")
}
