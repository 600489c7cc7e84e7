//! Key expressions. Nobody formats a Skyhook key by hand elsewhere: every key is
//! `skyhook/<drone>/<topic>`, built from a [`DroneId`] and a [`Topic`] defined here.

use std::fmt;
use std::marker::PhantomData;

use crate::messages::*;
use crate::Message;

/// First chunk of every Skyhook key.
pub const ROOT: &str = "skyhook";

/// Name of one drone on the bus: a single key chunk of lowercase letters, digits, `-` and `_`.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct DroneId(String);

#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("invalid drone id {id:?}: {reason}")]
pub struct InvalidDroneId {
    pub id: String,
    pub reason: &'static str,
}

impl DroneId {
    pub fn new(id: impl Into<String>) -> Result<Self, InvalidDroneId> {
        let id = id.into();
        let reason = if id.is_empty() {
            Some("must not be empty")
        } else if id.len() > 32 {
            Some("longer than 32 characters")
        } else if !id
            .bytes()
            .all(|b| b.is_ascii_lowercase() || b.is_ascii_digit() || b == b'-' || b == b'_')
        {
            Some("only lowercase letters, digits, '-' and '_' are allowed")
        } else {
            None
        };
        match reason {
            Some(reason) => Err(InvalidDroneId { id, reason }),
            None => Ok(Self(id)),
        }
    }

    pub fn as_str(&self) -> &str {
        &self.0
    }

    /// `skyhook/<drone>/**`: everything about this drone.
    pub fn everything(&self) -> String {
        format!("{ROOT}/{}/**", self.0)
    }

    /// Liveliness token key of one node of this drone.
    pub fn alive_key(&self, node: &str) -> String {
        format!("{ROOT}/{}/{ALIVE_PLANE}/{node}", self.0)
    }

    /// Liveliness tokens of every node of this drone.
    pub fn alive_all(&self) -> String {
        format!("{ROOT}/{}/{ALIVE_PLANE}/*", self.0)
    }
}

impl fmt::Display for DroneId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::str::FromStr for DroneId {
    type Err = InvalidDroneId;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Self::new(s)
    }
}

/// Key plane of the liveliness tokens; kept apart from data keys.
pub const ALIVE_PLANE: &str = "alive";

/// A data key of a drone, typed by the message it carries.
pub struct Topic<T> {
    pub suffix: &'static str,
    _message: PhantomData<fn() -> T>,
}

impl<T> Clone for Topic<T> {
    fn clone(&self) -> Self {
        *self
    }
}
impl<T> Copy for Topic<T> {}

impl<T: Message> Topic<T> {
    const fn new(suffix: &'static str) -> Self {
        Self {
            suffix,
            _message: PhantomData,
        }
    }

    pub fn key(&self, drone: &DroneId) -> String {
        format!("{ROOT}/{}/{}", drone.as_str(), self.suffix)
    }
}

impl<T: Message> fmt::Debug for Topic<T> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "Topic({} : {})", self.suffix, T::NAME)
    }
}

/// Frames of the external (or the Tello's own) camera.
pub const CAMERA_FRAME: Topic<CameraFrame> = Topic::new("camera/frame");
/// Annotated frames from the vision node, for people watching.
pub const CAMERA_DEBUG: Topic<CameraFrame> = Topic::new("camera/debug");
/// Latency of each decoded frame of the Tello's own camera (bridge with video only).
pub const CAMERA_LATENCY: Topic<FrameLatency> = Topic::new("camera/latency");
/// The payload's tracked state, one per frame.
pub const STATE: Topic<PayloadObservation> = Topic::new("state");
/// (s_t, a_t, s_{t+1}) once per control step, from the planner.
pub const TRANSITION: Topic<Transition> = Topic::new("transition");
/// The adapter's posterior over the dynamics variable.
pub const POSTERIOR: Topic<LatentPosterior> = Topic::new("posterior");
/// Velocity set-points for the drone.
pub const CMD_VEL: Topic<VelocityCommand> = Topic::new("cmd/vel");
/// Take-off, land, emergency stop, payload release.
pub const CMD_FLIGHT: Topic<FlightCommand> = Topic::new("cmd/flight");
/// The path the planner is following.
pub const REFERENCE: Topic<Reference> = Topic::new("reference");
/// A new reference for the planner, from an operator or a live target.
pub const REFERENCE_SET: Topic<Reference> = Topic::new("reference/set");
/// Payload attached / detached / flush events, as the deployment decides them (vision's phase
/// detector, an operator): what the planner's mission and the adapter act on.
pub const PHASE: Topic<PhaseEvent> = Topic::new("phase");
/// What the simulator's physics did to the payload (simulated deployments only): the truth
/// detections are scored against, never acted on.
pub const SIM_PHASE: Topic<PhaseEvent> = Topic::new("sim/phase");
/// What the drone reports about itself.
pub const TELEMETRY: Topic<Telemetry> = Topic::new("telemetry");
/// The simulator's exact state (simulated deployments only).
pub const SIM_TRUTH: Topic<SimGroundTruth> = Topic::new("sim/truth");
/// What the planner decided at each tick: its horizon's goals and predicted path (for viewers).
pub const PLAN: Topic<PlanPreview> = Topic::new("plan");
/// The simulated camera's pose and intrinsics (simulated deployments only, for viewers).
pub const SIM_CAMERA: Topic<SimCamera> = Topic::new("sim/camera");
/// Simulation time, once per control tick (simulation-time mode only).
pub const CLOCK: Topic<Clock> = Topic::new("clock");

/// One row of the key table: which suffix carries which message.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TopicInfo {
    pub suffix: &'static str,
    pub message: &'static str,
}

const fn info<T: Message>(topic: Topic<T>) -> TopicInfo {
    TopicInfo {
        suffix: topic.suffix,
        message: T::NAME,
    }
}

/// Every data key that exists; `schemas/keys.toml` must list exactly these.
pub const ALL_TOPICS: &[TopicInfo] = &[
    info(CAMERA_FRAME),
    info(CAMERA_DEBUG),
    info(CAMERA_LATENCY),
    info(STATE),
    info(TRANSITION),
    info(POSTERIOR),
    info(CMD_VEL),
    info(CMD_FLIGHT),
    info(REFERENCE),
    info(REFERENCE_SET),
    info(PHASE),
    info(TELEMETRY),
    info(SIM_TRUTH),
    info(SIM_PHASE),
    info(CLOCK),
    info(PLAN),
    info(SIM_CAMERA),
];

/// Splits `skyhook/<drone>/<suffix>` into its drone and suffix.
pub fn parse_key(key: &str) -> Option<(&str, &str)> {
    let rest = key.strip_prefix(ROOT)?.strip_prefix('/')?;
    let (drone, suffix) = rest.split_once('/')?;
    Some((drone, suffix))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_are_namespaced_per_drone() {
        let a = DroneId::new("sim0").unwrap();
        let b = DroneId::new("tello-2").unwrap();
        assert_eq!(CMD_VEL.key(&a), "skyhook/sim0/cmd/vel");
        assert_eq!(CMD_VEL.key(&b), "skyhook/tello-2/cmd/vel");
        assert_eq!(parse_key("skyhook/sim0/cmd/vel"), Some(("sim0", "cmd/vel")));
        assert_eq!(a.alive_key("planner"), "skyhook/sim0/alive/planner");
    }

    #[test]
    fn drone_ids_that_would_break_keys_are_refused() {
        for bad in ["", "a/b", "*", "Sim", "x y", "@admin", "$*"] {
            let err = DroneId::new(bad).unwrap_err();
            assert_eq!(err.id, bad);
        }
    }

    #[test]
    fn topic_suffixes_are_unique() {
        let mut suffixes: Vec<_> = ALL_TOPICS.iter().map(|t| t.suffix).collect();
        suffixes.sort_unstable();
        let before = suffixes.len();
        suffixes.dedup();
        assert_eq!(before, suffixes.len());
    }
}
