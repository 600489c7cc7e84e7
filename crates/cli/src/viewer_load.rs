//! `skyhook bench view`: what a connected Foxglove viewer costs the flight.
//!
//! Runs the default deployment (`deploy/sim.toml`, wall clock) with `skyhook view` beside it,
//! and alternates phases without a client and with one subscribed to every channel (reading
//! every message, images included), `rounds` times each, the order swapped every round. The
//! figures are the planner's own (its status line: plan time and frame capture → command
//! latency, p50 over its last 40 ticks), taken only from lines whose whole window lies inside
//! a phase, and the view process's CPU time per phase. The spread between rounds of the same
//! condition is the run-to-run noise the difference is judged against.

use std::collections::BTreeMap;
use std::time::{Duration, Instant};

use anyhow::Context;
use tokio::io::{AsyncBufReadExt, BufReader};

use crate::bench::figure;

/// The planner's status window: 40 ticks at 4 Hz.
const STATUS_WINDOW: Duration = Duration::from_secs(10);
/// Time for the deployment to settle (model loading, the adapter's first posterior).
const WARM_UP: Duration = Duration::from_secs(20);

#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
enum Condition {
    Without,
    With,
}

impl Condition {
    fn name(self) -> &'static str {
        match self {
            Condition::Without => "without_viewer",
            Condition::With => "with_viewer",
        }
    }
}

/// One status line's figures.
#[derive(Debug, Clone, Copy)]
struct Status {
    at: Instant,
    plan_p50_ms: f64,
    capture_to_command_p50_ms: f64,
}

fn number_after(line: &str, marker: &str) -> Option<f64> {
    let rest = &line[line.find(marker)? + marker.len()..];
    rest.split_whitespace().next()?.parse().ok()
}

fn parse_status(line: &str, at: Instant) -> Option<Status> {
    if !line.starts_with("[planner") || !line.contains("tick timing") {
        return None;
    }
    Some(Status {
        at,
        plan_p50_ms: number_after(line, "plan p50 ")?,
        capture_to_command_p50_ms: number_after(line, "command p50 ")?,
    })
}

/// CPU time (user + system) of a process so far, in seconds.
fn cpu_seconds(pid: u32) -> Option<f64> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    let after = &stat[stat.rfind(')')? + 2..];
    let fields: Vec<&str> = after.split_whitespace().collect();
    // Fields 14 and 15 of stat (utime, stime), counted from the state (field 3) here.
    let ticks: f64 = fields.get(11)?.parse::<f64>().ok()? + fields.get(12)?.parse::<f64>().ok()?;
    // In USER_HZ, which Linux fixes at 100 for /proc whatever the kernel's tick.
    Some(ticks / 100.0)
}

/// Takes the launcher's lines so far: the planner's status lines, and the view's pid.
fn take_lines(
    lines: &mut tokio::sync::mpsc::UnboundedReceiver<(Instant, String)>,
    statuses: &mut Vec<Status>,
    view_pid: &mut Option<u32>,
) {
    while let Ok((at, line)) = lines.try_recv() {
        if let Some(s) = parse_status(&line, at) {
            statuses.push(s);
        }
        if let Some(rest) = line.split("started view (pid ").nth(1) {
            *view_pid = rest.split(')').next().and_then(|p| p.parse().ok());
        }
        if line.contains("panicked") || line.contains("ERROR") {
            eprintln!("{line}");
        }
    }
}

fn median(values: &mut [f64]) -> f64 {
    values.sort_by(f64::total_cmp);
    if values.is_empty() {
        return f64::NAN;
    }
    values[values.len() / 2]
}

/// One phase as run.
struct Phase {
    condition: Condition,
    from: Instant,
    to: Instant,
    /// The view process's CPU time per second of the phase (1.0 is one core).
    view_cpu_cores: f64,
    /// Messages the client read (none without a client).
    messages_to_client: u64,
}

/// One phase's figures.
struct PhaseFigures {
    /// The median of the planner's plan p50s over its status lines inside the phase.
    plan_p50_ms: f64,
    /// The median of the planner's capture → command p50s over the same lines.
    capture_to_command_p50_ms: f64,
    /// As [`Phase::view_cpu_cores`].
    view_cpu_cores: f64,
}

pub async fn run(phase_s: f64, rounds: usize) -> anyhow::Result<()> {
    anyhow::ensure!(
        phase_s >= 2.0 * STATUS_WINDOW.as_secs_f64(),
        "--phase-s must be at least {} s (two of the planner's status windows)",
        2.0 * STATUS_WINDOW.as_secs_f64()
    );
    anyhow::ensure!(rounds >= 1, "--rounds must be at least 1");
    let root = std::env::current_dir()?;
    let template = std::fs::read_to_string(root.join("deploy/sim.toml"))
        .context("reading deploy/sim.toml (run from the repository's root)")?;
    let hub_port = free_loopback_port()?;
    let view_port = free_loopback_port()?;
    let dir = std::env::temp_dir().join(format!("skyhook-bench-view-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    let deployment = dir.join("deployment.toml");
    let text = bench_deployment(&template, &root, hub_port, view_port)?;
    std::fs::write(&deployment, text)?;
    let (mut launcher, mut lines) = start_deployment(&deployment)?;

    let mut statuses = Vec::new();
    let mut view_pid = None;
    eprintln!(
        "bench view: deployment starting, {} s warm-up, then {rounds} × (without, with) phases of {phase_s} s",
        WARM_UP.as_secs()
    );
    tokio::time::sleep(WARM_UP).await;
    take_lines(&mut lines, &mut statuses, &mut view_pid);
    let view_pid = view_pid.context("the view node did not start")?;

    let url = format!("ws://127.0.0.1:{view_port}");
    let phase = Duration::from_secs_f64(phase_s);
    let mut phases = Vec::new();
    for round in 0..rounds {
        // Alternating the order between rounds keeps a drift over the run out of the difference.
        let order = if round % 2 == 0 {
            [Condition::Without, Condition::With]
        } else {
            [Condition::With, Condition::Without]
        };
        for condition in order {
            phases.push(run_phase(round, condition, view_pid, &url, phase).await?);
        }
    }
    take_lines(&mut lines, &mut statuses, &mut None);
    let _ = launcher.start_kill();
    let _ = launcher.wait().await;
    let _ = std::fs::remove_dir_all(&dir);

    let per_condition = figures_per_condition(&phases, &statuses)?;
    report(&per_condition, &phases, phase_s, rounds);
    Ok(())
}

/// A TCP port on 127.0.0.1 that was free a moment ago (the system's pick).
fn free_loopback_port() -> anyhow::Result<u16> {
    Ok(std::net::TcpListener::bind("127.0.0.1:0")?
        .local_addr()?
        .port())
}

/// `template` (`deploy/sim.toml`'s text) moved onto the bench's own drone and hub, never the
/// default deployment's, its `deploy/` paths made absolute under `root`, and a view node on
/// `view_port` added.
fn bench_deployment(
    template: &str,
    root: &std::path::Path,
    hub_port: u16,
    view_port: u16,
) -> anyhow::Result<String> {
    for expected in ["drone = \"sim0\"", "hub = \"tcp/127.0.0.1:7447\""] {
        anyhow::ensure!(
            template.contains(expected),
            "deploy/sim.toml no longer says {expected}: the bench cannot move it off the default deployment"
        );
    }
    Ok(template
        .replace("drone = \"sim0\"", "drone = \"bench-view\"")
        .replace(
            "hub = \"tcp/127.0.0.1:7447\"",
            &format!("hub = \"tcp/127.0.0.1:{hub_port}\""),
        )
        .replace("deploy/", &format!("{}/deploy/", root.display()))
        + &format!(
            "\n[[nodes]]\nname = \"view\"\nprogram = \"skyhook\"\nargs = [\"view\", \"--port\", \"{view_port}\"]\n"
        ))
}

/// Starts `skyhook up deployment` and a task that sends each line of its output, with the
/// instant it arrived, to the receiver given back.
fn start_deployment(
    deployment: &std::path::Path,
) -> anyhow::Result<(
    tokio::process::Child,
    tokio::sync::mpsc::UnboundedReceiver<(Instant, String)>,
)> {
    let mut launcher = tokio::process::Command::new(std::env::current_exe()?)
        .arg("up")
        .arg(deployment)
        .env("RUST_LOG", "info,zenoh=warn")
        .stdout(std::process::Stdio::piped())
        .stdin(std::process::Stdio::null())
        .kill_on_drop(true)
        .spawn()
        .context("starting the deployment")?;
    let (tx, lines) = tokio::sync::mpsc::unbounded_channel();
    let mut reader = BufReader::new(launcher.stdout.take().expect("piped")).lines();
    tokio::spawn(async move {
        while let Ok(Some(line)) = reader.next_line().await {
            if tx.send((Instant::now(), line)).is_err() {
                break;
            }
        }
    });
    Ok((launcher, lines))
}

/// Runs the `round`'s phase of `condition` for `phase`, measuring the view process
/// (`view_pid`) and, with a viewer, the messages a client on `url` reads; prints the phase's
/// line.
async fn run_phase(
    round: usize,
    condition: Condition,
    view_pid: u32,
    url: &str,
    phase: Duration,
) -> anyhow::Result<Phase> {
    let cpu_before = cpu_seconds(view_pid).unwrap_or(f64::NAN);
    let from = Instant::now();
    let messages_to_client = match condition {
        Condition::Without => {
            tokio::time::sleep(phase).await;
            0
        }
        Condition::With => read_every_channel(url, from, phase).await?,
    };
    let to = Instant::now();
    let cpu = cpu_seconds(view_pid).unwrap_or(f64::NAN) - cpu_before;
    let view_cpu_cores = cpu / (to - from).as_secs_f64();
    eprintln!(
        "round {} {}: {:.0} s, view CPU {:.1} %, {messages_to_client} messages to the client",
        round + 1,
        condition.name(),
        (to - from).as_secs_f64(),
        view_cpu_cores * 100.0
    );
    Ok(Phase {
        condition,
        from,
        to,
        view_cpu_cores,
        messages_to_client,
    })
}

/// Connects a Foxglove client to the view at `url`, subscribes it to every channel once the
/// view announces them all, and counts the messages it reads until `phase` after `from`.
async fn read_every_channel(url: &str, from: Instant, phase: Duration) -> anyhow::Result<u64> {
    let mut client = skyhook_view::client::FoxgloveClient::connect(url).await?;
    client
        .wait_for_channels(&skyhook_view::topics::ALL, Duration::from_secs(10))
        .await?;
    client.subscribe_all().await?;
    let mut received = 0u64;
    while from.elapsed() < phase {
        if client
            .next_message(phase.saturating_sub(from.elapsed()))
            .await?
            .is_some()
        {
            received += 1;
        }
    }
    client.close().await;
    Ok(received)
}

/// Per condition, each phase's figures in the order run: the medians of the planner's status
/// lines whose window lies inside the phase. An error where a phase has none.
fn figures_per_condition(
    phases: &[Phase],
    statuses: &[Status],
) -> anyhow::Result<BTreeMap<Condition, Vec<PhaseFigures>>> {
    let mut per_condition: BTreeMap<Condition, Vec<PhaseFigures>> = BTreeMap::new();
    for phase in phases {
        let (mut plan, mut latency): (Vec<f64>, Vec<f64>) = statuses
            .iter()
            .filter(|s| s.at >= phase.from + STATUS_WINDOW && s.at <= phase.to)
            .map(|s| (s.plan_p50_ms, s.capture_to_command_p50_ms))
            .unzip();
        anyhow::ensure!(
            !plan.is_empty(),
            "no planner status line inside a {} phase (is the planner planning?)",
            phase.condition.name()
        );
        per_condition
            .entry(phase.condition)
            .or_default()
            .push(PhaseFigures {
                plan_p50_ms: median(&mut plan),
                capture_to_command_p50_ms: median(&mut latency),
                view_cpu_cores: phase.view_cpu_cores,
            });
    }
    Ok(per_condition)
}

/// The largest value less the smallest.
fn spread(values: &[f64]) -> f64 {
    values.iter().cloned().fold(f64::MIN, f64::max)
        - values.iter().cloned().fold(f64::MAX, f64::min)
}

/// Prints the bench's figures: per condition, the medians over its phases and their spread,
/// and the messages the client read per second of viewer phase.
fn report(
    per_condition: &BTreeMap<Condition, Vec<PhaseFigures>>,
    phases: &[Phase],
    phase_s: f64,
    rounds: usize,
) {
    figure("view.phase", phase_s, "s");
    figure("view.rounds", rounds as f64, "");
    for (condition, runs) in per_condition {
        let name = condition.name();
        let (plan, latency): (Vec<f64>, Vec<f64>) = runs
            .iter()
            .map(|r| (r.plan_p50_ms, r.capture_to_command_p50_ms))
            .unzip();
        figure(
            &format!("view.{name}.plan_p50"),
            median(&mut plan.clone()),
            "ms",
        );
        figure(&format!("view.{name}.plan_p50_spread"), spread(&plan), "ms");
        figure(
            &format!("view.{name}.capture_to_command_p50"),
            median(&mut latency.clone()),
            "ms",
        );
        figure(
            &format!("view.{name}.capture_to_command_p50_spread"),
            spread(&latency),
            "ms",
        );
        let mut cpu: Vec<f64> = runs.iter().map(|r| r.view_cpu_cores * 100.0).collect();
        figure(
            &format!("view.{name}.view_cpu"),
            median(&mut cpu),
            "% of a core",
        );
    }
    let received: u64 = phases.iter().map(|p| p.messages_to_client).sum();
    figure(
        "view.with_viewer.messages_to_client",
        received as f64 / (rounds as f64 * phase_s),
        "per s",
    );
}
