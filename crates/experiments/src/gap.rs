//! Where a learned controller's gap to the oracle is: the plan audits a run's planners wrote
//! (`--audit`, [`skyhook_planner::audit`]) summed up per method and column.
//!
//! For every tick of the tracking part (from the path's start) the audit holds the model's
//! predicted path of its chosen sequence, the simulator's physics' path of the same sequence
//! from the exact state, and the costs of the horizon: what the model expected of its plan,
//! what the plan does on the physics (as the camera shows it, and at the ticks, the oracle's
//! objective), and what the oracle's own plans from the same state do at the same CEM budget
//! and at four times it. From them:
//!
//! - **model error along its own plan**, per horizon step: the RMS pixel distance of the
//!   model's prediction from the physics', and its mean (a bias the planner can exploit
//!   shows as a mean near the RMS);
//! - **one step, against what happened**: the model's and the physics' predictions of the
//!   next observation against the observation (the physics' is the floor no model of the
//!   mean dynamics passes: gusts, per-tick latency, tracking noise);
//! - **optimism**: the plan's physics cost as the camera shows it minus what the model
//!   expected (both of observations, a camera latency behind the ticks);
//! - **regret**: the plan's physics cost at the ticks minus the oracle's at the same budget
//!   (both the oracle's objective: what the model, and the observation it plans from instead
//!   of the exact state, cost);
//! - **budget headroom**: the oracle's cost at the budget minus at four times it.
//!
//! Costs are per tick (the CEM's weighted L1 summed over the horizon), each a mean over the
//! trials' means with its 95 % interval over trials.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::Context;
use serde::Serialize;
use skyhook_msgs::PayloadState;
use skyhook_planner::audit::{horizon_cost, read_audit, PlanAuditLine};

use crate::flight_record::FlightRecord;
use crate::report::{IMAGE_HEIGHT_PX, IMAGE_WIDTH_PX};

#[derive(clap::Args, Debug, Clone)]
pub struct GapArgs {
    /// A run's output directory whose flights were flown with `--audit`
    /// (flights/*.audit.jsonl beside flights/*.json).
    pub run: PathBuf,
    /// Also copy gap.md and gap.json here (docs/results/... for the results page).
    #[arg(long)]
    pub publish: Option<PathBuf>,
}

/// A mean over trials with its 95 % interval (half-width; 0 for one trial).
#[derive(Debug, Clone, Copy, Serialize, PartialEq)]
pub struct OverTrials {
    pub mean: f64,
    pub ci95: f64,
    pub trials: usize,
}

impl OverTrials {
    pub fn of(values: &[f64]) -> Option<Self> {
        let values: Vec<f64> = values.iter().copied().filter(|v| v.is_finite()).collect();
        let n = values.len();
        if n == 0 {
            return None;
        }
        let mean = values.iter().sum::<f64>() / n as f64;
        let ci95 = if n > 1 {
            let var = values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1) as f64;
            crate::paired::t_975(n - 1) * (var / n as f64).sqrt()
        } else {
            0.0
        };
        Some(Self {
            mean,
            ci95,
            trials: n,
        })
    }

    fn text(this: Option<Self>) -> String {
        this.map_or("–".into(), |s| format!("{:.2} ± {:.2}", s.mean, s.ci95))
    }
}

/// One method on one column.
#[derive(Debug, Clone, Serialize)]
pub struct GapCell {
    pub method: String,
    pub column: String,
    pub trials: usize,
    /// Audited ticks of the tracking part, over all trials.
    pub ticks: usize,
    /// RMS pixel distance of the model's predicted observation from the physics', per horizon
    /// step (1 step ahead first), over ticks where the physics keeps the payload in view.
    pub model_vs_physics_rms_px: Vec<f64>,
    /// The length of the mean of those distances as vectors, px: the systematic part.
    pub model_vs_physics_bias_px: Vec<f64>,
    /// The depth channel the pixels leave out: RMS of the model's predicted blob area off the
    /// physics', per cent of the physics', per horizon step.
    pub model_vs_physics_area_rms_pct: Vec<f64>,
    /// One step ahead, RMS pixel distance from the next observation: the model's prediction,
    /// and the physics' (the floor of a model of the mean dynamics).
    pub next_observation_model_rms_px: Option<f64>,
    pub next_observation_physics_rms_px: Option<f64>,
    pub expected_cost: Option<OverTrials>,
    /// The plan on the physics as the camera shows it (the like of `expected_cost`).
    pub physics_observed_cost: Option<OverTrials>,
    /// The plan on the physics at the ticks (the like of the oracle's costs).
    pub physics_cost: Option<OverTrials>,
    pub oracle_cost: Option<OverTrials>,
    pub oracle_larger_budget_cost: Option<OverTrials>,
    /// Physics cost as the camera shows it − expected cost, per trial.
    pub optimism: Option<OverTrials>,
    /// Physics cost at the ticks − the oracle's at the same budget, per trial.
    pub regret: Option<OverTrials>,
    /// The oracle's cost at the budget − at four times it, per trial.
    pub budget_headroom: Option<OverTrials>,
}

fn pixels(a: [f64; 3], b: [f64; 3]) -> (f64, f64) {
    (
        (a[0] - b[0]) * IMAGE_WIDTH_PX,
        (a[1] - b[1]) * IMAGE_HEIGHT_PX,
    )
}

/// Accumulates one cell's ticks.
#[derive(Default)]
struct CellAccumulator {
    trials: usize,
    ticks: usize,
    /// Per horizon step: (sum of squared distance, sum of du, sum of dv, count).
    steps: Vec<(f64, f64, f64, usize)>,
    /// Per horizon step: (sum of squared relative area error, count).
    area_steps: Vec<(f64, usize)>,
    next_model: (f64, usize),
    next_physics: (f64, usize),
    /// Per trial: mean expected, physics at the ticks, oracle, oracle at the larger budget,
    /// physics as the camera shows it.
    per_trial: Vec<[f64; 5]>,
}

impl CellAccumulator {
    fn add_flight(&mut self, record: &FlightRecord, lines: &[PlanAuditLine]) {
        let start = record.started_at.unwrap_or(0);
        let tracked: Vec<&PlanAuditLine> = lines.iter().filter(|l| l.tick >= start).collect();
        if tracked.is_empty() {
            return;
        }
        self.trials += 1;
        self.ticks += tracked.len();
        let mut sums = [0.0; 5];
        for line in &tracked {
            let h = line.predicted.len().min(line.physics_observed.len());
            if self.steps.len() < h {
                self.steps.resize(h, (0.0, 0.0, 0.0, 0));
                self.area_steps.resize(h, (0.0, 0));
            }
            for k in 0..h {
                if let Some(physics) = line.physics_observed[k] {
                    let (du, dv) = pixels(line.predicted[k], physics);
                    let s = &mut self.steps[k];
                    (s.0, s.1, s.2, s.3) = (s.0 + du * du + dv * dv, s.1 + du, s.2 + dv, s.3 + 1);
                    if physics[2] > 0.0 {
                        let relative = (line.predicted[k][2] - physics[2]) / physics[2];
                        let a = &mut self.area_steps[k];
                        (a.0, a.1) = (a.0 + relative * relative, a.1 + 1);
                    }
                }
            }
            if let Some(next) = record.states.get(&(line.tick + 1)).map(|s| s.to_array()) {
                if let Some(first) = line.predicted.first() {
                    let (du, dv) = pixels(*first, next);
                    self.next_model.0 += du * du + dv * dv;
                    self.next_model.1 += 1;
                }
                if let Some(Some(first)) = line.physics_observed.first() {
                    let (du, dv) = pixels(*first, next);
                    self.next_physics.0 += du * du + dv * dv;
                    self.next_physics.1 += 1;
                }
            }
            let observed_cost = horizon_cost(
                &line.cost,
                line.physics_observed
                    .iter()
                    .map(|s| s.map(PayloadState::from_array)),
                &line
                    .goals
                    .iter()
                    .map(|g| PayloadState::from_array(*g))
                    .collect::<Vec<_>>(),
            );
            for (sum, cost) in sums.iter_mut().zip([
                line.expected_cost,
                line.physics_cost,
                line.oracle_cost,
                line.oracle_larger_budget_cost,
                observed_cost,
            ]) {
                *sum += cost;
            }
        }
        self.per_trial.push(sums.map(|s| s / tracked.len() as f64));
    }

    fn finish(self, method: &str, column: &str) -> GapCell {
        let rms = |(sq, n): (f64, usize)| (n > 0).then(|| (sq / n as f64).sqrt());
        let column_of = |i: usize| -> Vec<f64> { self.per_trial.iter().map(|t| t[i]).collect() };
        let difference = |a: usize, b: usize| -> Vec<f64> {
            self.per_trial.iter().map(|t| t[a] - t[b]).collect()
        };
        GapCell {
            method: method.into(),
            column: column.into(),
            trials: self.trials,
            ticks: self.ticks,
            model_vs_physics_rms_px: self
                .steps
                .iter()
                .map(|s| (s.0 / s.3.max(1) as f64).sqrt())
                .collect(),
            model_vs_physics_bias_px: self
                .steps
                .iter()
                .map(|s| (s.1 / s.3.max(1) as f64).hypot(s.2 / s.3.max(1) as f64))
                .collect(),
            model_vs_physics_area_rms_pct: self
                .area_steps
                .iter()
                .map(|a| 100.0 * (a.0 / a.1.max(1) as f64).sqrt())
                .collect(),
            next_observation_model_rms_px: rms(self.next_model),
            next_observation_physics_rms_px: rms(self.next_physics),
            expected_cost: OverTrials::of(&column_of(0)),
            physics_observed_cost: OverTrials::of(&column_of(4)),
            physics_cost: OverTrials::of(&column_of(1)),
            oracle_cost: OverTrials::of(&column_of(2)),
            oracle_larger_budget_cost: OverTrials::of(&column_of(3)),
            optimism: OverTrials::of(&difference(4, 0)),
            regret: OverTrials::of(&difference(1, 2)),
            budget_headroom: OverTrials::of(&difference(2, 3)),
        }
    }
}

/// The column a flight belongs to, as the tables name it (`circle-18cm`).
fn column_key(record: &FlightRecord) -> String {
    format!(
        "{}-{}cm",
        record.path,
        crate::report::cm(record.cable_length_m)
    )
}

/// Reads every audited flight of `run` and sums them up per method and column.
pub fn cells(run: &Path) -> anyhow::Result<Vec<GapCell>> {
    let flights = run.join("flights");
    let mut audits: Vec<PathBuf> = std::fs::read_dir(&flights)
        .with_context(|| format!("reading {}", flights.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.to_string_lossy().ends_with(".audit.jsonl"))
        .collect();
    audits.sort();
    anyhow::ensure!(
        !audits.is_empty(),
        "{} has no plan audits (*.audit.jsonl): fly the run with --audit",
        flights.display()
    );
    let mut accumulators: BTreeMap<(String, String), CellAccumulator> = BTreeMap::new();
    for audit in &audits {
        let name = audit.to_string_lossy();
        let record_path = PathBuf::from(name.trim_end_matches(".audit.jsonl").to_owned() + ".json");
        let text = std::fs::read_to_string(&record_path).with_context(|| {
            format!(
                "reading {}, the flight record of {}",
                record_path.display(),
                audit.display()
            )
        })?;
        let record: FlightRecord = serde_json::from_str(&text)
            .with_context(|| format!("{} is not a flight record", record_path.display()))?;
        let lines = read_audit(audit)?;
        accumulators
            .entry((record.method.name().to_owned(), column_key(&record)))
            .or_default()
            .add_flight(&record, &lines);
    }
    Ok(accumulators
        .into_iter()
        .map(|((method, column), acc)| acc.finish(&method, &column))
        .collect())
}

/// The gap tables, in markdown.
pub fn markdown(run: &Path, cells: &[GapCell]) -> String {
    let mut text = format!(
        "### Where the gap to the oracle is (plan audits of {})\n\n\
         Every tick from the path's start, the plan each planner chose replayed on the \
         simulator's physics (noise off) from the exact state, beside the oracle's plans from \
         the same state at the same CEM budget and at 4 times it.\n\n\
         **Costs per tick** (the CEM's weighted L1 summed over the horizon; mean over trials \
         ± 95 % interval): what the model expected of its plan (its predicted observations), \
         what the plan does on the physics as the camera shows it and at the ticks (the \
         oracle's objective), the oracle's plan at the budget and at 4× (at the ticks); \
         optimism = physics as seen − expected, regret = physics at the ticks − oracle, \
         headroom = oracle − oracle at 4×.\n\n\
         | method | column | trials (ticks) | expected | physics as seen | physics at the ticks \
         | oracle | oracle 4× | optimism | regret | headroom |\n\
         |---|---|---|---|---|---|---|---|---|---|---|\n",
        run.display()
    );
    for c in cells {
        text += &format!(
            "| {} | {} | {} ({}) | {} | {} | {} | {} | {} | {} | {} | {} |\n",
            c.method,
            c.column,
            c.trials,
            c.ticks,
            OverTrials::text(c.expected_cost),
            OverTrials::text(c.physics_observed_cost),
            OverTrials::text(c.physics_cost),
            OverTrials::text(c.oracle_cost),
            OverTrials::text(c.oracle_larger_budget_cost),
            OverTrials::text(c.optimism),
            OverTrials::text(c.regret),
            OverTrials::text(c.budget_headroom),
        );
    }
    let steps = cells
        .iter()
        .map(|c| c.model_vs_physics_rms_px.len())
        .max()
        .unwrap_or(0);
    text += &format!(
        "\n**The model along its own plan**: RMS pixel distance of its predicted observation \
         from the physics' per horizon step (the length of the mean distance, the systematic \
         part, in brackets); then one step ahead against the observation that came, the \
         model's and the physics' (the floor of a model of the mean dynamics); last, the \
         depth the pixels leave out: the RMS of the predicted blob area off the physics', per \
         cent, one and {steps} steps ahead.\n\n\
         | method | column | {} | next obs.: model | next obs.: physics | area, step 1 / {steps} |\n|---|---|{}---|---|---|\n",
        (1..=steps)
            .map(|k| format!("step {k}"))
            .collect::<Vec<_>>()
            .join(" | "),
        "---|".repeat(steps)
    );
    let px = |v: Option<f64>| v.map_or("–".into(), |v| format!("{v:.1}"));
    for c in cells {
        let per_step: Vec<String> = (0..steps)
            .map(|k| {
                match (
                    c.model_vs_physics_rms_px.get(k),
                    c.model_vs_physics_bias_px.get(k),
                ) {
                    (Some(r), Some(b)) => format!("{r:.1} ({b:.1})"),
                    _ => "–".into(),
                }
            })
            .collect();
        let area = |k: usize| {
            c.model_vs_physics_area_rms_pct
                .get(k)
                .map_or("–".into(), |a| format!("{a:.0} %"))
        };
        text += &format!(
            "| {} | {} | {} | {} | {} | {} / {} |\n",
            c.method,
            c.column,
            per_step.join(" | "),
            px(c.next_observation_model_rms_px),
            px(c.next_observation_physics_rms_px),
            area(0),
            area(steps.saturating_sub(1)),
        );
    }
    text
}

/// `skyhook experiment gap`: gap.md and gap.json in the run directory (and `--publish`).
pub fn run(args: &GapArgs) -> anyhow::Result<()> {
    let cells = cells(&args.run)?;
    let text = markdown(&args.run, &cells);
    let json = serde_json::to_string_pretty(&cells)?;
    let mut dirs = vec![args.run.clone()];
    dirs.extend(args.publish.clone());
    for dir in dirs {
        std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
        for (name, body) in [("gap.md", &text), ("gap.json", &json)] {
            let path = dir.join(name);
            std::fs::write(&path, body).with_context(|| format!("writing {}", path.display()))?;
        }
    }
    println!("{text}");
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn record(started_at: u64, states: &[(u64, [f64; 3])]) -> FlightRecord {
        let states: serde_json::Map<String, serde_json::Value> = states
            .iter()
            .map(|(t, s)| {
                (
                    t.to_string(),
                    serde_json::json!({"u_frac": s[0], "v_frac": s[1], "area_frac": s[2]}),
                )
            })
            .collect();
        serde_json::from_value(serde_json::json!({
            "method": "latent", "path": "circle", "cable_length_m": 0.18, "seed": 1,
            "states": states, "truth": {}, "posteriors": [], "started_at": started_at,
            "left_view_at": null, "finished": true, "wall_s": 1.0, "waypoints": [],
            "time_indexed_from_zero": false
        }))
        .unwrap()
    }

    /// Ticks 0..6 of a flight whose model is `du_frac` off the physics at every step from the
    /// path's start (tick 2) and 100 px off before it, its blob a tenth larger throughout;
    /// the observation that comes is 0.01 of the height below the physics' prediction, and
    /// the goals are the physics' path.
    fn flight(du_frac: f64) -> (FlightRecord, Vec<PlanAuditLine>) {
        let physics = |t: u64, k: usize| [0.3 + 0.01 * t as f64 + 0.02 * k as f64, 0.4, 0.001];
        let lines: Vec<PlanAuditLine> = (0..6)
            .map(|t| {
                let off = if t < 2 {
                    100.0 / IMAGE_WIDTH_PX
                } else {
                    du_frac
                };
                PlanAuditLine {
                    tick: t,
                    state: physics(t, 0),
                    goals: (0..3).map(|k| physics(t, k)).collect(),
                    predicted: (0..3)
                        .map(|k| {
                            let p = physics(t, k);
                            [p[0] + off, p[1], p[2] * 1.1]
                        })
                        .collect(),
                    physics_observed: (0..3).map(|k| Some(physics(t, k))).collect(),
                    cost: skyhook_planner::mpc::TrackingCost::WeightedL1,
                    expected_cost: 1.0,
                    physics_cost: 2.0,
                    oracle_cost: 1.5,
                    oracle_larger_budget_cost: 1.25,
                }
            })
            .collect();
        let states: Vec<(u64, [f64; 3])> = (1..7)
            .map(|t| {
                let p = physics(t - 1, 0);
                (t, [p[0], p[1] + 0.01, p[2]])
            })
            .collect();
        (record(2, &states), lines)
    }

    #[test]
    fn the_gap_pools_the_tracking_ticks_and_tells_bias_from_scatter() {
        let mut acc = CellAccumulator::default();
        for du in [0.01, -0.01] {
            let (r, lines) = flight(du);
            acc.add_flight(&r, &lines);
        }
        let cell = acc.finish("latent", "circle-18cm");
        assert_eq!(
            (cell.trials, cell.ticks),
            (2, 8),
            "ticks 2..6 of two flights"
        );
        for k in 0..3 {
            // 0.01 of the width is 6.4 px either way: the RMS, and no bias in the mean.
            assert!((cell.model_vs_physics_rms_px[k] - 6.4).abs() < 1e-9);
            assert!(cell.model_vs_physics_bias_px[k] < 1e-9);
        }
        // The observation is 4.8 px below the physics, the model 6.4 px beside it too.
        assert!((cell.next_observation_physics_rms_px.unwrap() - 4.8).abs() < 1e-9);
        assert!((cell.next_observation_model_rms_px.unwrap() - 8.0).abs() < 1e-9);
        let close = |s: Option<OverTrials>, v: f64| (s.unwrap().mean - v).abs() < 1e-12;
        // The goals are the physics' path as seen: it costs nothing, a tick below the 1.0
        // the model expected; at the ticks the plan costs 2.0, 0.5 above the oracle's.
        assert!(close(cell.physics_observed_cost, 0.0) && close(cell.optimism, -1.0));
        assert!(close(cell.regret, 0.5));
        assert!(close(cell.budget_headroom, 0.25));
        // The model's blob is a tenth larger than the physics' at every step.
        assert!(cell
            .model_vs_physics_area_rms_pct
            .iter()
            .all(|a| (a - 10.0).abs() < 1e-9));
        assert_eq!(cell.regret.unwrap().ci95, 0.0, "the same in both trials");

        // One flight alone: the same offset every tick is all bias.
        let mut one = CellAccumulator::default();
        let (r, lines) = flight(0.01);
        one.add_flight(&r, &lines);
        let cell = one.finish("latent", "circle-18cm");
        assert!((cell.model_vs_physics_bias_px[0] - 6.4).abs() < 1e-9);
    }
}
