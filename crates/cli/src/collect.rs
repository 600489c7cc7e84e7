//! `skyhook collect`: a data-collection flight through the real processes. A hub, the `sim`
//! in simulation time (lockstep, `--ticks`), `vision` and the `planner` with the random pilot
//! run as in `just up sim-fast`; this process joins the bus and writes every transition the
//! planner publishes to a dataset recording, crash-safely (at most the last second lost).

use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::Context;
use skyhook_bus::{Bus, BusArgs, ClockMode, ClockRole, Delivery};
use skyhook_model::{Recording, RecordingWriter, TaskLabel};
use skyhook_msgs::keys::TRANSITION;
use skyhook_msgs::DroneId;

use crate::launcher::{self, Deployment, NodeSpec, Restart};

#[derive(clap::Args, Debug)]
pub struct CollectArgs {
    /// Cable length of the flight, metres: the task.
    #[arg(long)]
    pub cable: f64,
    /// Simulated flight time, minutes.
    #[arg(long, default_value_t = 5.0)]
    pub minutes: f64,
    /// Dataset directory; the recording goes in as cable-<L>m-seed<S>.npz.
    #[arg(long)]
    pub out: PathBuf,
    /// Seed of the episode and of the pilot's noise.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Sim scenario (default: the built-in one, deploy/scenarios/default.toml).
    #[arg(long)]
    pub scenario: Option<PathBuf>,
    /// Drone id on the bus.
    #[arg(long, default_value = "collect")]
    pub drone: String,
    /// Hub endpoint (default: a free port on loopback).
    #[arg(long)]
    pub hub: Option<String>,
}

/// Give up when no transition arrives for this long (wall clock).
const SILENCE_LIMIT: Duration = Duration::from_secs(60);

pub async fn run(args: CollectArgs) -> anyhow::Result<()> {
    anyhow::ensure!(
        args.cable.is_finite() && (0.02..=2.0).contains(&args.cable),
        "--cable must be within 0.02..=2 m"
    );
    anyhow::ensure!(
        args.minutes.is_finite() && args.minutes > 0.0,
        "--minutes must be positive"
    );
    let drone = DroneId::new(args.drone.clone()).context("--drone")?;
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let task = TaskLabel::for_cable(args.cable);
    let path = args
        .out
        .join(format!("{}-seed{}.npz", task.name, args.seed));
    anyhow::ensure!(
        !path.exists(),
        "{} exists; choose another --seed or remove it",
        path.display()
    );
    // The scenario sets the control rate; read it (and refuse a bad file) before any node starts.
    let scenario = match &args.scenario {
        Some(p) => skyhook_sim::scenario::Scenario::load(p)
            .with_context(|| format!("--scenario {}", p.display()))?,
        None => skyhook_sim::scenario::Scenario::default_scenario(),
    };
    let control_period_s = 1.0 / scenario.physics.control_rate_hz;
    let ticks = (args.minutes * 60.0 / control_period_s).round() as u64;
    let hub = match &args.hub {
        Some(h) => h.clone(),
        None => format!(
            "tcp/127.0.0.1:{}",
            std::net::TcpListener::bind("127.0.0.1:0")?
                .local_addr()?
                .port()
        ),
    };
    let mut sim_args = vec![
        "--ticks".to_string(),
        ticks.to_string(),
        "--cable-length-m".into(),
        args.cable.to_string(),
        "--seed".into(),
        args.seed.to_string(),
    ];
    if let Some(s) = &args.scenario {
        sim_args.extend(["--scenario".into(), s.display().to_string()]);
    }
    let node = |name: &str, program: &str, args: Vec<String>, restart| NodeSpec {
        name: name.into(),
        program: program.into(),
        args,
        env: Default::default(),
        restart,
    };
    let deployment = Deployment {
        drone: args.drone.clone(),
        clock: ClockMode::Sim,
        hub: hub.clone(),
        hub_config: None,
        nodes: vec![
            node("sim", "skyhook-sim", sim_args, Restart::Never),
            node("vision", "skyhook-vision", vec![], Restart::OnFailure),
            node(
                "planner",
                "skyhook-planner",
                vec![
                    "--controller".into(),
                    "random".into(),
                    "--seed".into(),
                    args.seed.to_string(),
                ],
                Restart::OnFailure,
            ),
        ],
    };

    // The hub first, then this process on it, then the nodes: no transition is missed.
    let hub_session = launcher::open_hub(&hub, std::path::Path::new("")).await?;
    let bus = Bus::open(
        &BusArgs::connecting_to(drone, &hub, ClockMode::Sim),
        "collector",
        ClockRole::Follower,
    )
    .await
    .context("joining the bus")?;
    let mut transitions = bus.subscriber(TRANSITION, Delivery::FIFO).await?;
    let mut writer = RecordingWriter::create(
        &path,
        Recording::new(
            task,
            control_period_s,
            format!("skyhook collect --seed {}", args.seed),
        ),
    )?;
    println!(
        "collecting {:.1} simulated minutes ({ticks} ticks) with a {} m cable into {}",
        args.minutes,
        args.cable,
        path.display()
    );

    let (done_tx, done_rx) = tokio::sync::oneshot::channel::<()>();
    let nodes = tokio::spawn(launcher::run_with_hub(
        deployment,
        hub_session,
        async move {
            let _ = done_rx.await;
        },
    ));
    let bar = indicatif::ProgressBar::new(ticks);
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "{elapsed_precise} [{bar:30}] tick {pos}/{len} {msg}",
        )
        .expect("valid template")
        .progress_chars("=> "),
    );
    let mut last = Instant::now();
    let mut last_tick = None;
    let outcome: anyhow::Result<()> = async {
        loop {
            tokio::select! {
                _ = skyhook_bus::shutdown_signal() => {
                    bar.println("interrupted: keeping what was recorded");
                    return Ok(());
                }
                received = transitions.recv_timeout(Duration::from_millis(500)) => match received {
                    // The same transition again is a planner asking its adapter to answer
                    // (simulation time, a message lost): the data already has it.
                    Some(r) if last_tick == Some(r.message.tick) => last = Instant::now(),
                    Some(r) => {
                        let t = r.message;
                        last_tick = Some(t.tick);
                        writer.push_transition(t.tick, t.state.to_array(), t.action.to_array(), t.next_state.to_array())?;
                        last = Instant::now();
                        bar.set_position(t.tick + 2);
                        bar.set_message(format!("{} transitions", writer.len()));
                        if t.tick + 2 >= ticks {
                            return Ok(());
                        }
                    }
                    None if last.elapsed() > SILENCE_LIMIT => anyhow::bail!(
                        "no transition for {SILENCE_LIMIT:?}; the nodes' logs above say why"
                    ),
                    None => {}
                },
            }
        }
    }
    .await;
    bar.finish_and_clear();
    let _ = done_tx.send(());
    let recorded = writer.finish()?;
    let _ = nodes.await;
    bus.close().await;
    outcome?;
    let segments = recorded.steps.last().map(|s| s.segment + 1).unwrap_or(0);
    println!(
        "wrote {} transitions in {segments} unbroken segments to {}",
        recorded.steps.len(),
        path.display()
    );
    Ok(())
}
