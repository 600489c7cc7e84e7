//! What the planner node says and hears on the bus besides the state and the clock: its
//! publishers ([`Io`]: commands, transitions, references, flight actions, plans) and its other
//! inputs ([`Inputs`]: the posterior, the simulator's truth, references, phase events,
//! telemetry), with the waits and resends of simulation time.

use std::time::Duration;

use anyhow::Context;
use skyhook_bus::{
    unix_time_ns, Bus, ClockMode, Delivery, Publisher, ResendTimer, TypedSubscriber,
};
use skyhook_msgs::keys::{
    CMD_FLIGHT, CMD_VEL, PHASE, PLAN, POSTERIOR, REFERENCE, REFERENCE_SET, SIM_TRUTH, TELEMETRY,
    TRANSITION,
};
use skyhook_msgs::*;

use super::tick::{Decision, Planner};

/// How long, in wall time, a simulation-time tick waits for the adapter's posterior.
const POSTERIOR_WAIT: Duration = Duration::from_millis(1000);
/// How long, in wall time, a simulation-time tick waits for a live target's position.
const REFERENCE_WAIT: Duration = Duration::from_millis(1000);
/// The pending transition is sent again after a few typical answer times, between these.
const POSTERIOR_RESEND_FLOOR: Duration = Duration::from_millis(100);
const POSTERIOR_RESEND_CEILING: Duration = Duration::from_millis(500);

pub(super) struct Io {
    pub(super) commands: Publisher<VelocityCommand>,
    pub(super) transitions: Publisher<Transition>,
    pub(super) reference: Publisher<Reference>,
    pub(super) flight: Publisher<FlightCommand>,
    pub(super) plan: Publisher<PlanPreview>,
    /// Who the commands say sent them (`Bus::sender`).
    pub(super) sender: String,
}

impl Io {
    /// A tick's outputs: a mission's actions and new reference first, then the velocity, then
    /// the transition, then (for viewers) the plan made from the observation of the frame
    /// stamped `frame_stamp`; the drone thus acts on a release in the tick that asked for it.
    pub(super) async fn send_decision(
        &self,
        planner: &Planner,
        tick: u64,
        decision: Decision,
        stamp: Stamp,
        frame_stamp: Option<Stamp>,
    ) -> anyhow::Result<()> {
        for action in &decision.actions {
            tracing::info!(
                tick,
                ?action,
                "flight action (a mission leg's or the failsafe's)"
            );
            self.flight
                .publish_stamped(
                    FlightCommand {
                        header: Header::default(),
                        action: *action,
                        sender: self.sender.clone(),
                    },
                    stamp,
                )
                .await?;
        }
        if decision.reference_changed {
            self.reference
                .publish_stamped(planner.reference_message(), stamp)
                .await?;
        }
        self.send(
            tick,
            decision.velocity,
            decision.transition,
            stamp,
            planner.options().command_ttl_ms,
        )
        .await?;
        if let (Some(h), Some(frame_stamp)) = (decision.horizon, frame_stamp) {
            let preview = PlanPreview {
                header: Header::default(),
                tick,
                frame_stamp,
                state: h.state,
                goals: h.goals,
                predicted: h.predicted,
            };
            self.plan.publish_stamped(preview, stamp).await?;
        }
        Ok(())
    }

    pub(super) async fn send(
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
            sender: self.sender.clone(),
        };
        self.commands.publish_stamped(command, stamp).await?;
        if let Some(t) = transition {
            self.transitions.publish_stamped(t, stamp).await?;
        }
        Ok(())
    }
}

/// What a tick reads besides the state: the adapter's posterior and new references.
pub(super) struct Inputs {
    pub(super) posteriors: Option<TypedSubscriber<LatentPosterior>>,
    /// The simulator's exact state, for the oracle.
    pub(super) truths: Option<TypedSubscriber<SimGroundTruth>>,
    pub(super) references: TypedSubscriber<Reference>,
    /// Payload attached / detached, for a mission.
    pub(super) phases: Option<TypedSubscriber<PhaseEvent>>,
    /// The drone's telemetry, for the return failsafe's odometry.
    pub(super) telemetry: TypedSubscriber<Telemetry>,
    /// False once a simulation-time tick waited for the adapter in vain; true again when it
    /// publishes. While false, ticks fly on the last posterior without waiting.
    pub(super) adapter_answering: bool,
    /// False once a simulation-time tick waited for a live target's position in vain; true
    /// again when a reference comes.
    pub(super) live_reference_answering: bool,
    /// Simulation time: the newest transition sent, whose posterior the next plan waits for.
    pub(super) pending: Option<PendingTransition>,
    /// Simulation time: when to send the pending transition again (a message may be lost).
    pub(super) posterior_resend: ResendTimer,
}

/// A transition sent for the adapter, not yet answered by a posterior that includes it.
pub(super) struct PendingTransition {
    pub(super) message: Transition,
    pub(super) stamp: Stamp,
    pub(super) sent_wall_ns: u64,
    pub(super) answered: bool,
}

impl Inputs {
    /// The drone's velocity from its newest telemetry, if it is at most a second old.
    pub(super) fn telemetry_velocity(&self) -> Option<Velocity3> {
        self.telemetry
            .latest()
            .filter(|t| t.received_at.elapsed() < Duration::from_secs(1))
            .map(|t| t.message.velocity)
    }

    /// Takes in whatever arrived since the last tick. Returns true when the reference changed.
    pub(super) fn drain(&mut self, planner: &mut Planner, tick: u64) -> bool {
        if let Some(posteriors) = &mut self.posteriors {
            while let Some(p) = posteriors.try_recv() {
                take_posterior(
                    planner,
                    &mut self.pending,
                    &mut self.posterior_resend,
                    &p.message,
                );
                self.adapter_answering = true;
            }
        }
        self.drain_phases(planner);
        let mut changed = false;
        while let Some(r) = self.references.try_recv() {
            planner.set_reference(&r.message, tick);
            self.live_reference_answering = true;
            changed = true;
        }
        changed
    }

    /// The phase events that have come (vision publishes a frame's before its observation).
    pub(super) fn drain_phases(&mut self, planner: &mut Planner) {
        if let Some(phases) = &mut self.phases {
            while let Some(p) = phases.try_recv() {
                let p = p.message;
                tracing::info!(
                    tick = p.tick,
                    phase = ?p.phase,
                    confidence = p.confidence,
                    evidence = %p.evidence,
                    "phase event"
                );
                planner.on_phase(p.phase);
            }
        }
    }

    /// Simulation time: a live target's position for this tick is waited for (at most
    /// `REFERENCE_WAIT` of wall time), so which position a tick aims at does not depend on
    /// whether its publisher or the planner ran first. A target gone silent is waited for
    /// once; its last position is then held. Returns whether the reference changed.
    pub(super) async fn await_live_reference(&mut self, planner: &mut Planner, tick: u64) -> bool {
        if !self.live_reference_answering || !planner.awaits_live_reference(tick) {
            return false;
        }
        let give_up = tokio::time::Instant::now() + REFERENCE_WAIT;
        while planner.awaits_live_reference(tick) {
            match tokio::time::timeout_at(give_up, self.references.recv()).await {
                Ok(Some(r)) => planner.set_reference(&r.message, tick),
                _ => {
                    tracing::warn!(
                        tick,
                        "no live target position for this tick: holding its last one"
                    );
                    self.live_reference_answering = false;
                    break;
                }
            }
        }
        true
    }

    /// Simulation time: waits (at most `POSTERIOR_WAIT` of wall time) for the posterior that
    /// includes the transition sent at the previous tick, so an episode does not depend on
    /// how fast the adapter ran. The transition is sent again while no answer comes (it, or
    /// the posterior, may have been lost; the adapter answers a repeat with its posterior). A
    /// silent adapter is waited for once, then flown without.
    pub(super) async fn await_posterior(
        &mut self,
        planner: &mut Planner,
        io: &Io,
    ) -> anyhow::Result<()> {
        let (Some(posteriors), Some(pending)) = (&mut self.posteriors, &self.pending) else {
            return Ok(());
        };
        let expected_tick = pending.message.tick;
        if !self.adapter_answering || planner.posterior_tick() >= Some(expected_tick) {
            return Ok(());
        }
        let now = tokio::time::Instant::now();
        let give_up = now + POSTERIOR_WAIT;
        let since_sent = Duration::from_nanos(unix_time_ns().saturating_sub(pending.sent_wall_ns));
        let mut ask_again = now + self.posterior_resend.interval().saturating_sub(since_sent);
        loop {
            let until = ask_again.min(give_up);
            match tokio::time::timeout_at(until, posteriors.recv()).await {
                Ok(Some(p)) => {
                    take_posterior(
                        planner,
                        &mut self.pending,
                        &mut self.posterior_resend,
                        &p.message,
                    );
                    if p.message.tick >= expected_tick {
                        return Ok(());
                    }
                }
                Err(_) if until < give_up => {
                    if let Some(pending) = &self.pending {
                        tracing::debug!(
                            tick = expected_tick,
                            "no posterior yet: sending the transition again"
                        );
                        io.transitions
                            .publish_stamped(pending.message.clone(), pending.stamp)
                            .await?;
                    }
                    ask_again = tokio::time::Instant::now() + self.posterior_resend.interval();
                }
                _ => {
                    tracing::warn!(
                        expected_tick,
                        "no posterior from the adapter: flying on the last one"
                    );
                    self.adapter_answering = false;
                    return Ok(());
                }
            }
        }
    }

    /// Simulation time: the simulator's exact state at `t_ns` (it publishes one per frame,
    /// and frames fall on the tick grid), waiting until `deadline` at most.
    pub(super) async fn truth_at(
        &mut self,
        t_ns: u64,
        deadline: tokio::time::Instant,
    ) -> Option<SimGroundTruth> {
        let truths = self.truths.as_mut()?;
        while let Ok(Some(t)) = tokio::time::timeout_at(deadline, truths.recv()).await {
            match t.message.header.stamp.sim_time_ns.cmp(&t_ns) {
                std::cmp::Ordering::Less => continue,
                std::cmp::Ordering::Equal => return Some(t.message),
                std::cmp::Ordering::Greater => return None,
            }
        }
        None
    }
}

/// Takes in a posterior; the first that includes the pending transition tells how long the
/// adapter takes to answer (both stamps are wall time on this host's clock in a lockstep run).
fn take_posterior(
    planner: &mut Planner,
    pending: &mut Option<PendingTransition>,
    resend: &mut ResendTimer,
    posterior: &LatentPosterior,
) {
    planner.set_posterior(posterior);
    if let Some(p) = pending
        .as_mut()
        .filter(|p| !p.answered && posterior.tick >= p.message.tick)
    {
        p.answered = true;
        let after_ns = posterior
            .header
            .stamp
            .wall_time_ns
            .saturating_sub(p.sent_wall_ns);
        resend.answered(Duration::from_nanos(after_ns));
    }
}

impl Io {
    /// The planner's publishers.
    pub(super) async fn declare(bus: &Bus) -> anyhow::Result<Self> {
        Ok(Self {
            commands: bus.publisher(CMD_VEL).await?,
            transitions: bus.publisher(TRANSITION).await?,
            reference: bus.publisher(REFERENCE).await?,
            flight: bus.publisher(CMD_FLIGHT).await?,
            // For viewers: dropped rather than ever holding up a tick on a congested link.
            plan: bus.lossy_publisher(PLAN).await?,
            sender: bus.sender(),
        })
    }
}

impl Inputs {
    /// Subscribes to what `planner` listens to besides the state and the clock: the posterior
    /// (a model following the adapter), the simulator's truth (the oracle), references, phase
    /// events (a mission) and the telemetry.
    pub(super) async fn subscribe(bus: &Bus, planner: &Planner) -> anyhow::Result<Self> {
        let wall = bus.clock().mode() == ClockMode::Wall;
        let mut posteriors = None;
        if planner.follows_adapter() {
            let delivery = if wall {
                Delivery::Latest
            } else {
                Delivery::FIFO
            };
            let subscriber = bus.subscriber(POSTERIOR, delivery).await;
            posteriors = Some(subscriber.context("subscribing to the posterior")?);
        }
        let mut truths = None;
        if planner.needs_truth() {
            let delivery = if wall {
                Delivery::Latest
            } else {
                Delivery::Fifo { capacity: 4096 }
            };
            let subscriber = bus.subscriber(SIM_TRUTH, delivery).await;
            truths = Some(subscriber.context("subscribing to sim/truth")?);
        }
        let mut phases = None;
        if planner.flies_mission() {
            let subscriber = bus.subscriber(PHASE, Delivery::FIFO).await;
            phases = Some(subscriber.context("subscribing to the phase events")?);
        }
        Ok(Self {
            posteriors,
            truths,
            references: bus
                .subscriber(REFERENCE_SET, Delivery::FIFO)
                .await
                .context("subscribing to reference/set")?,
            phases,
            telemetry: bus
                .subscriber(TELEMETRY, Delivery::Latest)
                .await
                .context("subscribing to the telemetry")?,
            adapter_answering: true,
            live_reference_answering: true,
            pending: None,
            posterior_resend: ResendTimer::new(POSTERIOR_RESEND_FLOOR, POSTERIOR_RESEND_CEILING),
        })
    }
}
