//! Sim flights for the model's tests.

use skyhook_model::{Dataset, Recording};
use skyhook_physics::scenario::Scenario;

/// `minutes` of random-pilot flight with a `cable_length_m` cable in the simple lab.
pub fn sim_recording(cable_length_m: f64, minutes: f64, seed: u64) -> Recording {
    skyhook_planner::simulated::random_pilot_recording(
        &Scenario::simple(),
        cable_length_m,
        minutes,
        seed,
        skyhook_planner::random_pilot::PilotBounds::simple_lab(),
    )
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
