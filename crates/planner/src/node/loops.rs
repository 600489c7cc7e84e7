//! The planner node's loops: on the wall clock, a tick every control period with the newest
//! observation and a hover at once when vision goes silent; in simulation time, a tick per
//! clock message, waiting for its observation (through the sim's resends).

use std::time::Duration;

use anyhow::Context;
use skyhook_bus::{unix_time_ns, Bus, ClockMode, Delivery, TypedSubscriber};
use skyhook_msgs::keys::{CLOCK, STATE};
use skyhook_msgs::*;

use super::io::{Inputs, Io, PendingTransition};
use super::options::PlannerOptions;
use super::tick::{Planner, STATUS_EVERY_TICKS};
use crate::tick_timing::{TickTiming, TickTimings};

/// In simulation time an observation lost on its way (the frame to vision, or the state from
/// it) comes again when the sim, its command late, resends the tick's frame and clock. A tick
/// waits for its observation through this many of those resends before it hovers: with 30% of
/// every node's input lost an ask brings the observation with probability 0.7² = 0.49 (the
/// frame to vision, the state from it), and nine asks all fail with probability 0.51⁹ ≈ 0.2%
/// (the `in_simulation_time_…_30_percent_is_lost` test in `tests/adaptation.rs`; a wait of
/// 1.5 s, one or two asks on a loaded machine, hovered on a quarter of its ticks). Waiting
/// costs wall time only: simulation time stands still.
const OBSERVATION_RESENDS: u32 = 8;
/// ... or this long in wall time, if the resends stop coming (the sim gone).
const OBSERVATION_WAIT: Duration = Duration::from_secs(10);

pub async fn run(
    bus: Bus,
    options: PlannerOptions,
    shutdown: impl std::future::Future<Output = ()>,
) -> anyhow::Result<()> {
    let io = Io::declare(&bus).await?;
    let planner = Planner::new(options)?;
    let mode = bus.clock().mode();
    let inputs = Inputs::subscribe(&bus, &planner).await?;
    let result = match mode {
        ClockMode::Wall => {
            let states = bus
                .subscriber(STATE, Delivery::Latest)
                .await
                .context("subscribing to the state")?;
            tokio::select! {
                r = run_wall_clock(&bus, planner, states, inputs, &io) => r,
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
                r = run_lockstep(planner, states, clock, inputs, &io) => r,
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
    mut inputs: Inputs,
    io: &Io,
) -> anyhow::Result<()> {
    let clock = bus.clock().clone();
    let period_ns = planner.options().control_period.as_nanos() as u64;
    let stale_ns = planner.options().stale_after.as_nanos() as i128;
    let reference_every = (5.0 / planner.options().control_period.as_secs_f64()).ceil() as u64;
    let silence_after = planner.options().silence_after;
    let ttl_ms = planner.options().command_ttl_ms;
    // The arrival of the observation last declared silent (hover sent between ticks).
    let mut silent_since: Option<std::time::Instant> = None;
    let mut timings = TickTimings::default();
    let mut tick = 0u64;
    loop {
        let hover = || io.send(tick, Velocity3::ZERO, None, clock.stamp(), ttl_ms);
        await_tick(
            tick,
            &clock,
            period_ns,
            &states,
            &mut silent_since,
            silence_after,
            hover,
        )
        .await?;
        let changed = inputs.drain(&mut planner, tick);
        if changed || tick.is_multiple_of(reference_every) {
            io.reference.publish(planner.reference_message()).await?;
        }
        let fresh = fresh_observation(&states, silence_after, stale_ns);
        if let Some(truths) = &inputs.truths {
            planner.set_truth(truths.latest().map(|r| r.message));
        }
        planner.set_telemetry_velocity(inputs.telemetry_velocity());
        let decide_started = std::time::Instant::now();
        let decision = planner.decide(tick, fresh.as_ref().map(|o| o.state));
        let decide_ms = decide_started.elapsed().as_secs_f64() * 1e3;
        let frame_stamp = fresh.as_ref().map(|o| o.frame_stamp);
        io.send_decision(&planner, tick, decision, clock.stamp(), frame_stamp)
            .await?;
        if let Some(o) = fresh {
            let age_ns = i128::from(unix_time_ns()) - i128::from(o.frame_stamp.wall_time_ns);
            timings.record(TickTiming {
                decide_ms,
                frame_to_command_ms: age_ns as f64 / 1e6,
            });
        }
        if tick.is_multiple_of(STATUS_EVERY_TICKS) {
            timings.log(tick);
        }
        tick += 1;
        // After a stall (suspend, debugger), skip the missed ticks instead of bursting.
        let now_tick = clock.now_ns() / period_ns;
        if now_tick > tick {
            tick = now_tick;
        }
    }
}

/// Sleeps until tick `tick` on `clock`, watching for vision to go silent meanwhile: once no
/// observation has arrived for `silence_after`, `hover` is sent at once rather than at the
/// next tick (up to a period later), once per silence (`silent_since` holds the arrival it was
/// declared for).
async fn await_tick<F>(
    tick: u64,
    clock: &skyhook_bus::Clock,
    period_ns: u64,
    states: &TypedSubscriber<PayloadObservation>,
    silent_since: &mut Option<std::time::Instant>,
    silence_after: Duration,
    hover: impl Fn() -> F,
) -> anyhow::Result<()>
where
    F: std::future::Future<Output = anyhow::Result<()>>,
{
    let tick_due = clock.sleep_until_ns(tick * period_ns);
    tokio::pin!(tick_due);
    loop {
        let last_arrival = states.latest().map(|r| r.received_at);
        let silence = last_arrival
            .filter(|at| *silent_since != Some(*at))
            .map(|at| at + silence_after);
        tokio::select! {
            _ = &mut tick_due => return Ok(()),
            _ = tokio::time::sleep_until(silence.unwrap_or_else(std::time::Instant::now).into()), if silence.is_some() => {
                if states.latest().map(|r| r.received_at) == last_arrival {
                    tracing::warn!(tick, "no fresh valid observation: hovering (none arrived for {silence_after:?})");
                    hover().await?;
                    *silent_since = last_arrival;
                }
            }
        }
    }
}

/// The newest observation, if it arrived within `silence_after`, is valid and its frame is no
/// older than `stale_ns`.
fn fresh_observation(
    states: &TypedSubscriber<PayloadObservation>,
    silence_after: Duration,
    stale_ns: i128,
) -> Option<PayloadObservation> {
    states
        .latest()
        .filter(|r| r.received_at.elapsed() < silence_after)
        .map(|r| r.message)
        .filter(|o| {
            let age_ns = i128::from(unix_time_ns()) - i128::from(o.frame_stamp.wall_time_ns);
            o.valid && age_ns <= stale_ns
        })
}

async fn run_lockstep(
    mut planner: Planner,
    mut states: TypedSubscriber<PayloadObservation>,
    mut clock: TypedSubscriber<Clock>,
    mut inputs: Inputs,
    io: &Io,
) -> anyhow::Result<()> {
    let mut answered: Option<(u64, Velocity3)> = None;
    let mut reference_sent = false;
    // A clock of another tick that arrived while a tick waited for its observation.
    let mut next_clock = None;
    loop {
        let r = match next_clock.take() {
            Some(r) => r,
            None => match clock.recv().await {
                Some(r) => r,
                None => break,
            },
        };
        let tick = r.message.tick;
        let t_k = r.message.header.stamp.sim_time_ns;
        let stamp = Stamp {
            wall_time_ns: unix_time_ns(),
            sim_time_ns: t_k,
        };
        let changed = inputs.drain(&mut planner, tick);
        let changed = inputs.await_live_reference(&mut planner, tick).await || changed;
        if !reference_sent || changed {
            io.reference
                .publish_stamped(planner.reference_message(), stamp)
                .await?;
            reference_sent = true;
        }
        if let Some((done, velocity)) = answered {
            if done == tick {
                // The sim resent the tick: it did not get our command. Send it again.
                io.send(
                    tick,
                    velocity,
                    None,
                    stamp,
                    planner.options().command_ttl_ms,
                )
                .await?;
                continue;
            }
        }
        let deadline = tokio::time::Instant::now() + OBSERVATION_WAIT;
        let (observation, other_clock) =
            await_observation(&mut states, &mut clock, tick, t_k, deadline).await;
        next_clock = other_clock;
        // A phase change seen in this tick's frame came before its observation.
        inputs.drain_phases(&mut planner);
        inputs.await_posterior(&mut planner, io).await?;
        if planner.needs_truth() {
            let truth = inputs.truth_at(t_k, deadline).await;
            planner.set_truth(truth);
        }
        let fresh = observation.filter(|o| o.valid);
        planner.set_telemetry_velocity(inputs.telemetry_velocity());
        let decision = planner.decide(tick, fresh.as_ref().map(|o| o.state));
        let transition = decision.transition.clone();
        let velocity = decision.velocity;
        let frame_stamp = fresh.map(|o| o.frame_stamp);
        io.send_decision(&planner, tick, decision, stamp, frame_stamp)
            .await?;
        if let Some(message) = transition {
            inputs.pending = Some(PendingTransition {
                message,
                stamp,
                sent_wall_ns: unix_time_ns(),
                answered: false,
            });
        }
        answered = Some((tick, velocity));
    }
    Ok(())
}

/// Waits for the observation of the frame at `t_k` (tick `tick`) through
/// [`OBSERVATION_RESENDS`] resends of the tick's clock, until `deadline` at the latest. Also
/// returns a clock of another tick if one came meanwhile (a new episode), for the caller to
/// handle next.
async fn await_observation(
    states: &mut TypedSubscriber<PayloadObservation>,
    clock: &mut TypedSubscriber<Clock>,
    tick: u64,
    t_k: u64,
    deadline: tokio::time::Instant,
) -> (
    Option<PayloadObservation>,
    Option<skyhook_bus::Received<Clock>>,
) {
    let mut resends = 0;
    loop {
        tokio::select! {
            o = states.recv() => match o {
                Some(o) if o.message.frame_stamp.sim_time_ns == t_k => return (Some(o.message), None),
                Some(_) => {}
                None => return (None, None),
            },
            c = clock.recv() => match c {
                Some(c) if c.message.tick == tick => {
                    resends += 1;
                    if resends > OBSERVATION_RESENDS {
                        tracing::warn!(tick, "no observation through {OBSERVATION_RESENDS} resends of the frame: hovering");
                        return (None, None);
                    }
                }
                other => return (None, other),
            },
            _ = tokio::time::sleep_until(deadline) => {
                tracing::warn!(tick, "no observation within {OBSERVATION_WAIT:?}: hovering");
                return (None, None);
            }
        }
    }
}
