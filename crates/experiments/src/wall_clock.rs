//! `skyhook experiment wall-clock`: the default deployment (`deploy/sim.toml`: the latent
//! controller and its adapter on the realistic lab's simulated drone, lap after lap of the
//! circle) on the wall clock, as `just up` runs it, against the same seed in simulation time: tracking error, how
//! soon the posterior leaves the prior, the adapter's gradient steps per round and, on the wall
//! clock, how late after its tick each command went out. On the wall clock the renderer,
//! vision, the adapter and the planner share the machine's cores in real time; in simulation
//! time every turn waits for the others.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::Context;
use serde::Serialize;
use skyhook_bus::{Bus, BusArgs, ClockMode, ClockRole, Delivery, TypedSubscriber};
use skyhook_msgs::keys::{CMD_VEL, POSTERIOR, SIM_TRUTH, TRANSITION};
use skyhook_msgs::{
    DroneId, LatentPosterior, PayloadState, SimGroundTruth, Transition, VelocityCommand,
};
use skyhook_planner::reference::{tracking_errors, PathShape};

use crate::report::nearest_rank_percentile as percentile;
use skyhook_adapter::command_line::AdapterArgs;
use skyhook_bus::command_line::NodeArgs;
use skyhook_launch::{self as launcher, Deployment, LogSink, NodeSpec, Restart};
use skyhook_planner::command_line::PlannerArgs;
use skyhook_sim::command_line::SimArgs;

#[derive(clap::Args, Debug, Clone)]
pub struct WallClockArgs {
    /// The deployment to fly (its nodes, their arguments; the clock, hub and drone id are set
    /// here).
    #[arg(long, default_value = "deploy/sim.toml")]
    pub deployment: PathBuf,
    /// Minutes of flight in each clock mode.
    #[arg(long, default_value_t = 5.0)]
    pub minutes: f64,
    /// Seed of the episode and of the nodes' sampling (given to the sim, the adapter and the
    /// planner).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Output directory (the report, the node logs).
    #[arg(long, default_value = "results/wall-clock")]
    pub out: PathBuf,
}

/// Percentiles of a delay, ms.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct DelayPercentiles {
    pub p5: f64,
    pub p50: f64,
    pub p95: f64,
    pub p99: f64,
}

/// What one flight showed.
#[derive(Debug, Clone, Serialize)]
pub struct ClockRun {
    pub clock: String,
    pub ticks_planned: u64,
    /// Ticks with an observed state (from the planner's transitions).
    pub ticks_observed: usize,
    pub frames: usize,
    pub frames_out_of_view: usize,
    /// Mean pixel error against the circle, lap after lap, as the planner saw it.
    pub tracking_error_px: Option<f64>,
    /// Seconds of flight until the posterior first had σ below 0.5 and |μ| above 2σ.
    pub left_prior_after_s: Option<f64>,
    /// (seconds, μ, σ) of the posterior every 30 s of flight.
    pub posterior_every_30_s: Vec<(f64, f64, f64)>,
    /// Gradient steps between consecutive posteriors: median, p10, p90.
    pub adapter_steps_per_round: Option<(u64, u64, u64)>,
    /// How long after its tick each command was sent (wall clock only), ms: what the
    /// realistic lab's `command_latency_s` and `command_latency_tick_log_std` stand on.
    pub command_delay_ms: Option<DelayPercentiles>,
    pub wall_s: f64,
}

/// The deployment as `just up` runs it, in `clock` mode on `hub`, with the seed given to the
/// nodes that take one and, in simulation time, the sim's tick budget.
fn deployment(
    args: &WallClockArgs,
    clock: ClockMode,
    hub: &str,
    ticks: u64,
) -> anyhow::Result<Deployment> {
    let mut deployment = Deployment::load(&args.deployment)?;
    deployment.clock = clock;
    deployment.hub = hub.to_owned();
    deployment.drone = format!("wall-clock-{}", std::process::id());
    for node in &mut deployment.nodes {
        node.restart = Restart::Never;
        let sim_ticks = (clock == ClockMode::Sim).then_some(ticks);
        node.args = seeded(node, args.seed, sim_ticks)
            .with_context(|| format!("{}'s node {}", args.deployment.display(), node.name))?;
    }
    Ok(deployment)
}

/// `node`'s arguments, read by its program's own options, with `seed` given to the sim, the
/// adapter and the planner, and the sim's tick budget `ticks` (simulation time). Another
/// program's arguments are kept as they are.
fn seeded(node: &NodeSpec, seed: u64, ticks: Option<u64>) -> anyhow::Result<Vec<String>> {
    Ok(match node.program_name() {
        SimArgs::PROGRAM => {
            let mut sim = SimArgs::from_args(&node.args)?;
            sim.seed = Some(seed);
            sim.ticks = ticks.or(sim.ticks);
            sim.to_args()
        }
        AdapterArgs::PROGRAM => {
            let mut adapter = AdapterArgs::from_args(&node.args)?;
            adapter.seed = seed;
            adapter.to_args()
        }
        PlannerArgs::PROGRAM => {
            let mut planner = PlannerArgs::from_args(&node.args)?;
            planner.seed = seed;
            planner.to_args()
        }
        _ => node.args.clone(),
    })
}

/// The control period of the deployment's planner, seconds: the realistic lab's 4 Hz.
const CONTROL_PERIOD_S: f64 = 0.25;

/// Flies the deployment for `args.minutes` in `clock` mode, its nodes' logs to `log`, and
/// says what the flight showed.
async fn fly(args: &WallClockArgs, clock: ClockMode, log: &Path) -> anyhow::Result<ClockRun> {
    let ticks = (args.minutes * 60.0 / CONTROL_PERIOD_S).round() as u64;
    let hub = format!(
        "tcp/127.0.0.1:{}",
        std::net::TcpListener::bind("127.0.0.1:0")?
            .local_addr()?
            .port()
    );
    let deployment = deployment(args, clock, &hub, ticks)?;
    let drone = DroneId::new(deployment.drone.clone()).context("drone id")?;
    let hub_session = launcher::open_hub(&hub, Path::new("")).await?;
    let bus = Bus::open(
        &BusArgs::connecting_to(drone, &hub, clock),
        "wall-clock",
        ClockRole::Follower,
    )
    .await?;
    let mut feeds = Feeds::subscribe(&bus).await?;
    let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
    let nodes = tokio::spawn(launcher::run_logged(
        deployment,
        hub_session,
        async move {
            let _ = stop_rx.await;
        },
        LogSink::file(log)?,
    ));
    let started = Instant::now();
    let wall_limit = Duration::from_secs_f64(args.minutes * 60.0);
    let mut observed = Observed::new(clock);
    loop {
        if clock == ClockMode::Wall && started.elapsed() >= wall_limit {
            break;
        }
        if clock == ClockMode::Sim && observed.last_tick + 1 >= ticks {
            break;
        }
        anyhow::ensure!(
            observed.last_activity.elapsed() < Duration::from_secs(60),
            "nothing on the bus for 60 s; see {}",
            log.display()
        );
        observed.take_next(&mut feeds).await;
    }
    let wall_s = started.elapsed().as_secs_f64();
    let _ = stop_tx.send(());
    let _ = nodes.await;
    bus.close().await;
    Ok(observed.into_clock_run(wall_s))
}

/// What the flight is watched by, subscribed before its nodes start: the planner's
/// transitions and commands, the adapter's posteriors and the simulator's truth.
struct Feeds {
    transitions: TypedSubscriber<Transition>,
    posteriors: TypedSubscriber<LatentPosterior>,
    commands: TypedSubscriber<VelocityCommand>,
    truths: TypedSubscriber<SimGroundTruth>,
}

impl Feeds {
    async fn subscribe(bus: &Bus) -> anyhow::Result<Self> {
        Ok(Self {
            transitions: bus
                .subscriber(TRANSITION, Delivery::Fifo { capacity: 4096 })
                .await?,
            posteriors: bus
                .subscriber(POSTERIOR, Delivery::Fifo { capacity: 8192 })
                .await?,
            commands: bus
                .subscriber(CMD_VEL, Delivery::Fifo { capacity: 4096 })
                .await?,
            truths: bus
                .subscriber(SIM_TRUTH, Delivery::Fifo { capacity: 16384 })
                .await?,
        })
    }
}

/// What one flight's feeds brought, as they bring it.
struct Observed {
    clock: ClockMode,
    /// The observed state at each tick, from the planner's transitions.
    states: BTreeMap<u64, PayloadState>,
    /// (tick, μ, σ, gradient steps) of each posterior.
    posterior: Vec<(u64, f64, f64, u64)>,
    /// How long after its tick each command went out, ms (wall clock only).
    delays_ms: Vec<f64>,
    frames: usize,
    frames_out_of_view: usize,
    /// The latest tick a command or a frame was for.
    last_tick: u64,
    /// When a transition or a frame last arrived (wall clock).
    last_activity: Instant,
}

impl Observed {
    fn new(clock: ClockMode) -> Self {
        Self {
            clock,
            states: BTreeMap::new(),
            posterior: Vec::new(),
            delays_ms: Vec::new(),
            frames: 0,
            frames_out_of_view: 0,
            last_tick: 0,
            last_activity: Instant::now(),
        }
    }

    /// Takes the next message of any feed, or returns after 200 ms without one.
    async fn take_next(&mut self, feeds: &mut Feeds) {
        tokio::select! {
            Some(t) = feeds.transitions.recv() => {
                let t = t.message;
                self.states.insert(t.tick, t.state);
                self.states.insert(t.tick + 1, t.next_state);
                self.last_activity = Instant::now();
            }
            Some(p) = feeds.posteriors.recv() => {
                let p = p.message;
                if let (Some(&m), Some(&v)) = (p.mean.first(), p.variance.first()) {
                    self.posterior.push((p.tick, m, v.sqrt(), p.steps));
                }
            }
            Some(c) = feeds.commands.recv() => {
                let c = c.message;
                self.last_tick = self.last_tick.max(c.tick);
                if self.clock == ClockMode::Wall {
                    // The planner's tick k is due at k periods of its own clock; the command's
                    // stamp is that clock when it went out.
                    let due_ns = c.tick as f64 * CONTROL_PERIOD_S * 1e9;
                    self.delays_ms
                        .push((c.header.stamp.sim_time_ns as f64 - due_ns) / 1e6);
                }
            }
            Some(g) = feeds.truths.recv() => {
                self.frames += 1;
                self.frames_out_of_view += usize::from(!g.message.projection.in_view);
                self.last_tick = self.last_tick.max(g.message.tick);
                self.last_activity = Instant::now();
            }
            _ = tokio::time::sleep(Duration::from_millis(200)) => {}
        }
    }

    /// What the flight showed, flown in `wall_s` seconds.
    fn into_clock_run(mut self, wall_s: f64) -> ClockRun {
        let errors = tracking_errors(PathShape::Circle.waypoints(), true, &self.states, |a, b| {
            crate::report::pixel_distance(a, b)
        });
        let left_prior_after_s = self
            .posterior
            .iter()
            .find(|(_, m, s, _)| *s < crate::report::MAX_ADAPTED_POSTERIOR_STD && m.abs() > 2.0 * s)
            .map(|(tick, ..)| *tick as f64 * CONTROL_PERIOD_S);
        let mut rounds: Vec<u64> = self
            .posterior
            .windows(2)
            .filter(|w| w[1].3 >= w[0].3 && w[1].0 > w[0].0)
            .map(|w| w[1].3 - w[0].3)
            .collect();
        rounds.sort_unstable();
        self.delays_ms.sort_by(f64::total_cmp);
        let delays_ms = &self.delays_ms;
        ClockRun {
            clock: format!("{:?}", self.clock).to_lowercase(),
            ticks_planned: self.last_tick + 1,
            ticks_observed: self.states.len(),
            frames: self.frames,
            frames_out_of_view: self.frames_out_of_view,
            tracking_error_px: (!errors.is_empty())
                .then(|| errors.iter().map(|e| e.1).sum::<f64>() / errors.len() as f64),
            left_prior_after_s,
            posterior_every_30_s: self.posterior_every_30_s(),
            adapter_steps_per_round: percentile(&rounds, 50.0)
                .zip(percentile(&rounds, 10.0))
                .zip(percentile(&rounds, 90.0))
                .map(|((a, b), c)| (a, b, c)),
            command_delay_ms: (!delays_ms.is_empty()).then(|| {
                let at = |p| percentile(delays_ms, p).expect("not empty");
                DelayPercentiles {
                    p5: at(5.0),
                    p50: at(50.0),
                    p95: at(95.0),
                    p99: at(99.0),
                }
            }),
            wall_s,
        }
    }

    /// (seconds, μ, σ) of the first posterior at or after each 30 s of flight.
    fn posterior_every_30_s(&self) -> Vec<(f64, f64, f64)> {
        let mut every_30_s = Vec::new();
        let mut next_s = 30.0;
        for &(tick, m, s, _) in &self.posterior {
            let t = tick as f64 * CONTROL_PERIOD_S;
            if t >= next_s {
                every_30_s.push((t, m, s));
                next_s += 30.0;
            }
        }
        every_30_s
    }
}

fn markdown(args: &WallClockArgs, runs: &[ClockRun]) -> String {
    let mut out = format!(
        "## The default deployment on the wall clock and in simulation time\n\n\
         `{}`, seed {}, {:.1} minutes of flight each.\n\n\
         | clock | ticks (observed) | frames out of view | tracking error | posterior left the prior after | posterior every 30 s (μ, σ) | adapter steps per round (p10, p50, p90) | command after its tick (p5, p50, p95, p99) | wall time |\n\
         |---|---|---|---|---|---|---|---|---|\n",
        args.deployment.display(),
        args.seed,
        args.minutes
    );
    for r in runs {
        let posterior = r
            .posterior_every_30_s
            .iter()
            .map(|(t, m, s)| format!("{t:.0} s: {m:+.2}, {s:.2}"))
            .collect::<Vec<_>>()
            .join("; ");
        out += &format!(
            "| {} | {} ({}) | {} of {} | {} | {} | {} | {} | {} | {:.0} s |\n",
            r.clock,
            r.ticks_planned,
            r.ticks_observed,
            r.frames_out_of_view,
            r.frames,
            r.tracking_error_px
                .map_or("—".into(), |e| format!("{e:.1} px")),
            r.left_prior_after_s
                .map_or("never".into(), |s| format!("{s:.1} s")),
            posterior,
            r.adapter_steps_per_round
                .map_or("—".into(), |(p50, p10, p90)| format!(
                    "{p10}, {p50}, {p90}"
                )),
            r.command_delay_ms
                .map_or("— (lockstep: the lab's latency)".into(), |d| format!(
                    "{:.0}, {:.0}, {:.0}, {:.0} ms",
                    d.p5, d.p50, d.p95, d.p99
                )),
            r.wall_s
        );
    }
    out
}

pub async fn run(args: WallClockArgs) -> anyhow::Result<()> {
    anyhow::ensure!(
        args.minutes.is_finite() && args.minutes > 0.0,
        "--minutes must be positive"
    );
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let mut runs = Vec::new();
    for clock in [ClockMode::Wall, ClockMode::Sim] {
        let name = format!("{clock:?}").to_lowercase();
        println!(
            "flying {:.1} minutes on the {name} clock (logs: {})",
            args.minutes,
            args.out.join(format!("{name}.log")).display()
        );
        let run = fly(&args, clock, &args.out.join(format!("{name}.log"))).await?;
        println!("{run:?}");
        runs.push(run);
    }
    let md = markdown(&args, &runs);
    println!("\n{md}");
    std::fs::write(args.out.join("report.md"), &md)?;
    std::fs::write(
        args.out.join("report.json"),
        serde_json::to_string_pretty(&runs)?,
    )?;
    println!("everything is in {}", args.out.display());
    Ok(())
}
