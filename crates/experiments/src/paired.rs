//! Paired comparisons: two methods flown on the same seeds, the difference taken trial by
//! trial.
//!
//! Every method of a table flies the same seeds (the same drone, camera and wind draws), so
//! most of the spread between trials is shared: a seed that is hard for one planner is hard for
//! the other. The difference per seed removes that shared part, and its mean with a Student-t
//! 95 % interval says whether one method is ahead of the other outside the noise of the draw.
//! Trials are matched by seed, never by position, and only seeds both methods flew count. A
//! failed trial enters at its headline score (the worse of what it flew and the failure
//! penalty, [`crate::report::Outcome::scored`]), as in the table.

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::Context;
use serde::Serialize;
use statrs::distribution::{ContinuousCDF, StudentsT};

use crate::report::{Column, Table};
use crate::trial::Method;

/// The paired statistics of `a − b` over the seeds both flew.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct PairedStat {
    /// Seeds both methods flew.
    pub n: usize,
    /// Mean of `a − b`, pixels.
    pub mean_px: f64,
    /// Sample standard deviation of the per-seed differences, pixels.
    pub std_px: f64,
    /// Half-width of the 95 % Student-t interval of the mean difference, pixels; `None` with
    /// fewer than two seeds.
    pub ci95_half_px: Option<f64>,
    /// Mean of `a` over mean of `b` on the same seeds (`None` when `b`'s is not positive).
    pub ratio_of_means: Option<f64>,
}

/// Which side a paired interval puts the difference on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Verdict {
    /// The whole interval is below zero: `a`'s error is lower.
    AAhead,
    /// The whole interval is above zero: `b`'s error is lower.
    BAhead,
    /// The interval holds zero (or there are too few seeds for one).
    WithinNoise,
}

impl PairedStat {
    /// From `(a, b)` scores of the same seeds; `None` when there are none.
    pub fn of(pairs: &[(f64, f64)]) -> Option<Self> {
        if pairs.is_empty() {
            return None;
        }
        let n = pairs.len();
        let nf = n as f64;
        let diffs: Vec<f64> = pairs.iter().map(|(a, b)| a - b).collect();
        let mean_px = diffs.iter().sum::<f64>() / nf;
        let std_px = if n > 1 {
            (diffs.iter().map(|d| (d - mean_px).powi(2)).sum::<f64>() / (nf - 1.0)).sqrt()
        } else {
            0.0
        };
        let ci95_half_px = (n > 1).then(|| t_975(n - 1) * std_px / nf.sqrt());
        let mean_a = pairs.iter().map(|p| p.0).sum::<f64>() / nf;
        let mean_b = pairs.iter().map(|p| p.1).sum::<f64>() / nf;
        Some(Self {
            n,
            mean_px,
            std_px,
            ci95_half_px,
            ratio_of_means: (mean_b > 0.0).then(|| mean_a / mean_b),
        })
    }

    pub fn verdict(&self) -> Verdict {
        match self.ci95_half_px {
            Some(h) if self.mean_px + h < 0.0 => Verdict::AAhead,
            Some(h) if self.mean_px - h > 0.0 => Verdict::BAhead,
            _ => Verdict::WithinNoise,
        }
    }

    /// "−2.1 ± 1.4 px (n 10)".
    pub fn describe(&self) -> String {
        match self.ci95_half_px {
            Some(h) => format!("{:+.1} ± {h:.1} px (n {})", self.mean_px, self.n),
            None => format!("{:+.1} px (n {}, no interval)", self.mean_px, self.n),
        }
    }
}

/// The 97.5 % quantile of Student's t with `dof` degrees of freedom (a two-sided 95 %
/// interval's multiplier).
pub(crate) fn t_975(dof: usize) -> f64 {
    StudentsT::new(0.0, 1.0, dof as f64)
        .expect("a standard t with at least one degree of freedom")
        .inverse_cdf(0.975)
}

/// Pairs two lists of `(seed, score)` by seed: the seeds in both, in seed order.
pub fn pair_by_seed(a: &[(u64, f64)], b: &[(u64, f64)]) -> Vec<(u64, f64, f64)> {
    let b: BTreeMap<u64, f64> = b.iter().copied().collect();
    let mut pairs: Vec<(u64, f64, f64)> = a
        .iter()
        .filter_map(|&(seed, x)| b.get(&seed).map(|&y| (seed, x, y)))
        .collect();
    pairs.sort_by_key(|p| p.0);
    pairs
}

/// One column's comparison.
#[derive(Debug, Clone, Serialize)]
pub struct PairedColumn {
    pub column: String,
    /// `None` when the methods share no seed in this column.
    pub stat: Option<PairedStat>,
    pub verdict: Verdict,
}

/// `a − b` column by column over one table or two.
#[derive(Debug, Clone, Serialize)]
pub struct PairedComparison {
    pub a: String,
    pub b: String,
    pub columns: Vec<PairedColumn>,
}

impl PairedComparison {
    /// From per-column `(seed, score)` lists of each side, in `columns`' order.
    pub fn of(
        a: String,
        b: String,
        columns: &[String],
        scores_a: &BTreeMap<String, Vec<(u64, f64)>>,
        scores_b: &BTreeMap<String, Vec<(u64, f64)>>,
    ) -> Self {
        let columns = columns
            .iter()
            .map(|key| {
                let pairs: Vec<(f64, f64)> = match (scores_a.get(key), scores_b.get(key)) {
                    (Some(x), Some(y)) => pair_by_seed(x, y)
                        .into_iter()
                        .map(|(_, x, y)| (x, y))
                        .collect(),
                    _ => Vec::new(),
                };
                let stat = PairedStat::of(&pairs);
                PairedColumn {
                    column: key.clone(),
                    stat,
                    verdict: stat.map_or(Verdict::WithinNoise, |s| s.verdict()),
                }
            })
            .collect();
        Self { a, b, columns }
    }

    /// Two methods of one table.
    pub fn within(table: &Table, a: Method, b: Method) -> Self {
        let keys: Vec<String> = table.columns.iter().map(Column::key).collect();
        Self::of(
            a.name().to_owned(),
            b.name().to_owned(),
            &keys,
            &scores_of(table, a),
            &scores_of(table, b),
        )
    }

    /// Columns with the interval on `a`'s side.
    pub fn a_ahead(&self) -> usize {
        self.count(Verdict::AAhead)
    }

    pub fn count(&self, verdict: Verdict) -> usize {
        self.columns.iter().filter(|c| c.verdict == verdict).count()
    }

    /// Columns where `a`'s mean is below `b`'s, on the shared seeds.
    pub fn a_lower(&self) -> usize {
        self.columns
            .iter()
            .filter(|c| c.stat.is_some_and(|s| s.mean_px < 0.0))
            .count()
    }

    pub fn markdown(&self) -> String {
        let mut out = format!(
            "| column | {a} − {b}, mean ± 95 % interval | {a} / {b} | verdict |\n|---|---|---|---|\n",
            a = self.a,
            b = self.b
        );
        for c in &self.columns {
            let (diff, ratio) = match c.stat {
                Some(s) => (
                    s.describe(),
                    s.ratio_of_means
                        .map_or_else(|| "—".to_owned(), |r| format!("{r:.2}")),
                ),
                None => ("no shared seed".to_owned(), "—".to_owned()),
            };
            let verdict = match c.verdict {
                Verdict::AAhead => format!("{} ahead", self.a),
                Verdict::BAhead => format!("{} ahead", self.b),
                Verdict::WithinNoise => "within the noise".to_owned(),
            };
            out += &format!("| {} | {diff} | {ratio} | {verdict} |\n", c.column);
        }
        out += &format!(
            "\n{a} lower on {} of {n} columns; the interval excludes zero on {} ({a} ahead) and {} ({b} ahead).\n",
            self.a_lower(),
            self.a_ahead(),
            self.count(Verdict::BAhead),
            a = self.a,
            b = self.b,
            n = self.columns.len()
        );
        out
    }
}

/// A method's `(seed, headline pixel error)` per column key.
fn scores_of(table: &Table, method: Method) -> BTreeMap<String, Vec<(u64, f64)>> {
    table
        .cells
        .get(&method)
        .map(|cells| {
            cells
                .iter()
                .map(|(key, cell)| {
                    let scores = cell
                        .outcomes
                        .iter()
                        .map(|o| (o.seed, o.scored.pixel_error))
                        .collect();
                    (key.clone(), scores)
                })
                .collect()
        })
        .unwrap_or_default()
}

/// One side of a comparison across runs: a method's cells in a run's `table.json`.
#[derive(Debug, Clone)]
pub struct RunSide {
    pub label: String,
    /// Column keys in the table's order.
    pub columns: Vec<String>,
    pub scores: BTreeMap<String, Vec<(u64, f64)>>,
    /// The run's `scenario.toml` beside its table.json, when there is one.
    pub scenario: Option<String>,
}

impl RunSide {
    /// Reads `method`'s cells from the `table.json` a table run wrote (`dir/table.json`, or
    /// the file itself).
    pub fn read(path: &Path, method: &str) -> anyhow::Result<Self> {
        let file = if path.is_dir() {
            path.join("table.json")
        } else {
            path.to_owned()
        };
        let text = std::fs::read_to_string(&file)
            .with_context(|| format!("reading {}", file.display()))?;
        let json: serde_json::Value = serde_json::from_str(&text)
            .with_context(|| format!("{} is not JSON", file.display()))?;
        let table = &json["table"];
        let columns: Vec<String> = table["columns"]
            .as_array()
            .with_context(|| format!("{}: no table.columns", file.display()))?
            .iter()
            .enumerate()
            .map(
                |(i, c)| match (c["path"].as_str(), c["cable_cm"].as_u64()) {
                    (Some(path), Some(cable)) => Ok(format!("{path}-{cable}cm")),
                    _ => Err(anyhow::anyhow!(
                        "{}: table.columns[{i}] is not {{path, cable_cm}}: {c}",
                        file.display()
                    )),
                },
            )
            .collect::<anyhow::Result<_>>()?;
        let cells = table["cells"][method].as_object().with_context(|| {
            let flown: Vec<&String> = table["cells"]
                .as_object()
                .map(|m| m.keys().collect())
                .unwrap_or_default();
            format!(
                "{}: no `{method}` cells (the run flew {flown:?})",
                file.display()
            )
        })?;
        let mut scores = BTreeMap::new();
        for (key, cell) in cells {
            let outcomes = cell["outcomes"]
                .as_array()
                .with_context(|| format!("{}: {method} {key} has no outcomes", file.display()))?;
            let list = outcomes
                .iter()
                .enumerate()
                .map(|(i, o)| {
                    let seed = o["seed"].as_u64().with_context(|| {
                        format!(
                            "{}: {method} {key} trial {i} has no seed (written before trials \
                             carried their seed: score the run again with --rescore and its \
                             own arguments to pair it)",
                            file.display()
                        )
                    })?;
                    let px = o["scored"]["pixel_error"].as_f64().with_context(|| {
                        format!(
                            "{}: {method} {key} trial {i} has no scored.pixel_error",
                            file.display()
                        )
                    })?;
                    Ok((seed, px))
                })
                .collect::<anyhow::Result<Vec<_>>>()?;
            scores.insert(key.clone(), list);
        }
        let scenario = file
            .parent()
            .and_then(|dir| std::fs::read_to_string(dir.join("scenario.toml")).ok());
        Ok(Self {
            label: format!("{method} ({})", path.display()),
            columns,
            scores,
            scenario,
        })
    }
}

/// Why two runs' seeds are not the same episodes, if they are not: their scenario files
/// differ (or one is missing).
pub fn labs_differ(a: &RunSide, b: &RunSide) -> Option<String> {
    match (&a.scenario, &b.scenario) {
        (Some(x), Some(y)) if x == y => None,
        (Some(_), Some(_)) => Some(format!(
            "{} and {} flew different scenario files",
            a.label, b.label
        )),
        _ => Some(format!(
            "the scenario file of {} or {} is missing",
            a.label, b.label
        )),
    }
}

/// Compares two methods across runs (an ablation against the reference), on the columns of
/// `a`'s table that `b`'s also has.
pub fn across_runs(a: &RunSide, b: &RunSide) -> PairedComparison {
    let columns: Vec<String> = a
        .columns
        .iter()
        .filter(|c| b.columns.contains(c))
        .cloned()
        .collect();
    PairedComparison::of(
        a.label.clone(),
        b.label.clone(),
        &columns,
        &a.scores,
        &b.scores,
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_interval_is_the_t_interval_of_the_per_seed_differences() {
        // Differences 1..5: mean 3, sample std √2.5, t(0.975, 4) = 2.7764.
        let pairs: Vec<(f64, f64)> = (1..=5).map(|d| (10.0 + d as f64, 10.0)).collect();
        let s = PairedStat::of(&pairs).unwrap();
        assert_eq!(s.n, 5);
        assert!((s.mean_px - 3.0).abs() < 1e-12);
        assert!((s.std_px - 2.5f64.sqrt()).abs() < 1e-12);
        let half = 2.776_445 * 2.5f64.sqrt() / 5f64.sqrt();
        assert!((s.ci95_half_px.unwrap() - half).abs() < 1e-5, "{s:?}");
        assert_eq!(s.verdict(), Verdict::BAhead);
        assert!((s.ratio_of_means.unwrap() - 13.0 / 10.0).abs() < 1e-12);
    }

    #[test]
    fn pairing_removes_what_the_seeds_share() {
        // The seeds differ by ±10 px for both methods alike; a is 1 px better on every one.
        // Unpaired, the two means' intervals overlap by far; paired, a is ahead.
        let hard = [5.0, 25.0, 10.0, 30.0, 15.0, 20.0];
        let pairs: Vec<(f64, f64)> = hard.iter().map(|&h| (h - 1.0, h)).collect();
        let s = PairedStat::of(&pairs).unwrap();
        assert_eq!(s.verdict(), Verdict::AAhead, "{s:?}");
        assert!(s.std_px < 1e-12);
        // Break the pairing (b's seeds shifted by one) and the same scores say nothing.
        let shifted: Vec<(f64, f64)> = (0..hard.len())
            .map(|i| (hard[i] - 1.0, hard[(i + 1) % hard.len()]))
            .collect();
        let s = PairedStat::of(&shifted).unwrap();
        assert_eq!(s.verdict(), Verdict::WithinNoise, "{s:?}");
    }

    #[test]
    fn trials_pair_by_seed_not_by_position_and_unshared_seeds_drop_out() {
        let a = [(102, 12.0), (100, 10.0), (101, 11.0), (107, 99.0)];
        let b = [(100, 20.0), (101, 21.0), (102, 22.0), (103, 23.0)];
        assert_eq!(
            pair_by_seed(&a, &b),
            vec![(100, 10.0, 20.0), (101, 11.0, 21.0), (102, 12.0, 22.0)]
        );
    }

    #[test]
    fn one_seed_gives_a_difference_but_no_interval() {
        let s = PairedStat::of(&[(3.0, 5.0)]).unwrap();
        assert_eq!((s.n, s.ci95_half_px), (1, None));
        assert_eq!(s.verdict(), Verdict::WithinNoise);
        assert_eq!(PairedStat::of(&[]), None);
    }
}
