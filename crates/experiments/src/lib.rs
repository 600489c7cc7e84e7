//! `skyhook experiment`: the paper's Tables I and II and its result figures, reproduced in
//! simulation through the real system.
//!
//! Each run: training flights ([`training`]), the models trained on them, then every trial
//! flown through the real processes in simulation time ([`flight`]), scored ([`report`]) and
//! drawn ([`figures`]). Everything lands in the output directory: the data, the checkpoints,
//! each flight's record (JSON) and node logs, `table.md`, `table.json` and the PNGs.

// Layered one way, each module importing only those listed before it: the task and the trial
// are data, a flight's record holds what was flown, scoring and detection read records, flight
// and mission fly trials, and this module runs the tables.
pub mod collect;
pub mod collection;
pub mod detection;
pub mod figures;
pub mod flight;
pub mod flight_export;
pub mod flight_record;
pub mod flights;
pub mod gap;
pub mod mission;
pub mod on_policy;
pub mod paired;
pub mod report;
pub mod task;
pub mod training;
pub mod trial;
pub mod wall_clock;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;
use skyhook_planner::reference::PathShape;

use flight_record::FlightRecord;
use report::{cm, Cell, Column, PaperCell, Table};
use training::{DataPlan, Lab, ModelJob, TrainingData};
use trial::{Course, FlightSpec, Method, Sabotage};

pub use flights::fly_trial;
use flights::{fly_all, write_json};

#[derive(clap::Subcommand, Debug)]
pub enum ExperimentCommand {
    /// Table I: latent, known, MBRL, MBRL with history, PID and the oracle on the circle,
    /// square and figure-8 with 18 cm and 30 cm cables, trained on 16,000 transitions of 18 and
    /// 30 cm flights; 5 trials per cell.
    Table1(RunArgs),
    /// Table II: generalisation. Trained on 18 and 30 cm plus a few minutes of 24 cm, latent
    /// dimension 3; latent versus history on 21 cm and 27 cm cables.
    Table2(RunArgs),
    /// The paper's other use cases: following a moving target (known only where it is now),
    /// and the authors' obstacle path (the payload brought toward the camera and back, around
    /// an obstacle in depth); latent, history, PID and the oracle with 18 and 30 cm cables.
    UseCases(RunArgs),
    /// The paper's end-to-end task (its magnetic pick-up): fly the magnet to a payload on a
    /// stand, pick it up, carry it to a goal, release it and fly back, as a planner mission;
    /// success rate over 20 seeded trials each for latent, history and PID, with the latent and
    /// the tracking error over time, phase boundaries marked. Trained as Table I (reuse its
    /// models: copy results/table1/{data,models} into the output and pass --reuse-models).
    Magnetic(RunArgs),
    /// Write the pick-up task's mission file (for `skyhook-planner --mission`), drawn for
    /// deploy/scenarios/pickup.toml; deploy/missions/pickup.toml is this command's output.
    PickupMission {
        /// Where to write it.
        #[arg(long, default_value = "deploy/missions/pickup.toml")]
        out: PathBuf,
    },
    /// The default deployment (latent controller and adapter, the realistic lab) flown on the
    /// wall clock as `just up` runs it and in simulation time from the same seed: tracking,
    /// the posterior, the adapter's steps, the command's delay.
    WallClock(wall_clock::WallClockArgs),
    /// What `skyhook collect` brings back of what it is asked for, over many process seeds
    /// per cable (24 by default), flown as a user flies it.
    Collection(collection::CollectionArgs),
    /// Pair two runs' trials by seed and compare one method of each, column by column (an
    /// ablation's row against the reference's): the mean difference of the headline pixel
    /// error with its 95 % interval, and the ratio of the means.
    Compare {
        /// The first side, `RUN:METHOD` (a run's output directory or its table.json, and the
        /// method's name in it), e.g. `results/i35-c1:latent`.
        a: String,
        /// The second side, the same way, e.g. `results/table1:history`.
        b: String,
    },
    /// Where a learned controller's gap to the oracle is, from the plan audits of a run
    /// flown with --audit: per method and column, the model's error along its own plans
    /// against the simulator's physics step by step, the plans' cost on the physics against
    /// what the model expected and against the oracle's plans from the same state at the
    /// same CEM budget and at 4 times it. Writes gap.md and gap.json in the run.
    Gap(gap::GapArgs),
    /// Tune the PID baseline as the paper did: on a path not used in the experiments, with
    /// one payload (24 cm), a coordinate search over each axis' gains; prints the gains.
    TunePid {
        /// Episodes (seeds) each candidate is flown on.
        #[arg(long, default_value_t = 3)]
        seeds: u64,
        /// Passes over the three axes.
        #[arg(long, default_value_t = 2)]
        rounds: usize,
        /// Write the tuned gains here (TOML, for `skyhook-planner --pid`).
        #[arg(long)]
        out: Option<PathBuf>,
        /// The lab to tune in: `realistic`, `simple` or a scenario file.
        #[arg(long, default_value = "realistic")]
        scenario: String,
    },
}

#[derive(clap::Args, Debug, Clone)]
pub struct RunArgs {
    /// The CI check, in a fraction of the time: the circle only. Table I: the paper's data
    /// and models, latent (adapting and with z held at the prior), history and PID; fails
    /// unless adaptation pays, the learned planners beat PID, the latent posteriors separate
    /// and at most one latent trial per cell fails. Table II and the use cases: small models
    /// briefly trained on a few minutes per cable.
    #[arg(long)]
    pub quick: bool,
    /// Output directory [default: results/<table>, results/<table>-quick].
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Seed of the training data, the training and the trials; also the lab's drone and
    /// webcam (seed N flies drone N of the scenario: its `drone_seed` and `camera_seed` + N).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Trials per cell [default: Table I 5, Table II 5 (quick 2), use cases 3 (quick 1),
    /// magnetic 20 (quick 2)].
    #[arg(long)]
    pub trials: Option<usize>,
    /// Flights (and trainings) run at once.
    #[arg(long, default_value_t = 2)]
    pub jobs: usize,
    /// Keep checkpoints an earlier run left in the output directory, when their settings match.
    #[arg(long)]
    pub reuse_models: bool,
    /// Score the flights an earlier run left in the output directory (flights/*.json) instead
    /// of flying them: the table, the paired statistics and the figures again after a change
    /// to the scoring or the report. Neither collects nor trains; every flight must be there.
    #[arg(long)]
    pub rescore: bool,
    /// Also copy the table and the figures here (docs/results/<table> for the results page).
    #[arg(long)]
    pub publish: Option<PathBuf>,
    /// Only these methods (comma-separated: latent, latent-prior, known, mbrl, history, pid, oracle).
    #[arg(long, value_delimiter = ',')]
    pub methods: Option<Vec<Method>>,
    /// Only these paths (comma-separated: circle, square, figure8).
    #[arg(long, value_delimiter = ',')]
    pub paths: Option<Vec<PathShape>>,
    /// Fly these cable lengths, centimetres (comma-separated), instead of the table's: for
    /// Table II, `14,21,27,36` adds cables shorter and longer than any in training (18-30 cm)
    /// beside the paper's interpolation columns. The training data stay the table's.
    #[arg(long, value_delimiter = ',', value_name = "CM", value_parser = clap::value_parser!(u32).range(2..=200))]
    pub test_cables_cm: Option<Vec<u32>>,
    /// Past steps the known and latent models see, instead of their default (an ablation).
    #[arg(long)]
    pub dynamics_variable_history: Option<usize>,
    /// Weight of the KL term in the latent model's meta-training, instead of the paper's 1
    /// (`skyhook train --kl-weight`; an ablation: larger keeps the tasks near the prior).
    #[arg(long, value_name = "WEIGHT")]
    pub latent_kl_weight: Option<f64>,
    /// A floor on the latent model's task posteriors' σ in meta-training (`skyhook train
    /// --posterior-std-floor`; an ablation: the network sees a band of z around each task).
    #[arg(long, value_name = "SIGMA")]
    pub latent_posterior_std_floor: Option<f64>,
    /// CEM settings for every model-based planner and the oracle, instead of the paper's
    /// (TOML, as `skyhook-planner --cem`; an ablation).
    #[arg(long)]
    pub cem: Option<PathBuf>,
    /// The lab the training flights and the trials fly: `realistic` (the delays and noise
    /// measured on a real Tello and webcam), `simple` (the first, gentler lab) or a scenario
    /// file. A run in another lab than `realistic` is written to results/<table>-<lab>.
    #[arg(long, default_value = "realistic")]
    pub scenario: String,
    /// What the models are trained on: `tracked`, flights through the renderer and vision as
    /// `skyhook collect` flies them (what a Tello user has), or `exact`, the camera's exact
    /// projection (an ablation; written to results/<table>-exact).
    #[arg(long, value_enum, default_value_t = TrainingData::Tracked)]
    pub training_data: TrainingData,
    /// Break the adapting methods on purpose, to see the checks fail: `posterior-at-prior`
    /// (the planner ignores the adapter's posterior) or `adapter-dead` (no adapter runs).
    #[arg(long, value_enum)]
    pub sabotage: Option<Sabotage>,
    /// An argument for every flight's adapter, appended to its command line (an ablation;
    /// repeat for several: `--adapter-arg=--settle-transitions=8`).
    #[arg(long = "adapter-arg", allow_hyphen_values = true)]
    pub adapter_args: Vec<String>,
    /// Audit every plan of the model-based planners and the oracle on the simulator's
    /// physics (`skyhook-planner --audit-out`): flights/*.audit.jsonl beside each flight,
    /// for `skyhook experiment gap`. The flights fly as without it.
    #[arg(long)]
    pub audit: bool,
    /// One on-policy round before the test flights (PETS' loop; an ablation, the paper trains
    /// once on its pilot's flights): every learned method flies the circle, square and
    /// figure-8 with each training cable on this many seeds of its own (from 1000 × seed +
    /// 500, never a test trial's), and its model is trained again on the table's data plus
    /// its own flights. The round-0 models stay in models/round0/, the flights in on-policy/.
    #[arg(long, value_name = "TRIALS", value_parser = clap::value_parser!(u64).range(1..))]
    pub on_policy_trials: Option<u64>,
    /// Train every learned model on rollouts of this many control steps, its own predictions
    /// fed back (`skyhook train --rollout-steps`; an ablation, the paper's loss is one step).
    #[arg(long, value_name = "STEPS", value_parser = clap::value_parser!(u64).range(2..=50))]
    pub rollout_loss_steps: Option<u64>,
}

impl RunArgs {
    /// The output directory's name for table `base`: the lab and the training data appended
    /// when they are not the defaults.
    fn run_name(&self, base: &str) -> String {
        let mut name = base.to_owned();
        if self.scenario != "realistic" {
            let lab = Path::new(&self.scenario)
                .file_stem()
                .and_then(|s| s.to_str())
                .unwrap_or("lab");
            name += &format!("-{lab}");
        }
        if self.training_data == TrainingData::Exact {
            name += "-exact";
        }
        if self.on_policy_trials.is_some() {
            name += "-on-policy";
        }
        if let Some(k) = self.rollout_loss_steps {
            name += &format!("-rollout{k}");
        }
        if self.quick {
            name += "-quick";
        }
        name
    }
}

/// What one run does.
struct Plan {
    name: String,
    title: String,
    data: DataPlan,
    small_models: bool,
    latent_dim: usize,
    methods: Vec<Method>,
    courses: Vec<Course>,
    test_cables_m: Vec<f64>,
    trials: usize,
    paper: fn(Method) -> Option<[PaperCell; 6]>,
    /// The paper's two cable lengths of the table, cm.
    paper_cables_cm: [u32; 2],
    /// (better, worse) orderings the paper claims; a quick run fails unless they hold.
    claims: Vec<(Method, Method)>,
    /// Orderings shown column by column but not part of the verdict (the quick check's
    /// latent against history, which its small models cannot tell apart: docs/RESULTS.md).
    shown: Vec<(Method, Method)>,
    /// The quick check's further conditions on the latent method: its posteriors for the two
    /// cables separate and leave the prior, and at most this many trials of a cell fail.
    latent_checks: Option<usize>,
}

/// Control ticks allowed for reaching a path's first waypoint (15 s).
const LEAD_IN_TICKS: u64 = 60;
/// Minutes of flight per cable for 8,000 transitions at 4 Hz (16,000 for two cables).
const PAPER_MINUTES_PER_CABLE: f64 = 8000.0 * 0.25 / 60.0;

/// The paper's three paths, or the circle alone for a quick run.
fn paper_paths(quick: bool) -> Vec<Course> {
    let shapes = if quick {
        vec![PathShape::Circle]
    } else {
        vec![PathShape::Circle, PathShape::Square, PathShape::Figure8]
    };
    shapes.into_iter().map(Course::Path).collect()
}

/// The tables there are.
#[derive(Debug, Clone, Copy)]
enum TableKind {
    One,
    Two,
    UseCases,
}

/// A target moving across the view for 25 s: held 3 s at (0.5, 0.4), then a Lissajous
/// sweep (12 s across, 8 s up and down) at the mean size.
fn moving_target() -> Course {
    use skyhook_planner::reference::MEAN_AREA_FRAC;
    let positions = (0..100)
        .map(|k| {
            let t = (k as f64 - 12.0).max(0.0) * 0.25;
            let tau = std::f64::consts::TAU;
            skyhook_msgs::PayloadState {
                u_frac: 0.5 + 0.25 * (tau * t / 12.0).sin(),
                v_frac: 0.4 + 0.1 * (tau * t / 8.0).sin(),
                area_frac: MEAN_AREA_FRAC,
            }
        })
        .collect();
    Course::MovingTarget {
        name: "moving-target".into(),
        positions,
    }
}

/// The authors' `obstacle` path: across the view at constant height while the blob grows from
/// 0.0006 to 0.0017 of the image and back (the payload passes in front of an obstacle), 60
/// waypoints (15 s).
fn obstacle() -> Course {
    let waypoints = (0..60)
        .map(|k| {
            let x = k as f64 / 59.0;
            let bump = (std::f64::consts::PI * x).sin().powi(2);
            skyhook_msgs::PayloadState {
                u_frac: 0.3 + 0.4 * x,
                v_frac: 0.5,
                area_frac: 0.0006 + (0.0017 - 0.0006) * bump,
            }
        })
        .collect();
    Course::Waypoints {
        name: "obstacle".into(),
        waypoints,
    }
}

/// Table I's training flights: 18 and 30 cm, 8,000 transitions each (quick runs too).
fn table1_data(args: &RunArgs) -> DataPlan {
    // The quick run keeps the paper's amount: the data decide latent against history (with
    // 60% of it, in the first wave's lab, latent beat history on the circle for 1 of 3 data
    // seeds: docs/RESULTS.md).
    let minutes = PAPER_MINUTES_PER_CABLE;
    DataPlan {
        flights: vec![(0.18, minutes), (0.30, minutes)],
        seed: args.seed,
        source: args.training_data,
    }
}

fn plan(which: TableKind, args: &RunArgs) -> Plan {
    match which {
        TableKind::UseCases => {
            let quick = args.quick;
            Plan {
                name: args.run_name("use-cases"),
                title: "Use cases: a moving target and a path around an obstacle (simulation)"
                    .into(),
                data: table1_data(args),
                small_models: quick,
                latent_dim: 1,
                methods: if quick {
                    vec![Method::Latent, Method::Pid]
                } else {
                    vec![Method::Latent, Method::History, Method::Pid, Method::Oracle]
                },
                courses: vec![moving_target(), obstacle()],
                test_cables_m: vec![0.18, 0.30],
                trials: args.trials.unwrap_or(if quick { 1 } else { 3 }),
                paper: |_| None,
                paper_cables_cm: [18, 30],
                claims: vec![],
                shown: vec![],
                latent_checks: None,
            }
        }
        TableKind::One => {
            let quick = args.quick;
            Plan {
                name: args.run_name("table1"),
                title: "Table I: average pixel tracking error (simulation)".into(),
                data: table1_data(args),
                // The paper's model size even for the quick check: with 3x128 models the
                // latent controller lost the payload in 2 of 10 circle trials on data seed 2
                // and lost to its own no-adaptation self (docs/RESULTS.md, the quick check).
                small_models: false,
                latent_dim: 1,
                methods: if quick {
                    vec![
                        Method::Latent,
                        Method::LatentPrior,
                        Method::History,
                        Method::Pid,
                    ]
                } else {
                    vec![
                        Method::Latent,
                        Method::Known,
                        Method::Mbrl,
                        Method::History,
                        Method::Pid,
                        Method::Oracle,
                    ]
                },
                courses: paper_paths(quick),
                test_cables_m: vec![0.18, 0.30],
                // Single trials differ by ±2 px, about as much as the methods do: with
                // fewer than 5 the verdict turns on one trial (docs/RESULTS.md).
                trials: args.trials.unwrap_or(5),
                paper: report::paper_table1,
                paper_cables_cm: [18, 30],
                claims: if quick {
                    // Adaptation must pay (latent beats the same model at the prior), and the
                    // learned planners beat the PID.
                    vec![
                        (Method::Latent, Method::LatentPrior),
                        (Method::Latent, Method::Pid),
                        (Method::History, Method::Pid),
                    ]
                } else {
                    vec![
                        (Method::Latent, Method::History),
                        (Method::History, Method::Pid),
                    ]
                },
                shown: if quick {
                    vec![(Method::Latent, Method::History)]
                } else {
                    vec![]
                },
                // At most 1 of 5 latent trials may fail in a quick run's cell.
                latent_checks: quick.then_some(1),
            }
        }
        TableKind::Two => {
            let quick = args.quick;
            let (main, extra) = if quick {
                (3.0, 1.0)
            } else {
                (PAPER_MINUTES_PER_CABLE, 5.0)
            };
            Plan {
                name: args.run_name("table2"),
                title: "Table II: generalisation to 21 cm and 27 cm (simulation)".into(),
                data: DataPlan {
                    flights: vec![(0.18, main), (0.30, main), (0.24, extra)],
                    seed: args.seed,
                    source: args.training_data,
                },
                small_models: quick,
                latent_dim: 3,
                methods: vec![Method::Latent, Method::History],
                courses: paper_paths(quick),
                test_cables_m: vec![0.21, 0.27],
                trials: args.trials.unwrap_or(if quick { 2 } else { 5 }),
                paper: report::paper_table2,
                paper_cables_cm: [21, 27],
                claims: vec![(Method::Latent, Method::History)],
                shown: vec![],
                latent_checks: None,
            }
        }
    }
}

/// Wall time of each stage, for the results page.
#[derive(Debug, Default, serde::Serialize, serde::Deserialize)]
struct Timings {
    data_s: f64,
    training_s: f64,
    flights_s: f64,
    total_s: f64,
    flights: usize,
    jobs: usize,
    machine: String,
    /// The flights were scored again by a later `--rescore`; the times are the run's.
    #[serde(default)]
    rescored: bool,
}

impl Timings {
    /// The run's own times, for a `--rescore` of its flights (`None` when its table.json is
    /// missing or has none).
    fn of_earlier_run(out: &Path) -> Option<Self> {
        let text = std::fs::read_to_string(out.join("table.json")).ok()?;
        let json: serde_json::Value = serde_json::from_str(&text).ok()?;
        serde_json::from_value(json.get("timings")?.clone()).ok()
    }

    /// The line the tables end with.
    fn markdown(&self) -> String {
        format!(
            "\n{}Took {:.1} min on {} ({} flights, {} at a time): data {:.0} s, training {:.0} s, flights {:.0} s.\n",
            if self.rescored {
                "Scored again from the flight records (`--rescore`). The run that flew them: "
            } else {
                ""
            },
            self.total_s / 60.0,
            self.machine,
            self.flights,
            self.jobs,
            self.data_s,
            self.training_s,
            self.flights_s
        )
    }
}

fn machine() -> String {
    let cores = std::thread::available_parallelism().map_or(0, |n| n.get());
    let cpu = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|t| {
            t.lines()
                .find(|l| l.starts_with("model name"))
                .and_then(|l| l.split(':').nth(1))
                .map(|s| s.trim().to_owned())
        })
        .unwrap_or_else(|| "unknown CPU".into());
    format!("{cores} cores, {cpu}")
}

fn tune_pid(seeds: u64, rounds: usize, out: Option<&Path>, lab: &str) -> anyhow::Result<()> {
    use skyhook_physics::scenario::Scenario;
    use skyhook_planner::pid::PidConfig;
    use skyhook_planner::pid_tuning;
    anyhow::ensure!(seeds >= 1, "--seeds must be at least 1");
    let seeds: Vec<u64> = (1..=seeds).collect();
    let started = Instant::now();
    let (lab_scenario, current) = match lab {
        "realistic" => (Scenario::realistic(), PidConfig::default()),
        "simple" => (Scenario::simple(), PidConfig::simple_lab()),
        path => (
            Scenario::load(Path::new(path)).with_context(|| format!("--scenario {path}"))?,
            PidConfig::default(),
        ),
    };
    let mut scenario = lab_scenario.clone();
    scenario.cable.length_m = skyhook_physics::scenario::Param::Fixed(pid_tuning::TUNING_CABLE_M);
    println!(
        "current gains: weighted L1 {:.3} on the tuning path ({lab} lab)",
        pid_tuning::cost(&scenario, &current, &seeds)
    );
    let (tuned, cost) = pid_tuning::tune(&lab_scenario, current, &seeds, rounds);
    let text = toml::to_string(&tuned)?;
    println!(
        "tuned in {:.0} s: weighted L1 {cost:.3}\n{text}",
        started.elapsed().as_secs_f64()
    );
    if let Some(out) = out {
        std::fs::write(out, &text).with_context(|| format!("writing {}", out.display()))?;
        println!("wrote {}", out.display());
    }
    Ok(())
}

pub async fn run(command: ExperimentCommand) -> anyhow::Result<()> {
    match command {
        ExperimentCommand::Table1(args) => run_table(TableKind::One, &args).await,
        ExperimentCommand::Table2(args) => run_table(TableKind::Two, &args).await,
        ExperimentCommand::UseCases(args) => run_table(TableKind::UseCases, &args).await,
        ExperimentCommand::Magnetic(args) => run_magnetic(&args).await,
        ExperimentCommand::WallClock(args) => wall_clock::run(args).await,
        ExperimentCommand::Collection(args) => collection::run(args).await,
        ExperimentCommand::Compare { a, b } => {
            let side = |spec: &str| -> anyhow::Result<paired::RunSide> {
                let (run, method) = spec.rsplit_once(':').with_context(|| {
                    if Path::new(spec).exists() {
                        format!("`{spec}`: the method is missing (RUN:METHOD, e.g. {spec}:latent)")
                    } else {
                        format!("`{spec}`: expected RUN:METHOD, e.g. results/table1:latent")
                    }
                })?;
                paired::RunSide::read(Path::new(run), method)
            };
            let (side_a, side_b) = (side(&a)?, side(&b)?);
            if let Some(why) = paired::labs_differ(&side_a, &side_b) {
                println!("warning: {why}: the same seed is not the same episode in both\n");
            }
            let comparison = paired::across_runs(&side_a, &side_b);
            anyhow::ensure!(
                comparison.columns.iter().any(|c| c.stat.is_some()),
                "`{a}` and `{b}` share no trial (no column with a seed both flew: another \
                 --seed, or other paths and cables)"
            );
            println!("{}", comparison.markdown());
            Ok(())
        }
        ExperimentCommand::Gap(args) => gap::run(&args),
        ExperimentCommand::PickupMission { out } => {
            let text = task::committed_task()?.mission_toml();
            std::fs::write(&out, text).with_context(|| format!("writing {}", out.display()))?;
            println!("wrote {}", out.display());
            Ok(())
        }
        ExperimentCommand::TunePid {
            seeds,
            rounds,
            out,
            scenario,
        } => tokio::task::block_in_place(|| tune_pid(seeds, rounds, out.as_deref(), &scenario)),
    }
}

use task::PICKUP_CABLE_M;

/// The detection table of a pick-up run: per method, each phase's events, latency p50 and
/// p95, misses, and the false detections.
fn detection_markdown(methods: &[(Method, &[mission::TaskScore])]) -> String {
    let ms = |v: Option<f64>| v.map_or("–".into(), |v| format!("{:.0}", v * 1e3));
    let mut text = String::from(
        "\n### Phase detection (vision's detector against the simulator's truth)\n\n\
         | method | attaches detected | attach latency p50 / p95 (ms) | releases detected \
         | release latency p50 / p95 (ms) | false detections |\n|---|---|---|---|---|---|\n",
    );
    let mut all: Vec<f64> = Vec::new();
    let mut total_missed = 0;
    let mut total_false = 0;
    for (method, scores) in methods {
        let mut cells = Vec::new();
        for phase in ["attached", "detached"] {
            let latencies: Vec<f64> = scores
                .iter()
                .flat_map(|s| s.detection.latencies_of(phase).collect::<Vec<_>>())
                .collect();
            let missed: usize = scores
                .iter()
                .map(|s| {
                    s.detection
                        .missed
                        .iter()
                        .filter(|m| m.phase == phase)
                        .count()
                })
                .sum();
            total_missed += missed;
            all.extend(&latencies);
            cells.push(format!("{}/{}", latencies.len(), latencies.len() + missed));
            cells.push(format!(
                "{} / {}",
                ms(detection::quantile(&latencies, 0.5)),
                ms(detection::quantile(&latencies, 0.95))
            ));
        }
        let false_detections: usize = scores
            .iter()
            .map(|s| s.detection.false_detections.len())
            .sum();
        total_false += false_detections;
        text += &format!(
            "| {} | {} | {false_detections} |\n",
            method.label(),
            cells.join(" | ")
        );
    }
    text += &format!(
        "\nEvery attach and release: {} detected, {total_missed} missed, latency p95 {} ms \
         (issue 20 asks for all within 500 ms); {total_false} false detections.\n",
        all.len(),
        ms(detection::quantile(&all, 0.95)),
    );
    text
}

async fn run_magnetic(args: &RunArgs) -> anyhow::Result<()> {
    use mission::{TaskOutcome, TaskScore};
    use task::PickupTask;
    let started = Instant::now();
    let quick = args.quick;
    let scenario_text = task::PICKUP_SCENARIO_TEXT;
    let task = task::committed_task()?;
    let mut plan = Plan {
        name: args.run_name("magnetic"),
        title: "The pick-up task (simulation)".into(),
        data: table1_data(args),
        small_models: quick,
        latent_dim: 1,
        methods: if quick {
            vec![Method::Latent]
        } else {
            vec![Method::Latent, Method::History, Method::Pid]
        },
        courses: vec![Course::Mission(Box::new(task.clone()))],
        test_cables_m: vec![PICKUP_CABLE_M],
        trials: args.trials.unwrap_or(if quick { 2 } else { 20 }),
        paper: |_| None,
        paper_cables_cm: [18, 30],
        claims: vec![],
        shown: vec![],
        latent_checks: None,
    };
    if let Some(methods) = &args.methods {
        plan.methods = methods.clone();
    }
    anyhow::ensure!(
        !args.rescore,
        "--rescore is for the tables (table1, table2, use-cases), not the pick-up task"
    );
    let (out, flights_dir) = output_dirs(&plan, args)?;
    let lab = Lab::write(&args.scenario, &out, args.seed)?;
    // The task flies in the lab, with the task's cable, magnet and payloads laid over it.
    let scenario_file = out.join("pickup.toml");
    let lab_text = std::fs::read_to_string(&lab.file)?;
    let layered = skyhook_physics::scenario::Scenario::layered_toml(&lab_text, scenario_text)
        .context("laying the pick-up task over the lab")?;
    std::fs::write(&scenario_file, layered)
        .with_context(|| format!("writing {}", scenario_file.display()))?;
    let mut timings = Timings {
        jobs: args.jobs.max(1),
        machine: machine(),
        ..Timings::default()
    };
    println!(
        "{}: {} methods x {} trials of the pick-up task ({} cm cable)",
        plan.name,
        plan.methods.len(),
        plan.trials,
        cm(PICKUP_CABLE_M)
    );
    let model_of = prepare_models(&plan, args, &lab, &out, &mut timings).await?;

    let t = Instant::now();
    let mut specs = Vec::new();
    for &method in &plan.methods {
        for trial in 0..plan.trials {
            let seed = 1000 * args.seed + 100 + trial as u64;
            specs.push(FlightSpec {
                method,
                course: plan.courses[0].clone(),
                cable_length_m: PICKUP_CABLE_M,
                seed,
                model: model_of.get(&method).cloned(),
                cem: args.cem.clone(),
                lead_in_ticks: LEAD_IN_TICKS,
                scenario: Some(scenario_file.clone()),
                pid: lab.pid_gains.clone(),
                sabotage: args.sabotage,
                adapter_args: args.adapter_args.clone(),
                audit: args.audit,
                log: flights_dir.join(format!("{}-pickup-seed{seed}.log", method.name())),
            });
        }
    }
    timings.flights = specs.len();
    let records = fly_all(&specs, args.jobs.max(1)).await?;
    for (spec, record) in specs.iter().zip(&records) {
        write_json(&spec.log.with_extension("json"), record)?;
    }
    timings.flights_s = t.elapsed().as_secs_f64();

    // Scores by method.
    let scores: Vec<TaskScore> = records.iter().map(|r| mission::score(r, &task)).collect();
    let mean =
        |v: Vec<f64>| -> Option<(f64, f64)> { report::Stat::of(&v).map(|s| (s.mean, s.std)) };
    let fmt = |v: Option<(f64, f64)>, scale: f64| match v {
        Some((m, s)) => format!("{:.1} ± {:.1}", m * scale, s * scale),
        None => "–".into(),
    };
    let mut markdown = format!(
        "## {}\n\n{} trials per method, {} cm cable, seeds {}..{}. The mission's legs end and \
         the adapter flushes on the phases vision detects; the simulator's own events \
         (`sim/phase`) only score them.\n\n\
         | method | delivered | picked up | released at the goal | returned \
         | pick-up time (s) | release error (cm) \
         | approach (px) | carry (px) | return (px) | failures |\n\
         |---|---|---|---|---|---|---|---|---|---|---|\n",
        plan.title,
        plan.trials,
        cm(PICKUP_CABLE_M),
        1000 * args.seed + 100,
        1000 * args.seed + 100 + plan.trials as u64 - 1
    );
    #[derive(serde::Serialize)]
    struct MethodRow {
        method: Method,
        trials: usize,
        delivered: usize,
        picked_up: usize,
        released_at_goal: usize,
        returned: usize,
        scores: Vec<TaskScore>,
    }
    let mut rows = Vec::new();
    for &method in &plan.methods {
        let mine: Vec<&TaskScore> = specs
            .iter()
            .zip(&scores)
            .filter(|(s, _)| s.method == method)
            .map(|(_, sc)| sc)
            .collect();
        let delivered = mine
            .iter()
            .filter(|s| s.outcome == TaskOutcome::Delivered)
            .count();
        let picked_up = mine.iter().filter(|s| s.pickup_s.is_some()).count();
        let released_at_goal = mine.iter().filter(|s| s.released_at_goal).count();
        let returned = mine.iter().filter(|s| s.returned).count();
        let leg = |name: &str| {
            mean(
                mine.iter()
                    .filter_map(|s| s.leg_errors_px.iter().find(|l| l.0 == name).map(|l| l.1))
                    .collect(),
            )
        };
        let mut failures: BTreeMap<&str, usize> = BTreeMap::new();
        for s in mine.iter().filter(|s| s.outcome != TaskOutcome::Delivered) {
            *failures.entry(s.outcome.describe()).or_default() += 1;
        }
        let failures = failures
            .iter()
            .map(|(k, n)| format!("{n} {k}"))
            .collect::<Vec<_>>()
            .join(", ");
        markdown += &format!(
            "| {} | {delivered}/{} | {picked_up}/{} | {released_at_goal}/{} | {returned}/{} \
             | {} | {} | {} | {} | {} | {} |\n",
            method.label(),
            mine.len(),
            mine.len(),
            mine.len(),
            mine.len(),
            fmt(mean(mine.iter().filter_map(|s| s.pickup_s).collect()), 1.0),
            fmt(
                mean(mine.iter().filter_map(|s| s.release_error_m).collect()),
                100.0
            ),
            fmt(leg("approach"), 1.0),
            fmt(leg("carry"), 1.0),
            fmt(leg("return"), 1.0),
            if failures.is_empty() {
                "–".into()
            } else {
                failures
            },
        );
        rows.push(MethodRow {
            method,
            trials: mine.len(),
            delivered,
            picked_up,
            released_at_goal,
            returned,
            scores: mine.into_iter().cloned().collect(),
        });
    }
    markdown += &detection_markdown(
        &rows
            .iter()
            .map(|r| (r.method, &r.scores[..]))
            .collect::<Vec<_>>(),
    );
    markdown += "\nDelivered: picked up, carried to the goal, released there (the planner's leg \
                 ends when the magnet's image reaches the goal by the authors' rule) and flown \
                 back, never leaving the view. Picked up, released at the goal (the magnet's \
                 true image within the authors' rule of the goal when the payload came off) and \
                 returned (the return leg flown to its end in view) are the simulator's truth. \
                 Release error: the magnet's distance from the release point when it let go. Leg \
                 errors: mean pixel distance to the goal of the tick before, over the trials \
                 that flew the leg. Detection latency: from the physics step of the event to the \
                 frame vision decided on (its capture latency included); missed: true events \
                 never detected before the flight ended; false: detections with no event behind \
                 them.\n";
    println!("\n{markdown}");

    // Figures: each method's first delivered flight (or its first), the latent method's
    // timeline.
    let shown: Vec<FlightRecord> = plan
        .methods
        .iter()
        .filter_map(|&m| {
            let mine = || {
                records
                    .iter()
                    .zip(&scores)
                    .filter(move |(r, _)| r.method == m)
            };
            mine()
                .find(|(_, s)| s.outcome == TaskOutcome::Delivered)
                .or_else(|| mine().next())
                .map(|(r, _)| r.clone())
        })
        .collect();
    figures::task(&out.join("magnetic.png"), &shown, &task)?;
    if let Some(f) = shown
        .iter()
        .find(|f| f.method.adapts())
        .or_else(|| shown.first())
    {
        figures::task_timeline(&out.join("magnetic-thumbnail.png"), f)?;
    }
    timings.total_s = started.elapsed().as_secs_f64();
    let timing_md = timings.markdown();
    println!("{timing_md}");
    std::fs::write(out.join("table.md"), format!("{markdown}{timing_md}"))
        .context("writing table.md")?;
    #[derive(serde::Serialize)]
    struct Summary<'a> {
        task: &'a PickupTask,
        lab: &'a str,
        methods: &'a [MethodRow],
        data: &'a DataPlan,
        small_models: bool,
        seed: u64,
        timings: &'a Timings,
    }
    write_json(
        &out.join("table.json"),
        &Summary {
            task: &task,
            lab: &lab.name,
            methods: &rows,
            data: &plan.data,
            small_models: plan.small_models,
            seed: args.seed,
            timings: &timings,
        },
    )?;
    publish(args, &out)?;
    println!("everything is in {}", out.display());
    Ok(())
}

/// The run's output directory (`--out`, or results/<name>) and its `flights/`, created; checks
/// the trial count first.
fn output_dirs(plan: &Plan, args: &RunArgs) -> anyhow::Result<(PathBuf, PathBuf)> {
    anyhow::ensure!(plan.trials >= 1, "--trials must be at least 1");
    let out = args
        .out
        .clone()
        .unwrap_or_else(|| PathBuf::from("results").join(&plan.name));
    let flights_dir = out.join("flights");
    std::fs::create_dir_all(&flights_dir)
        .with_context(|| format!("creating {}", flights_dir.display()))?;
    Ok((out, flights_dir))
}

/// Copies a run's table and figures to `--publish`.
fn publish(args: &RunArgs, out: &Path) -> anyhow::Result<()> {
    let Some(publish) = &args.publish else {
        return Ok(());
    };
    std::fs::create_dir_all(publish)?;
    for entry in std::fs::read_dir(out)? {
        let path = entry?.path();
        if matches!(
            path.extension().and_then(|e| e.to_str()),
            Some("md" | "json" | "png")
        ) {
            std::fs::copy(&path, publish.join(path.file_name().expect("a file")))?;
        }
    }
    println!("copied the table and figures to {}", publish.display());
    Ok(())
}

async fn run_table(which: TableKind, args: &RunArgs) -> anyhow::Result<()> {
    let started = Instant::now();
    let mut plan = plan(which, args);
    if let Some(methods) = &args.methods {
        plan.methods = methods.clone();
        plan.claims
            .retain(|(a, b)| methods.contains(a) && methods.contains(b));
    }
    if let Some(paths) = &args.paths {
        plan.courses
            .retain(|c| c.shape().is_some_and(|s| paths.contains(&s)));
    }
    if let Some(cables) = &args.test_cables_cm {
        anyhow::ensure!(
            !cables.is_empty(),
            "--test-cables-cm needs at least one length"
        );
        plan.test_cables_m = cables.iter().map(|&c| f64::from(c) / 100.0).collect();
    }
    let (out, flights_dir) = output_dirs(&plan, args)?;
    let lab = if args.rescore {
        earlier_lab(&out, args)?
    } else {
        Lab::write(&args.scenario, &out, args.seed)?
    };
    let mut timings = Timings {
        jobs: args.jobs.max(1),
        machine: machine(),
        ..Timings::default()
    };

    let model_of = if args.rescore {
        earlier_models(&plan, &out)
    } else {
        prepare_models(&plan, args, &lab, &out, &mut timings).await?
    };

    // 3. Flights, the same seeds for every method.
    let t = Instant::now();
    let mut specs = Vec::new();
    for &method in &plan.methods {
        for course in &plan.courses {
            for &cable in &plan.test_cables_m {
                for trial in 0..plan.trials {
                    let seed = 1000 * args.seed + 100 + trial as u64;
                    specs.push(FlightSpec {
                        method,
                        course: course.clone(),
                        cable_length_m: cable,
                        seed,
                        model: model_of.get(&method).cloned(),
                        cem: args.cem.clone(),
                        lead_in_ticks: LEAD_IN_TICKS,
                        scenario: Some(lab.file.clone()),
                        pid: lab.pid_gains.clone(),
                        sabotage: args.sabotage,
                        adapter_args: args.adapter_args.clone(),
                        audit: args.audit,
                        log: flights_dir.join(format!(
                            "{}-{}-{}cm-seed{seed}.log",
                            method.name(),
                            course.name(),
                            cm(cable)
                        )),
                    });
                }
            }
        }
    }
    timings.flights = specs.len();
    let records = if args.rescore {
        earlier_flights(&specs)?
    } else {
        let records = fly_all(&specs, args.jobs.max(1)).await?;
        for (spec, record) in specs.iter().zip(&records) {
            write_json(&spec.log.with_extension("json"), record)?;
        }
        records
    };
    timings.flights_s = t.elapsed().as_secs_f64();

    // 4. The table, the figures.
    let table = build_table(&plan, &specs, &records);
    let markdown = table.markdown();
    println!("\n{markdown}");
    let mut claim_failures = Vec::new();
    let mut claims_md = if plan.claims.is_empty() {
        String::new()
    } else {
        String::from("\nThe orderings, column by column (on the all-trials figure):\n\n")
    };
    let claimed = plan.claims.iter().map(|c| (c, true));
    let shown = plan.shown.iter().map(|c| (c, false));
    for (&(better, worse), verdict) in claimed.chain(shown) {
        let failures = report::ordering_failures(&table, better, worse);
        claims_md += &format!(
            "- {} beats {}: {} of {} columns{}{}\n",
            better.name(),
            worse.name(),
            table.columns.len() - failures.len(),
            table.columns.len(),
            if failures.is_empty() {
                String::new()
            } else {
                format!(" (not: {})", failures.join("; "))
            },
            if verdict {
                ""
            } else {
                " — shown, not part of the verdict"
            }
        );
        if verdict {
            claim_failures.extend(failures);
        }
    }
    // Paired over the same seeds: the orderings above, latent against history, and latent
    // against the oracle (the gap a perfect model would close).
    let mut pairs: Vec<(Method, Method)> = Vec::new();
    let always = [
        (Method::Latent, Method::History),
        (Method::Latent, Method::Oracle),
    ];
    for &pair in plan.claims.iter().chain(&plan.shown).chain(&always) {
        if !pairs.contains(&pair) {
            pairs.push(pair);
        }
    }
    let paired: Vec<paired::PairedComparison> = pairs
        .iter()
        .filter(|(a, b)| plan.methods.contains(a) && plan.methods.contains(b))
        .map(|&(a, b)| paired::PairedComparison::within(&table, a, b))
        .collect();
    for comparison in &paired {
        claims_md += &format!(
            "\nPaired over the same seeds, {} − {} (the headline pixel error per trial):\n\n{}",
            comparison.a,
            comparison.b,
            comparison.markdown()
        );
    }
    // The adapting methods' end posteriors, per path: shown for every run; for the quick
    // check's latent method also a condition of the verdict.
    let mut posteriors_md = String::new();
    let mut end_posteriors = BTreeMap::new();
    for &method in plan.methods.iter().filter(|m| m.adapts()) {
        for course in &plan.courses {
            let ends = report::end_posteriors(&records, method, course.name());
            for e in &ends {
                let label = format!("{} {} {} cm", method.name(), course.name(), e.cable_cm);
                posteriors_md += &if e.without == e.flights {
                    format!("- {label}: no posterior in any of {} flights\n", e.flights)
                } else {
                    format!(
                        "- {label}: last posterior μ {:+.2} (spread σ {:.2}, posterior σ {:.2}) over {} flights{}; settled after {} s (p50; longest {} s), overshoot {} (mean; largest {})\n",
                        e.mean,
                        e.std,
                        e.mean_posterior_std,
                        e.flights,
                        if e.without > 0 { format!(", {} without any", e.without) } else { String::new() },
                        e.settling_s_p50.map_or("–".into(), |s| format!("{s:.1}")),
                        e.settling_s_max.map_or("–".into(), |s| format!("{s:.1}")),
                        e.overshoot_mean.map_or("–".into(), |o| format!("{o:.2}")),
                        e.overshoot_max.map_or("–".into(), |o| format!("{o:.2}")),
                    )
                };
            }
            if method == Method::Latent && plan.latent_checks.is_some() {
                claim_failures.extend(report::posterior_failures(method, course.name(), &ends));
            }
            end_posteriors.insert(format!("{}-{}", method.name(), course.name()), ends);
        }
    }
    if let Some(allowed) = plan.latent_checks {
        claim_failures.extend(report::failure_count_failures(
            &table,
            Method::Latent,
            allowed,
        ));
    }
    if !posteriors_md.is_empty() {
        claims_md += &format!(
            "\nThe posteriors the flights ended with (settled: from where the mean stays within two of its last σ, and at least 0.1, of its last value; overshoot: how far it went past that value, away from the prior):\n\n{posteriors_md}"
        );
    }
    // Every flight's vision watches for a cargo as the pick-up deployment does; on these
    // paths no pick-up happens, so every phase event is false.
    let false_phases: Vec<String> = records
        .iter()
        .flat_map(|r| {
            r.detected_phases.iter().map(move |p| {
                format!(
                    "{} {} seed {} tick {}: {} ({})",
                    r.method.name(),
                    r.path,
                    r.seed,
                    p.tick,
                    p.phase,
                    p.evidence
                )
            })
        })
        .collect();
    claims_md += &format!(
        "\nPhase detection (vision's cargo detector, on in every flight; no pick-up happens \
         here): {} false detections over {} flights{}\n",
        false_phases.len(),
        records.len(),
        if false_phases.is_empty() {
            String::new()
        } else {
            format!(": {}", false_phases.join("; "))
        }
    );
    if plan.latent_checks.is_some() && !false_phases.is_empty() {
        claim_failures.push(format!(
            "{} false phase detections on the paths",
            false_phases.len()
        ));
    }
    if plan.latent_checks.is_some() {
        claims_md += &format!(
            "\nThe quick check's verdict (the orderings above that are part of it, the latent \
             posteriors separated by more than {} pooled posterior σ with σ below {}, at most \
             {} failed latent trial per cell, no phase detected): {}\n",
            report::MIN_SEPARATION_STD,
            report::MAX_ADAPTED_POSTERIOR_STD,
            plan.latent_checks.unwrap_or(0),
            if claim_failures.is_empty() {
                "pass".to_owned()
            } else {
                format!("fail ({})", claim_failures.join("; "))
            }
        );
    }
    if let Some(s) = args.sabotage {
        claims_md += &format!("\nSabotaged run: {s:?}.\n");
    }
    println!("{claims_md}");
    figures_for(&plan, &records, &out)?;
    timings.total_s = started.elapsed().as_secs_f64();
    if args.rescore {
        if let Some(earlier) = Timings::of_earlier_run(&out) {
            timings = Timings {
                rescored: true,
                ..earlier
            };
        }
    }
    let timing_md = timings.markdown();
    println!("{timing_md}");
    std::fs::write(
        out.join("table.md"),
        format!("{markdown}{claims_md}{timing_md}"),
    )
    .context("writing table.md")?;
    #[derive(serde::Serialize)]
    struct Summary<'a> {
        table: &'a Table,
        paired: &'a [paired::PairedComparison],
        end_posteriors: &'a BTreeMap<String, Vec<report::EndPosterior>>,
        sabotage: Option<Sabotage>,
        lab: &'a str,
        data: &'a DataPlan,
        small_models: bool,
        latent_dim: usize,
        seed: u64,
        claims_failed: &'a [String],
        timings: &'a Timings,
    }
    write_json(
        &out.join("table.json"),
        &Summary {
            table: &table,
            paired: &paired,
            end_posteriors: &end_posteriors,
            sabotage: args.sabotage,
            lab: &lab.name,
            data: &plan.data,
            small_models: plan.small_models,
            latent_dim: plan.latent_dim,
            seed: args.seed,
            claims_failed: &claim_failures,
            timings: &timings,
        },
    )?;
    publish(args, &out)?;
    println!("everything is in {}", out.display());
    if args.quick && !claim_failures.is_empty() {
        anyhow::bail!("the quick check fails: {}", claim_failures.join("; "));
    }
    Ok(())
}

/// The lab an earlier run flew (`--rescore`): its own `scenario.toml` and the lab's name from
/// its table.json, which must have been flown with the sabotage asked for now.
fn earlier_lab(out: &Path, args: &RunArgs) -> anyhow::Result<Lab> {
    let file = out.join("scenario.toml");
    anyhow::ensure!(
        file.exists(),
        "--rescore: {} is missing (fly the run first; --rescore flies nothing)",
        file.display()
    );
    // Reads the run's scenario and writes the same text back.
    // Its drone is already in the file.
    let mut lab = Lab::write(&file.display().to_string(), out, 0)?;
    let summary = out.join("table.json");
    if let Some(earlier) = std::fs::read_to_string(&summary)
        .ok()
        .and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok())
    {
        if let Some(name) = earlier["lab"].as_str() {
            lab.name = name.to_owned();
        }
        let asked = serde_json::to_value(args.sabotage)?;
        anyhow::ensure!(
            earlier["sabotage"] == asked,
            "--rescore: {} was flown with sabotage {}, not {asked}: pass the same --sabotage",
            summary.display(),
            earlier["sabotage"]
        );
    }
    Ok(lab)
}

/// The checkpoints an earlier run left for the plan's methods (`--rescore`: only their paths
/// go into the flight specs; nothing is flown with them).
fn earlier_models(plan: &Plan, out: &Path) -> BTreeMap<Method, PathBuf> {
    plan.methods
        .iter()
        .filter(|m| m.variant().is_some())
        .map(|&m| {
            let owner = m.model_owner();
            (m, out.join("models").join(format!("{}.skm", owner.name())))
        })
        .collect()
}

/// The flight records an earlier run wrote for `specs` (`--rescore`), in their order.
fn earlier_flights(specs: &[FlightSpec]) -> anyhow::Result<Vec<FlightRecord>> {
    specs
        .iter()
        .map(|spec| {
            let path = spec.log.with_extension("json");
            let text = std::fs::read_to_string(&path).with_context(|| {
                format!(
                    "--rescore: reading {} (fly the run first; --rescore flies nothing)",
                    path.display()
                )
            })?;
            let record: FlightRecord = serde_json::from_str(&text)
                .with_context(|| format!("--rescore: {} is not a flight record", path.display()))?;
            anyhow::ensure!(
                record.method == spec.method
                    && record.seed == spec.seed
                    && cm(record.cable_length_m) == cm(spec.cable_length_m),
                "--rescore: {} is {} seed {} at {} cm, not the {} seed {} at {} cm the plan asks for",
                path.display(),
                record.method.name(),
                record.seed,
                cm(record.cable_length_m),
                spec.method.name(),
                spec.seed,
                cm(spec.cable_length_m)
            );
            Ok(record)
        })
        .collect()
}

/// Steps 1 and 2 of every run: the training flights, then the models of the plan's methods
/// (one per learned method, reused from an earlier run with `--reuse-models`).
async fn prepare_models(
    plan: &Plan,
    args: &RunArgs,
    lab: &Lab,
    out: &Path,
    timings: &mut Timings,
) -> anyhow::Result<BTreeMap<Method, PathBuf>> {
    // 1. Training data.
    let t = Instant::now();
    let period_s = 1.0 / lab.scenario.physics.control_rate_hz;
    println!(
        "{}: {} training transitions ({}), {} methods, {} paths x {} cables x {} trials",
        plan.name,
        plan.data.transitions(period_s),
        plan.data
            .battery_flights()
            .iter()
            .map(|(c, m)| format!("{} cm {m:.1} min", cm(*c)))
            .collect::<Vec<_>>()
            .join(", "),
        plan.methods.len(),
        plan.courses.len(),
        plan.test_cables_m.len(),
        plan.trials
    );
    println!(
        "lab: {}; training data: {}",
        lab.name,
        match plan.data.source {
            TrainingData::Tracked => "tracked (renderer and vision, as `skyhook collect`)",
            TrainingData::Exact => "exact projection (ablation)",
        }
    );
    let dataset = training::collect(&plan.data, lab, &out.join("data"), args.jobs).await?;
    timings.data_s = t.elapsed().as_secs_f64();

    // 2. Models.
    let t = Instant::now();
    let models_dir = out.join("models");
    // With an on-policy round the first models are its start, and the round's own are flown.
    let round0_dir = if args.on_policy_trials.is_some() {
        models_dir.join("round0")
    } else {
        models_dir.clone()
    };
    std::fs::create_dir_all(&round0_dir)?;
    let mut owners: Vec<Method> = plan.methods.iter().map(|m| m.model_owner()).collect();
    owners.sort();
    owners.dedup();
    let jobs: Vec<(Method, ModelJob)> = owners
        .iter()
        .filter_map(|&m| {
            m.variant().map(|v| {
                (
                    m,
                    ModelJob {
                        config: {
                            let mut c =
                                training::model_config(v, plan.small_models, plan.latent_dim);
                            if let (Some(h), true) = (args.dynamics_variable_history, m.adapts()) {
                                c.history_steps = h;
                            }
                            c
                        },
                        options: {
                            let mut o = training::train_config(plan.small_models, args.seed);
                            if let Some(k) = args.rollout_loss_steps {
                                o.rollout_steps = k as usize;
                            }
                            if v == skyhook_model::Variant::Latent {
                                o.kl_weight = args.latent_kl_weight.unwrap_or(o.kl_weight);
                                o.min_posterior_std = args.latent_posterior_std_floor;
                            }
                            o
                        },
                        out: round0_dir.join(format!("{}.skm", m.name())),
                    },
                )
            })
        })
        .collect();
    let to_train: Vec<ModelJob> = jobs
        .iter()
        .filter(|(_, j)| !(args.reuse_models && training::reusable(j)))
        .map(|(_, j)| j.clone())
        .collect();
    if !to_train.is_empty() {
        println!(
            "training {} models, {} at a time",
            to_train.len(),
            args.jobs.max(1)
        );
        tokio::task::block_in_place(|| training::train_all(&dataset, &to_train, args.jobs))?;
    }
    let trained: BTreeMap<Method, PathBuf> = match args.on_policy_trials {
        None => jobs.into_iter().map(|(m, j)| (m, j.out)).collect(),
        Some(trials) => {
            let round = on_policy::Round {
                models: &jobs,
                base: &dataset,
                trials: trials as usize,
                data_seed: args.seed,
                lab,
                cem: args.cem.clone(),
                adapter_args: args.adapter_args.clone(),
                lead_in_ticks: LEAD_IN_TICKS,
                out,
                jobs: args.jobs,
                reuse_models: args.reuse_models,
            };
            round.run().await?
        }
    };
    let model_of: BTreeMap<Method, PathBuf> = plan
        .methods
        .iter()
        .filter_map(|&m| Some((m, trained.get(&m.model_owner())?.clone())))
        .collect();
    timings.training_s = t.elapsed().as_secs_f64();

    Ok(model_of)
}

fn build_table(plan: &Plan, specs: &[FlightSpec], records: &[FlightRecord]) -> Table {
    let columns: Vec<Column> = plan
        .courses
        .iter()
        .flat_map(|course| {
            plan.test_cables_m.iter().map(move |&c| Column {
                path: course.name().into(),
                cable_cm: cm(c),
            })
        })
        .collect();
    let mut outcomes: BTreeMap<(Method, String), Vec<report::Outcome>> = BTreeMap::new();
    for (spec, record) in specs.iter().zip(records) {
        let column = Column {
            path: spec.course.name().into(),
            cable_cm: cm(spec.cable_length_m),
        };
        outcomes
            .entry((spec.method, column.key()))
            .or_default()
            .push(report::outcome(record));
    }
    let mut cells: BTreeMap<Method, BTreeMap<String, Cell>> = BTreeMap::new();
    for ((method, key), o) in outcomes {
        cells.entry(method).or_default().insert(key, Cell::of(o));
    }
    let mut paper = BTreeMap::new();
    for &method in &plan.methods {
        if let Some(row) = (plan.paper)(method) {
            let mut by_key = BTreeMap::new();
            for c in &columns {
                if let Some(i) = report::paper_column_index(c, plan.paper_cables_cm) {
                    by_key.insert(c.key(), row[i]);
                }
            }
            paper.insert(method, by_key);
        }
    }
    Table {
        title: plan.title.clone(),
        columns,
        methods: plan.methods.clone(),
        cells,
        paper,
    }
}

fn figures_for(plan: &Plan, records: &[FlightRecord], out: &Path) -> anyhow::Result<()> {
    let cables: Vec<u32> = plan.test_cables_m.iter().map(|&c| cm(c)).collect();
    // The first trial of each cell is the one drawn.
    let first: Vec<FlightRecord> = {
        let mut seen = std::collections::BTreeSet::new();
        records
            .iter()
            .filter(|r| seen.insert((r.method, r.path.clone(), cm(r.cable_length_m))))
            .cloned()
            .collect()
    };
    figures::paths(&out.join("paths.png"), &first, &plan.courses, &cables)?;
    let timeline = plan.courses.first().expect("a course").name();
    figures::test_time(&out.join("test-time.png"), &first, timeline, &cables)?;
    if plan.methods.contains(&Method::Latent) {
        figures::posterior_trajectories(
            &out.join("posteriors.png"),
            records,
            Method::Latent,
            &cables,
        )?;
    }
    if let Some(circle) = first.iter().find(|r| {
        r.method == Method::Latent
            && r.path == PathShape::Circle.name()
            && cm(r.cable_length_m) == *cables.last().expect("cables")
    }) {
        figures::thumbnail(&out.join("circle-thumbnail.png"), circle)?;
    }
    Ok(())
}
