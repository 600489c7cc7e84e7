//! Scores of flights and the tables made of them, with the paper's numbers beside ours.
//!
//! A trial's tracking error is the mean over the path's ticks of the distance between the
//! payload the planner saw and the waypoint it was aiming for (the authors' time-indexed
//! scoring, [`tracking_errors`]): in pixels (u, v) as the paper's tables, and the authors'
//! weighted L1 over (u, v, area) beside it. A trial fails when the payload leaves the camera's
//! view, or never reaches the path's first waypoint; a cell is ∞ when every trial failed, and
//! otherwise the mean ± standard deviation over the trials that did not.

use std::collections::BTreeMap;

use serde::Serialize;
use skyhook_planner::mpc::TrackingCost;
use skyhook_planner::reference::{tracking_errors, weighted_l1, PathShape};

use super::flight::{FlightRecord, Method};

pub const IMAGE_WIDTH_PX: f64 = 640.0;
pub const IMAGE_HEIGHT_PX: f64 = 480.0;

/// How a trial went.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Outcome {
    Flown { pixel_error: f64, weighted_l1: f64 },
    LeftView,
    NeverStarted,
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
/// distance to where the target is at the same tick).
pub fn errors_with(
    record: &FlightRecord,
    distance: impl Fn(&skyhook_msgs::PayloadState, &skyhook_msgs::PayloadState) -> f64,
) -> Vec<(u64, f64)> {
    if !record.goals.is_empty() {
        // Each state against the goal aimed at the tick before.
        record
            .states
            .iter()
            .filter_map(|(&tick, state)| {
                let goal = record.goals.get(&tick.checked_sub(1)?)?;
                Some((tick, distance(state, goal)))
            })
            .collect()
    } else if record.time_indexed_from_zero {
        let n = record.waypoints.len();
        record
            .states
            .range(1..n as u64)
            .map(|(&tick, state)| (tick, distance(state, &record.waypoints[tick as usize])))
            .collect()
    } else {
        tracking_errors(record.waypoints.clone(), false, &record.states, distance)
    }
}

/// The per-tick pixel errors.
pub fn errors_over_time(record: &FlightRecord) -> Vec<(u64, f64)> {
    errors_with(record, pixel_distance)
}

pub fn outcome(record: &FlightRecord) -> Outcome {
    if record.left_view_at.is_some() {
        return Outcome::LeftView;
    }
    let pixels = errors_over_time(record);
    if record.started_at.is_none() || pixels.is_empty() {
        return Outcome::NeverStarted;
    }
    let l1 = errors_with(record, weighted_l1);
    let mean = |v: &[(u64, f64)]| v.iter().map(|e| e.1).sum::<f64>() / v.len() as f64;
    Outcome::Flown {
        pixel_error: mean(&pixels),
        weighted_l1: mean(&l1),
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
    pub failed: usize,
    /// `None` = ∞ (every trial failed).
    pub pixel_error: Option<Stat>,
    pub weighted_l1: Option<Stat>,
    pub outcomes: Vec<Outcome>,
}

impl Cell {
    pub fn of(outcomes: Vec<Outcome>) -> Self {
        let flown: Vec<(f64, f64)> = outcomes
            .iter()
            .filter_map(|o| match *o {
                Outcome::Flown {
                    pixel_error,
                    weighted_l1,
                } => Some((pixel_error, weighted_l1)),
                _ => None,
            })
            .collect();
        let px: Vec<f64> = flown.iter().map(|f| f.0).collect();
        let l1: Vec<f64> = flown.iter().map(|f| f.1).collect();
        Self {
            trials: outcomes.len(),
            failed: outcomes.len() - flown.len(),
            pixel_error: Stat::of(&px),
            weighted_l1: Stat::of(&l1),
            outcomes,
        }
    }

    /// The mean pixel error, ∞ when every trial failed (for orderings).
    pub fn mean_or_infinity(&self) -> f64 {
        self.pixel_error.map_or(f64::INFINITY, |s| s.mean)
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
        Method::Oracle => return None,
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

    /// Markdown: ours (pixels, failures, weighted L1), then the paper's.
    pub fn markdown(&self) -> String {
        let mut out = format!("### {}\n\n", self.title);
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
                        let count = |o: Outcome| cell.outcomes.iter().filter(|x| **x == o).count();
                        let (left, never) =
                            (count(Outcome::LeftView), count(Outcome::NeverStarted));
                        let mut failed = Vec::new();
                        if left > 0 {
                            failed.push(format!("{left}/{} left the view", cell.trials));
                        }
                        if never > 0 {
                            failed.push(format!("{never}/{} never reached the start", cell.trials));
                        }
                        let failed = if failed.is_empty() {
                            String::new()
                        } else {
                            format!(" ({})", failed.join(", "))
                        };
                        format!(
                            "{} px{failed}<br>L1 {}",
                            fmt_stat(cell.pixel_error, 1),
                            fmt_stat(cell.weighted_l1, 2)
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
/// mean pixel error is lower (∞ loses to anything finite).
pub fn ordering_failures(table: &Table, better: Method, worse: Method) -> Vec<String> {
    table
        .columns
        .iter()
        .filter_map(|c| {
            let (b, w) = (table.cell(better, c)?, table.cell(worse, c)?);
            let (bm, wm) = (b.mean_or_infinity(), w.mean_or_infinity());
            (bm >= wm).then(|| {
                format!(
                    "{}: {} {} px is not below {} {} px",
                    c.key(),
                    better.name(),
                    fmt_stat(b.pixel_error, 1),
                    worse.name(),
                    fmt_stat(w.pixel_error, 1)
                )
            })
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stats_are_the_sample_mean_and_deviation() {
        let s = Stat::of(&[1.0, 2.0, 3.0, 4.0]).unwrap();
        assert_eq!(s.mean, 2.5);
        assert!((s.std - (5.0f64 / 3.0).sqrt()).abs() < 1e-12);
        assert_eq!(Stat::of(&[]), None);
    }

    #[test]
    fn a_cell_of_failures_is_infinite_and_partial_failures_are_counted() {
        let flown = Outcome::Flown {
            pixel_error: 20.0,
            weighted_l1: 1.0,
        };
        let all_failed = Cell::of(vec![Outcome::LeftView, Outcome::NeverStarted]);
        assert_eq!(all_failed.pixel_error, None);
        assert_eq!(all_failed.mean_or_infinity(), f64::INFINITY);
        let some = Cell::of(vec![flown, Outcome::LeftView]);
        assert_eq!((some.trials, some.failed), (2, 1));
        assert_eq!(some.pixel_error.unwrap().mean, 20.0);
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
