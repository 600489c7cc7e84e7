//! What a planner is told at start: its controller, the reference or mission, the control
//! period, the time-to-live and staleness limits, and the failsafe for a lost payload.

use std::time::Duration;

use skyhook_msgs::PayloadState;

use crate::controller::Controller;
use crate::mission::Mission;
use crate::pid::PidConfig;
use crate::reference::PathShape;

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
    /// Audit every plan on the simulator's physics (experiments only; [`crate::audit`]).
    pub audit: Option<crate::audit::AuditSettings>,
}

/// The failsafe for a lost payload.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Failsafe {
    /// Out of view (no fresh valid observation) for this long: act.
    pub after: Duration,
    pub action: FailsafeAction,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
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
            audit: None,
        }
    }
}
