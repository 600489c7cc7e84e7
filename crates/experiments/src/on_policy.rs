//! On-policy rounds: PETS' loop, an ablation the paper does not run. The paper trains once,
//! on data a pilot flew ("any off-policy data collection method ... could also be used",
//! section IV-A); PETS (Chua et al. 2018) flies its controller, adds the flights to the data
//! and trains again. Here each learned controller flies the paper's three paths with each
//! training cable on seeds of its own (never a test trial's), its flights become recordings
//! of their cable's task beside the table's training flights, and its model is trained again,
//! from scratch, on both, with the same configuration and options. The plan audits (`crate::gap`)
//! say why this may matter: along their own plans the models miss the next observation by
//! 5-12 px, against about 3 px on flights like their training data (`skyhook model eval`),
//! so CEM plans where the pilot's data are thin.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::Context;
use skyhook_model::{Dataset, Recording};
use skyhook_planner::reference::PathShape;

use crate::flight_record::FlightRecord;
use crate::training::{Lab, ModelJob};
use crate::trial::{Course, FlightSpec, Method};

/// Trial seeds of the on-policy flights start here (per data seed, as the test trials' start
/// at 100): well clear of any table's test trials.
pub const FIRST_SEED: u64 = 500;

/// What one round flies and trains.
pub struct Round<'a> {
    /// The round-0 models: each learned method's job, its checkpoint trained on the table's
    /// data alone.
    pub models: &'a [(Method, ModelJob)],
    /// The table's training data, which the round-0 models were trained on: the round's
    /// datasets are its files with the round's flights beside them, and its tasks' cables
    /// are the ones the round flies.
    pub base: &'a Dataset,
    /// Flights per path and cable.
    pub trials: usize,
    /// The run's data seed (`--seed`).
    pub data_seed: u64,
    pub lab: &'a Lab,
    pub cem: Option<PathBuf>,
    pub adapter_args: Vec<String>,
    pub lead_in_ticks: u64,
    /// Where the flights, their recordings and the new checkpoints go.
    pub out: &'a Path,
    pub jobs: usize,
    pub reuse_models: bool,
}

impl Round<'_> {
    /// The training tasks' cable lengths, metres.
    fn cables_m(&self) -> Vec<f64> {
        self.base
            .tasks
            .iter()
            .filter_map(|t| t.label.cable_length_m)
            .collect()
    }

    /// The checkpoint a method's round writes.
    pub fn checkpoint(&self, method: Method) -> PathBuf {
        self.out
            .join("models")
            .join(format!("{}.skm", method.name()))
    }

    /// The flights a method flies for the round: the paper's three paths, every training
    /// cable, `trials` seeds from [`FIRST_SEED`].
    pub fn flights(&self, method: Method, model: &Path) -> Vec<FlightSpec> {
        let flights_dir = self.out.join("on-policy").join("flights");
        let mut specs = Vec::new();
        for shape in [PathShape::Circle, PathShape::Square, PathShape::Figure8] {
            let course = Course::Path(shape);
            for cable in self.cables_m() {
                for trial in 0..self.trials {
                    let seed = 1000 * self.data_seed + FIRST_SEED + trial as u64;
                    specs.push(FlightSpec {
                        method,
                        course: course.clone(),
                        cable_length_m: cable,
                        seed,
                        model: Some(model.to_path_buf()),
                        cem: self.cem.clone(),
                        lead_in_ticks: self.lead_in_ticks,
                        scenario: Some(self.lab.file.clone()),
                        pid: None,
                        sabotage: None,
                        adapter_args: self.adapter_args.clone(),
                        audit: false,
                        log: flights_dir.join(format!(
                            "{}-{}-{}cm-seed{seed}.log",
                            method.name(),
                            course.name(),
                            crate::report::cm(cable)
                        )),
                    });
                }
            }
        }
        specs
    }

    /// Flies every method's round, writes the flights' recordings to
    /// `on-policy/<method>/`, and trains each method again on the table's data and its own
    /// flights. Returns each method's new checkpoint. A checkpoint an earlier run left is kept
    /// under `reuse_models` when its settings match, and its round is not flown again.
    pub async fn run(&self) -> anyhow::Result<BTreeMap<Method, PathBuf>> {
        let mut checkpoints = BTreeMap::new();
        let mut to_train: Vec<(Dataset, ModelJob)> = Vec::new();
        for (method, round0) in self.models {
            let job = ModelJob {
                out: self.checkpoint(*method),
                ..round0.clone()
            };
            checkpoints.insert(*method, job.out.clone());
            if self.reuse_models && crate::training::reusable(&job) {
                println!(
                    "on-policy round: {} kept from an earlier run ({})",
                    method.name(),
                    job.out.display()
                );
                continue;
            }
            let specs = self.flights(*method, &round0.out);
            println!(
                "on-policy round: {} flies {} flights (3 paths x {} cables x {} seeds from {})",
                method.name(),
                specs.len(),
                self.cables_m().len(),
                self.trials,
                1000 * self.data_seed + FIRST_SEED
            );
            if let Some(dir) = specs.first().and_then(|s| s.log.parent()) {
                std::fs::create_dir_all(dir)
                    .with_context(|| format!("creating {}", dir.display()))?;
            }
            let records = crate::flights::fly_all(&specs, self.jobs.max(1)).await?;
            let data_dir = self.out.join("on-policy").join(method.name());
            std::fs::create_dir_all(&data_dir)
                .with_context(|| format!("creating {}", data_dir.display()))?;
            let mut own = Vec::new();
            for (spec, record) in specs.iter().zip(&records) {
                crate::flights::write_json(&spec.log.with_extension("json"), record)?;
                if let Some(r) = self.recording_of(spec, record, &round0.out) {
                    let path = data_dir.join(
                        spec.log
                            .with_extension("npz")
                            .file_name()
                            .expect("a file name"),
                    );
                    r.save(&path)
                        .with_context(|| format!("writing {}", path.display()))?;
                    own.push((path, r));
                }
            }
            let added: usize = own.iter().map(|(_, r)| r.steps.len()).sum();
            let dataset = Dataset::from_recordings([self.base_recordings()?, own].concat())
                .context("the table's data with the on-policy flights")?;
            println!(
                "on-policy round: {} trains again on {} transitions ({added} of its own flights)",
                method.name(),
                dataset.transitions()
            );
            to_train.push((dataset, job));
        }
        if !to_train.is_empty() {
            tokio::task::block_in_place(|| crate::training::train_each(&to_train, self.jobs))?;
        }
        Ok(checkpoints)
    }

    /// The recordings the base dataset was made of, read again from its files.
    fn base_recordings(&self) -> anyhow::Result<Vec<(PathBuf, Recording)>> {
        self.base
            .tasks
            .iter()
            .flat_map(|t| &t.files)
            .map(|f| Ok((f.clone(), Recording::load(f)?)))
            .collect()
    }

    /// A flight's transitions as training data, `None` for a flight without any.
    fn recording_of(
        &self,
        spec: &FlightSpec,
        record: &FlightRecord,
        model: &Path,
    ) -> Option<Recording> {
        let period_s = 1.0 / self.lab.scenario.physics.control_rate_hz;
        let source = format!(
            "on-policy flight: {} on the {}, {} m cable, seed {}, model {}",
            spec.method.name(),
            spec.course.name(),
            spec.cable_length_m,
            spec.seed,
            model.display()
        );
        let r = record.recording(period_s, source);
        (!r.steps.is_empty()).then_some(r)
    }
}
