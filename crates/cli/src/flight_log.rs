//! `skyhook record`, `skyhook replay` and `skyhook dataset build`.

use std::path::{Path, PathBuf};

use anyhow::Context;
use skyhook_bus::{Bus, BusArgs, ClockRole};
use skyhook_model::{Recording, TaskLabel};
use skyhook_msgs::DroneId;
use skyhook_record::replay::Pace;

/// Records every key of the drone to `out` until Ctrl-C (or `duration`).
pub async fn record(
    bus_args: &BusArgs,
    out: &Path,
    duration: Option<std::time::Duration>,
) -> anyhow::Result<()> {
    let bus = Bus::open(bus_args, "recorder", ClockRole::Owner)
        .await
        .context("joining the bus")?;
    let recorder = skyhook_record::Recorder::create(out)?;
    println!(
        "recording {} to {} (Ctrl-C stops)",
        bus.drone().everything(),
        out.display()
    );
    let stop = async move {
        match duration {
            Some(d) => {
                tokio::select! {
                    _ = skyhook_bus::shutdown_signal() => {}
                    _ = tokio::time::sleep(d) => {}
                }
            }
            None => skyhook_bus::shutdown_signal().await,
        }
    };
    let n = skyhook_record::replay::record_bus(bus.session(), bus.drone(), recorder, stop).await?;
    bus.close().await;
    println!("wrote {n} messages to {}", out.display());
    Ok(())
}

/// Plays a recording back onto the bus.
pub async fn replay(
    bus_args: &BusArgs,
    file: &Path,
    retarget: bool,
    pace: Pace,
) -> anyhow::Result<()> {
    let recording = skyhook_record::read(file)?;
    if let Some(note) = &recording.truncated {
        eprintln!(
            "warning: {} ends early ({note}); replaying what is there",
            file.display()
        );
    }
    let bus = Bus::open(bus_args, "replay", ClockRole::Owner)
        .await
        .context("joining the bus")?;
    let target = retarget.then(|| bus.drone().clone());
    let n =
        skyhook_record::replay::replay(bus.session(), &recording.messages, target.as_ref(), pace)
            .await?;
    // Closing the session at once can drop what is still in flight to the hub.
    tokio::time::sleep(std::time::Duration::from_millis(500)).await;
    bus.close().await;
    println!("replayed {n} messages from {}", file.display());
    Ok(())
}

#[derive(clap::Args, Debug)]
pub struct DatasetBuildArgs {
    /// MCAP recordings (`skyhook record`) of one task.
    #[arg(required = true)]
    pub recordings: Vec<PathBuf>,
    /// Dataset directory to write into.
    #[arg(long)]
    pub out: PathBuf,
    /// Cable length of the flights, metres (labels the task cable-<L>m).
    #[arg(long, conflicts_with = "task")]
    pub cable: Option<f64>,
    /// Task label when the cable length is unknown.
    #[arg(long)]
    pub task: Option<String>,
    /// The recorded drone, when a recording holds several.
    #[arg(long)]
    pub drone: Option<DroneId>,
    /// Control period to resample at when the recording has no planner transitions.
    #[arg(long, default_value_t = 0.25)]
    pub control_period_s: f64,
}

#[derive(clap::Args, Debug)]
pub struct DatasetFromFlightsArgs {
    /// Flight records (`results/<run>/flights/*.json`, `on-policy/flights/*.json`).
    #[arg(required = true)]
    pub flights: Vec<PathBuf>,
    /// Dataset directory to write into (one `<flight>.npz` per flight).
    #[arg(long)]
    pub out: PathBuf,
    /// The flights' control period (flight records do not keep it; the paper's 4 Hz).
    #[arg(long, default_value_t = 0.25)]
    pub control_period_s: f64,
}

/// Turns flight records into dataset files, one per flight. A record without commands
/// (written before records kept them) is refused by name; a flight without a single
/// transition is skipped with a line saying so.
pub fn dataset_from_flights(args: &DatasetFromFlightsArgs) -> anyhow::Result<()> {
    anyhow::ensure!(
        args.control_period_s.is_finite() && args.control_period_s > 0.0,
        "--control-period-s must be a positive number of seconds"
    );
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let mut written = 0;
    for path in &args.flights {
        let record = skyhook_experiments::flight_record::FlightRecord::read(path)?;
        anyhow::ensure!(
            !record.actions.is_empty() || record.states.is_empty(),
            "{}: the record keeps no commands (written before flight records kept them): fly it again",
            path.display()
        );
        let recording = record.recording(
            args.control_period_s,
            format!("skyhook dataset from-flights {}", path.display()),
        );
        if recording.steps.is_empty() {
            println!("{}: no transitions; skipped", path.display());
            continue;
        }
        let stem = path.file_stem().context("a flight record's file name")?;
        let out = args.out.join(stem).with_extension("npz");
        recording
            .save(&out)
            .with_context(|| format!("writing {}", out.display()))?;
        println!(
            "{}: {} transitions of {} into {}",
            path.display(),
            recording.steps.len(),
            recording.task.name,
            out.display()
        );
        written += 1;
    }
    println!("{written} dataset files in {}", args.out.display());
    Ok(())
}

/// Turns recordings into dataset files, one per recording.
pub fn dataset_build(args: &DatasetBuildArgs) -> anyhow::Result<()> {
    let task = match (&args.cable, &args.task) {
        (Some(c), _) => {
            anyhow::ensure!(
                c.is_finite() && *c > 0.0,
                "--cable must be a positive length"
            );
            TaskLabel::for_cable(*c)
        }
        (None, Some(name)) => TaskLabel {
            name: name.clone(),
            cable_length_m: None,
        },
        (None, None) => anyhow::bail!("give --cable L or --task NAME"),
    };
    anyhow::ensure!(
        args.control_period_s.is_finite() && args.control_period_s > 0.0,
        "--control-period-s must be positive"
    );
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    for file in &args.recordings {
        let recording = skyhook_record::read(file)?;
        if let Some(note) = &recording.truncated {
            eprintln!(
                "warning: {} ends early ({note}); using what is there",
                file.display()
            );
        }
        let mut drones: Vec<&str> = recording
            .messages
            .iter()
            .filter_map(|m| skyhook_msgs::keys::parse_key(&m.key).map(|(d, _)| d))
            .collect();
        drones.sort_unstable();
        drones.dedup();
        let drone = match (&args.drone, drones.as_slice()) {
            (Some(d), _) => d.as_str().to_string(),
            (None, [one]) => one.to_string(),
            (None, []) => anyhow::bail!("{}: no Skyhook messages", file.display()),
            (None, many) => anyhow::bail!(
                "{}: several drones ({}); choose one with --drone",
                file.display(),
                many.join(", ")
            ),
        };
        let prefix = format!("{}/{drone}/", skyhook_msgs::keys::ROOT);
        let messages: Vec<_> = recording
            .messages
            .into_iter()
            .filter(|m| m.key.starts_with(&prefix))
            .collect();
        let period_ns = (args.control_period_s * 1e9).round() as u64;
        let extracted = skyhook_record::transitions::extract(&messages, period_ns);
        anyhow::ensure!(
            !extracted.rows.is_empty(),
            "{}: no transitions (neither planner transitions nor valid observations of drone {drone})",
            file.display()
        );
        let mut out = Recording::new(
            task.clone(),
            args.control_period_s,
            format!("skyhook dataset build {}", file.display()),
        );
        for (tick, s, a, next) in &extracted.rows {
            out.push_transition(*tick, *s, *a, *next);
        }
        let stem = file
            .file_stem()
            .and_then(|s| s.to_str())
            .unwrap_or("recording");
        let path = args.out.join(format!("{}-{stem}.npz", task.name));
        out.save(&path)?;
        println!(
            "{}: {} transitions ({}){} -> {}",
            file.display(),
            out.steps.len(),
            if extracted.from_transitions {
                "the planner's"
            } else {
                "rebuilt from observations and commands"
            },
            if extracted.undecodable > 0 {
                format!(", {} undecodable messages skipped", extracted.undecodable)
            } else {
                String::new()
            },
            path.display()
        );
    }
    Ok(())
}
