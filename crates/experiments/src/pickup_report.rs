//! The pick-up task's report: per method, what was delivered, picked up, released at the
//! goal and flown back, the times and errors of each leg, vision's phase detection against
//! the simulator's truth, and the figures of one flight per method.

use std::collections::BTreeMap;
use std::path::Path;

use crate::detection;
use crate::figures;
use crate::flight_record::FlightRecord;
use crate::mission::{self, TaskOutcome, TaskScore};
use crate::plan::{trial_seed, Plan};
use crate::report::{self, cm};
use crate::task::{PickupTask, PICKUP_CABLE_M};
use crate::trial::{FlightSpec, Method};

/// One method's row of the pick-up table, as table.json keeps it.
#[derive(serde::Serialize)]
pub(crate) struct MethodRow {
    method: Method,
    trials: usize,
    delivered: usize,
    picked_up: usize,
    released_at_goal: usize,
    returned: usize,
    scores: Vec<TaskScore>,
}

/// The report of a pick-up run: its table (markdown) and rows.
pub(crate) struct PickupReport {
    pub(crate) markdown: String,
    pub(crate) rows: Vec<MethodRow>,
}

impl PickupReport {
    /// The report on `scores`, one per flight of `specs`, of a run of `plan` on data seed
    /// `data_seed`.
    pub(crate) fn of(
        plan: &Plan,
        specs: &[FlightSpec],
        scores: &[TaskScore],
        data_seed: u64,
    ) -> Self {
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
            trial_seed(data_seed, 0),
            trial_seed(data_seed, plan.trials - 1)
        );
        let mut rows = Vec::new();
        for &method in &plan.methods {
            let mine: Vec<&TaskScore> = specs
                .iter()
                .zip(scores)
                .filter(|(s, _)| s.method == method)
                .map(|(_, sc)| sc)
                .collect();
            let row = MethodRow {
                method,
                trials: mine.len(),
                delivered: mine
                    .iter()
                    .filter(|s| s.outcome == TaskOutcome::Delivered)
                    .count(),
                picked_up: mine.iter().filter(|s| s.pickup_s.is_some()).count(),
                released_at_goal: mine.iter().filter(|s| s.released_at_goal).count(),
                returned: mine.iter().filter(|s| s.returned).count(),
                scores: mine.into_iter().cloned().collect(),
            };
            markdown += &row.markdown();
            rows.push(row);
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
        PickupReport { markdown, rows }
    }
}

impl MethodRow {
    /// The row's line of the table.
    fn markdown(&self) -> String {
        let mine = &self.scores;
        let mean =
            |v: Vec<f64>| -> Option<(f64, f64)> { report::Stat::of(&v).map(|s| (s.mean, s.std)) };
        let fmt = |v: Option<(f64, f64)>, scale: f64| match v {
            Some((m, s)) => format!("{:.1} ± {:.1}", m * scale, s * scale),
            None => "–".into(),
        };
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
        format!(
            "| {} | {}/{} | {}/{} | {}/{} | {}/{} \
             | {} | {} | {} | {} | {} | {} |\n",
            self.method.label(),
            self.delivered,
            mine.len(),
            self.picked_up,
            mine.len(),
            self.released_at_goal,
            mine.len(),
            self.returned,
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
        )
    }
}

/// The pick-up figures: each method's first delivered flight (or its first) over the task,
/// and the timeline of the first adapting method's (or the first) of them.
pub(crate) fn figures(
    out: &Path,
    plan: &Plan,
    records: &[FlightRecord],
    scores: &[TaskScore],
    task: &PickupTask,
) -> anyhow::Result<()> {
    let shown: Vec<FlightRecord> = plan
        .methods
        .iter()
        .filter_map(|&m| {
            let mine = || {
                records
                    .iter()
                    .zip(scores)
                    .filter(move |(r, _)| r.method == m)
            };
            mine()
                .find(|(_, s)| s.outcome == TaskOutcome::Delivered)
                .or_else(|| mine().next())
                .map(|(r, _)| r.clone())
        })
        .collect();
    figures::task(&out.join("magnetic.png"), &shown, task)?;
    if let Some(f) = shown
        .iter()
        .find(|f| f.method.adapts())
        .or_else(|| shown.first())
    {
        figures::task_timeline(&out.join("magnetic-thumbnail.png"), f)?;
    }
    Ok(())
}

/// Scores every flight of the run on the task.
pub(crate) fn scores(records: &[FlightRecord], task: &PickupTask) -> Vec<TaskScore> {
    records.iter().map(|r| mission::score(r, task)).collect()
}

/// The detection table of a pick-up run: per method, each phase's events, latency p50 and
/// p95, misses, and the false detections.
fn detection_markdown(methods: &[(Method, &[TaskScore])]) -> String {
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
         (the detector's target: every event within 500 ms); {total_false} false detections.\n",
        all.len(),
        ms(detection::quantile(&all, 0.95)),
    );
    text
}
