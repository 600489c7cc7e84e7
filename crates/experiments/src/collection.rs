//! `skyhook experiment collection`: how much of what `skyhook collect` is asked for it brings
//! back, flown as a user flies it (the real sim, vision and planner processes, the realistic
//! lab, one battery-length flight per process seed) over many seeds per cable.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;
use serde::Serialize;
use skyhook_launch::LogSink;

use crate::collect::{CollectFlight, CollectOutcome, FlightEnd};

#[derive(clap::Args, Debug)]
pub struct CollectionArgs {
    /// Process seeds flown per cable, from --first-seed on.
    #[arg(long, default_value_t = 24)]
    pub seeds: u64,
    /// The first process seed.
    #[arg(long, default_value_t = 1)]
    pub first_seed: u64,
    /// Cable lengths, metres, comma-separated.
    #[arg(long, value_delimiter = ',', default_values_t = [0.18, 0.30])]
    pub cables: Vec<f64>,
    /// Transitions requested per flight, as minutes of control ticks (11.1: one battery of
    /// the training flights).
    #[arg(long, default_value_t = 11.1)]
    pub minutes: f64,
    /// Flights at once.
    #[arg(long, default_value_t = 2)]
    pub jobs: usize,
    /// Sim scenario (default: the built-in realistic lab).
    #[arg(long)]
    pub scenario: Option<PathBuf>,
    /// Output directory: the recordings, the node logs, table.md and table.json.
    #[arg(long, default_value = "results/collection")]
    pub out: PathBuf,
}

/// One flight's outcome.
#[derive(Debug, Clone, Serialize)]
pub struct CollectionRow {
    pub cable_length_m: f64,
    pub seed: u64,
    pub requested: usize,
    pub delivered: usize,
    pub segments: u64,
    pub ticks_flown: u64,
    /// How the flight ended: complete, out of time, payload lost.
    pub end: String,
}

impl CollectionRow {
    pub fn fraction(&self) -> f64 {
        self.delivered as f64 / self.requested.max(1) as f64
    }

    /// The row of `flight`, flown with `outcome`.
    fn of(flight: &CollectFlight, outcome: &CollectOutcome) -> Self {
        Self {
            cable_length_m: flight.cable_length_m,
            seed: flight.seed,
            requested: outcome.requested,
            delivered: outcome.recorded.steps.len(),
            segments: outcome.recorded.steps.last().map_or(0, |s| s.segment + 1),
            ticks_flown: outcome.ticks_flown,
            end: match outcome.end {
                FlightEnd::Complete => "complete".into(),
                FlightEnd::OutOfTime { .. } => "out of time".into(),
                FlightEnd::PayloadLost { since_tick, .. } => {
                    format!("payload lost from tick {since_tick}")
                }
                FlightEnd::Interrupted => "interrupted".into(),
            },
        }
    }
}

pub async fn run(args: CollectionArgs) -> anyhow::Result<()> {
    anyhow::ensure!(args.seeds > 0, "--seeds must be at least 1");
    anyhow::ensure!(!args.cables.is_empty(), "--cables needs a length");
    let data = args.out.join("data");
    let logs = args.out.join("logs");
    for dir in [&data, &logs] {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let started = Instant::now();
    let flights = flights(&args, &data, &logs)?;
    println!(
        "{} collection flights of {} minutes' transitions, {} at once (logs: {})",
        flights.len(),
        args.minutes,
        args.jobs.max(1),
        logs.display()
    );
    let semaphore = std::sync::Arc::new(tokio::sync::Semaphore::new(args.jobs.max(1)));
    let mut tasks = tokio::task::JoinSet::new();
    for flight in flights {
        let semaphore = semaphore.clone();
        tasks.spawn(async move {
            let _permit = semaphore.acquire_owned().await.expect("never closed");
            let source = flight.provenance("skyhook experiment collection");
            let outcome = crate::collect::fly(&flight, &source).await;
            (flight, outcome)
        });
    }
    let mut rows = Vec::new();
    while let Some(done) = tasks.join_next().await {
        let (flight, outcome) = done.context("a collection task panicked")?;
        let outcome = outcome.with_context(|| {
            format!(
                "{} m seed {}: the flight failed (see its log)",
                flight.cable_length_m, flight.seed
            )
        })?;
        let row = CollectionRow::of(&flight, &outcome);
        println!(
            "{} m seed {}: {} of {} ({:.1} %), {} segments, {} ticks, {}",
            row.cable_length_m,
            row.seed,
            row.delivered,
            row.requested,
            100.0 * row.fraction(),
            row.segments,
            row.ticks_flown,
            row.end
        );
        rows.push(row);
    }
    rows.sort_by(|a, b| {
        a.cable_length_m
            .total_cmp(&b.cable_length_m)
            .then(a.seed.cmp(&b.seed))
    });
    let md = markdown(&args, &rows, started.elapsed().as_secs_f64());
    println!("\n{md}");
    std::fs::write(args.out.join("table.md"), &md)?;
    std::fs::write(
        args.out.join("table.json"),
        serde_json::to_string_pretty(&rows)?,
    )?;
    Ok(())
}

/// The flights of `args`, cable by cable and seed by seed, each recording into `data` and
/// logging into `logs`.
fn flights(args: &CollectionArgs, data: &Path, logs: &Path) -> anyhow::Result<Vec<CollectFlight>> {
    let mut flights = Vec::new();
    for (c, &cable) in args.cables.iter().enumerate() {
        for seed in args.first_seed..args.first_seed + args.seeds {
            let task = skyhook_model::TaskLabel::for_cable(cable);
            let name = format!("{}-seed{seed}", task.name);
            let out = data.join(format!("{name}.npz"));
            // An earlier run's recording of the same flight is flown again: the table is
            // about this code's collection, not the file's.
            let _ = std::fs::remove_file(&out);
            flights.push(CollectFlight {
                cable_length_m: cable,
                minutes: args.minutes,
                max_minutes: None,
                seed,
                scenario: args.scenario.clone(),
                drone: format!("collection-{}-{c}-{seed}", std::process::id()),
                hub: None,
                pilot: None,
                out,
                logs: LogSink::file(&logs.join(format!("{name}.log")))?,
                progress_bar: false,
            });
        }
    }
    Ok(flights)
}

/// The table: per cable, the worst and mean fraction delivered and how the flights ended;
/// then every flight.
fn markdown(args: &CollectionArgs, rows: &[CollectionRow], wall_s: f64) -> String {
    let mut out = format!(
        "## What `skyhook collect` brings back\n\n{} process seeds per cable from seed {}, \
         {} minutes' transitions requested per flight ({} at 4 Hz), the flight allowed 15 % \
         longer to make up for ticks without one; {:.1} min of wall time.\n\n\
         | cable | flights | delivered, worst | delivered, mean | complete | ticks flown, most | \
         unbroken segments, most |\n|---|---|---|---|---|---|---|\n",
        args.seeds,
        args.first_seed,
        args.minutes,
        rows.first().map_or(0, |r| r.requested),
        wall_s / 60.0
    );
    for &cable in &args.cables {
        let mine: Vec<&CollectionRow> = rows.iter().filter(|r| r.cable_length_m == cable).collect();
        if mine.is_empty() {
            continue;
        }
        let worst = mine
            .iter()
            .map(|r| r.fraction())
            .fold(f64::INFINITY, f64::min);
        let mean = mine.iter().map(|r| r.fraction()).sum::<f64>() / mine.len() as f64;
        let complete = mine.iter().filter(|r| r.end == "complete").count();
        out += &format!(
            "| {:.0} cm | {} | {:.1} % | {:.1} % | {complete} of {} | {} | {} |\n",
            cable * 100.0,
            mine.len(),
            100.0 * worst,
            100.0 * mean,
            mine.len(),
            mine.iter().map(|r| r.ticks_flown).max().unwrap_or(0),
            mine.iter().map(|r| r.segments).max().unwrap_or(0),
        );
    }
    out += "\n| cable | seed | delivered | ticks flown | segments | end |\n|---|---|---|---|---|---|\n";
    for r in rows {
        out += &format!(
            "| {:.0} cm | {} | {} of {} ({:.1} %) | {} | {} | {} |\n",
            r.cable_length_m * 100.0,
            r.seed,
            r.delivered,
            r.requested,
            100.0 * r.fraction(),
            r.ticks_flown,
            r.segments,
            r.end
        );
    }
    out
}
