//! Scores of flights and the tables made of them, with the paper's numbers beside ours.
//!
//! A trial's tracking error is the mean over the path's ticks of the distance between the
//! payload the planner saw and the waypoint it was aiming for (the authors' time-indexed
//! scoring): in pixels (u, v) as the paper's tables, and the authors' weighted L1 over
//! (u, v, area) beside it. A tick without an observation is scored too, with the payload where
//! it was last seen (the planner hovers meanwhile and its reference waits).
//!
//! A trial fails when the payload leaves the camera's view (the paper's failure), when it
//! never reaches the path's first waypoint, or when the flight ends before the path does. Every
//! cell reports its successes, the mean over them, and a headline over **all** its trials in
//! which a failed trial scores the worse of what it flew and the failure penalty: the error of
//! a drone that holds the path's first waypoint for the whole path ([`hold_start_penalty`]),
//! which is what doing nothing useful earns. Orderings and verdicts use the headline.

use std::collections::BTreeMap;

use serde::Serialize;
use skyhook_planner::mpc::TrackingCost;
use skyhook_planner::reference::{weighted_l1, PathShape, ReferenceFollower};

use crate::flight_record::FlightRecord;
use crate::trial::Method;

pub const IMAGE_WIDTH_PX: f64 = 640.0;
pub const IMAGE_HEIGHT_PX: f64 = 480.0;

/// How a trial ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Ending {
    /// The whole path flown with the payload in view.
    Flown,
    /// The payload's centre left the image.
    LeftView,
    /// The path's first waypoint was never reached.
    NeverStarted,
    /// The flight ended (its time ran out, or the nodes stopped) before the path did.
    Incomplete,
}

impl Ending {
    pub fn describe(self) -> &'static str {
        match self {
            Ending::Flown => "flown",
            Ending::LeftView => "left the view",
            Ending::NeverStarted => "never reached the start",
            Ending::Incomplete => "did not finish",
        }
    }
}

/// A pair of error figures: pixels and the authors' weighted L1.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Errors {
    pub pixel_error: f64,
    pub weighted_l1: f64,
}

impl Errors {
    fn worse(self, other: Errors) -> Errors {
        Errors {
            pixel_error: self.pixel_error.max(other.pixel_error),
            weighted_l1: self.weighted_l1.max(other.weighted_l1),
        }
    }
}

/// One trial's scores.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Outcome {
    /// The trial's seed: every method of a table flies the same ones, and comparisons pair
    /// trials by it ([`crate::paired`]).
    pub seed: u64,
    pub ending: Ending,
    /// The mean over the ticks of the path it flew; `None` when it flew none.
    pub flown: Option<Errors>,
    /// Ticks of the path flown without an observation (scored with the last seen state).
    pub unseen_ticks: usize,
    /// What it counts in its cell's headline: `flown` for a success, the worse of `flown` and
    /// the failure penalty otherwise.
    pub scored: Errors,
}

impl Outcome {
    pub fn succeeded(&self) -> bool {
        self.ending == Ending::Flown
    }
}

/// A cable's length in whole centimetres, as columns, files and logs name it.
pub fn cm(cable_m: f64) -> u32 {
    (cable_m * 100.0).round() as u32
}

/// The nearest-rank `p`-th percentile of sorted samples; `None` when there are none.
pub fn nearest_rank_percentile<T: Copy + PartialOrd>(sorted: &[T], p: f64) -> Option<T> {
    if sorted.is_empty() {
        return None;
    }
    let rank = (p / 100.0 * (sorted.len() - 1) as f64).round() as usize;
    Some(sorted[rank.min(sorted.len() - 1)])
}

pub fn pixel_distance(a: &skyhook_msgs::PayloadState, b: &skyhook_msgs::PayloadState) -> f64 {
    TrackingCost::Pixels {
        width_px: IMAGE_WIDTH_PX,
        height_px: IMAGE_HEIGHT_PX,
    }
    .of(a, b)
}

/// The per-tick errors along what was followed (tick, error): a path's time-indexed from
/// the tick its first waypoint was reached, a moving target's from tick 0 (the payload's
/// distance to where the target is at the same tick), a mission's against the goal of the tick
/// before. Ticks without an observation between the first and the last observed one are
/// scored with the payload where it was last seen; the second value counts them.
pub fn errors_with(
    record: &FlightRecord,
    distance: impl Fn(&skyhook_msgs::PayloadState, &skyhook_msgs::PayloadState) -> f64,
) -> (Vec<(u64, f64)>, usize) {
    let states = &record.states;
    let (Some(&first), Some(&last)) = (states.keys().next(), states.keys().next_back()) else {
        return (Vec::new(), 0);
    };
    // The state at each tick of the span: observed, or carried from the last observation.
    let seen = (first..=last).scan(None, |last_seen, tick| {
        Some(match states.get(&tick) {
            Some(s) => {
                *last_seen = Some(*s);
                (tick, *s, true)
            }
            None => (tick, last_seen.expect("the span starts observed"), false),
        })
    });
    let mut errors = Vec::new();
    let mut unseen = 0;
    if !record.goals.is_empty() {
        for (tick, state, observed) in seen {
            let Some(goal) = tick.checked_sub(1).and_then(|t| record.goals.get(&t)) else {
                continue;
            };
            errors.push((tick, distance(&state, goal)));
            unseen += usize::from(!observed);
        }
    } else if record.time_indexed_from_zero {
        let n = record.waypoints.len() as u64;
        for (tick, state, observed) in seen.filter(|(t, _, _)| (1..n).contains(t)) {
            errors.push((tick, distance(&state, &record.waypoints[tick as usize])));
            unseen += usize::from(!observed);
        }
    } else {
        // The follower replayed over what the planner saw; it waits while nothing is seen,
        // as the planner's does, so the goal aimed at stays the same.
        let mut follower = ReferenceFollower::new(record.waypoints.clone(), false);
        let mut aimed = None;
        for (tick, state, observed) in seen {
            let previous = aimed.take();
            if let Some(goal) = previous {
                errors.push((tick, distance(&state, &goal)));
                unseen += usize::from(!observed);
            }
            if observed {
                if follower.started() && !follower.finished() {
                    aimed = Some(follower.goal(0));
                }
                follower.step(&state);
            } else {
                aimed = previous;
            }
        }
    }
    (errors, unseen)
}

/// The per-tick pixel errors.
pub fn errors_over_time(record: &FlightRecord) -> Vec<(u64, f64)> {
    errors_with(record, pixel_distance).0
}

/// A failed trial's penalty: the mean error of a drone that holds the first waypoint (the
/// first position of a moving target) for the whole path.
pub fn hold_start_penalty(waypoints: &[skyhook_msgs::PayloadState]) -> Errors {
    let start = waypoints[0];
    let mean = |d: fn(&skyhook_msgs::PayloadState, &skyhook_msgs::PayloadState) -> f64| {
        let rest = &waypoints[1.min(waypoints.len() - 1)..];
        rest.iter().map(|w| d(&start, w)).sum::<f64>() / rest.len() as f64
    };
    Errors {
        pixel_error: mean(pixel_distance),
        weighted_l1: mean(weighted_l1),
    }
}

pub fn outcome(record: &FlightRecord) -> Outcome {
    let (pixels, unseen_ticks) = errors_with(record, pixel_distance);
    let (l1, _) = errors_with(record, weighted_l1);
    let mean = |v: &[(u64, f64)]| v.iter().map(|e| e.1).sum::<f64>() / v.len() as f64;
    let flown = (!pixels.is_empty()).then(|| Errors {
        pixel_error: mean(&pixels),
        weighted_l1: mean(&l1),
    });
    let ending = if record.left_view_at.is_some() {
        Ending::LeftView
    } else if record.started_at.is_none() || pixels.is_empty() {
        Ending::NeverStarted
    } else if !record.finished {
        Ending::Incomplete
    } else {
        Ending::Flown
    };
    let penalty = hold_start_penalty(&record.waypoints);
    let scored = match (ending, flown) {
        (Ending::Flown, Some(f)) => f,
        (_, Some(f)) => f.worse(penalty),
        (_, None) => penalty,
    };
    Outcome {
        seed: record.seed,
        ending,
        flown,
        unseen_ticks,
        scored,
    }
}

/// Mean and sample standard deviation.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Stat {
    pub mean: f64,
    pub std: f64,
}

impl Stat {
    pub fn of(values: &[f64]) -> Option<Self> {
        if values.is_empty() {
            return None;
        }
        let n = values.len() as f64;
        let mean = values.iter().sum::<f64>() / n;
        let var = if values.len() > 1 {
            values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1.0)
        } else {
            0.0
        };
        Some(Self {
            mean,
            std: var.sqrt(),
        })
    }
}

/// One cell: a method on one path with one cable.
#[derive(Debug, Clone, Serialize)]
pub struct Cell {
    pub trials: usize,
    /// Trials flown to the end with the payload in view.
    pub succeeded: usize,
    pub failed: usize,
    /// The headline: every trial, a failure at its penalty (see the module's comment).
    pub all_trials_pixel_error: Option<Stat>,
    pub all_trials_weighted_l1: Option<Stat>,
    /// Over the successes only; `None` (∞) when every trial failed.
    pub pixel_error: Option<Stat>,
    pub weighted_l1: Option<Stat>,
    pub outcomes: Vec<Outcome>,
}

impl Cell {
    pub fn of(outcomes: Vec<Outcome>) -> Self {
        let successes: Vec<Errors> = outcomes
            .iter()
            .filter(|o| o.succeeded())
            .filter_map(|o| o.flown)
            .collect();
        let stat =
            |v: &[Errors], f: fn(&Errors) -> f64| Stat::of(&v.iter().map(f).collect::<Vec<_>>());
        let scored: Vec<Errors> = outcomes.iter().map(|o| o.scored).collect();
        Self {
            trials: outcomes.len(),
            succeeded: successes.len(),
            failed: outcomes.len() - successes.len(),
            all_trials_pixel_error: stat(&scored, |e| e.pixel_error),
            all_trials_weighted_l1: stat(&scored, |e| e.weighted_l1),
            pixel_error: stat(&successes, |e| e.pixel_error),
            weighted_l1: stat(&successes, |e| e.weighted_l1),
            outcomes,
        }
    }

    /// The headline pixel error, over all trials (for orderings).
    pub fn headline_px(&self) -> f64 {
        self.all_trials_pixel_error
            .map_or(f64::INFINITY, |s| s.mean)
    }

    /// How many trials ended each way but flown, as "1 left the view, 2 did not finish".
    pub fn failures(&self) -> String {
        let mut counts: BTreeMap<&str, usize> = BTreeMap::new();
        for o in self.outcomes.iter().filter(|o| !o.succeeded()) {
            *counts.entry(o.ending.describe()).or_default() += 1;
        }
        counts
            .iter()
            .map(|(what, n)| format!("{n} {what}"))
            .collect::<Vec<_>>()
            .join(", ")
    }
}

/// A column of a table: a path (or other course) with one cable.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Column {
    pub path: String,
    pub cable_cm: u32,
}

impl Column {
    pub fn key(&self) -> String {
        format!("{}-{}cm", self.path, self.cable_cm)
    }
}

/// The paper's figure for a cell: mean ± std, or ∞.
pub type PaperCell = Option<(f64, f64)>;

/// The paper's Table I, columns circle/square/figure-8 × 18/30 cm.
pub fn paper_table1(method: Method) -> Option<[PaperCell; 6]> {
    let s = |m, s| Some((m, s));
    Some(match method {
        Method::Latent => [
            s(23.62, 2.67),
            s(24.41, 3.90),
            s(23.88, 2.81),
            s(26.57, 3.84),
            s(24.67, 1.33),
            s(29.08, 6.00),
        ],
        Method::Known => [
            s(31.81, 6.49),
            s(30.49, 2.65),
            s(26.37, 3.63),
            s(31.68, 4.68),
            s(29.84, 2.84),
            s(28.28, 3.76),
        ],
        Method::Mbrl => [None; 6],
        Method::History => [
            s(39.96, 4.40),
            s(42.36, 2.84),
            s(32.37, 2.40),
            s(39.26, 5.16),
            s(34.17, 1.90),
            s(41.01, 7.26),
        ],
        Method::Pid => [
            s(70.58, 4.01),
            s(67.98, 2.50),
            s(65.79, 9.99),
            s(69.53, 6.85),
            s(90.15, 10.40),
            s(86.37, 9.27),
        ],
        Method::Oracle | Method::LatentPrior => return None,
    })
}

/// The paper's Table II, columns circle/square/figure-8 × 21/27 cm.
pub fn paper_table2(method: Method) -> Option<[PaperCell; 6]> {
    let s = |m, s| Some((m, s));
    Some(match method {
        Method::Latent => [
            s(16.8, 1.3),
            s(21.7, 2.1),
            s(24.1, 2.4),
            s(24.3, 1.4),
            s(36.2, 2.5),
            s(40.1, 3.8),
        ],
        Method::History => [
            s(21.1, 4.7),
            s(25.9, 1.6),
            s(28.3, 2.5),
            s(37.0, 2.6),
            s(43.8, 3.7),
            s(41.9, 3.9),
        ],
        _ => return None,
    })
}

/// The paper's column order: circle, square, figure-8, each with the two cables.
pub fn paper_column_index(column: &Column, cables_cm: [u32; 2]) -> Option<usize> {
    let path = [PathShape::Circle, PathShape::Square, PathShape::Figure8]
        .iter()
        .position(|p| p.name() == column.path)?;
    let cable = cables_cm.iter().position(|&c| c == column.cable_cm)?;
    Some(path * 2 + cable)
}

/// A finished table.
#[derive(Debug, Clone, Serialize)]
pub struct Table {
    pub title: String,
    pub columns: Vec<Column>,
    pub methods: Vec<Method>,
    /// cells[method][column key]
    pub cells: BTreeMap<Method, BTreeMap<String, Cell>>,
    /// The paper's numbers, same layout, where it has them.
    pub paper: BTreeMap<Method, BTreeMap<String, PaperCell>>,
}

fn fmt_stat(stat: Option<Stat>, digits: usize) -> String {
    match stat {
        Some(s) => format!("{:.digits$} ± {:.digits$}", s.mean, s.std),
        None => "∞".into(),
    }
}

fn fmt_paper(cell: PaperCell) -> String {
    match cell {
        Some((m, s)) => format!("{m:.2} ± {s:.2}"),
        None => "∞".into(),
    }
}

impl Table {
    pub fn cell(&self, method: Method, column: &Column) -> Option<&Cell> {
        self.cells.get(&method)?.get(&column.key())
    }

    /// Markdown: ours (the all-trials pixels, successes and failures, the successes' pixels,
    /// the all-trials weighted L1), then the paper's.
    pub fn markdown(&self) -> String {
        let mut out = format!("### {}\n\n", self.title);
        out += "Bold: the mean ± std over all trials, a failed trial at the worse of what it flew \
                and the error of holding the path's first waypoint throughout; then the trials \
                flown to the end, the mean over them alone (∞ when none), and the all-trials \
                weighted L1.\n\n";
        let header: Vec<String> = self
            .columns
            .iter()
            .map(|c| format!("{} {} cm", c.path, c.cable_cm))
            .collect();
        out += &format!("| method | {} |\n", header.join(" | "));
        out += &format!("|---|{}\n", "---|".repeat(header.len()));
        for &method in &self.methods {
            let cells: Vec<String> = self
                .columns
                .iter()
                .map(|c| match self.cell(method, c) {
                    Some(cell) => {
                        let failures = cell.failures();
                        let failures = if failures.is_empty() {
                            String::new()
                        } else {
                            format!("; {failures}")
                        };
                        format!(
                            "**{}** px ({}/{} flown{failures})<br>flown {} px · L1 {}",
                            fmt_stat(cell.all_trials_pixel_error, 1),
                            cell.succeeded,
                            cell.trials,
                            fmt_stat(cell.pixel_error, 1),
                            fmt_stat(cell.all_trials_weighted_l1, 2)
                        )
                    }
                    None => "—".into(),
                })
                .collect();
            out += &format!("| {} | {} |\n", method.label(), cells.join(" | "));
        }
        if !self.paper.is_empty() {
            out += "\nThe paper's (real Tello, pixels):\n\n";
            out += &format!("| method | {} |\n", header.join(" | "));
            out += &format!("|---|{}\n", "---|".repeat(header.len()));
            for &method in &self.methods {
                let Some(row) = self.paper.get(&method) else {
                    continue;
                };
                let cells: Vec<String> = self
                    .columns
                    .iter()
                    .map(|c| row.get(&c.key()).map_or("—".into(), |p| fmt_paper(*p)))
                    .collect();
                out += &format!("| {} | {} |\n", method.label(), cells.join(" | "));
            }
        }
        out
    }
}

/// The orderings the paper claims, checked on every column: `better` beats `worse` when its
/// all-trials pixel error (failures at their penalty) is lower. A cell missing from either
/// method is a failure of the claim, not a pass.
pub fn ordering_failures(table: &Table, better: Method, worse: Method) -> Vec<String> {
    table
        .columns
        .iter()
        .filter_map(|c| {
            let (b, w) = match (table.cell(better, c), table.cell(worse, c)) {
                (Some(b), Some(w)) => (b, w),
                (b, _) => {
                    let missing = if b.is_none() { better } else { worse };
                    return Some(format!("{}: no {} cell", c.key(), missing.name()));
                }
            };
            (b.headline_px() >= w.headline_px()).then(|| {
                format!(
                    "{}: {} {} px ({}/{} flown) is not below {} {} px ({}/{} flown)",
                    c.key(),
                    better.name(),
                    fmt_stat(b.all_trials_pixel_error, 1),
                    b.succeeded,
                    b.trials,
                    worse.name(),
                    fmt_stat(w.all_trials_pixel_error, 1),
                    w.succeeded,
                    w.trials
                )
            })
        })
        .collect()
}

/// The posteriors an adapting method ended its flights with, for one cable.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct EndPosterior {
    pub cable_cm: u32,
    pub flights: usize,
    /// Flights that published no posterior at all.
    pub without: usize,
    /// Mean over the flights of the last posterior's mean (first dimension).
    pub mean: f64,
    /// The group's spread: √(mean posterior variance + variance of the means across flights).
    pub std: f64,
    /// Mean of the last posterior's standard deviation (the prior's is 1).
    pub mean_posterior_std: f64,
    /// How long the posterior took to settle, over the flights that published one: the
    /// median and the longest, s from the flight's first tick ([`settling_tick`]).
    pub settling_s_p50: Option<f64>,
    pub settling_s_max: Option<f64>,
    /// How far the posterior went past where it ended, away from the prior it starts at
    /// (z units; 0 when it never did): the mean and the largest over the flights.
    pub overshoot_mean: Option<f64>,
    pub overshoot_max: Option<f64>,
}

/// The control period the flights' ticks count, s.
pub const CONTROL_PERIOD_S: f64 = 0.25;

/// The settling band about a flight's last posterior mean: two of its last standard
/// deviations, and never narrower than a tenth of the prior's.
fn settling_band(last_std: f64) -> f64 {
    (2.0 * last_std).max(0.1)
}

/// The tick from which a flight's posterior mean (first dimension) stays within
/// [`settling_band`] of its last value; `None` without a posterior.
pub fn settling_tick(posteriors: &[(u64, Vec<f64>, Vec<f64>)]) -> Option<u64> {
    let (_, last_mean, last_var) = posteriors.last()?;
    let (end, band) = (*last_mean.first()?, settling_band(last_var.first()?.sqrt()));
    // The newest posterior outside the band; the one after it is where the mean settled.
    let outside = posteriors
        .iter()
        .rposition(|(_, m, _)| m.first().is_some_and(|m| (m - end).abs() > band));
    Some(match outside {
        Some(i) => posteriors[(i + 1).min(posteriors.len() - 1)].0,
        None => posteriors[0].0,
    })
}

/// How far a flight's posterior mean went past its last value on the far side from the
/// prior's mean 0 (z units, 0 when it never did); `None` without a posterior.
pub fn overshoot(posteriors: &[(u64, Vec<f64>, Vec<f64>)]) -> Option<f64> {
    let end = *posteriors.last()?.1.first()?;
    let away = end.signum();
    Some(
        posteriors
            .iter()
            .filter_map(|(_, m, _)| m.first())
            .map(|m| (m - end) * away)
            .fold(0.0, f64::max),
    )
}

/// The last posterior of each of `method`'s flights on `path`, grouped by cable.
pub fn end_posteriors(records: &[FlightRecord], method: Method, path: &str) -> Vec<EndPosterior> {
    let mut by_cable: BTreeMap<u32, Vec<Option<(f64, f64)>>> = BTreeMap::new();
    let mut paths_by_cable: BTreeMap<u32, Vec<(f64, f64)>> = BTreeMap::new();
    for r in records
        .iter()
        .filter(|r| r.method == method && r.path == path)
    {
        let cable_cm = cm(r.cable_length_m);
        let last = r
            .posteriors
            .last()
            .and_then(|(_, mean, var)| Some((*mean.first()?, *var.first()?)));
        by_cable.entry(cable_cm).or_default().push(last);
        if let (Some(tick), Some(past)) = (settling_tick(&r.posteriors), overshoot(&r.posteriors)) {
            paths_by_cable
                .entry(cable_cm)
                .or_default()
                .push((tick as f64 * CONTROL_PERIOD_S, past));
        }
    }
    by_cable
        .into_iter()
        .map(|(cable_cm, ends)| {
            let mut settling: Vec<f64> = Vec::new();
            let mut overshoots: Vec<f64> = Vec::new();
            for &(s, o) in paths_by_cable.get(&cable_cm).into_iter().flatten() {
                settling.push(s);
                overshoots.push(o);
            }
            settling.sort_by(f64::total_cmp);
            let median = |v: &[f64]| -> Option<f64> {
                (!v.is_empty()).then(|| {
                    let n = v.len();
                    if n % 2 == 1 {
                        v[n / 2]
                    } else {
                        0.5 * (v[n / 2 - 1] + v[n / 2])
                    }
                })
            };
            let flights = ends.len();
            let seen: Vec<(f64, f64)> = ends.into_iter().flatten().collect();
            let n = seen.len().max(1) as f64;
            let mean = seen.iter().map(|e| e.0).sum::<f64>() / n;
            let spread = seen.iter().map(|e| (e.0 - mean).powi(2)).sum::<f64>() / n;
            let variance = seen.iter().map(|e| e.1).sum::<f64>() / n;
            EndPosterior {
                cable_cm,
                flights,
                without: flights - seen.len(),
                mean,
                std: (variance + spread).sqrt(),
                mean_posterior_std: seen.iter().map(|e| e.1.sqrt()).sum::<f64>() / n,
                settling_s_p50: median(&settling),
                settling_s_max: settling.last().copied(),
                overshoot_mean: (!overshoots.is_empty())
                    .then(|| overshoots.iter().sum::<f64>() / overshoots.len() as f64),
                overshoot_max: overshoots.iter().copied().reduce(f64::max),
            }
        })
        .collect()
}

/// Separation in pooled standard deviations that two payloads' posteriors must show.
pub const MIN_SEPARATION_STD: f64 = 3.0;
/// A posterior narrower than this (the prior's is 1) has learned from the flight.
pub const MAX_ADAPTED_POSTERIOR_STD: f64 = 0.5;

/// What the adaptation check finds wrong with two cables' end posteriors: every flight must
/// have published one, each cable's must have narrowed from the prior, and the two groups'
/// means must lie apart by [`MIN_SEPARATION_STD`] pooled posterior standard deviations
/// (√ of the two groups' mean posterior variances' mean). The spread of the means across
/// flights is reported beside it, not tested: in the realistic lab each episode draws its own
/// drone and camera, and the posterior absorbs some of that.
pub fn posterior_failures(method: Method, path: &str, ends: &[EndPosterior]) -> Vec<String> {
    let mut failures = Vec::new();
    for e in ends {
        if e.without > 0 {
            failures.push(format!(
                "{path} {} cm: {} of {} {} flights published no posterior",
                e.cable_cm,
                e.without,
                e.flights,
                method.name()
            ));
        } else if e.mean_posterior_std > MAX_ADAPTED_POSTERIOR_STD {
            failures.push(format!(
                "{path} {} cm: {}'s posterior stayed near the prior (σ {:.2} > {MAX_ADAPTED_POSTERIOR_STD})",
                e.cable_cm,
                method.name(),
                e.mean_posterior_std
            ));
        }
    }
    match ends {
        [a, b] if a.without == 0 && b.without == 0 => {
            let pooled =
                ((a.mean_posterior_std.powi(2) + b.mean_posterior_std.powi(2)) / 2.0).sqrt();
            let gap = (a.mean - b.mean).abs();
            if gap <= MIN_SEPARATION_STD * pooled {
                failures.push(format!(
                    "{path}: {}'s posteriors for {} and {} cm are {gap:.2} apart, not more than \
                     {MIN_SEPARATION_STD} pooled posterior σ ({:.2})",
                    method.name(),
                    a.cable_cm,
                    b.cable_cm,
                    MIN_SEPARATION_STD * pooled
                ));
            }
        }
        [_, _] => {}
        _ => failures.push(format!(
            "{path}: {} has posteriors for {} cables, not 2",
            method.name(),
            ends.len()
        )),
    }
    failures
}

/// Cells of `method` with more failed trials than `allowed`.
pub fn failure_count_failures(table: &Table, method: Method, allowed: usize) -> Vec<String> {
    table
        .columns
        .iter()
        .filter_map(|c| {
            let Some(cell) = table.cell(method, c) else {
                return Some(format!("{}: no {} cell", c.key(), method.name()));
            };
            (cell.failed > allowed).then(|| {
                format!(
                    "{}: {} failed {} of {} trials ({}), more than {allowed}",
                    c.key(),
                    method.name(),
                    cell.failed,
                    cell.trials,
                    cell.failures()
                )
            })
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn posterior_path(means: &[f64], std: f64) -> Vec<(u64, Vec<f64>, Vec<f64>)> {
        means
            .iter()
            .enumerate()
            .map(|(i, m)| (i as u64 + 4, vec![*m], vec![std * std]))
            .collect()
    }

    #[test]
    fn a_posterior_settles_where_it_last_leaves_the_band_about_its_end() {
        // Walks from the prior to -3, past it to -3.5, back to -3.05: the band is 0.1 (two
        // σ of 0.02 would be narrower), so it settles at the first of the last three.
        let walk = posterior_path(&[0.0, -1.0, -2.0, -3.5, -3.2, -3.02, -3.06, -3.05], 0.02);
        assert_eq!(settling_tick(&walk), Some(4 + 5));
        assert!((overshoot(&walk).unwrap() - 0.45).abs() < 1e-12);
        // A wide posterior's band is two of its σ: everything within ±1 of the end.
        let wide = posterior_path(&[0.0, 0.8, 1.6, 1.2, 1.5], 0.5);
        assert_eq!(settling_tick(&wide), Some(4 + 1));
        assert!((overshoot(&wide).unwrap() - 0.1).abs() < 1e-12);
        // One that never went past its end, from the first posterior on.
        let steady = posterior_path(&[-2.0, -1.99, -2.0], 0.02);
        assert_eq!(settling_tick(&steady), Some(4));
        assert_eq!(overshoot(&steady), Some(0.0));
        assert_eq!(settling_tick(&[]), None);
    }

    #[test]
    fn stats_are_the_sample_mean_and_deviation() {
        let s = Stat::of(&[1.0, 2.0, 3.0, 4.0]).unwrap();
        assert_eq!(s.mean, 2.5);
        assert!((s.std - (5.0f64 / 3.0).sqrt()).abs() < 1e-12);
        assert_eq!(Stat::of(&[]), None);
    }

    fn flown(px: f64) -> Outcome {
        let e = Errors {
            pixel_error: px,
            weighted_l1: px / 50.0,
        };
        Outcome {
            seed: 0,
            ending: Ending::Flown,
            flown: Some(e),
            unseen_ticks: 0,
            scored: e,
        }
    }

    fn failed(ending: Ending, px: f64) -> Outcome {
        let e = Errors {
            pixel_error: px,
            weighted_l1: px / 50.0,
        };
        Outcome {
            seed: 0,
            ending,
            flown: None,
            unseen_ticks: 0,
            scored: e,
        }
    }

    #[test]
    fn a_cell_counts_successes_and_its_headline_counts_every_trial() {
        let all_failed = Cell::of(vec![
            failed(Ending::LeftView, 90.0),
            failed(Ending::NeverStarted, 90.0),
        ]);
        assert_eq!(all_failed.pixel_error, None, "no success: ∞ over successes");
        assert_eq!(
            all_failed.headline_px(),
            90.0,
            "the headline is the penalty"
        );
        let some = Cell::of(vec![flown(20.0), failed(Ending::Incomplete, 60.0)]);
        assert_eq!((some.trials, some.succeeded, some.failed), (2, 1, 1));
        assert_eq!(some.pixel_error.unwrap().mean, 20.0);
        assert_eq!(some.headline_px(), 40.0);
        assert_eq!(some.failures(), "1 did not finish");
    }

    #[test]
    fn one_survivor_does_not_beat_five_successes() {
        // The survivor's own figure is better, but four of its trials failed.
        let survivor = Cell::of(vec![
            flown(15.0),
            failed(Ending::LeftView, 90.0),
            failed(Ending::LeftView, 90.0),
            failed(Ending::LeftView, 90.0),
            failed(Ending::LeftView, 90.0),
        ]);
        let steady = Cell::of(vec![flown(25.0); 5]);
        let column = Column {
            path: "circle".into(),
            cable_cm: 18,
        };
        let table = Table {
            title: "t".into(),
            columns: vec![column.clone()],
            methods: vec![Method::Latent, Method::Pid],
            cells: [
                (Method::Latent, [(column.key(), survivor)].into()),
                (Method::Pid, [(column.key(), steady)].into()),
            ]
            .into(),
            paper: BTreeMap::new(),
        };
        assert_eq!(
            ordering_failures(&table, Method::Latent, Method::Pid).len(),
            1
        );
        assert!(ordering_failures(&table, Method::Pid, Method::Latent).is_empty());
        // A method without a cell fails the claim instead of passing it silently.
        let missing = ordering_failures(&table, Method::Latent, Method::History);
        assert_eq!(missing, vec!["circle-18cm: no history cell".to_string()]);
    }

    fn record_of(waypoints: Vec<skyhook_msgs::PayloadState>) -> FlightRecord {
        FlightRecord {
            method: Method::Pid,
            path: "test".into(),
            cable_length_m: 0.18,
            seed: 0,
            states: BTreeMap::new(),
            actions: BTreeMap::new(),
            truth: BTreeMap::new(),
            posteriors: Vec::new(),
            started_at: None,
            left_view_at: None,
            finished: false,
            wall_s: 0.0,
            waypoints,
            time_indexed_from_zero: false,
            goals: BTreeMap::new(),
            detected_phases: Vec::new(),
            true_phases: Vec::new(),
            legs: Vec::new(),
        }
    }

    #[test]
    fn a_tick_without_an_observation_is_scored_where_the_payload_was_last_seen() {
        let at = |u: f64| skyhook_msgs::PayloadState {
            u_frac: u,
            v_frac: 0.5,
            area_frac: 7e-4,
        };
        // Waypoints at u = 0.5, 0.6, 0.7; the payload sits at the first throughout.
        let mut record = record_of(vec![at(0.5), at(0.6), at(0.7)]);
        for tick in 0..6 {
            record.states.insert(tick, at(0.5));
        }
        let (full, unseen) = errors_with(&record, pixel_distance);
        assert_eq!(unseen, 0);
        // Reached at tick 0; tick 2 against waypoint 1 (aimed at tick 1), tick 3 against
        // waypoint 2, then the path is done.
        let px = |du: f64| du * IMAGE_WIDTH_PX;
        assert_eq!(full.len(), 2);
        assert!((full[0].1 - px(0.1)).abs() < 1e-9 && (full[1].1 - px(0.2)).abs() < 1e-9);
        // Tick 2 unseen: scored with the state of tick 1 against the goal aimed at (waypoint
        // 1); the reference waits while nothing is seen, so tick 3 is scored against waypoint
        // 1 again and tick 4 against waypoint 2.
        record.states.remove(&2);
        let (gap, unseen) = errors_with(&record, pixel_distance);
        assert_eq!(unseen, 1);
        assert_eq!(
            gap.iter().map(|e| e.0).collect::<Vec<_>>(),
            vec![2, 3, 4],
            "{gap:?}"
        );
        assert!((gap[0].1 - px(0.1)).abs() < 1e-9, "{gap:?}");
        assert!((gap[1].1 - px(0.1)).abs() < 1e-9, "{gap:?}");
        assert!((gap[2].1 - px(0.2)).abs() < 1e-9, "{gap:?}");
    }

    #[test]
    fn holding_the_start_of_the_circle_costs_its_mean_chord() {
        let circle = PathShape::Circle.waypoints();
        let p = hold_start_penalty(&circle);
        let expected = circle[1..]
            .iter()
            .map(|w| pixel_distance(&circle[0], w))
            .sum::<f64>()
            / (circle.len() - 1) as f64;
        assert_eq!(p.pixel_error, expected);
        assert!(p.pixel_error > 10.0, "{p:?}");
    }

    #[test]
    fn paper_columns_follow_the_papers_order() {
        let c = Column {
            path: "square".into(),
            cable_cm: 30,
        };
        assert_eq!(paper_column_index(&c, [18, 30]), Some(3));
        assert_eq!(paper_table1(Method::Pid).unwrap()[3], Some((69.53, 6.85)));
    }
}
