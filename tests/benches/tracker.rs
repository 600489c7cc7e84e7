//! Time to track the payload in one 640x480 frame rendered by the simulator.

use criterion::{criterion_group, criterion_main, Criterion};
use rand::SeedableRng;
use skyhook_physics::scenario::Scenario;
use skyhook_physics::world::World;
use skyhook_vision::tracker::{Tracker, TrackerConfig};

fn tracker(c: &mut Criterion) {
    let scenario = Scenario::simple();
    let mut world = World::new(&scenario);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
    let mut renderer = world.renderer().unwrap();
    let frame = renderer
        .render(&world.scene(), 1.0, &mut rng)
        .unwrap()
        .clone();
    let mut tracker = Tracker::new(TrackerConfig::default()).unwrap();
    opencv::core::set_num_threads(1).unwrap();
    c.bench_function("tracker 640x480, one thread", |b| {
        b.iter(|| tracker.detect(&frame).unwrap())
    });
}

criterion_group!(benches, tracker);
criterion_main!(benches);
