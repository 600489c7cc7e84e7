//! One control tick, without the bus: [`Planner::decide`] turns the tick's fresh state (or its
//! absence) into a velocity, the transition it completes and what a mission's leg asks for;
//! the failsafe for a lost payload; the posterior, references and phase events it is given.

use std::collections::VecDeque;

use skyhook_model::Posterior;
use skyhook_msgs::*;

use super::options::{FailsafeAction, PlannerOptions, RETURN_LIMIT};
use crate::audit::PlanAuditor;
use crate::controller::{Control, Horizon, TickInput};
use crate::mission::{LegAction, MissionProgress, MissionStatus, MissionStep};
use crate::reference::ReferenceFollower;

/// Return: command per metre still to go (per second), and the most it commands.
const RETURN_GAIN_PER_S: f64 = 0.3;
const RETURN_MAX_MPS: f64 = 0.3;
/// Return: this close to where the payload was last well in view, hover.
const RETURN_ARRIVED_M: f64 = 0.05;
/// The payload counts as well in view this far (image fraction) inside every edge.
const WELL_IN_VIEW_MARGIN: f64 = 0.15;

/// Ticks between status lines in the log.
pub(super) const STATUS_EVERY_TICKS: u64 = 16;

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
    /// Every plan replayed on the simulator's physics (experiments only).
    auditor: Option<PlanAuditor>,
}

impl Planner {
    /// What it was started with (the history steps raised to what its controller needs).
    pub fn options(&self) -> &PlannerOptions {
        &self.options
    }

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
        let auditor = options
            .audit
            .as_ref()
            .map(PlanAuditor::create)
            .transpose()?;
        Ok(Self {
            auditor,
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

    /// Whether ticks need the simulator's exact state (the oracle, or the plan audit).
    pub fn needs_truth(&self) -> bool {
        self.controller.needs_truth() || self.auditor.is_some()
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
        let decision = self.decide_unaudited(tick, fresh_state);
        if let Some(auditor) = &mut self.auditor {
            // The audit is a measurement: a failure to write it stops the audit, never the
            // flight.
            if let Err(e) = auditor.tick(
                tick,
                self.truth.as_ref(),
                decision.horizon.as_ref(),
                decision.velocity,
            ) {
                tracing::error!(tick, "plan audit stopped: {e}");
                self.auditor = None;
            }
        }
        decision
    }

    fn decide_unaudited(&mut self, tick: u64, fresh_state: Option<PayloadState>) -> Decision {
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
        let output = self.controller.command(&TickInput {
            tick,
            state,
            dt_s,
            follower: self.guide.follower(),
            history: self.history.make_contiguous(),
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
        let own = self.controller.lost_sight();
        self.previous = None;
        self.history.clear();
        let (back, action) = if self.controller.searches() {
            // The person the data-collection pilot stands in for: once the payload is not
            // where it left the view, they fly the drone back to where it was last well in
            // view, and never land it (the collector ends a flight lost for good).
            let back = own.or_else(|| self.last_seen_tick.map(|_| self.return_velocity()));
            (back, None)
        } else {
            self.failsafe(tick)
        };
        Decision {
            velocity: back.unwrap_or(Velocity3::ZERO),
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
        if self.failed_safe {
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
                (Some(self.return_velocity()), None)
            }
        }
    }

    /// Back toward where the payload was last well in view, by the drone's displacement since
    /// (its telemetry); zero once there.
    fn return_velocity(&self) -> Velocity3 {
        let d = self.displaced_m;
        let distance = d.iter().map(|x| x * x).sum::<f64>().sqrt();
        if distance < RETURN_ARRIVED_M {
            return Velocity3::ZERO;
        }
        let back = d.map(|x| (-RETURN_GAIN_PER_S * x).clamp(-RETURN_MAX_MPS, RETURN_MAX_MPS));
        Velocity3::from_array(back)
    }

    pub fn reference_message(&self) -> Reference {
        match &self.guide {
            Guide::Reference { name, follower } => Reference {
                header: Header::default(),
                path_name: name.clone(),
                start_tick: 0,
                waypoints: follower.waypoints().to_vec(),
                status: ReferenceStatus::Following,
            },
            Guide::Mission(m) => m.reference_message(),
        }
    }
}

#[cfg(test)]
mod tests {
    use std::time::Duration;

    use super::super::options::Failsafe;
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
            status: ReferenceStatus::Following,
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

    #[test]
    fn the_collection_pilot_searches_then_flies_back_by_the_telemetry_and_never_lands() {
        use crate::controller::Controller;
        use crate::random_pilot::PilotBounds;
        let mut planner = Planner::new(PlannerOptions {
            controller: Controller::Random {
                bounds: PilotBounds::default(),
                seed: 1,
            },
            ..PlannerOptions::default()
        })
        .unwrap();
        // Never seen: nothing to search for, nowhere to go back to.
        assert_eq!(planner.decide(0, None).velocity, Velocity3::ZERO);
        planner.decide(1, Some(SEEN));
        // Drifting right at 0.1 m/s while the pilot's own search (16 ticks, 4 s) runs.
        planner.set_telemetry_velocity(Some(Velocity3 {
            x_mps: 0.1,
            y_mps: 0.0,
            z_mps: 0.0,
        }));
        for tick in 2..18 {
            let d = planner.decide(tick, None);
            assert!(d.actions.is_empty(), "tick {tick}");
        }
        // 16 ticks × 0.025 m = 0.4 m to the right: then flown back left, at 0.3 /s × 0.4 m =
        // 0.12 m/s, for as long as it takes, with no landing.
        planner.set_telemetry_velocity(Some(Velocity3::ZERO));
        let back = planner.decide(18, None);
        assert!(
            (back.velocity.x_mps + 0.3 * 0.4).abs() < 1e-9,
            "{:?}",
            back.velocity
        );
        assert!((19..400).all(|tick| planner.decide(tick, None).actions.is_empty()));
    }
}
