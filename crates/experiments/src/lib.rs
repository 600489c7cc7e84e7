//! `skyhook experiment`: the paper's Tables I and II and its result figures, reproduced in
//! simulation through the real system.
//!
//! Each run: training flights ([`training`]), the models trained on them, then every trial
//! flown through the real processes in simulation time ([`flight`]), scored ([`report`]) and
//! drawn ([`figures`]). Everything lands in the output directory: the data, the checkpoints,
//! each flight's record (JSON) and node logs, `table.md`, `table.json` and the PNGs.

// Layered one way, each module importing only those listed before it: the task and the trial
// are data, a flight's record holds what was flown, scoring and detection read records, flight
// and mission fly trials; a run's options, its plan, the stages every run goes through and the
// reports of the tables and the pick-up task come last, and this module runs them.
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
mod pickup_report;
mod plan;
pub mod report;
pub mod run_args;
mod stages;
mod table_report;
pub mod task;
pub mod training;
pub mod trial;
pub mod wall_clock;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;

use pickup_report::PickupReport;
use plan::{Plan, TableKind};
use report::Table;
pub use run_args::RunArgs;
use stages::{Run, Timings};
use table_report::Verdict;
use task::PickupTask;
use training::DataPlan;
use trial::Sabotage;

pub use flights::fly_trial;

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

/// The pick-up task: the task laid over the lab, its flights through the stages, each scored
/// on the task.
async fn run_magnetic(args: &RunArgs) -> anyhow::Result<()> {
    let started = Instant::now();
    let task = task::committed_task()?;
    let plan = Plan::pickup(args, &task);
    anyhow::ensure!(
        !args.rescore,
        "--rescore is for the tables (table1, table2, use-cases), not the pick-up task"
    );
    let mut run = Run::start(args, plan, started)?;
    // The task flies in the lab, with the task's cable, magnet and payloads laid over it.
    let scenario_file = run.out.join("pickup.toml");
    let lab_text = std::fs::read_to_string(&run.lab.file)?;
    let layered =
        skyhook_physics::scenario::Scenario::layered_toml(&lab_text, task::PICKUP_SCENARIO_TEXT)
            .context("laying the pick-up task over the lab")?;
    std::fs::write(&scenario_file, layered)
        .with_context(|| format!("writing {}", scenario_file.display()))?;
    println!(
        "{}: {} methods x {} trials of the pick-up task ({} cm cable)",
        run.plan.name,
        run.plan.methods.len(),
        run.plan.trials,
        report::cm(task::PICKUP_CABLE_M)
    );
    let model_of = run.models().await?;
    let specs = run.specs(&model_of, &scenario_file);
    let records = run.fly(&specs).await?;

    let scores = pickup_report::scores(&records, &task);
    let report = PickupReport::of(&run.plan, &specs, &scores, args.seed);
    println!("\n{}", report.markdown);
    pickup_report::figures(&run.out, &run.plan, &records, &scores, &task)?;
    #[derive(serde::Serialize)]
    struct Summary<'a> {
        task: &'a PickupTask,
        lab: &'a str,
        methods: &'a [pickup_report::MethodRow],
        data: &'a DataPlan,
        /// The checkpoints' directory when `--models` gave them: nothing was collected or
        /// trained, and `data` says what the run's own training would have been.
        #[serde(skip_serializing_if = "Option::is_none")]
        models_from: Option<&'a Path>,
        small_models: bool,
        seed: u64,
        timings: Timings,
    }
    let (lab, data, small_models) = (
        run.lab.name.clone(),
        run.plan.data.clone(),
        run.plan.small_models,
    );
    run.finish(&report.markdown, |timings| Summary {
        task: &task,
        lab: &lab,
        methods: &report.rows,
        data: &data,
        models_from: args.models.as_deref(),
        small_models,
        seed: args.seed,
        timings: timings.clone(),
    })
}

/// A table (Table I, Table II, the use cases): the plan's flights through the stages, the
/// table and its verdict; a quick run fails unless its checks hold.
async fn run_table(which: TableKind, args: &RunArgs) -> anyhow::Result<()> {
    let started = Instant::now();
    let plan = Plan::table(which, args)?;
    let mut run = Run::start(args, plan, started)?;
    let model_of = run.models().await?;
    // 3. Flights, the same seeds for every method.
    let specs = run.specs(&model_of, &run.lab.file);
    let records = run.fly(&specs).await?;

    // 4. The table, the figures.
    let table = table_report::build_table(&run.plan, &specs, &records);
    let markdown = table.markdown();
    println!("\n{markdown}");
    let verdict = Verdict::of(&run.plan, &table, &records, args.sabotage);
    println!("{}", verdict.markdown);
    table_report::figures_for(&run.plan, &records, &run.out)?;
    #[derive(serde::Serialize)]
    struct Summary<'a> {
        table: &'a Table,
        paired: &'a [paired::PairedComparison],
        end_posteriors: &'a BTreeMap<String, Vec<report::EndPosterior>>,
        sabotage: Option<Sabotage>,
        lab: &'a str,
        data: &'a DataPlan,
        /// The checkpoints' directory when `--models` gave them: nothing was collected or
        /// trained, and `data` says what the run's own training would have been.
        #[serde(skip_serializing_if = "Option::is_none")]
        models_from: Option<&'a Path>,
        small_models: bool,
        latent_dim: usize,
        seed: u64,
        claims_failed: &'a [String],
        timings: Timings,
    }
    let (lab, data) = (run.lab.name.clone(), run.plan.data.clone());
    let (small_models, latent_dim) = (run.plan.small_models, run.plan.latent_dim);
    run.finish(&format!("{markdown}{}", verdict.markdown), |timings| {
        Summary {
            table: &table,
            paired: &verdict.paired,
            end_posteriors: &verdict.end_posteriors,
            sabotage: args.sabotage,
            lab: &lab,
            data: &data,
            models_from: args.models.as_deref(),
            small_models,
            latent_dim,
            seed: args.seed,
            claims_failed: &verdict.failures,
            timings: timings.clone(),
        }
    })?;
    if args.quick && !verdict.failures.is_empty() {
        anyhow::bail!("the quick check fails: {}", verdict.failures.join("; "));
    }
    Ok(())
}
