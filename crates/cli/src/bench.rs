//! `skyhook bench <part>`: the one entry point for performance figures. Each figure is one
//! `name: value unit` line, so runs can be compared with a diff.

use std::time::{Duration, Instant};

use anyhow::Context;
use skyhook_bus::{unix_time_ns, Bus, BusArgs, ClockMode, ClockRole, Delivery};
use skyhook_msgs::keys::{CAMERA_FRAME, STATE};
use skyhook_msgs::*;

pub fn figure(name: &str, value: f64, unit: &str) {
    println!("{name}: {value:.3} {unit}");
}

use skyhook_experiments::report::nearest_rank_percentile;

fn percentile(sorted: &[f64], p: f64) -> f64 {
    nearest_rank_percentile(sorted, p).unwrap_or(f64::NAN)
}

const BENCH_DRONE: &str = "bench";

/// Publishes `count` state-sized and frame-sized messages from a child process to this one,
/// and reports the publish-to-receive latency (both processes read the same system clock).
/// The topology is a deployment's: a hub, and two peer nodes joined through it.
pub async fn bus(state_count: usize, frame_count: usize) -> anyhow::Result<()> {
    let endpoint = skyhook_launch::free_loopback_endpoint()?;
    let hub = skyhook_launch::open_hub(&endpoint, std::path::Path::new("")).await?;
    let drone = DroneId::new(BENCH_DRONE)?;
    let args = BusArgs::connecting_to(drone.clone(), &endpoint, ClockMode::Wall);
    let bus = Bus::open(&args, "bench-receiver", ClockRole::Owner).await?;
    let mut states = bus
        .subscriber(
            STATE,
            Delivery::Fifo {
                capacity: state_count + 16,
            },
        )
        .await?;
    let mut frames = bus
        .subscriber(
            CAMERA_FRAME,
            Delivery::Fifo {
                capacity: frame_count + 16,
            },
        )
        .await?;

    let exe = std::env::current_exe()?;
    let mut child = tokio::process::Command::new(exe)
        .args([
            "bench",
            "bus-publisher",
            "--state-count",
            &state_count.to_string(),
            "--frame-count",
            &frame_count.to_string(),
        ])
        .env("SKYHOOK_CONNECT", &endpoint)
        .env("SKYHOOK_DRONE", BENCH_DRONE)
        .kill_on_drop(true)
        .spawn()
        .context("starting the publishing process")?;

    let mut state_ms = Vec::with_capacity(state_count);
    let mut frame_ms = Vec::with_capacity(frame_count);
    let deadline = Duration::from_secs(60);
    let started = Instant::now();
    while (state_ms.len() < state_count || frame_ms.len() < frame_count)
        && started.elapsed() < deadline
    {
        tokio::select! {
            Some(r) = states.recv() => state_ms.push((unix_time_ns() as f64 - r.message.header.stamp.wall_time_ns as f64) / 1e6),
            Some(r) = frames.recv() => frame_ms.push((unix_time_ns() as f64 - r.message.header.stamp.wall_time_ns as f64) / 1e6),
            _ = tokio::time::sleep(Duration::from_secs(1)) => {}
        }
    }
    let status = child.wait().await?;
    anyhow::ensure!(status.success(), "the publishing process failed: {status}");
    for (name, mut samples, total) in [
        ("state", state_ms, state_count),
        ("frame", frame_ms, frame_count),
    ] {
        samples.sort_by(f64::total_cmp);
        figure(
            &format!("bus.{name}.latency_p50"),
            percentile(&samples, 50.0),
            "ms",
        );
        figure(
            &format!("bus.{name}.latency_p99"),
            percentile(&samples, 99.0),
            "ms",
        );
        figure(
            &format!("bus.{name}.received"),
            samples.len() as f64 / total as f64 * 100.0,
            "%",
        );
    }
    bus.close().await;
    let _ = hub.close().await;
    Ok(())
}

/// The other end of [`bus`]: a separate process publishing at a steady rate.
pub async fn bus_publisher(state_count: usize, frame_count: usize) -> anyhow::Result<()> {
    let endpoint = std::env::var("SKYHOOK_CONNECT").context("SKYHOOK_CONNECT names the hub")?;
    let args = BusArgs::connecting_to(DroneId::new(BENCH_DRONE)?, &endpoint, ClockMode::Wall);
    let bus = Bus::open(&args, "bench-publisher", ClockRole::Owner).await?;
    let states = bus.publisher(STATE).await?;
    let frames = bus.publisher(CAMERA_FRAME).await?;
    anyhow::ensure!(
        states.wait_for_subscribers(Duration::from_secs(10)).await,
        "no receiver for states"
    );
    anyhow::ensure!(
        frames.wait_for_subscribers(Duration::from_secs(10)).await,
        "no receiver for frames"
    );
    // A moment for the subscriber's declarations to settle on both paths.
    tokio::time::sleep(Duration::from_millis(300)).await;
    let observation = PayloadObservation {
        header: Header::default(),
        tick: 0,
        frame_seq: 0,
        frame_stamp: Stamp::default(),
        valid: true,
        state: PayloadState {
            u_frac: 0.5,
            v_frac: 0.35,
            area_frac: 7.5e-4,
        },
        u_px: 320.0,
        v_px: 168.0,
        area_px2: 229.0,
        image_width: 640,
        image_height: 480,
    };
    let frame = CameraFrame {
        header: Header::default(),
        tick: 0,
        width: 640,
        height: 480,
        encoding: PixelEncoding::Bgr8,
        stride_bytes: 640 * 3,
        data: vec![128; 640 * 480 * 3],
    };
    // States at 100 Hz, frames at 30 Hz, interleaved as in a flight.
    let mut sent_frames = 0;
    for i in 0..state_count.max(frame_count * 10 / 3) {
        if i < state_count {
            states.publish(observation.clone()).await?;
        }
        if i % 10 < 3 && sent_frames < frame_count {
            frames.publish(frame.clone()).await?;
            sent_frames += 1;
        }
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    tokio::time::sleep(Duration::from_millis(500)).await;
    bus.close().await;
    Ok(())
}

/// Physics steps per second, real-time factor and frames rendered per second.
pub fn sim(seconds: f64, frames: usize) -> anyhow::Result<()> {
    use skyhook_physics::camera::Renderer;
    use skyhook_physics::scenario::Scenario;
    use skyhook_physics::world::World;
    use skyhook_physics::Vec3;

    let scenario = Scenario::default_scenario();
    let mut world = World::new(&scenario);
    let steps = (seconds / world.dt_s()).round() as usize;
    let started = Instant::now();
    for i in 0..steps {
        if i % 250 == 0 {
            let t = world.time_s();
            world.command_velocity(Vec3::new(
                0.4 * (t * 0.9).sin(),
                0.1 * (t * 0.5).cos(),
                0.2 * (t * 1.7).sin(),
            ));
        }
        world.step();
    }
    let elapsed = started.elapsed().as_secs_f64();
    let steps_per_s = steps as f64 / elapsed;
    figure("sim.physics.steps_per_second", steps_per_s, "steps/s");
    figure(
        "sim.physics.real_time_factor",
        steps_per_s * world.dt_s(),
        "x",
    );
    figure("sim.physics.rate", 1.0 / world.dt_s(), "Hz");

    let mut rng = <rand_chacha::ChaCha8Rng as rand::SeedableRng>::seed_from_u64(1);
    let mut renderer = world.renderer()?;
    let scene = world.scene();
    let started = Instant::now();
    for _ in 0..frames {
        renderer.render(&scene, 1.0, &mut rng)?;
    }
    let per_s = frames as f64 / started.elapsed().as_secs_f64();
    figure("sim.render.frames_per_second", per_s, "frames/s");
    let mut blurred = Renderer::new(
        world.camera.clone(),
        world.params.camera.noise_std.value(),
        0.02,
        &mut rng,
    )?;
    let mut moving = scene.clone();
    for s in &mut moving.spheres {
        s.velocity_mps = Vec3::new(0.8, 0.0, 0.3);
    }
    let started = Instant::now();
    for _ in 0..frames {
        blurred.render(&moving, 1.0, &mut rng)?;
    }
    figure(
        "sim.render.motion_blur_frames_per_second",
        frames as f64 / started.elapsed().as_secs_f64(),
        "frames/s",
    );
    Ok(())
}

/// Time to track the payload in one 640x480 frame, on one thread and on all.
pub fn vision(frames: usize) -> anyhow::Result<()> {
    use skyhook_physics::scenario::Scenario;
    use skyhook_physics::world::World;
    use skyhook_vision::tracker::{Tracker, TrackerConfig};

    let scenario = Scenario::default_scenario();
    let mut world = World::new(&scenario);
    let mut rng = <rand_chacha::ChaCha8Rng as rand::SeedableRng>::seed_from_u64(1);
    let mut renderer = world.renderer()?;
    let frame = renderer.render(&world.scene(), 1.0, &mut rng)?.clone();
    let mut tracker = Tracker::new(TrackerConfig::default())?;
    anyhow::ensure!(
        tracker.detect(&frame)?.is_some(),
        "the benchmark frame has no payload in it"
    );
    let default_threads = opencv::core::get_num_threads()?;
    for (label, threads) in [("one_thread", 1), ("all_threads", default_threads)] {
        opencv::core::set_num_threads(threads)?;
        for _ in 0..20 {
            tracker.detect(&frame)?;
        }
        let mut ms = Vec::with_capacity(frames);
        for _ in 0..frames {
            let started = Instant::now();
            tracker.detect(&frame)?;
            ms.push(started.elapsed().as_secs_f64() * 1e3);
        }
        ms.sort_by(f64::total_cmp);
        figure(
            &format!("vision.tracker.{label}.time_per_frame_p50"),
            percentile(&ms, 50.0),
            "ms",
        );
        figure(
            &format!("vision.tracker.{label}.time_per_frame_p99"),
            percentile(&ms, 99.0),
            "ms",
        );
    }
    opencv::core::set_num_threads(default_threads)?;
    Ok(())
}

/// Training throughput and time to the holdout plateau of the paper-size latent model on a
/// `transitions`-row dataset of simulated 18 cm and 30 cm flights, and the time of one
/// test-time gradient step for 50, 200 and 1,000 transitions.
pub fn model(transitions: usize, max_epochs: usize, seed: u64) -> anyhow::Result<()> {
    use skyhook_model::{ModelConfig, Variant};

    anyhow::ensure!(transitions >= 2000, "--transitions must be at least 2000");
    let scenario = skyhook_physics::scenario::Scenario::default_scenario();
    let started = Instant::now();
    let dataset = two_cable_dataset(&scenario, transitions, seed)?;
    figure(
        "model.data.transitions",
        dataset.transitions() as f64,
        "transitions",
    );
    figure(
        "model.data.simulate_s",
        started.elapsed().as_secs_f64(),
        "s",
    );

    let config = ModelConfig::paper(Variant::Latent);
    let model = train_and_report(&dataset, &config, max_epochs, seed, started)?;
    report_test_time_steps(&model, &dataset.tasks[1], &config)
}

/// Random-pilot flights of at most `transitions / 2` steps each on an 18 cm and on a 30 cm
/// cable (seeds `seed` and `seed + 1`), as one dataset.
fn two_cable_dataset(
    scenario: &skyhook_physics::scenario::Scenario,
    transitions: usize,
    seed: u64,
) -> anyhow::Result<skyhook_model::Dataset> {
    // Fly half again as long as needed (out-of-view ticks give no transition), then trim.
    let per_task = transitions / 2;
    let per_task_minutes = 1.5 * per_task as f64 / scenario.physics.control_rate_hz / 60.0;
    let recordings: Vec<(std::path::PathBuf, skyhook_model::Recording)> = [0.18, 0.30]
        .iter()
        .enumerate()
        .map(|(i, cable)| {
            let mut r = skyhook_planner::simulated::random_pilot_recording(
                scenario,
                *cable,
                per_task_minutes,
                seed + i as u64,
                skyhook_planner::random_pilot::PilotBounds::default(),
            );
            r.steps.truncate(per_task);
            (format!("bench-{i}.npz").into(), r)
        })
        .collect();
    Ok(skyhook_model::Dataset::from_recordings(recordings)?)
}

/// Trains `config` on `dataset` for up to `max_epochs` with a progress bar, and prints the
/// training figures: throughput, epochs, and the times to the best holdout epoch and to the
/// early stop (the latter counted from `started`, so it includes the data generation).
fn train_and_report(
    dataset: &skyhook_model::Dataset,
    config: &skyhook_model::ModelConfig,
    max_epochs: usize,
    seed: u64,
    started: Instant,
) -> anyhow::Result<skyhook_model::DynamicsModel> {
    let options = skyhook_model::TrainConfig {
        max_epochs,
        seed,
        ..skyhook_model::TrainConfig::default()
    };
    let bar = indicatif::ProgressBar::new(max_epochs as u64);
    let mut rates = Vec::new();
    let mut best_at = Duration::ZERO;
    let model = skyhook_model::train(dataset, config, &options, |r| {
        rates.push(r.transitions_per_s);
        if r.holdout_nll <= r.best_holdout_nll {
            best_at = r.elapsed;
        }
        bar.set_position(r.epoch as u64);
        bar.set_message(format!("holdout {:.4}", r.holdout_nll));
    })?;
    let total = started.elapsed();
    bar.finish_and_clear();
    rates.sort_by(f64::total_cmp);
    let steps_per_s = percentile(&rates, 50.0) / (config.members * options.batch_size) as f64;
    figure(
        "model.train.throughput_p50",
        percentile(&rates, 50.0),
        "member-rows/s (5 members x 256 rows per Adam step)",
    );
    figure("model.train.steps_per_s_p50", steps_per_s, "Adam steps/s");
    figure(
        "model.train.epochs",
        model.training.epochs_run as f64,
        "epochs",
    );
    figure(
        "model.train.best_epoch",
        model.training.best_epoch as f64,
        "epoch",
    );
    figure("model.train.time_to_best_s", best_at.as_secs_f64(), "s");
    figure(
        "model.train.time_to_early_stop_s",
        total.as_secs_f64(),
        "s (incl. data generation)",
    );
    Ok(model)
}

/// Prints the p50 time of one test-time gradient step on the first 50, 200 and 1,000
/// transitions of `task`, over 7 inferences from the prior (40 steps each, 10 for 1,000
/// transitions).
fn report_test_time_steps(
    model: &skyhook_model::DynamicsModel,
    task: &skyhook_model::dataset::Task,
    config: &skyhook_model::ModelConfig,
) -> anyhow::Result<()> {
    use skyhook_model::inference::{Budget, InferenceOptions, TestTransition};
    use skyhook_model::Posterior;

    for n in [50usize, 200, 1000] {
        let test: Vec<TestTransition> = (0..n)
            .map(|i| TestTransition::from_steps(&task.steps, i, config.history_steps))
            .collect();
        let data = model.test_time_data(&test)?;
        let opts = InferenceOptions::default();
        let mut per_step = Vec::new();
        for rep in 0..7 {
            let steps = if n >= 1000 { 10 } else { 40 };
            let t = Instant::now();
            model.infer_posterior(
                &data,
                &Posterior::prior(1),
                Budget::Steps(steps),
                &InferenceOptions {
                    seed: rep,
                    ..opts.clone()
                },
            )?;
            per_step.push(t.elapsed().as_secs_f64() * 1e3 / steps as f64);
        }
        per_step.sort_by(f64::total_cmp);
        figure(
            &format!("model.test_time_step.{n}_p50"),
            percentile(&per_step, 50.0),
            "ms",
        );
    }
    Ok(())
}

/// A small model of `config`'s shape trained briefly on a simulated flight: plan times do not
/// depend on the weights.
fn bench_model(
    dataset: &skyhook_model::Dataset,
    config: &skyhook_model::ModelConfig,
) -> anyhow::Result<skyhook_model::DynamicsModel> {
    let options = skyhook_model::TrainConfig {
        max_epochs: 2,
        ..skyhook_model::TrainConfig::default()
    };
    Ok(skyhook_model::train(dataset, config, &options, |_| {})?)
}

/// Plan times (ms, sorted) of `plans` CEM plans after 3 untimed ones, from states of
/// `steps` toward the circle's first waypoints.
fn plan_times(
    model: std::sync::Arc<skyhook_model::DynamicsModel>,
    config: &skyhook_planner::mpc::CemConfig,
    steps: &[skyhook_model::Step],
    plans: usize,
) -> anyhow::Result<Vec<f64>> {
    use skyhook_planner::reference::PathShape;
    let dz = model.dynamics_variable_dim();
    let mut cem = skyhook_planner::mpc::CemPlanner::new(model, config.clone())?;
    let goals: Vec<_> = PathShape::Circle.waypoints()[..config.horizon].to_vec();
    let posterior = skyhook_model::Posterior {
        mean: vec![0.5; dz],
        std: vec![0.2; dz],
    };
    let mut rng = <rand_chacha::ChaCha8Rng as rand::SeedableRng>::seed_from_u64(0);
    let mut times = Vec::with_capacity(plans);
    for i in 0..plans + 3 {
        let s = &steps[(i * 7) % steps.len()];
        let state = skyhook_msgs::PayloadState::from_array(s.state);
        let t = Instant::now();
        cem.plan(&state, &[], &goals, &posterior, &mut rng)?;
        if i >= 3 {
            times.push(t.elapsed().as_secs_f64() * 1e3);
        }
    }
    times.sort_by(f64::total_cmp);
    Ok(times)
}

/// Throughput of one hidden layer on the planner's shapes: every member's 200 rows (50
/// samples × 4 particles) through a `width`×`width` SiLU layer, in the planner's 100-row work
/// items across the thread pool, timed over repeated passes.
fn hidden_layer_gflops(kernel: skyhook_model::Kernel, config: &skyhook_model::ModelConfig) -> f64 {
    use rayon::prelude::*;
    use skyhook_dense::{Activation, DenseLayer};
    let (members, width, rows, item_rows) = (config.members, config.hidden_width, 200, 100);
    let weights: Vec<f32> = (0..members * width * width)
        .map(|i| ((i * 7919 % 1000) as f32 - 500.0) * 1e-4)
        .collect();
    let layer = DenseLayer::new(width, width, weights, vec![0.01; members * width]);
    let x: Vec<f32> = (0..members * rows * width)
        .map(|i| ((i * 104_729 % 1000) as f32 - 500.0) * 1e-3)
        .collect();
    let stride = layer.padded_width();
    let items: Vec<(usize, usize)> = (0..members)
        .flat_map(|m| (0..rows / item_rows).map(move |k| (m, k * item_rows)))
        .collect();
    let mut outs = vec![vec![0.0f32; item_rows * stride]; items.len()];
    let pass = |outs: &mut Vec<Vec<f32>>| {
        outs.par_iter_mut().zip(&items).for_each(|(out, &(m, r0))| {
            let x = &x[(m * rows + r0) * width..(m * rows + r0 + item_rows) * width];
            layer.apply(
                kernel,
                m,
                x,
                width,
                item_rows,
                std::slice::from_ref(&(0..width)),
                None,
                Activation::Silu,
                out,
                stride,
            );
        });
    };
    pass(&mut outs);
    let passes = 400;
    let started = Instant::now();
    for _ in 0..passes {
        pass(&mut outs);
    }
    std::hint::black_box(&outs);
    let flops = (passes * members * rows * width * width * 2) as f64;
    flops / started.elapsed().as_secs_f64() / 1e9
}

/// Member-rows through the network per plan.
fn member_rows(c: &skyhook_planner::mpc::CemConfig) -> usize {
    c.samples * c.particles * c.horizon * c.iterations
}

/// Times of CEM plans over the paper-size latent ensemble (5 members × 4×200; its weights
/// after a short training on simulated flights: the time does not depend on them) on each
/// kernel this CPU runs, against the CPU's measured multiply-add peak; the authors'
/// one-network configuration; the largest population that plans within 50 ms at p99; and one
/// oracle plan over the simulator.
pub fn planner(plans: usize, cem_file: Option<&std::path::Path>) -> anyhow::Result<()> {
    use skyhook_model::{Kernel, ModelConfig, Variant};

    anyhow::ensure!(plans >= 1, "--plans must be at least 1");
    let scenario = skyhook_physics::scenario::Scenario::default_scenario();
    let recording = skyhook_planner::simulated::random_pilot_recording(
        &scenario,
        0.30,
        2.0,
        0,
        skyhook_planner::random_pilot::PilotBounds::default(),
    );
    let dataset = skyhook_model::Dataset::from_recordings(vec![("bench.npz".into(), recording)])?;
    let steps = &dataset.tasks[0].steps;
    let paper = ModelConfig::paper(Variant::Latent);
    let model = bench_model(&dataset, &paper)?;
    let config = cem_config(cem_file)?;
    let rows = member_rows(&config);
    let flop_per_plan = rows * flops_per_member_row(&paper);
    figure("planner.cem.rows_per_plan", rows as f64, "member-rows");
    figure(
        "planner.cem.gflop_per_plan",
        flop_per_plan as f64 / 1e9,
        "GFLOP (every input column; the planner skips the real past's)",
    );
    let detected = Kernel::detect();
    println!("planner.kernel: {}", detected.name());
    report_fma_peak_and_hidden_layer(detected, &paper);
    println!(
        "planner.cem.bf16: not built (no bf16 path; this CPU's AMX/AVX-512 BF16: {})",
        if cpu_has_bf16() { "present" } else { "absent" }
    );
    let mut model =
        report_plan_times_per_kernel(model, &config, steps, plans, detected, flop_per_plan)?;
    model.set_kernel(detected)?;
    let model = std::sync::Arc::new(model);
    report_one_network_plan_times(&dataset, &paper, &config, steps, plans)?;
    report_largest_population_within_budget(&model, &config, steps, plans)?;
    report_oracle_plan_time(&scenario, config, plans)
}

/// The CEM settings in the TOML file `cem_file`, or the defaults without one.
fn cem_config(
    cem_file: Option<&std::path::Path>,
) -> anyhow::Result<skyhook_planner::mpc::CemConfig> {
    Ok(match cem_file {
        Some(p) => toml::from_str(
            &std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?,
        )
        .with_context(|| format!("CEM settings {}", p.display()))?,
        None => skyhook_planner::mpc::CemConfig::default(),
    })
}

/// Floating-point operations per member-row through `config`'s network, every input column
/// counted: two per multiply-add, and the layers' d_in × d_out multiply-adds.
fn flops_per_member_row(config: &skyhook_model::ModelConfig) -> usize {
    let layout = config.layout();
    let widths: Vec<usize> = std::iter::once(layout.input_dim())
        .chain(std::iter::repeat_n(
            config.hidden_width,
            config.hidden_layers,
        ))
        .chain(std::iter::once(6))
        .collect();
    widths.windows(2).map(|w| 2 * w[0] * w[1]).sum()
}

/// Prints one core's measured multiply-add peak on `kernel`, that peak times the threads, and
/// one hidden layer's throughput as a share of the latter. The peak is measured once and both
/// figures use it; a kernel with no vector peak to measure (the portable one) prints neither.
fn report_fma_peak_and_hidden_layer(
    kernel: skyhook_model::Kernel,
    paper: &skyhook_model::ModelConfig,
) {
    let Some(peak_one_core_gflops) = skyhook_dense::fma_peak_gflops(kernel, 300) else {
        return;
    };
    let threads = rayon::current_num_threads();
    let peak_all_cores_gflops = peak_one_core_gflops * threads as f64;
    figure("planner.fma_peak_one_core", peak_one_core_gflops, "GFLOP/s");
    figure(
        "planner.fma_peak_all_cores",
        peak_all_cores_gflops,
        &format!("GFLOP/s ({threads} threads, one core's × threads)"),
    );
    let gflops = hidden_layer_gflops(kernel, paper);
    figure(
        "planner.kernel.hidden_layer",
        gflops,
        &format!(
            "GFLOP/s ({:.0} % of the FMA peak; {} members x 200 rows x {w}x{w}, SiLU, in 100-row items on all threads)",
            100.0 * gflops / peak_all_cores_gflops,
            paper.members,
            w = paper.hidden_width
        ),
    );
}

/// Prints the plan times and whole-plan throughput of `model` under `config` on each kernel
/// this CPU runs (and says which it does not), and the planner's own plan times: those on
/// `detected`, the kernel it runs on. Gives the model back, its kernel the last one timed.
fn report_plan_times_per_kernel(
    mut model: skyhook_model::DynamicsModel,
    config: &skyhook_planner::mpc::CemConfig,
    steps: &[skyhook_model::Step],
    plans: usize,
    detected: skyhook_model::Kernel,
    flop_per_plan: usize,
) -> anyhow::Result<skyhook_model::DynamicsModel> {
    use skyhook_model::Kernel;
    for kernel in [Kernel::Avx2Fma, Kernel::Portable] {
        if !kernel.available() {
            println!("planner.cem.{}: not available on this CPU", kernel.name());
            continue;
        }
        model.set_kernel(kernel)?;
        let shared = std::sync::Arc::new(model);
        let times = plan_times(shared.clone(), config, steps, plans)?;
        model = std::sync::Arc::try_unwrap(shared).expect("the planner is gone");
        let name = kernel.name().replace('-', "_");
        let p50 = percentile(&times, 50.0);
        figure(&format!("planner.cem.{name}.plan_p50"), p50, "ms");
        figure(
            &format!("planner.cem.{name}.plan_p99"),
            percentile(&times, 99.0),
            "ms",
        );
        figure(
            &format!("planner.cem.{name}.throughput"),
            flop_per_plan as f64 / p50 / 1e6,
            "GFLOP/s at p50 (whole plan)",
        );
        if kernel == detected {
            // The planner's own figures: the kernel it runs on.
            figure("planner.cem.plan_p50", p50, "ms");
            figure("planner.cem.plan_p99", percentile(&times, 99.0), "ms");
        }
    }
    Ok(model)
}

/// Prints the plan times of the authors' configuration: one deterministic network of 3×200,
/// no particles, `config`'s population otherwise.
fn report_one_network_plan_times(
    dataset: &skyhook_model::Dataset,
    paper: &skyhook_model::ModelConfig,
    config: &skyhook_planner::mpc::CemConfig,
    steps: &[skyhook_model::Step],
    plans: usize,
) -> anyhow::Result<()> {
    let authors = skyhook_model::ModelConfig {
        members: 1,
        hidden_layers: 3,
        ..paper.clone()
    };
    let authors_model = std::sync::Arc::new(bench_model(dataset, &authors)?);
    let authors_cem = skyhook_planner::mpc::CemConfig {
        particles: 1,
        sample_next_state: false,
        ..config.clone()
    };
    let times = plan_times(authors_model, &authors_cem, steps, plans)?;
    figure(
        "planner.cem.one_network.plan_p50",
        percentile(&times, 50.0),
        "ms",
    );
    figure(
        "planner.cem.one_network.plan_p99",
        percentile(&times, 99.0),
        "ms",
    );
    Ok(())
}

/// The plan-time budget the largest population is searched for, at p99.
const PLAN_BUDGET_MS: f64 = 50.0;

/// `config` with `samples` samples per iteration and a fifth of them (at least one) as
/// elites, as in the paper's 50/10.
fn cem_with_samples(
    config: &skyhook_planner::mpc::CemConfig,
    samples: usize,
) -> skyhook_planner::mpc::CemConfig {
    skyhook_planner::mpc::CemConfig {
        samples,
        elites: (samples / 5).max(1),
        ..config.clone()
    }
}

/// The largest population within [`PLAN_BUDGET_MS`] at p99, and that probe's own p99 (ms):
/// samples doubled from `config`'s, then bisected to within a tenth, the paper's iterations.
/// Each probe times at least 50 plans; the p99 given is the chosen probe's own (a p99 of 50
/// plans moves by several ms from run to run on this machine). `(0, NaN)` where even
/// `config`'s population is over the budget.
fn largest_population_within_budget(
    model: &std::sync::Arc<skyhook_model::DynamicsModel>,
    config: &skyhook_planner::mpc::CemConfig,
    steps: &[skyhook_model::Step],
    plans: usize,
) -> anyhow::Result<(usize, f64)> {
    let p99_of = |samples: usize| -> anyhow::Result<f64> {
        let c = cem_with_samples(config, samples);
        let times = plan_times(model.clone(), &c, steps, plans.max(50))?;
        Ok(percentile(&times, 99.0))
    };
    let (mut fits, mut fits_p99, mut over) = (0, f64::NAN, config.samples);
    loop {
        let p99 = p99_of(over)?;
        if p99 > PLAN_BUDGET_MS {
            break;
        }
        (fits, fits_p99) = (over, p99);
        over *= 2;
        if over > skyhook_planner::mpc::MAX_CEM_SAMPLES {
            break;
        }
    }
    while over - fits > (fits / 10).max(1) {
        let mid = (fits + over) / 2;
        let p99 = p99_of(mid)?;
        if p99 <= PLAN_BUDGET_MS {
            (fits, fits_p99) = (mid, p99);
        } else {
            over = mid;
        }
    }
    Ok((fits, fits_p99))
}

/// Prints the largest population that plans within [`PLAN_BUDGET_MS`] at p99: its samples,
/// iterations, p99 and member-rows per plan, or that there is none.
fn report_largest_population_within_budget(
    model: &std::sync::Arc<skyhook_model::DynamicsModel>,
    config: &skyhook_planner::mpc::CemConfig,
    steps: &[skyhook_model::Step],
    plans: usize,
) -> anyhow::Result<()> {
    let (fits, fits_p99) = largest_population_within_budget(model, config, steps, plans)?;
    if fits == 0 {
        println!(
            "planner.cem.largest_within_50ms: none (the paper's population is over 50 ms at p99)"
        );
    } else {
        let c = cem_with_samples(config, fits);
        figure(
            "planner.cem.largest_within_50ms.samples",
            fits as f64,
            "per iteration",
        );
        figure(
            "planner.cem.largest_within_50ms.iterations",
            c.iterations as f64,
            "",
        );
        figure("planner.cem.largest_within_50ms.p99", fits_p99, "ms");
        figure(
            "planner.cem.largest_within_50ms.rows_per_plan",
            member_rows(&c) as f64,
            "member-rows",
        );
    }
    Ok(())
}

/// Prints the p50 time of `plans` (at most 20) oracle plans over the simulator, from the
/// scenario's state 2 s in toward the circle's first waypoints.
fn report_oracle_plan_time(
    scenario: &skyhook_physics::scenario::Scenario,
    config: skyhook_planner::mpc::CemConfig,
    plans: usize,
) -> anyhow::Result<()> {
    let goals: Vec<_> =
        skyhook_planner::reference::PathShape::Circle.waypoints()[..config.horizon].to_vec();
    let mut rng = <rand_chacha::ChaCha8Rng as rand::SeedableRng>::seed_from_u64(0);
    let mut oracle = skyhook_planner::oracle::OraclePlanner::new(scenario, config)
        .map_err(anyhow::Error::msg)?;
    let mut world = skyhook_physics::world::World::new(scenario);
    world.advance_to(2.0);
    let truth = world.ground_truth(0);
    let mut times = Vec::with_capacity(plans);
    for _ in 0..plans.min(20) {
        let t = Instant::now();
        oracle
            .plan(&truth, &goals, &mut rng)
            .map_err(anyhow::Error::msg)?;
        times.push(t.elapsed().as_secs_f64() * 1e3);
    }
    times.sort_by(f64::total_cmp);
    figure("planner.oracle.plan_p50", percentile(&times, 50.0), "ms");
    Ok(())
}

/// Whether the CPU reports AMX-BF16 or AVX-512 BF16 (Linux's /proc/cpuinfo flags).
fn cpu_has_bf16() -> bool {
    std::fs::read_to_string("/proc/cpuinfo").is_ok_and(|info| {
        info.split_whitespace()
            .any(|flag| flag == "amx_bf16" || flag == "avx512_bf16")
    })
}
