//! The planner's control loop.
//!
//! Every tick: take the freshest observation; if it is valid and younger than
//! `stale_after`, command toward the reference, otherwise hover (zero velocity). Commands are
//! clamped by the controller and carry a time-to-live. Once s_{t+1} is seen, the transition
//! (s_t, a_t, s_{t+1}) goes out for the adapter and for data collection.
//!
//! In simulation time a tick starts with the sim's clock message for tick k; the observation
//! of the frame taken at t_k is awaited (vision handles frames in order), and the command is
//! stamped with t_k and tick k so the sim can proceed.

use std::collections::VecDeque;
use std::time::Duration;

use anyhow::Context;
use skyhook_bus::{unix_time_ns, Bus, ClockMode, Delivery, Publisher, TypedSubscriber};
use skyhook_msgs::keys::{CLOCK, CMD_VEL, REFERENCE, STATE, TRANSITION};
use skyhook_msgs::*;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::pid::{PidConfig, PidController};
use crate::random_pilot::{PilotBounds, RandomPilot};
use crate::reference::{PathShape, ReferenceFollower};

/// What decides the velocity from the state.
#[derive(Debug, Clone, PartialEq)]
pub enum Controller {
    /// PID toward the reference path.
    Pid(PidConfig),
    /// The data-collection pilot: step noise kept in view (the reference is ignored). The
    /// seed and the node name seed its noise.
    Random { bounds: PilotBounds, seed: u64 },
}

#[derive(Debug, Clone)]
pub struct PlannerOptions {
    pub controller: Controller,
    pub path: PathShape,
    /// Fly the path lap after lap.
    pub repeat: bool,
    pub control_period: Duration,
    /// Time-to-live stamped on every command.
    pub command_ttl_ms: u32,
    /// An observation older than this is not acted on: hover instead.
    pub stale_after: Duration,
    /// Earlier steps carried in each transition.
    pub history_steps: usize,
}

impl Default for PlannerOptions {
    fn default() -> Self {
        Self {
            controller: Controller::Pid(PidConfig::default()),
            path: PathShape::Circle,
            repeat: true,
            control_period: Duration::from_millis(250),
            command_ttl_ms: 500,
            stale_after: Duration::from_millis(500),
            history_steps: 8,
        }
    }
}

/// Ticks between status lines in the log.
const STATUS_EVERY_TICKS: u64 = 16;

/// How long, in wall time, a simulation-time tick waits for its observation before hovering.
const OBSERVATION_WAIT: Duration = Duration::from_millis(1500);

struct Step {
    tick: u64,
    state: PayloadState,
    action: Velocity3,
}

enum Pilot {
    Pid(PidController),
    Random(Box<RandomPilot>, ChaCha8Rng),
}

pub struct Planner {
    options: PlannerOptions,
    pilot: Pilot,
    follower: ReferenceFollower,
    previous: Option<Step>,
    history: VecDeque<HistoryStep>,
    hovering: bool,
}

impl Planner {
    pub fn new(options: PlannerOptions) -> Self {
        let pilot = match &options.controller {
            Controller::Pid(gains) => Pilot::Pid(PidController::new(gains.clone())),
            Controller::Random { bounds, seed } => {
                // Seeded from the episode seed and the node's name, so the noise does not
                // depend on which process started first.
                let stream = seed ^ u64::from_le_bytes(*b"planner\0");
                Pilot::Random(
                    Box::new(RandomPilot::new(*bounds)),
                    ChaCha8Rng::seed_from_u64(stream),
                )
            }
        };
        Self {
            pilot,
            follower: ReferenceFollower::new(options.path.waypoints(), options.repeat),
            options,
            previous: None,
            history: VecDeque::new(),
            hovering: false,
        }
    }

    /// Decides tick `tick`'s velocity from a fresh valid state, or hovers on `None`.
    /// Returns the velocity and the transition that this observation completes.
    pub fn decide(
        &mut self,
        tick: u64,
        fresh_state: Option<PayloadState>,
    ) -> (Velocity3, Option<Transition>) {
        let dt = self.options.control_period.as_secs_f64();
        let Some(state) = fresh_state else {
            if !self.hovering {
                tracing::warn!(tick, "no fresh valid observation: hovering");
            }
            self.hovering = true;
            if let Pilot::Pid(pid) = &mut self.pilot {
                pid.reset();
            }
            self.previous = None;
            self.history.clear();
            return (Velocity3::ZERO, None);
        };
        if self.hovering {
            tracing::info!(tick, "observations are back: resuming");
            self.hovering = false;
        }
        let goal = self.follower.goal(0);
        let action = match &mut self.pilot {
            Pilot::Pid(pid) => pid.command(&state, &goal, dt),
            Pilot::Random(pilot, rng) => pilot.command(&state, rng),
        };
        if tick.is_multiple_of(STATUS_EVERY_TICKS) {
            tracing::info!(
                tick,
                "payload ({:.3}, {:.3}, {:.2e}), goal ({:.3}, {:.3}, {:.2e}), cost {:.2}, {}, command ({:+.2}, {:+.2}, {:+.2}) m/s",
                state.u_frac,
                state.v_frac,
                state.area_frac,
                goal.u_frac,
                goal.v_frac,
                goal.area_frac,
                crate::reference::weighted_l1(&state, &goal),
                if self.follower.started() { "on the path" } else { "going to the first waypoint" },
                action.x_mps,
                action.y_mps,
                action.z_mps
            );
        }
        self.follower.step(&state);

        let transition = match self.previous.take() {
            Some(prev) if prev.tick + 1 == tick => {
                let t = Transition {
                    header: Header::default(),
                    tick: prev.tick,
                    state: prev.state,
                    action: prev.action,
                    next_state: state,
                    history: self.history.iter().copied().collect(),
                };
                self.history.push_front(HistoryStep {
                    state: prev.state,
                    action: prev.action,
                });
                self.history.truncate(self.options.history_steps);
                Some(t)
            }
            _ => {
                self.history.clear();
                None
            }
        };
        self.previous = Some(Step {
            tick,
            state,
            action,
        });
        (action, transition)
    }

    pub fn reference_message(&self) -> Reference {
        Reference {
            header: Header::default(),
            path_name: self.options.path.name().to_owned(),
            start_tick: 0,
            waypoints: self.options.path.waypoints(),
        }
    }
}

struct Io {
    commands: Publisher<VelocityCommand>,
    transitions: Publisher<Transition>,
    reference: Publisher<Reference>,
}

impl Io {
    async fn send(
        &self,
        tick: u64,
        velocity: Velocity3,
        transition: Option<Transition>,
        stamp: Stamp,
        ttl_ms: u32,
    ) -> anyhow::Result<()> {
        let command = VelocityCommand {
            header: Header::default(),
            tick,
            velocity,
            yaw_rate_radps: 0.0,
            ttl_ms,
        };
        self.commands.publish_stamped(command, stamp).await?;
        if let Some(t) = transition {
            self.transitions.publish_stamped(t, stamp).await?;
        }
        Ok(())
    }
}

pub async fn run(
    bus: Bus,
    options: PlannerOptions,
    shutdown: impl std::future::Future<Output = ()>,
) -> anyhow::Result<()> {
    let io = Io {
        commands: bus.publisher(CMD_VEL).await?,
        transitions: bus.publisher(TRANSITION).await?,
        reference: bus.publisher(REFERENCE).await?,
    };
    let planner = Planner::new(options);
    let result = match bus.clock().mode() {
        ClockMode::Wall => {
            let states = bus
                .subscriber(STATE, Delivery::Latest)
                .await
                .context("subscribing to the state")?;
            tokio::select! {
                r = run_wall_clock(&bus, planner, states, &io) => r,
                _ = shutdown => Ok(()),
            }
        }
        ClockMode::Sim => {
            let states = bus
                .subscriber(STATE, Delivery::FIFO)
                .await
                .context("subscribing to the state")?;
            let clock = bus
                .subscriber(CLOCK, Delivery::FIFO)
                .await
                .context("subscribing to the clock")?;
            tokio::select! {
                r = run_lockstep(planner, states, clock, &io) => r,
                _ = shutdown => Ok(()),
            }
        }
    };
    bus.close().await;
    result
}

async fn run_wall_clock(
    bus: &Bus,
    mut planner: Planner,
    states: TypedSubscriber<PayloadObservation>,
    io: &Io,
) -> anyhow::Result<()> {
    let clock = bus.clock().clone();
    let period_ns = planner.options.control_period.as_nanos() as u64;
    let stale_ns = planner.options.stale_after.as_nanos() as i128;
    let reference_every = (5.0 / planner.options.control_period.as_secs_f64()).ceil() as u64;
    let mut tick = 0u64;
    loop {
        clock.sleep_until_ns(tick * period_ns).await;
        if tick.is_multiple_of(reference_every) {
            io.reference.publish(planner.reference_message()).await?;
        }
        let fresh = states.latest().map(|r| r.message).filter(|o| {
            let age_ns = i128::from(unix_time_ns()) - i128::from(o.frame_stamp.wall_time_ns);
            o.valid && age_ns <= stale_ns
        });
        let (velocity, transition) = planner.decide(tick, fresh.map(|o| o.state));
        io.send(
            tick,
            velocity,
            transition,
            clock.stamp(),
            planner.options.command_ttl_ms,
        )
        .await?;
        tick += 1;
        // After a stall (suspend, debugger), skip the missed ticks instead of bursting.
        let now_tick = clock.now_ns() / period_ns;
        if now_tick > tick {
            tick = now_tick;
        }
    }
}

async fn run_lockstep(
    mut planner: Planner,
    mut states: TypedSubscriber<PayloadObservation>,
    mut clock: TypedSubscriber<Clock>,
    io: &Io,
) -> anyhow::Result<()> {
    let mut answered: Option<(u64, Velocity3)> = None;
    let mut reference_sent = false;
    while let Some(r) = clock.recv().await {
        let tick = r.message.tick;
        let t_k = r.message.header.stamp.sim_time_ns;
        let stamp = Stamp {
            wall_time_ns: unix_time_ns(),
            sim_time_ns: t_k,
        };
        if !reference_sent {
            io.reference
                .publish_stamped(planner.reference_message(), stamp)
                .await?;
            reference_sent = true;
        }
        if let Some((done, velocity)) = answered {
            if done == tick {
                // The sim resent the tick: it did not get our command. Send it again.
                io.send(tick, velocity, None, stamp, planner.options.command_ttl_ms)
                    .await?;
                continue;
            }
        }
        let deadline = tokio::time::Instant::now() + OBSERVATION_WAIT;
        let mut observation = None;
        while let Ok(Some(o)) = tokio::time::timeout_at(deadline, states.recv()).await {
            let o = o.message;
            if o.frame_stamp.sim_time_ns == t_k {
                observation = Some(o);
                break;
            }
        }
        let fresh = observation.filter(|o| o.valid).map(|o| o.state);
        let (velocity, transition) = planner.decide(tick, fresh);
        io.send(
            tick,
            velocity,
            transition,
            stamp,
            planner.options.command_ttl_ms,
        )
        .await?;
        answered = Some((tick, velocity));
    }
    Ok(())
}
