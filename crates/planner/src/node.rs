//! The planner's control loop.
//!
//! Every tick: take the freshest observation; if it is valid and younger than
//! `stale_after`, command toward the reference, otherwise hover (zero velocity). On the wall
//! clock, observations that stop arriving for `silence_after` (vision or its camera gone)
//! bring a hover command at once, between ticks. Commands are
//! clamped by the controller and carry a time-to-live. Once s_{t+1} is seen, the transition
//! (s_t, a_t, s_{t+1}) goes out for the adapter and for data collection.
//!
//! In simulation time a tick starts with the sim's clock message for tick k; the observation
//! of the frame taken at t_k is awaited (vision handles frames in order), and the command is
//! stamped with t_k and tick k so the sim can proceed.
//!
//! With a mission ([`crate::mission`]) the planner follows its legs instead of one reference,
//! hears the phase events, and sends a leg's action (a release) before the tick's velocity.

use std::collections::VecDeque;
use std::time::Duration;

use anyhow::Context;
use skyhook_bus::{
    unix_time_ns, Bus, ClockMode, Delivery, Publisher, ResendTimer, TypedSubscriber,
};
use skyhook_model::Posterior;
use skyhook_msgs::keys::{
    CLOCK, CMD_FLIGHT, CMD_VEL, PHASE, PLAN, POSTERIOR, REFERENCE, REFERENCE_SET, SIM_TRUTH, STATE,
    TELEMETRY, TRANSITION,
};
use skyhook_msgs::*;

use crate::controller::{Control, Controller, Horizon, TickInput};
use crate::mission::{LegAction, Mission, MissionProgress, MissionStatus, MissionStep};
use crate::pid::PidConfig;
use crate::reference::{PathShape, ReferenceFollower};
use crate::tick_timing::{TickTiming, TickTimings};

/// The path to follow at start-up (a message on `reference/set` replaces it).
#[derive(Debug, Clone, PartialEq)]
pub struct ReferenceSpec {
    pub name: String,
    pub waypoints: Vec<PayloadState>,
    /// Fly the path lap after lap.
    pub repeat: bool,
}

impl ReferenceSpec {
    pub fn path(shape: PathShape, repeat: bool) -> Self {
        Self {
            name: shape.name().to_owned(),
            waypoints: shape.waypoints(),
            repeat,
        }
    }
}

#[derive(Debug, Clone)]
pub struct PlannerOptions {
    pub controller: Controller,
    pub reference: ReferenceSpec,
    pub control_period: Duration,
    /// Time-to-live stamped on every command.
    pub command_ttl_ms: u32,
    /// An observation older than this is not acted on: hover instead.
    pub stale_after: Duration,
    /// Wall clock: when no observation has arrived for this long, vision (or its camera) has
    /// gone silent: hover at once, between ticks, and until observations come again. Counted
    /// from arrival, so the camera's latency does not eat into it.
    pub silence_after: Duration,
    /// Earlier steps carried in each transition.
    pub history_steps: usize,
    /// A mission to fly instead of `reference` (legs with end conditions and actions).
    pub mission: Option<Mission>,
    /// What to do once the payload, seen before, has been out of view for a while. Not for
    /// the data-collection pilot, which searches.
    pub failsafe: Option<Failsafe>,
}

/// The failsafe for a lost payload.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Failsafe {
    /// Out of view (no fresh valid observation) for this long: act.
    pub after: Duration,
    pub action: FailsafeAction,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum FailsafeAction {
    /// Land where it is (a Tello's default: its own landing is the safest manoeuvre it has).
    Land,
    /// Fly back toward where the payload was last well in view, by the drone's own velocity
    /// (telemetry) integrated since, then hover; land if it is not back in view after
    /// [`RETURN_LIMIT`].
    Return,
}

/// The return failsafe gives up and lands after this long without the payload back in view.
pub const RETURN_LIMIT: Duration = Duration::from_secs(10);
/// Return: command per metre still to go (per second), and the most it commands.
const RETURN_GAIN_PER_S: f64 = 0.3;
const RETURN_MAX_MPS: f64 = 0.3;
/// Return: this close to where the payload was last well in view, hover.
const RETURN_ARRIVED_M: f64 = 0.05;
/// The payload counts as well in view this far (image fraction) inside every edge.
const WELL_IN_VIEW_MARGIN: f64 = 0.15;

impl Default for PlannerOptions {
    fn default() -> Self {
        Self {
            controller: Controller::Pid(PidConfig::default()),
            reference: ReferenceSpec::path(PathShape::Circle, true),
            control_period: Duration::from_millis(250),
            command_ttl_ms: 500,
            stale_after: Duration::from_millis(500),
            silence_after: Duration::from_millis(300),
            history_steps: 8,
            mission: None,
            failsafe: Some(Failsafe {
                after: Duration::from_secs(3),
                action: FailsafeAction::Land,
            }),
        }
    }
}

/// Ticks between status lines in the log.
const STATUS_EVERY_TICKS: u64 = 16;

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

struct Step {
    tick: u64,
    state: PayloadState,
    action: Velocity3,
}

/// What the planner follows: a reference, or a mission's current leg.
enum Guide {
    Reference {
        name: String,
        follower: ReferenceFollower,
    },
    Mission(Box<MissionProgress>),
}

impl Guide {
    fn follower(&self) -> &ReferenceFollower {
        match self {
            Guide::Reference { follower, .. } => follower,
            Guide::Mission(m) => m.follower(),
        }
    }
}

/// One tick's decision.
#[derive(Debug, Clone)]
pub struct Decision {
    pub velocity: Velocity3,
    /// The transition this tick's observation completes.
    pub transition: Option<Transition>,
    /// Flight actions a mission's leg asks for, to go out before the velocity.
    pub actions: Vec<FlightAction>,
    /// The reference changed (a mission's leg): publish it.
    pub reference_changed: bool,
    /// What the controller planned over, at ticks planned from a fresh state (published on
    /// `plan` for people watching).
    pub horizon: Option<Horizon>,
}

pub struct Planner {
    options: PlannerOptions,
    controller: Box<dyn Control>,
    guide: Guide,
    previous: Option<Step>,
    history: VecDeque<HistoryStep>,
    hovering: bool,
    /// The last tick with a fresh valid observation (the failsafe is armed once there is one).
    last_seen_tick: Option<u64>,
    /// The failsafe has landed the drone since the payload was last seen.
    failed_safe: bool,
    /// The drone's displacement since the payload was last seen, m (world frame), from its
    /// telemetry: where the return failsafe flies back from.
    displaced_m: [f64; 3],
    /// The drone's velocity from its newest telemetry, m/s.
    telemetry_velocity_mps: Option<Velocity3>,
    /// The adapter's newest posterior and the tick of the newest transition behind it.
    posterior: Option<(Posterior, u64)>,
    /// The simulator's exact state at this tick (the oracle only).
    truth: Option<SimGroundTruth>,
    /// Following a live target (a reference with `start_tick` > 0): the last tick its
    /// waypoints cover.
    live_through: Option<u64>,
}

impl Planner {
    pub fn new(mut options: PlannerOptions) -> anyhow::Result<Self> {
        let controller = options.controller.build()?;
        // Transitions carry at least the history the controller conditions on.
        options.history_steps = options.history_steps.max(controller.history_steps());
        anyhow::ensure!(
            !options.reference.waypoints.is_empty(),
            "the reference {:?} has no waypoints",
            options.reference.name
        );
        let guide = match &options.mission {
            Some(mission) => Guide::Mission(Box::new(MissionProgress::new(mission.clone()))),
            None => Guide::Reference {
                name: options.reference.name.clone(),
                follower: ReferenceFollower::new(
                    options.reference.waypoints.clone(),
                    options.reference.repeat,
                ),
            },
        };
        Ok(Self {
            controller,
            guide,
            options,
            previous: None,
            history: VecDeque::new(),
            hovering: false,
            last_seen_tick: None,
            failed_safe: false,
            displaced_m: [0.0; 3],
            telemetry_velocity_mps: None,
            posterior: None,
            truth: None,
            live_through: None,
        })
    }

    /// Whether ticks need the simulator's exact state.
    pub fn needs_truth(&self) -> bool {
        self.controller.needs_truth()
    }

    /// The simulator's exact state for the coming tick (the oracle plans from it).
    pub fn set_truth(&mut self, truth: Option<SimGroundTruth>) {
        self.truth = truth;
    }

    /// Whether ticks should wait for the adapter's posterior (simulation time).
    pub fn follows_adapter(&self) -> bool {
        self.controller.follows_adapter()
    }

    /// Takes in the adapter's posterior; one of the wrong dimension is ignored with a warning.
    pub fn set_posterior(&mut self, message: &LatentPosterior) {
        if let Some(dz) = self.controller.dynamics_variable_dim() {
            if message.mean.len() != dz {
                tracing::warn!(
                    got = message.mean.len(),
                    want = dz,
                    "ignoring a posterior of the wrong dimension"
                );
                return;
            }
        }
        let posterior = Posterior {
            mean: message.mean.clone(),
            std: message.variance.iter().map(|v| v.sqrt()).collect(),
        };
        self.posterior = Some((posterior, message.tick));
    }

    /// Tick of the newest transition behind the posterior in use.
    pub fn posterior_tick(&self) -> Option<u64> {
        self.posterior.as_ref().map(|p| p.1)
    }

    /// Replaces the reference with one from `reference/set`.
    pub fn set_reference(&mut self, reference: &Reference, now_tick: u64) {
        tracing::info!(
            name = %reference.path_name,
            waypoints = reference.waypoints.len(),
            start_tick = reference.start_tick,
            "new reference"
        );
        if let Guide::Mission(m) = &self.guide {
            tracing::warn!(mission = %m.mission().name, "a new reference replaces the mission");
        }
        let live = reference.start_tick > 0;
        // The next position of the live target being followed continues it: the plan carried
        // over from the last tick still aims the right way.
        let continues = live
            && self.live_through.is_some()
            && matches!(&self.guide, Guide::Reference { name, .. } if *name == reference.path_name);
        self.live_through = live
            .then(|| reference.start_tick + (reference.waypoints.len() as u64).saturating_sub(1));
        self.guide = Guide::Reference {
            name: reference.path_name.clone(),
            follower: ReferenceFollower::from_message(reference, now_tick),
        };
        if !continues {
            self.reset_warm_start();
        }
    }

    /// Whether tick `tick` is past what the live target followed has said (simulation time
    /// then waits for its position at this tick).
    pub fn awaits_live_reference(&self, tick: u64) -> bool {
        matches!(self.guide, Guide::Reference { .. })
            && self.live_through.is_some_and(|through| through < tick)
    }

    /// The plan carried over from the last tick aimed at the old reference: forget it.
    fn reset_warm_start(&mut self) {
        self.controller.forget_plan();
    }

    /// Whether a mission is flown (it needs the phase events).
    pub fn flies_mission(&self) -> bool {
        matches!(self.guide, Guide::Mission(_))
    }

    /// A payload attached or came off, before the coming tick.
    pub fn on_phase(&mut self, phase: Phase) {
        if let Guide::Mission(m) = &mut self.guide {
            m.on_phase(phase);
        }
    }

    /// Where the mission stands, if one is flown.
    pub fn mission_status(&self) -> Option<&MissionStatus> {
        match &self.guide {
            Guide::Mission(m) => Some(m.status()),
            Guide::Reference { .. } => None,
        }
    }

    /// Decides tick `tick`'s velocity from a fresh valid state, or hovers on `None`: the
    /// safety checks (no fresh observation: hover, or the failsafe), the transition this
    /// observation completes, the mission's leg, the controller's command, and the step the
    /// next transition starts from.
    pub fn decide(&mut self, tick: u64, fresh_state: Option<PayloadState>) -> Decision {
        let dt_s = self.options.control_period.as_secs_f64();
        self.track_displacement(fresh_state.as_ref(), dt_s);
        let Some(state) = fresh_state else {
            return self.hover(tick);
        };
        self.seen(tick);
        let transition = self.complete_transition(tick, state);
        let leg = match &mut self.guide {
            Guide::Mission(m) => m.begin_tick(tick, &state),
            Guide::Reference { .. } => MissionStep::default(),
        };
        if leg.reference_changed {
            self.reset_warm_start();
        }
        let history: Vec<HistoryStep> = self.history.iter().copied().collect();
        let output = self.controller.command(&TickInput {
            tick,
            state,
            dt_s,
            follower: self.guide.follower(),
            history: &history,
            posterior: self.posterior.as_ref().map(|(p, _)| p),
            truth: self.truth.as_ref(),
        });
        if tick.is_multiple_of(STATUS_EVERY_TICKS) {
            self.log_status(tick, &state, &output.velocity, output.posterior.as_ref());
        }
        match &mut self.guide {
            Guide::Reference { follower, .. } => follower.step(&state),
            Guide::Mission(m) => m.end_tick(&state),
        }
        self.previous = Some(Step {
            tick,
            state,
            action: output.velocity,
        });
        Decision {
            velocity: output.velocity,
            transition,
            actions: leg
                .actions
                .iter()
                .map(|a| match a {
                    LegAction::Release => FlightAction::ReleasePayload,
                })
                .collect(),
            reference_changed: leg.reference_changed,
            horizon: Some(output.horizon),
        }
    }

    /// A tick without a fresh valid observation: every controller hovers but the
    /// data-collection pilot, which stands in for a person who sees the drone and brings the
    /// payload back into view; the transitions' chain breaks; the failsafe may act.
    fn hover(&mut self, tick: u64) -> Decision {
        if !self.hovering {
            tracing::warn!(tick, "no fresh valid observation: hovering");
        }
        self.hovering = true;
        let velocity = self.controller.lost_sight();
        self.previous = None;
        self.history.clear();
        let (back, action) = self.failsafe(tick);
        Decision {
            velocity: back.unwrap_or(velocity),
            transition: None,
            actions: action.into_iter().collect(),
            reference_changed: false,
            horizon: None,
        }
    }

    /// A fresh valid observation at `tick`: the failsafe is armed again.
    fn seen(&mut self, tick: u64) {
        self.last_seen_tick = Some(tick);
        self.failed_safe = false;
        if self.hovering {
            tracing::info!(tick, "observations are back: resuming");
            self.hovering = false;
        }
    }

    /// The transition the observation `state` at `tick` completes (none unless the last tick
    /// had one too), and the history moved on by the step it closes.
    fn complete_transition(&mut self, tick: u64, state: PayloadState) -> Option<Transition> {
        match self.previous.take() {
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
        }
    }

    /// The planner's line every [`STATUS_EVERY_TICKS`] ticks: payload, goal, cost, command.
    fn log_status(
        &self,
        tick: u64,
        state: &PayloadState,
        action: &Velocity3,
        posterior: Option<&Posterior>,
    ) {
        let follower = self.guide.follower();
        let goal = follower.goal(0);
        let z = posterior
            .map(|p| format!(", z ~ N({:.2?}, σ {:.2?})", p.mean, p.std))
            .unwrap_or_default();
        tracing::info!(
            tick,
            "payload ({:.3}, {:.3}, {:.2e}), goal ({:.3}, {:.3}, {:.2e}), cost {:.2}, {}, command ({:+.2}, {:+.2}, {:+.2}) m/s{z}",
            state.u_frac,
            state.v_frac,
            state.area_frac,
            goal.u_frac,
            goal.v_frac,
            goal.area_frac,
            crate::reference::weighted_l1(state, &goal),
            if follower.started() { "on the path" } else { "going to the first waypoint" },
            action.x_mps,
            action.y_mps,
            action.z_mps
        );
    }

    /// The drone's displacement since the payload was last well inside the image (a margin of
    /// [`WELL_IN_VIEW_MARGIN`] from every edge), by its telemetry: where the return failsafe
    /// flies back from. Not since it was last seen at all: that is at the image's edge, and a
    /// drone hovering there may hold the payload just outside.
    fn track_displacement(&mut self, state: Option<&PayloadState>, dt: f64) {
        let inside = |x: f64| (WELL_IN_VIEW_MARGIN..=1.0 - WELL_IN_VIEW_MARGIN).contains(&x);
        if state.is_some_and(|s| inside(s.u_frac) && inside(s.v_frac)) {
            self.displaced_m = [0.0; 3];
        } else if let Some(v) = self.telemetry_velocity_mps {
            for (d, v) in self.displaced_m.iter_mut().zip(v.to_array()) {
                *d += v * dt;
            }
        }
    }

    /// The drone's velocity from its telemetry, for the return failsafe.
    pub fn set_telemetry_velocity(&mut self, velocity: Option<Velocity3>) {
        self.telemetry_velocity_mps = velocity;
    }

    /// The failsafe at a tick without a fresh valid observation, once the payload was seen and
    /// has been out of view for the failsafe's time: `Land` (once), or a velocity back toward
    /// where it was last seen (then `Land` if it is not back in view after [`RETURN_LIMIT`]).
    fn failsafe(&mut self, tick: u64) -> (Option<Velocity3>, Option<FlightAction>) {
        let (Some(failsafe), Some(seen)) = (self.options.failsafe, self.last_seen_tick) else {
            return (None, None);
        };
        if self.failed_safe || self.controller.searches() {
            return (None, None);
        }
        let unseen = self
            .options
            .control_period
            .mul_f64(tick.saturating_sub(seen) as f64);
        if unseen < failsafe.after {
            return (None, None);
        }
        let land = |why: &str| {
            tracing::error!(
                tick,
                unseen_s = unseen.as_secs_f64(),
                "failsafe: the payload has been out of view for {unseen:?} (limit {:?}){why}: landing",
                failsafe.after
            );
        };
        match failsafe.action {
            FailsafeAction::Land => {
                land("");
                self.failed_safe = true;
                (None, Some(FlightAction::Land))
            }
            FailsafeAction::Return if unseen >= failsafe.after + RETURN_LIMIT => {
                land(" and flying back did not bring it into view");
                self.failed_safe = true;
                (None, Some(FlightAction::Land))
            }
            FailsafeAction::Return => {
                let d = self.displaced_m;
                let distance = d.iter().map(|x| x * x).sum::<f64>().sqrt();
                if unseen < failsafe.after + self.options.control_period {
                    tracing::error!(
                        tick,
                        unseen_s = unseen.as_secs_f64(),
                        distance_m = distance,
                        "failsafe: the payload has been out of view for {unseen:?}: flying back to where it was last well in view"
                    );
                }
                if distance < RETURN_ARRIVED_M {
                    return (Some(Velocity3::ZERO), None);
                }
                let back =
                    d.map(|x| (-RETURN_GAIN_PER_S * x).clamp(-RETURN_MAX_MPS, RETURN_MAX_MPS));
                (Some(Velocity3::from_array(back)), None)
            }
        }
    }

    pub fn reference_message(&self) -> Reference {
        match &self.guide {
            Guide::Reference { name, follower } => Reference {
                header: Header::default(),
                path_name: name.clone(),
                start_tick: 0,
                waypoints: follower.waypoints().to_vec(),
            },
            Guide::Mission(m) => m.reference_message(),
        }
    }
}

struct Io {
    commands: Publisher<VelocityCommand>,
    transitions: Publisher<Transition>,
    reference: Publisher<Reference>,
    flight: Publisher<FlightCommand>,
    plan: Publisher<PlanPreview>,
    /// Who the commands say sent them (`Bus::sender`).
    sender: String,
}

impl Io {
    /// A tick's outputs: a mission's actions and new reference first, then the velocity, then
    /// the transition, then (for viewers) the plan made from the observation of the frame
    /// stamped `frame_stamp`; the drone thus acts on a release in the tick that asked for it.
    async fn send_decision(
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
            planner.options.command_ttl_ms,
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
struct Inputs {
    posteriors: Option<TypedSubscriber<LatentPosterior>>,
    /// The simulator's exact state, for the oracle.
    truths: Option<TypedSubscriber<SimGroundTruth>>,
    references: TypedSubscriber<Reference>,
    /// Payload attached / detached, for a mission.
    phases: Option<TypedSubscriber<PhaseEvent>>,
    /// The drone's telemetry, for the return failsafe's odometry.
    telemetry: TypedSubscriber<Telemetry>,
    /// False once a simulation-time tick waited for the adapter in vain; true again when it
    /// publishes. While false, ticks fly on the last posterior without waiting.
    adapter_answering: bool,
    /// False once a simulation-time tick waited for a live target's position in vain; true
    /// again when a reference comes.
    live_reference_answering: bool,
    /// Simulation time: the newest transition sent, whose posterior the next plan waits for.
    pending: Option<PendingTransition>,
    /// Simulation time: when to send the pending transition again (a message may be lost).
    posterior_resend: ResendTimer,
}

/// A transition sent for the adapter, not yet answered by a posterior that includes it.
struct PendingTransition {
    message: Transition,
    stamp: Stamp,
    sent_wall_ns: u64,
    answered: bool,
}

impl Inputs {
    /// The drone's velocity from its newest telemetry, if it is at most a second old.
    fn telemetry_velocity(&self) -> Option<Velocity3> {
        self.telemetry
            .latest()
            .filter(|t| t.received_at.elapsed() < Duration::from_secs(1))
            .map(|t| t.message.velocity)
    }

    /// Takes in whatever arrived since the last tick. Returns true when the reference changed.
    fn drain(&mut self, planner: &mut Planner, tick: u64) -> bool {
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
    fn drain_phases(&mut self, planner: &mut Planner) {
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
    async fn await_live_reference(&mut self, planner: &mut Planner, tick: u64) -> bool {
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
    async fn await_posterior(&mut self, planner: &mut Planner, io: &Io) -> anyhow::Result<()> {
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
    async fn truth_at(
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
    async fn declare(bus: &Bus) -> anyhow::Result<Self> {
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
    async fn subscribe(bus: &Bus, planner: &Planner) -> anyhow::Result<Self> {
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

/// How long, in wall time, a simulation-time tick waits for the adapter's posterior.
const POSTERIOR_WAIT: Duration = Duration::from_millis(1000);
/// How long, in wall time, a simulation-time tick waits for a live target's position.
const REFERENCE_WAIT: Duration = Duration::from_millis(1000);
/// The pending transition is sent again after a few typical answer times, between these.
const POSTERIOR_RESEND_FLOOR: Duration = Duration::from_millis(100);
const POSTERIOR_RESEND_CEILING: Duration = Duration::from_millis(500);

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
    let period_ns = planner.options.control_period.as_nanos() as u64;
    let stale_ns = planner.options.stale_after.as_nanos() as i128;
    let reference_every = (5.0 / planner.options.control_period.as_secs_f64()).ceil() as u64;
    let silence_after = planner.options.silence_after;
    let ttl_ms = planner.options.command_ttl_ms;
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
                io.send(tick, velocity, None, stamp, planner.options.command_ttl_ms)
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

#[cfg(test)]
mod tests {
    use super::*;

    fn live(start_tick: u64, waypoints: usize) -> Reference {
        Reference {
            header: Header::default(),
            path_name: "live".into(),
            start_tick,
            waypoints: vec![
                PayloadState {
                    u_frac: 0.5,
                    v_frac: 0.4,
                    area_frac: 7e-4,
                };
                waypoints
            ],
        }
    }

    #[test]
    fn a_live_target_is_awaited_past_the_ticks_it_covers() {
        let mut planner = Planner::new(PlannerOptions::default()).unwrap();
        // A path of its own: nothing to wait for.
        assert!(!planner.awaits_live_reference(5));
        planner.set_reference(&live(5, 1), 5);
        assert!(!planner.awaits_live_reference(5));
        assert!(planner.awaits_live_reference(6));
        planner.set_reference(&live(6, 3), 6);
        assert!(!planner.awaits_live_reference(8));
        assert!(planner.awaits_live_reference(9));
        // A path (start_tick 0) ends the live target.
        planner.set_reference(&live(0, 4), 10);
        assert!(!planner.awaits_live_reference(100));
    }

    const SEEN: PayloadState = PayloadState {
        u_frac: 0.5,
        v_frac: 0.45,
        area_frac: 7e-4,
    };

    fn with_failsafe(action: FailsafeAction) -> Planner {
        Planner::new(PlannerOptions {
            failsafe: Some(Failsafe {
                after: Duration::from_secs(3),
                action,
            }),
            ..PlannerOptions::default()
        })
        .unwrap()
    }

    #[test]
    fn a_payload_out_of_view_for_the_failsafe_time_lands_the_drone_once() {
        let mut planner = with_failsafe(FailsafeAction::Land);
        // Never seen (start-up): no failsafe, however long.
        for tick in 0..40 {
            assert!(planner.decide(tick, None).actions.is_empty());
        }
        planner.decide(40, Some(SEEN));
        // 3 s at 4 Hz: the twelfth tick without it lands, and only that one.
        let landed: Vec<u64> = (41..80)
            .filter(|&tick| planner.decide(tick, None).actions == [FlightAction::Land])
            .collect();
        assert_eq!(landed, [52]);
        // Seen again, then lost again: armed again.
        planner.decide(80, Some(SEEN));
        assert!((81..92).all(|tick| planner.decide(tick, None).actions.is_empty()));
        assert_eq!(planner.decide(92, None).actions, [FlightAction::Land]);
    }

    #[test]
    fn the_return_failsafe_flies_back_by_the_telemetry_then_lands_if_still_lost() {
        let mut planner = with_failsafe(FailsafeAction::Return);
        planner.decide(0, Some(SEEN));
        // Pushed right at 0.4 m/s for 11 ticks (1.1 m); the planner hovers meanwhile.
        planner.set_telemetry_velocity(Some(Velocity3 {
            x_mps: 0.4,
            y_mps: 0.0,
            z_mps: 0.0,
        }));
        for tick in 1..12 {
            assert_eq!(planner.decide(tick, None).velocity, Velocity3::ZERO);
        }
        planner.set_telemetry_velocity(Some(Velocity3::ZERO));
        let back = planner.decide(12, None);
        assert!(back.actions.is_empty());
        // 1.1 m to go: 0.3 /s × 1.1 m = 0.33, capped at 0.3 m/s, to the left.
        assert!(
            (back.velocity.x_mps + RETURN_MAX_MPS).abs() < 1e-9,
            "{back:?}"
        );
        assert_eq!((back.velocity.y_mps, back.velocity.z_mps), (0.0, 0.0));
        // Never back in view: it lands when the return's time is up.
        let limit_ticks = (RETURN_LIMIT.as_secs_f64() / 0.25) as u64;
        let landed: Vec<u64> = (13..12 + limit_ticks + 4)
            .filter(|&tick| planner.decide(tick, None).actions == [FlightAction::Land])
            .collect();
        assert_eq!(landed, [12 + limit_ticks]);
    }
}
