//! The experiments' training data and models.
//!
//! Training flights are flown as a user collects data ([`TrainingData::Tracked`], the
//! default): `skyhook collect`'s flight through the sim, the renderer, vision and the
//! data-collection pilot in simulation time, several side by side, the pilot's segments broken
//! where the tracker lost the payload. The ablation [`TrainingData::Exact`] flies the same
//! pilot in process ([`skyhook_planner::simulated`]), the camera's exact projection standing in
//! for vision. Each model trains on one thread of its own, two at a time, so a seed gives the
//! same model on any machine.

use std::path::{Path, PathBuf};

use anyhow::Context;
use indicatif::{MultiProgress, ProgressBar, ProgressStyle};
use skyhook_model::{Dataset, DynamicsModel, ModelConfig, Recording, TrainConfig, Variant};
use skyhook_physics::scenario::Scenario;

use crate::collect::CollectFlight;
use skyhook_launch::LogSink;

/// What the models learn from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum TrainingData {
    /// Flights through the renderer and the vision node, as `skyhook collect` flies them:
    /// what a Tello user's camera and tracker would give.
    Tracked,
    /// In-process flights whose observations are the camera's exact projection of the payload
    /// (no renderer, tracker, gating or lost frames): an ablation, an upper bound on data
    /// quality.
    Exact,
}

/// Minutes of random-pilot flight per cable length.
#[derive(Debug, Clone, serde::Serialize)]
pub struct DataPlan {
    pub flights: Vec<(f64, f64)>,
    pub seed: u64,
    pub source: TrainingData,
}

/// The longest a training flight lasts: a Tello's battery gives 13 minutes (the paper,
/// section V), so a payload's data comes from several flights, each its own episode (the
/// simulator draws the drone's response, the camera's latency and the rest afresh).
pub const BATTERY_MINUTES: f64 = 13.0;

impl DataPlan {
    /// The plan's flights as flown: each cable's minutes in as few equal flights as one
    /// battery each allows.
    pub fn battery_flights(&self) -> Vec<(f64, f64)> {
        self.flights
            .iter()
            .flat_map(|&(cable, minutes)| {
                let n = (minutes / BATTERY_MINUTES).ceil().max(1.0) as usize;
                std::iter::repeat_n((cable, minutes / n as f64), n)
            })
            .collect()
    }

    pub fn transitions(&self, control_period_s: f64) -> usize {
        self.flights
            .iter()
            .map(|&(_, minutes)| (minutes * 60.0 / control_period_s).round() as usize)
            .sum()
    }
}

/// The lab the training flights and trials fly: the scenario's text, written into the run's
/// directory so that every node reads the same file and the run records what it flew.
#[derive(Debug, Clone)]
pub struct Lab {
    /// `realistic`, `simple`, or the file it came from.
    pub name: String,
    pub scenario: Scenario,
    /// The copy in the run's directory.
    pub file: PathBuf,
    /// The PID baseline's gains for this lab, when they are not the built-in ones (tuned on
    /// the realistic lab): a file in the run's directory.
    pub pid_gains: Option<PathBuf>,
    /// The data-collection pilot for this lab, when it is not the built-in one (the realistic
    /// lab's): a file in the run's directory.
    pub pilot: Option<PathBuf>,
    pub pilot_bounds: skyhook_planner::random_pilot::PilotBounds,
}

impl Lab {
    /// Writes `name_or_path`'s scenario (a built-in name or a file) into `dir`, with its drone
    /// and camera `unit_offset` places on from the file's (`drone_seed`, `camera_seed`): an
    /// experiment's `--seed N` flies drone N of the lab, so an independent draw of training
    /// flights is also another drone and webcam, as another lab's would be.
    pub fn write(name_or_path: &str, dir: &Path, unit_offset: u64) -> anyhow::Result<Self> {
        let text = match name_or_path {
            "realistic" => skyhook_physics::scenario::REALISTIC_TOML.to_owned(),
            "simple" => skyhook_physics::scenario::SIMPLE_TOML.to_owned(),
            path => std::fs::read_to_string(path)
                .with_context(|| format!("reading the scenario {path}"))?,
        };
        let text = if unit_offset == 0 {
            text
        } else {
            let file = Scenario::parse(&text, name_or_path)?;
            let (drone, camera) = (
                file.drone_seed.checked_add(unit_offset),
                file.camera_seed.checked_add(unit_offset),
            );
            let (Some(drone), Some(camera)) = (drone, camera) else {
                anyhow::bail!("--seed {unit_offset} takes the lab's drone seed past u64");
            };
            Scenario::layered_toml(
                &text,
                &format!("drone_seed = {drone}\ncamera_seed = {camera}\n"),
            )?
        };
        let scenario = Scenario::parse(&text, name_or_path)?;
        let file = dir.join("scenario.toml");
        std::fs::write(&file, &text).with_context(|| format!("writing {}", file.display()))?;
        // The PID's gains were tuned in each built-in lab (`skyhook experiment tune-pid
        // --scenario ..`) and each has its data-collection pilot; a lab of one's own flies the
        // realistic lab's.
        use skyhook_planner::random_pilot::PilotBounds;
        let write = |name: &str, text: String| -> anyhow::Result<PathBuf> {
            let path = dir.join(name);
            std::fs::write(&path, text).with_context(|| format!("writing {}", path.display()))?;
            Ok(path)
        };
        let (pid_gains, pilot, pilot_bounds) = if name_or_path == "simple" {
            let gains = toml::to_string(&skyhook_planner::pid::PidConfig::simple_lab())?;
            let bounds = PilotBounds::simple_lab();
            (
                Some(write("pid.toml", gains)?),
                Some(write("pilot.toml", toml::to_string(&bounds)?)?),
                bounds,
            )
        } else {
            (None, None, PilotBounds::default())
        };
        Ok(Self {
            name: name_or_path.to_owned(),
            scenario,
            file,
            pid_gains,
            pilot,
            pilot_bounds,
        })
    }
}

/// Flies the plan's training flights in `lab` (tracked flights `jobs` at a time), writes them
/// to `dir` (one `.npz` per flight, make-up flights included) and returns the dataset. A
/// recording an earlier run left there is kept when it says it was flown the same way.
pub async fn collect(
    plan: &DataPlan,
    lab: &Lab,
    dir: &Path,
    jobs: usize,
) -> anyhow::Result<Dataset> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let lab_id = lab_id(lab)?;
    let flights = training_flights(plan, lab, dir);
    // Tracked flights look for what an earlier run left as they go (a flight and its make-up
    // flights, [`fly_with_make_ups`]).
    let mut recordings: Vec<Option<(PathBuf, Recording)>> = flights
        .iter()
        .map(|f| match plan.source {
            TrainingData::Exact => Recording::load(&f.path)
                .ok()
                .filter(|r| r.source == training_source(plan.source, &lab_id, &f.flight))
                .map(|r| (f.path.clone(), r)),
            TrainingData::Tracked => None,
        })
        .collect();
    let mut make_ups: Vec<Vec<(PathBuf, Recording)>> = vec![Vec::new(); flights.len()];
    let reused = recordings.iter().filter(|r| r.is_some()).count();
    if reused > 0 {
        println!(
            "reusing {reused} training recordings from {}",
            dir.display()
        );
    }
    match plan.source {
        TrainingData::Exact => fly_exact(&flights, &mut recordings, lab, &lab_id)?,
        TrainingData::Tracked => {
            for (i, flown) in fly_tracked(&flights, &recordings, lab, &lab_id, dir, jobs).await? {
                let mut flown = flown.into_iter();
                recordings[i] = flown.next();
                make_ups[i] = flown.collect();
            }
        }
    }
    let recordings: Vec<(PathBuf, Recording)> = recordings
        .into_iter()
        .zip(make_ups)
        .flat_map(|(r, more)| std::iter::once(r.expect("every flight collected")).chain(more))
        .collect();
    Ok(Dataset::from_recordings(recordings)?)
}

/// What identifies `lab` in a recording's provenance: its name and fingerprints of its
/// scenario's text and its pilot. The scenario's own text identifies it: an edited file is a
/// different lab.
fn lab_id(lab: &Lab) -> anyhow::Result<String> {
    let scenario_text = std::fs::read_to_string(&lab.file)
        .with_context(|| format!("reading {}", lab.file.display()))?;
    let pilot_text = toml::to_string(&lab.pilot_bounds)?;
    Ok(format!(
        "lab {} {:016x}, pilot {:016x}",
        lab.name,
        fnv1a(scenario_text.as_bytes()),
        fnv1a(pilot_text.as_bytes())
    ))
}

/// One of a plan's training flights and where its recording goes.
struct TrainingFlight {
    /// The recording's path (`.npz`); the flight writes beside it until it is done.
    path: PathBuf,
    flight: CollectFlight,
}

/// The plan's battery flights in `lab`, recorded into `dir`: the `i`-th flies seed
/// `plan.seed × 100 + i + 1`.
fn training_flights(plan: &DataPlan, lab: &Lab, dir: &Path) -> Vec<TrainingFlight> {
    plan.battery_flights()
        .into_iter()
        .enumerate()
        .map(|(i, (cable, minutes))| {
            let seed = plan.seed * 100 + i as u64 + 1;
            let task = skyhook_model::TaskLabel::for_cable(cable);
            let path = dir.join(format!("{}-seed{seed}.npz", task.name));
            let flight = CollectFlight {
                cable_length_m: cable,
                minutes,
                max_minutes: None,
                seed,
                scenario: Some(lab.file.clone()),
                drone: format!("collect-{}-{i}", std::process::id()),
                hub: None,
                pilot: lab.pilot.clone(),
                out: path.with_extension("npz.collecting"),
                logs: LogSink::Stdout,
                progress_bar: false,
            };
            TrainingFlight { path, flight }
        })
        .collect()
}

/// What a training recording of `flight` says produced it, flown from `data` in the lab
/// `lab_id` identifies: a later run reuses a recording that says the same.
fn training_source(data: TrainingData, lab_id: &str, flight: &CollectFlight) -> String {
    match data {
        TrainingData::Tracked => flight.provenance(lab_id),
        TrainingData::Exact => format!(
            "offline sim flight, exact projection, cable {} m, {} min, seed {}, {lab_id}",
            flight.cable_length_m, flight.minutes, flight.seed
        ),
    }
}

/// Flies in process, with the camera's exact projection, every flight without a recording
/// in `recordings`, writes each to its path and puts it there.
fn fly_exact(
    flights: &[TrainingFlight],
    recordings: &mut [Option<(PathBuf, Recording)>],
    lab: &Lab,
    lab_id: &str,
) -> anyhow::Result<()> {
    for (i, TrainingFlight { path, flight: f }) in flights.iter().enumerate() {
        if recordings[i].is_some() {
            continue;
        }
        let mut recording = skyhook_planner::simulated::random_pilot_recording(
            &lab.scenario,
            f.cable_length_m,
            f.minutes,
            f.seed,
            lab.pilot_bounds,
        );
        recording.source = training_source(TrainingData::Exact, lab_id, f);
        recording
            .save(path)
            .with_context(|| format!("writing {}", path.display()))?;
        recordings[i] = Some((path.clone(), recording));
    }
    Ok(())
}

/// Flies every flight without a recording in `recordings` through the processes, `jobs` at a
/// time, their logs in `dir/logs`, each with the make-up flights it needs; returns each
/// flight's index and its recordings in the order flown, saying what each brought back as it
/// comes. On the first failure the flights still running are stopped and waited for.
async fn fly_tracked(
    flights: &[TrainingFlight],
    recordings: &[Option<(PathBuf, Recording)>],
    lab: &Lab,
    lab_id: &str,
    dir: &Path,
    jobs: usize,
) -> anyhow::Result<Vec<(usize, Vec<(PathBuf, Recording)>)>> {
    let logs_dir = dir.join("logs");
    std::fs::create_dir_all(&logs_dir)?;
    let period_s = 1.0 / lab.scenario.physics.control_rate_hz;
    let semaphore = std::sync::Arc::new(tokio::sync::Semaphore::new(jobs.max(1)));
    let mut tasks = tokio::task::JoinSet::new();
    for (i, TrainingFlight { path, flight: f }) in flights.iter().enumerate() {
        if recordings[i].is_some() {
            continue;
        }
        let (f, path, logs_dir, semaphore) =
            (f.clone(), path.clone(), logs_dir.clone(), semaphore.clone());
        let lab_id = lab_id.to_owned();
        tasks.spawn(async move {
            let _permit = semaphore.acquire_owned().await.expect("never closed");
            let flown = fly_with_make_ups(f, path, &logs_dir, period_s, &lab_id).await;
            (i, flown)
        });
    }
    let mut collected = Vec::new();
    while let Some(done) = tasks.join_next().await {
        let flown = done
            .context("a collection task panicked")
            .and_then(|(i, flown)| flown.map(|f| (i, f)));
        let (i, flown) = match flown {
            Ok(flown) => flown,
            Err(e) => {
                // Said now, then the flights still running are stopped and waited
                // for: their buses close while the runtime still runs them.
                eprintln!("error: {e:#}");
                tasks.shutdown().await;
                return Err(e);
            }
        };
        for (path, recorded) in &flown {
            let segments = recorded.steps.last().map_or(0, |s| s.segment + 1);
            println!(
                "collected {}: {} transitions in {segments} unbroken segments",
                path.display(),
                recorded.steps.len()
            );
        }
        collected.push((i, flown));
    }
    Ok(collected)
}

/// Make-up flights a training flight may take when it comes back short.
const MAX_MAKE_UPS: u64 = 3;

/// The seed of a flight's `n`-th make-up flight: an episode of its own (another battery on
/// the same drone: what varies per flight is drawn afresh), far from the plans' data seeds (1..) and the
/// trials' (100.., 1100..).
fn make_up_seed(seed: u64, n: u64) -> u64 {
    seed.saturating_mul(10).saturating_add(1_000_000 + n)
}

/// Flies a training flight (or reuses the recording an earlier run left for it); when the
/// payload is lost for good and the flight comes back short, flies make-up flights for the
/// transitions it is missing, as a user would fly another battery, up to [`MAX_MAKE_UPS`].
/// Returns the recordings in the order flown, each written to its own `.npz` beside the
/// first (`…-seed<make-up seed>.npz`); a recording with no transition is left out.
async fn fly_with_make_ups(
    first: CollectFlight,
    first_path: PathBuf,
    logs_dir: &Path,
    period_s: f64,
    lab_id: &str,
) -> anyhow::Result<Vec<(PathBuf, Recording)>> {
    let task = skyhook_model::TaskLabel::for_cable(first.cable_length_m);
    let first_seed = first.seed;
    let (mut flight, mut path) = (first, first_path);
    let mut flown = Vec::new();
    for make_up in 1..=MAX_MAKE_UPS + 1 {
        let source = flight.provenance(lab_id);
        let requested = ((flight.minutes * 60.0 / period_s).round() as usize).max(1);
        let earlier = Recording::load(&path).ok().filter(|r| r.source == source);
        let recorded = match earlier {
            Some(r) => {
                println!("reusing {}", path.display());
                r
            }
            None => {
                let log =
                    logs_dir.join(path.with_extension("log").file_name().expect("a file name"));
                flight.logs = LogSink::file(&log)?;
                flight.out = path.with_extension("npz.collecting");
                let outcome = crate::collect::fly(&flight, &source)
                    .await
                    .with_context(|| {
                        format!("collecting {} (log: {})", path.display(), log.display())
                    })?;
                if let Some(shortfall) = outcome.shortfall() {
                    // Only a payload lost for good is what another battery makes up for; a
                    // flight short for any other reason (out of time, interrupted) says
                    // something is wrong, and its data are not trained on.
                    anyhow::ensure!(
                        matches!(outcome.end, crate::collect::FlightEnd::PayloadLost { .. }),
                        "{}: {shortfall} (recording kept at {})",
                        path.display(),
                        flight.out.display()
                    );
                    println!("{}: {shortfall}", path.display());
                }
                // A flight with nothing recorded leaves no .npz (a dataset refuses an empty
                // one); its partial file stays beside it for a look.
                if !outcome.recorded.steps.is_empty() {
                    std::fs::rename(&flight.out, &path)
                        .with_context(|| format!("writing {}", path.display()))?;
                }
                outcome.recorded
            }
        };
        let got = recorded.steps.len();
        if got > 0 {
            flown.push((path.clone(), recorded));
        }
        if got >= requested {
            return Ok(flown);
        }
        if make_up > MAX_MAKE_UPS {
            break;
        }
        let seed = make_up_seed(first_seed, make_up);
        println!(
            "{}: {} of {requested} transitions; a make-up flight (seed {seed}) flies the other {}",
            path.display(),
            got,
            requested - got
        );
        path = path.with_file_name(format!("{}-seed{seed}.npz", task.name));
        let minutes = (requested - got) as f64 * period_s / 60.0;
        flight = CollectFlight {
            minutes,
            // The usual overtime, and a minute more: a short make-up flight still has the
            // time to fly back to a payload that leaves the view.
            max_minutes: Some(minutes * (1.0 + crate::collect::DEFAULT_OVERTIME_FRACTION) + 1.0),
            seed,
            ..flight
        };
    }
    anyhow::bail!(
        "the training flight with seed {first_seed} ({} cm) is still short after {MAX_MAKE_UPS} \
         make-up flights: {}",
        crate::report::cm(flight.cable_length_m),
        flown
            .iter()
            .map(|(p, r)| format!("{} {} transitions", p.display(), r.steps.len()))
            .collect::<Vec<_>>()
            .join(", ")
    )
}

/// FNV-1a, 64 bits: a stable fingerprint of a scenario's text.
fn fnv1a(bytes: &[u8]) -> u64 {
    bytes.iter().fold(0xcbf2_9ce4_8422_2325, |h, &b| {
        (h ^ u64::from(b)).wrapping_mul(0x0100_0000_01b3)
    })
}

/// One model to train.
#[derive(Debug, Clone)]
pub struct ModelJob {
    pub config: ModelConfig,
    pub options: TrainConfig,
    pub out: PathBuf,
}

/// Trains every job on `dataset`, `parallel` at a time, each on a one-thread pool; returns
/// the checkpoints' paths in the jobs' order.
pub fn train_all(
    dataset: &Dataset,
    jobs: &[ModelJob],
    parallel: usize,
) -> anyhow::Result<Vec<PathBuf>> {
    let pairs: Vec<(&Dataset, &ModelJob)> = jobs.iter().map(|j| (dataset, j)).collect();
    train_jobs(&pairs, parallel)
}

/// Trains every job on its own dataset, as [`train_all`] does.
pub fn train_each(jobs: &[(Dataset, ModelJob)], parallel: usize) -> anyhow::Result<Vec<PathBuf>> {
    let pairs: Vec<(&Dataset, &ModelJob)> = jobs.iter().map(|(d, j)| (d, j)).collect();
    train_jobs(&pairs, parallel)
}

fn train_jobs(jobs: &[(&Dataset, &ModelJob)], parallel: usize) -> anyhow::Result<Vec<PathBuf>> {
    let bars = MultiProgress::new();
    let style = ProgressStyle::with_template("{prefix:>8} [{bar:25}] epoch {pos}/{len} {msg}")
        .expect("valid template")
        .progress_chars("=> ");
    let next = std::sync::atomic::AtomicUsize::new(0);
    let results: Vec<anyhow::Result<()>> = std::thread::scope(|s| {
        let workers: Vec<_> = (0..parallel.max(1))
            .map(|_| {
                s.spawn(|| -> Vec<anyhow::Result<()>> {
                    let mut out = Vec::new();
                    let pool = match rayon::ThreadPoolBuilder::new().num_threads(1).build() {
                        Ok(p) => p,
                        Err(e) => return vec![Err(e.into())],
                    };
                    loop {
                        let i = next.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
                        let Some(&(dataset, job)) = jobs.get(i) else {
                            break;
                        };
                        let bar = bars.add(ProgressBar::new(job.options.max_epochs as u64));
                        bar.set_style(style.clone());
                        bar.set_prefix(job.config.variant.to_string());
                        let trained = pool.install(|| {
                            skyhook_model::train(dataset, &job.config, &job.options, |r| {
                                if bar.is_hidden() && r.epoch % 10 == 0 {
                                    // No terminal (a log, CI): a line every ten epochs.
                                    println!(
                                        "{} epoch {}: holdout {:.3} (best {:.3})",
                                        job.config.variant,
                                        r.epoch,
                                        r.holdout_nll,
                                        r.best_holdout_nll
                                    );
                                }
                                bar.set_position(r.epoch as u64);
                                bar.set_message(format!(
                                    "holdout {:.3} (best {:.3})",
                                    r.holdout_nll, r.best_holdout_nll
                                ));
                            })
                        });
                        bar.finish();
                        out.push(
                            trained
                                .map_err(anyhow::Error::from)
                                .and_then(|m| {
                                    m.save(&job.out)
                                        .with_context(|| format!("writing {}", job.out.display()))
                                })
                                .with_context(|| format!("training {}", job.config.variant)),
                        );
                    }
                    out
                })
            })
            .collect();
        workers
            .into_iter()
            .flat_map(|w| w.join().expect("a training thread panicked"))
            .collect()
    });
    for r in results {
        r?;
    }
    Ok(jobs.iter().map(|(_, j)| j.out.clone()).collect())
}

/// Whether the checkpoint an earlier run left at the job's path was trained as the job would
/// train it (so an interrupted experiment does not retrain what it has): the same model
/// configuration and every training option (a checkpoint that does not record its options,
/// written before they were, by its seed alone).
pub fn reusable(job: &ModelJob) -> bool {
    match DynamicsModel::load(&job.out) {
        Ok(m) => {
            m.config == job.config
                && m.training.seed == job.options.seed
                && m.training
                    .options
                    .as_ref()
                    .is_none_or(|o| *o == job.options)
        }
        Err(_) => false,
    }
}

/// The model sizes: the paper's, or a small one for quick runs.
pub fn model_config(variant: Variant, small: bool, latent_dim: usize) -> ModelConfig {
    let paper = ModelConfig::paper(variant);
    let config = if small {
        ModelConfig {
            hidden_width: 128,
            hidden_layers: 3,
            ..paper
        }
    } else {
        paper
    };
    ModelConfig {
        latent_dim,
        ..config
    }
}

pub fn train_config(small: bool, seed: u64) -> TrainConfig {
    if small {
        TrainConfig {
            batch_size: 64,
            max_epochs: 300,
            steps_per_epoch: Some(40),
            seed,
            ..TrainConfig::default()
        }
    } else {
        TrainConfig {
            max_epochs: 150,
            seed,
            ..TrainConfig::default()
        }
    }
}
