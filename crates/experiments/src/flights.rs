//! Flying trials: one trial through its course's flight ([`flight::fly`] for paths and moving
//! targets, [`mission::fly`] for the pick-up), a set of them several at a time with a line
//! each as it lands, and their records written whole.

use std::path::Path;

use anyhow::Context;
use indicatif::{ProgressBar, ProgressStyle};

use crate::flight_record::FlightRecord;
use crate::report::{self, cm};
use crate::trial::{Course, FlightSpec};
use crate::{flight, mission};

/// Flies one trial on drone id `drone` (unique among flights running at once): a mission
/// through [`mission::fly`], any other course through [`flight::fly`].
pub async fn fly_trial(spec: &FlightSpec, drone: &str) -> anyhow::Result<FlightRecord> {
    match &spec.course {
        Course::Mission(task) => mission::fly(spec, task, drone).await,
        _ => flight::fly(spec, drone).await,
    }
}

/// Flies every spec, `jobs` at a time; the records in the specs' order. The first flight
/// that fails stops the rest.
pub async fn fly_all(specs: &[FlightSpec], jobs: usize) -> anyhow::Result<Vec<FlightRecord>> {
    let bar = ProgressBar::new(specs.len() as u64);
    bar.set_style(
        ProgressStyle::with_template("{elapsed_precise} [{bar:30}] flight {pos}/{len} {msg}")
            .expect("valid template")
            .progress_chars("=> "),
    );
    let semaphore = std::sync::Arc::new(tokio::sync::Semaphore::new(jobs));
    let mut tasks = tokio::task::JoinSet::new();
    for (i, spec) in specs.iter().cloned().enumerate() {
        let semaphore = semaphore.clone();
        tasks.spawn(async move {
            let _permit = semaphore.acquire_owned().await.expect("never closed");
            let drone = format!("exp-{}-{i}", std::process::id());
            (i, fly_trial(&spec, &drone).await)
        });
    }
    let mut records: Vec<Option<FlightRecord>> = vec![None; specs.len()];
    while let Some(done) = tasks.join_next().await {
        let (i, record) = done.context("a flight task panicked")?;
        let spec = &specs[i];
        let record = match record.with_context(|| {
            format!(
                "flight {} {} {} cm seed {}",
                spec.method.name(),
                spec.course.name(),
                cm(spec.cable_length_m),
                spec.seed
            )
        }) {
            Ok(record) => record,
            Err(e) => {
                // Said now: the flights still running are stopped on the way out, and
                // nothing after this may get printed if one of them fails to stop.
                bar.suspend(|| eprintln!("error: {e:#}"));
                tasks.shutdown().await;
                return Err(e);
            }
        };
        let how = match &spec.course {
            Course::Mission(task) => mission::score(&record, task).outcome.describe().to_owned(),
            _ => {
                let o = report::outcome(&record);
                match (o.ending, o.flown) {
                    (report::Ending::Flown, Some(e)) => format!("{:.1} px", e.pixel_error),
                    (ending, _) => ending.describe().to_owned(),
                }
            }
        };
        bar.inc(1);
        let line = format!(
            "{:>8} {:>8} {} cm seed {}: {how} ({:.0} s)",
            spec.method.name(),
            spec.course.name(),
            cm(spec.cable_length_m),
            spec.seed,
            record.wall_s
        );
        if bar.is_hidden() {
            // No terminal (a log, CI): the bar draws nothing, the lines still go out.
            println!("[{}/{}] {line}", bar.position(), specs.len());
        } else {
            bar.println(line);
        }
        records[i] = Some(record);
    }
    bar.finish_and_clear();
    Ok(records
        .into_iter()
        .map(|r| r.expect("every flight reported"))
        .collect())
}

/// Writes `value` as pretty JSON, whole or not at all.
pub fn write_json(path: &Path, value: &impl serde::Serialize) -> anyhow::Result<()> {
    let text = serde_json::to_string_pretty(value)?;
    // Whole or not at all: a reader never sees half a file.
    let partial = path.with_extension("json.partial");
    std::fs::write(&partial, text).with_context(|| format!("writing {}", partial.display()))?;
    std::fs::rename(&partial, path).with_context(|| format!("writing {}", path.display()))
}
