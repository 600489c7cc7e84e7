//! The stages every table run goes through, whatever it flies: the output directory and the
//! lab, the training data and the models, the flights and their records, and the files the
//! run ends with. A `--rescore` takes each stage's output from the earlier run instead.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;
use skyhook_model::DynamicsModel;

use crate::flight_record::FlightRecord;
use crate::flights::{fly_all, write_json};
use crate::on_policy;
use crate::plan::{Plan, LEAD_IN_TICKS};
use crate::report::cm;
use crate::run_args::RunArgs;
use crate::training::{self, Lab, ModelJob, TrainingData};
use crate::trial::{FlightSpec, Method};

/// One run on its way through the stages every experiment shares: where it writes, the lab it
/// flies, the times it takes. [`Run::start`] makes the output directory and writes the lab,
/// [`Run::models`] collects and trains (or finds an earlier run's models), [`Run::fly`] flies
/// the specs and writes each record (or reads them back under `--rescore`), and
/// [`Run::finish`] writes table.md and table.json and publishes them.
pub(crate) struct Run<'a> {
    pub(crate) args: &'a RunArgs,
    pub(crate) plan: Plan,
    pub(crate) out: PathBuf,
    pub(crate) flights_dir: PathBuf,
    pub(crate) lab: Lab,
    pub(crate) timings: Timings,
    started: Instant,
}

impl<'a> Run<'a> {
    /// The run's directories and lab: the scenario asked for written into the output
    /// directory, or under `--rescore` the one the earlier run flew.
    pub(crate) fn start(args: &'a RunArgs, plan: Plan, started: Instant) -> anyhow::Result<Self> {
        let (out, flights_dir) = output_dirs(&plan, args)?;
        let lab = if args.rescore {
            earlier_lab(&out, args)?
        } else {
            Lab::write(&args.scenario, &out, args.seed)?
        };
        Ok(Run {
            args,
            plan,
            out,
            flights_dir,
            lab,
            timings: Timings {
                jobs: args.jobs.max(1),
                machine: machine(),
                ..Timings::default()
            },
            started,
        })
    }

    /// Each method's checkpoint: trained ([`prepare_models`]), the ones `--models` names, or
    /// under `--rescore` the paths the earlier run left.
    pub(crate) async fn models(&mut self) -> anyhow::Result<BTreeMap<Method, PathBuf>> {
        if self.args.rescore {
            Ok(earlier_models(&self.plan, &self.out))
        } else if let Some(dir) = &self.args.models {
            given_models(&self.plan, dir)
        } else {
            prepare_models(
                &self.plan,
                self.args,
                &self.lab,
                &self.out,
                &mut self.timings,
            )
            .await
        }
    }

    /// The plan's flights in `scenario`, with the lab's PID gains, logged under the run's
    /// `flights/` ([`Plan::flight_specs`]).
    pub(crate) fn specs(
        &self,
        model_of: &BTreeMap<Method, PathBuf>,
        scenario: &Path,
    ) -> Vec<FlightSpec> {
        self.plan.flight_specs(
            self.args,
            model_of,
            scenario,
            self.lab.pid_gains.as_ref(),
            &self.flights_dir,
        )
    }

    /// Flies `specs`, `--jobs` at a time, and writes each flight's record beside its log; under
    /// `--rescore` reads the earlier run's records instead.
    pub(crate) async fn fly(&mut self, specs: &[FlightSpec]) -> anyhow::Result<Vec<FlightRecord>> {
        let t = Instant::now();
        self.timings.flights = specs.len();
        let records = if self.args.rescore {
            earlier_flights(specs)?
        } else {
            let records = fly_all(specs, self.args.jobs.max(1)).await?;
            for (spec, record) in specs.iter().zip(&records) {
                write_json(&spec.log.with_extension("json"), record)?;
            }
            records
        };
        self.timings.flights_s = t.elapsed().as_secs_f64();
        Ok(records)
    }

    /// Closes the run: its times (the earlier run's under `--rescore`) printed and appended to
    /// `report` in table.md, `summary` (given the times) in table.json, both copied to
    /// `--publish`.
    pub(crate) fn finish<S: serde::Serialize>(
        mut self,
        report: &str,
        summary: impl FnOnce(&Timings) -> S,
    ) -> anyhow::Result<()> {
        self.timings.total_s = self.started.elapsed().as_secs_f64();
        if self.args.rescore {
            if let Some(earlier) = Timings::of_earlier_run(&self.out) {
                self.timings = Timings {
                    rescored: true,
                    ..earlier
                };
            }
        }
        let timing_md = self.timings.markdown();
        println!("{timing_md}");
        std::fs::write(self.out.join("table.md"), format!("{report}{timing_md}"))
            .context("writing table.md")?;
        write_json(&self.out.join("table.json"), &summary(&self.timings))?;
        publish(self.args, &self.out)?;
        println!("everything is in {}", self.out.display());
        Ok(())
    }
}

/// Wall time of each stage, for the results page.
#[derive(Debug, Default, Clone, serde::Serialize, serde::Deserialize)]
pub(crate) struct Timings {
    pub(crate) data_s: f64,
    pub(crate) training_s: f64,
    pub(crate) flights_s: f64,
    pub(crate) total_s: f64,
    pub(crate) flights: usize,
    pub(crate) jobs: usize,
    pub(crate) machine: String,
    /// The flights were scored again by a later `--rescore`; the times are the run's.
    #[serde(default)]
    pub(crate) rescored: bool,
}

impl Timings {
    /// The run's own times, for a `--rescore` of its flights (`None` when its table.json is
    /// missing or has none).
    pub(crate) fn of_earlier_run(out: &Path) -> Option<Self> {
        let text = std::fs::read_to_string(out.join("table.json")).ok()?;
        let json: serde_json::Value = serde_json::from_str(&text).ok()?;
        serde_json::from_value(json.get("timings")?.clone()).ok()
    }

    /// The line the tables end with.
    pub(crate) fn markdown(&self) -> String {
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

/// The run's output directory (`--out`, or results/<name>) and its `flights/`, created; checks
/// the trial count and the adapter's extra arguments first.
fn output_dirs(plan: &Plan, args: &RunArgs) -> anyhow::Result<(PathBuf, PathBuf)> {
    anyhow::ensure!(plan.trials >= 1, "--trials must be at least 1");
    crate::flight::check_adapter_extras(&args.adapter_args).context("--adapter-arg")?;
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

/// The checkpoints `--models DIR` holds for the plan's learned methods (`DIR/<model>.skm`),
/// each loaded to check that it is there and is the variant its method flies.
fn given_models(plan: &Plan, dir: &Path) -> anyhow::Result<BTreeMap<Method, PathBuf>> {
    let mut model_of = BTreeMap::new();
    for &method in &plan.methods {
        let owner = method.model_owner();
        let Some(variant) = owner.variant() else {
            continue;
        };
        let path = dir.join(format!("{}.skm", owner.name()));
        let model = DynamicsModel::load(&path).with_context(|| {
            format!(
                "--models: {} flies {} (train it with `skyhook train --variant {variant} \
                 --out {}`)",
                method.name(),
                path.display(),
                path.display()
            )
        })?;
        anyhow::ensure!(
            model.config.variant == variant,
            "--models: {} is a {} model; {} flies a {variant} one",
            path.display(),
            model.config.variant,
            method.name()
        );
        model_of.insert(method, path);
    }
    println!(
        "{}: flying the models in {} ({} methods, {} paths x {} cables x {} trials); nothing \
         is collected or trained",
        plan.name,
        dir.display(),
        plan.methods.len(),
        plan.courses.len(),
        plan.test_cables_m.len(),
        plan.trials
    );
    Ok(model_of)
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
/// (one per learned method, reused from an earlier run with `--reuse-models`, and trained
/// again after an on-policy round when one is asked for). Returns each method's checkpoint.
async fn prepare_models(
    plan: &Plan,
    args: &RunArgs,
    lab: &Lab,
    out: &Path,
    timings: &mut Timings,
) -> anyhow::Result<BTreeMap<Method, PathBuf>> {
    // 1. Training data.
    let t = Instant::now();
    print_data_plan(plan, lab);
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
    let jobs = model_jobs(plan, args, &round0_dir);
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

/// The run's opening lines: how much training data of which cables, and what is flown.
fn print_data_plan(plan: &Plan, lab: &Lab) {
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
}

/// One training job per model the plan's methods fly (methods that share a model share its
/// job), with the run's ablations applied, writing to `models_dir`.
fn model_jobs(plan: &Plan, args: &RunArgs, models_dir: &Path) -> Vec<(Method, ModelJob)> {
    let mut owners: Vec<Method> = plan.methods.iter().map(|m| m.model_owner()).collect();
    owners.sort();
    owners.dedup();
    owners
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
                        out: models_dir.join(format!("{}.skm", m.name())),
                    },
                )
            })
        })
        .collect()
}
