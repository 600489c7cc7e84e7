//! A table run's report: the table built from its flights, the verdict the text after it
//! gives (orderings, paired comparisons, end posteriors, false phase detections, the quick
//! check), and the figures.

use std::collections::BTreeMap;
use std::path::Path;

use skyhook_planner::reference::PathShape;

use crate::figures;
use crate::flight_record::FlightRecord;
use crate::paired;
use crate::plan::Plan;
use crate::report::{self, cm, Cell, Column, Table};
use crate::trial::{FlightSpec, Method, Sabotage};

/// What a table run says beside its numbers: the orderings column by column, the paired
/// comparisons, the adapting methods' end posteriors, the false phase detections and, for the
/// quick check, its verdict.
pub(crate) struct Verdict {
    /// The report's text after the table.
    pub(crate) markdown: String,
    /// The checks that failed (the claimed orderings, and the quick check's own).
    pub(crate) failures: Vec<String>,
    pub(crate) paired: Vec<paired::PairedComparison>,
    /// Per `method-course`, the end posteriors of each cable.
    pub(crate) end_posteriors: BTreeMap<String, Vec<report::EndPosterior>>,
}

impl Verdict {
    /// The verdict on `table`, flown as `records`, of a run of `plan`.
    pub(crate) fn of(
        plan: &Plan,
        table: &Table,
        records: &[FlightRecord],
        sabotage: Option<Sabotage>,
    ) -> Self {
        let (mut markdown, mut failures) = orderings(plan, table);
        let paired = paired_comparisons(plan, table);
        for comparison in &paired {
            markdown += &format!(
                "\nPaired over the same seeds, {} − {} (the headline pixel error per trial):\n\n{}",
                comparison.a,
                comparison.b,
                comparison.markdown()
            );
        }
        let posteriors = Posteriors::of(plan, records);
        failures.extend(posteriors.failures);
        if let Some(allowed) = plan.latent_checks {
            failures.extend(report::failure_count_failures(
                table,
                Method::Latent,
                allowed,
            ));
        }
        if !posteriors.markdown.is_empty() {
            markdown += &format!(
                "\nThe posteriors the flights ended with (settled: from where the mean stays within two of its last σ, and at least 0.1, of its last value; overshoot: how far it went past that value, away from the prior):\n\n{}",
                posteriors.markdown
            );
        }
        let false_phases = false_phases(records);
        markdown += &format!(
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
            failures.push(format!(
                "{} false phase detections on the paths",
                false_phases.len()
            ));
        }
        if plan.latent_checks.is_some() {
            markdown += &quick_verdict(plan, &failures);
        }
        if let Some(s) = sabotage {
            markdown += &format!("\nSabotaged run: {s:?}.\n");
        }
        Verdict {
            markdown,
            failures,
            paired,
            end_posteriors: posteriors.by_course,
        }
    }
}

/// The plan's claimed and shown orderings, column by column (on the all-trials figure), and
/// the claimed ones' failures.
fn orderings(plan: &Plan, table: &Table) -> (String, Vec<String>) {
    let mut failures_of_claims = Vec::new();
    let mut markdown = if plan.claims.is_empty() {
        String::new()
    } else {
        String::from("\nThe orderings, column by column (on the all-trials figure):\n\n")
    };
    let claimed = plan.claims.iter().map(|c| (c, true));
    let shown = plan.shown.iter().map(|c| (c, false));
    for (&(better, worse), verdict) in claimed.chain(shown) {
        let failures = report::ordering_failures(table, better, worse);
        markdown += &format!(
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
            failures_of_claims.extend(failures);
        }
    }
    (markdown, failures_of_claims)
}

/// Paired over the same seeds: the plan's orderings, latent against history, and latent
/// against the oracle (the gap a perfect model would close), for the pairs the run flew.
fn paired_comparisons(plan: &Plan, table: &Table) -> Vec<paired::PairedComparison> {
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
    pairs
        .iter()
        .filter(|(a, b)| plan.methods.contains(a) && plan.methods.contains(b))
        .map(|&(a, b)| paired::PairedComparison::within(table, a, b))
        .collect()
}

/// The adapting methods' end posteriors, per course: shown for every run; for the quick
/// check's latent method also a condition of the verdict.
struct Posteriors {
    markdown: String,
    by_course: BTreeMap<String, Vec<report::EndPosterior>>,
    failures: Vec<String>,
}

impl Posteriors {
    fn of(plan: &Plan, records: &[FlightRecord]) -> Self {
        let mut markdown = String::new();
        let mut by_course = BTreeMap::new();
        let mut failures = Vec::new();
        for &method in plan.methods.iter().filter(|m| m.adapts()) {
            for course in &plan.courses {
                let ends = report::end_posteriors(records, method, course.name());
                for e in &ends {
                    markdown += &end_posterior_line(method, course.name(), e);
                }
                if method == Method::Latent && plan.latent_checks.is_some() {
                    failures.extend(report::posterior_failures(method, course.name(), &ends));
                }
                by_course.insert(format!("{}-{}", method.name(), course.name()), ends);
            }
        }
        Posteriors {
            markdown,
            by_course,
            failures,
        }
    }
}

/// One line of the end posteriors' list: where the posterior ended, how it spread across
/// flights, when it settled and how far it overshot.
fn end_posterior_line(method: Method, course: &str, e: &report::EndPosterior) -> String {
    let label = format!("{} {course} {} cm", method.name(), e.cable_cm);
    if e.without == e.flights {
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
    }
}

/// Every phase event vision reported: every flight's vision watches for a cargo as the
/// pick-up deployment does, and on these paths no pick-up happens, so every one is false.
fn false_phases(records: &[FlightRecord]) -> Vec<String> {
    records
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
        .collect()
}

/// The quick check's verdict line.
fn quick_verdict(plan: &Plan, failures: &[String]) -> String {
    format!(
        "\nThe quick check's verdict (the orderings above that are part of it, the latent \
         posteriors separated by more than {} pooled posterior σ with σ below {}, at most \
         {} failed latent trial per cell, no phase detected): {}\n",
        report::MIN_SEPARATION_STD,
        report::MAX_ADAPTED_POSTERIOR_STD,
        plan.latent_checks.unwrap_or(0),
        if failures.is_empty() {
            "pass".to_owned()
        } else {
            format!("fail ({})", failures.join("; "))
        }
    )
}

/// The table of a run: one column per course and cable, one cell per method and column from
/// its flights, the paper's figures beside them where the paper has them.
pub(crate) fn build_table(plan: &Plan, specs: &[FlightSpec], records: &[FlightRecord]) -> Table {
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

/// The run's figures: each cell's first trial drawn on the paths, the first course's
/// test-time timeline, the latent posteriors' trajectories and the 30 cm circle's thumbnail.
pub(crate) fn figures_for(plan: &Plan, records: &[FlightRecord], out: &Path) -> anyhow::Result<()> {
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
