//! The message types. Field order is the wire layout: append-only within a schema version is
//! *not* safe with postcard, so any change here bumps [`crate::SCHEMA_VERSION`] and
//! `schemas/messages.toml`.
//!
//! Axes, everywhere on the bus: the world frame is right-handed with `x` to the drone's right
//! as the external camera sees it (image u grows with x), `y` away from the camera (the
//! payload's apparent area shrinks with y) and `z` up (image v shrinks with z).
//! A velocity's `x_mps`, `y_mps`, `z_mps` are the Tello's `rc` a (left/right), b
//! (forward/back) and c (up/down) axes.

use serde::{Deserialize, Serialize};

use crate::validate::{all_finite, finite, length_within, InvalidField, Validate};
use crate::{Message, SCHEMA_VERSION};

/// When a message was made, on both clocks.
#[derive(Serialize, Deserialize, Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Stamp {
    /// Publishing host's system clock, nanoseconds since the UNIX epoch.
    pub wall_time_ns: u64,
    /// The deployment's clock: simulation time in simulation-time mode, nanoseconds since the
    /// node's clock started in wall-clock mode.
    pub sim_time_ns: u64,
}

/// First field of every message.
#[derive(Serialize, Deserialize, Debug, Clone, Copy, PartialEq, Eq)]
pub struct Header {
    /// [`SCHEMA_VERSION`] of the sender.
    pub schema_version: u16,
    /// Per-publisher sequence number, starting at 0; a gap means lost messages.
    pub seq: u64,
    pub stamp: Stamp,
}

impl Default for Header {
    fn default() -> Self {
        Self {
            schema_version: SCHEMA_VERSION,
            seq: 0,
            stamp: Stamp::default(),
        }
    }
}

/// Pixel layout of a [`CameraFrame`].
#[derive(Serialize, Deserialize, Debug, Clone, Copy, PartialEq, Eq)]
pub enum PixelEncoding {
    /// 8-bit blue, green, red (OpenCV's `CV_8UC3`).
    Bgr8,
    /// 8-bit grey (`CV_8UC1`).
    Mono8,
}

impl PixelEncoding {
    pub fn bytes_per_pixel(self) -> u32 {
        match self {
            PixelEncoding::Bgr8 => 3,
            PixelEncoding::Mono8 => 1,
        }
    }
}

/// Largest frame side accepted, to bound what a peer can make a receiver allocate.
pub const MAX_FRAME_SIDE_PX: u32 = 4096;

/// One uncompressed camera image.
#[derive(Serialize, Deserialize, Debug, Clone, PartialEq)]
pub struct CameraFrame {
    pub header: Header,
    /// Control tick the frame was taken in (simulation time); 0 on a free-running camera.
    pub tick: u64,
    pub width: u32,
    pub height: u32,
    pub encoding: PixelEncoding,
    /// Bytes from the start of one row to the next.
    pub stride_bytes: u32,
    #[serde(with = "serde_bytes")]
    pub data: Vec<u8>,
}

impl Validate for CameraFrame {
    fn validate(&self) -> Result<(), InvalidField> {
        for (field, side) in [("width", self.width), ("height", self.height)] {
            if side == 0 || side > MAX_FRAME_SIDE_PX {
                return Err(InvalidField::new(
                    field,
                    format!("{side} px outside 1..={MAX_FRAME_SIDE_PX}"),
                ));
            }
        }
        let row = self.width * self.encoding.bytes_per_pixel();
        if self.stride_bytes < row {
            return Err(InvalidField::new(
                "stride_bytes",
                format!(
                    "{} is shorter than a row of {} {:?} pixels ({row} bytes)",
                    self.stride_bytes, self.width, self.encoding
                ),
            ));
        }
        let expected = self.stride_bytes as usize * self.height as usize;
        if self.data.len() != expected {
            return Err(InvalidField::new(
                "data",
                format!(
                    "{} bytes, but stride {} x height {} needs {expected}",
                    self.data.len(),
                    self.stride_bytes,
                    self.height
                ),
            ));
        }
        Ok(())
    }
}

/// The payload's state as the models see it: the authors' normalised image coordinates.
#[derive(Serialize, Deserialize, Debug, Clone, Copy, PartialEq, Default)]
pub struct PayloadState {
    /// Blob centre column divided by the image width.
    pub u_frac: f64,
    /// Blob centre row divided by the image height.
    pub v_frac: f64,
    /// Blob area in pixels divided by width x height.
    pub area_frac: f64,
}

impl PayloadState {
    pub fn to_array(self) -> [f64; 3] {
        [self.u_frac, self.v_frac, self.area_frac]
    }

    pub fn from_array([u_frac, v_frac, area_frac]: [f64; 3]) -> Self {
        Self {
            u_frac,
            v_frac,
            area_frac,
        }
    }
}

impl Validate for PayloadState {
    fn validate(&self) -> Result<(), InvalidField> {
        finite("u_frac", self.u_frac)?;
        finite("v_frac", self.v_frac)?;
        finite("area_frac", self.area_frac)?;
        if self.area_frac < 0.0 {
            return Err(InvalidField::new(
                "area_frac",
                format!("must not be negative, got {}", self.area_frac),
            ));
        }
        Ok(())
    }
}

/// What the vision node saw of the payload in one frame.
#[derive(Serialize, Deserialize, Debug, Clone, PartialEq)]
pub struct PayloadObservation {
    pub header: Header,
    /// Tick of the frame this observation was made from.
    pub tick: u64,
    /// `header.seq` of that frame.
    pub frame_seq: u64,
    /// `header.stamp` of that frame, so a consumer knows the observation's age.
    pub frame_stamp: Stamp,
    /// False when the tracker has no trustworthy payload position; `state` is then meaningless.
    pub valid: bool,
    pub state: PayloadState,
    /// Blob centre, pixels from the left edge.
    pub u_px: f64,
    /// Blob centre, pixels from the top edge.
    pub v_px: f64,
    /// Blob area in square pixels.
    pub area_px2: f64,
    pub image_width: u32,
    pub image_height: u32,
}

impl Validate for PayloadObservation {
    fn validate(&self) -> Result<(), InvalidField> {
        self.state.validate().map_err(|e| e.within("state"))?;
        finite("u_px", self.u_px)?;
        finite("v_px", self.v_px)?;
        finite("area_px2", self.area_px2)
    }
}

/// A 3-D velocity in the world frame described at the top of this module.
#[derive(Serialize, Deserialize, Debug, Clone, Copy, PartialEq, Default)]
pub struct Velocity3 {
    /// Lateral, positive to the right as the camera sees the drone (Tello rc a).
    pub x_mps: f64,
    /// Depth, positive away from the camera (Tello rc b, forward).
    pub y_mps: f64,
    /// Vertical, positive up (Tello rc c).
    pub z_mps: f64,
}

impl Velocity3 {
    pub const ZERO: Velocity3 = Velocity3 {
        x_mps: 0.0,
        y_mps: 0.0,
        z_mps: 0.0,
    };

    pub fn to_array(self) -> [f64; 3] {
        [self.x_mps, self.y_mps, self.z_mps]
    }

    pub fn from_array([x_mps, y_mps, z_mps]: [f64; 3]) -> Self {
        Self {
            x_mps,
            y_mps,
            z_mps,
        }
    }
}

impl Validate for Velocity3 {
    fn validate(&self) -> Result<(), InvalidField> {
        finite("x_mps", self.x_mps)?;
        finite("y_mps", self.y_mps)?;
        finite("z_mps", self.z_mps)
    }
}

/// One earlier control step, for models that condition on history.
#[derive(Serialize, Deserialize, Debug, Clone, Copy, PartialEq, Default)]
pub struct HistoryStep {
    pub state: PayloadState,
    pub action: Velocity3,
}

/// Longest history a transition may carry.
pub const MAX_HISTORY_STEPS: usize = 32;

/// One control step as the learner sees it: (s_t, a_t, s_{t+1}) and what came before.
#[derive(Serialize, Deserialize, Debug, Clone, PartialEq)]
pub struct Transition {
    pub header: Header,
    /// Tick t of `state` and `action`; `next_state` was observed at tick t + 1.
    pub tick: u64,
    pub state: PayloadState,
    pub action: Velocity3,
    pub next_state: PayloadState,
    /// Steps t-1, t-2, ... (most recent first), as many as the planner keeps.
    pub history: Vec<HistoryStep>,
}

impl Validate for Transition {
    fn validate(&self) -> Result<(), InvalidField> {
        self.state.validate().map_err(|e| e.within("state"))?;
        self.action.validate().map_err(|e| e.within("action"))?;
        self.next_state
            .validate()
            .map_err(|e| e.within("next_state"))?;
        length_within("history", self.history.len(), 0, MAX_HISTORY_STEPS)?;
        for (i, step) in self.history.iter().enumerate() {
            let at = format!("history[{i}]");
            step.state
                .validate()
                .map_err(|e| e.within(&format!("{at}.state")))?;
            step.action
                .validate()
                .map_err(|e| e.within(&format!("{at}.action")))?;
        }
        Ok(())
    }
}

/// Largest latent dimension accepted.
pub const MAX_LATENT_DIM: usize = 64;

/// The adapter's current belief over the dynamics variable z: N(mean, diag(variance)).
#[derive(Serialize, Deserialize, Debug, Clone, PartialEq)]
pub struct LatentPosterior {
    pub header: Header,
    /// Tick of the newest transition the adapter has taken in (kept across a flush, so a
    /// simulation-time planner can tell the posterior answering its last transition); 0
    /// before any.
    pub tick: u64,
    pub mean: Vec<f64>,
    /// Diagonal of Σ; every entry > 0.
    pub variance: Vec<f64>,
    /// Transitions in the test-time data set behind this posterior.
    pub transitions_used: u32,
    /// Evidence lower bound of the posterior on those transitions (nats); 0 at the prior.
    pub elbo: f64,
    /// Gradient steps taken since the last reset to the prior.
    pub steps: u64,
}

impl Validate for LatentPosterior {
    fn validate(&self) -> Result<(), InvalidField> {
        length_within("mean", self.mean.len(), 1, MAX_LATENT_DIM)?;
        if self.variance.len() != self.mean.len() {
            return Err(InvalidField::new(
                "variance",
                format!(
                    "{} entries for a mean of {}",
                    self.variance.len(),
                    self.mean.len()
                ),
            ));
        }
        all_finite("mean", &self.mean)?;
        all_finite("variance", &self.variance)?;
        if let Some(i) = self.variance.iter().position(|v| *v <= 0.0) {
            return Err(InvalidField::new(
                format!("variance[{i}]"),
                format!("must be positive, got {}", self.variance[i]),
            ));
        }
        finite("elbo", self.elbo)
    }
}

/// Longest time-to-live a velocity command may ask for.
pub const MAX_COMMAND_TTL_MS: u32 = 5_000;

/// A velocity set-point for the drone's inner loop.
#[derive(Serialize, Deserialize, Debug, Clone, PartialEq)]
pub struct VelocityCommand {
    pub header: Header,
    /// Control tick the command was planned for.
    pub tick: u64,
    pub velocity: Velocity3,
    /// Yaw rate, positive counter-clockwise seen from above (Tello rc d, negated).
    pub yaw_rate_radps: f64,
    /// The command must not be acted on later than this many milliseconds after
    /// `header.stamp`; after that the drone hovers.
    pub ttl_ms: u32,
    /// Who sent it (a node's name and its bus session, e.g. `planner/5f1c0e2a`): the drone
    /// follows one sender at a time (see [`FlightAction::TakeControl`]).
    pub sender: String,
}

impl Validate for VelocityCommand {
    fn validate(&self) -> Result<(), InvalidField> {
        self.velocity.validate().map_err(|e| e.within("velocity"))?;
        finite("yaw_rate_radps", self.yaw_rate_radps)?;
        if self.ttl_ms == 0 || self.ttl_ms > MAX_COMMAND_TTL_MS {
            return Err(InvalidField::new(
                "ttl_ms",
                format!("{} outside 1..={MAX_COMMAND_TTL_MS}", self.ttl_ms),
            ));
        }
        sender_name(&self.sender)
    }
}

/// Longest sender name a command may carry.
pub const MAX_SENDER_BYTES: usize = 64;

/// A command's sender: 1..=[`MAX_SENDER_BYTES`] bytes of printable text (it is named in logs).
fn sender_name(sender: &str) -> Result<(), InvalidField> {
    length_within("sender", sender.len(), 1, MAX_SENDER_BYTES)?;
    if sender.chars().any(char::is_control) {
        return Err(InvalidField::new("sender", "contains a control character"));
    }
    Ok(())
}

/// Discrete flight actions.
#[derive(Serialize, Deserialize, Debug, Clone, Copy, PartialEq, Eq)]
pub enum FlightAction {
    Takeoff,
    Land,
    /// Motors off at once, wherever the drone is.
    Emergency,
    /// Open the external detacher: drop the payload.
    ReleasePayload,
    /// The sender becomes the drone's one commander at once: velocity commands from anyone
    /// else are refused until it releases control or falls silent past its commands' TTL.
    TakeControl,
    /// The sender, if it is the commander, gives control up: the drone hovers, and the next
    /// sender heard takes over.
    ReleaseControl,
}

#[derive(Serialize, Deserialize, Debug, Clone, PartialEq)]
pub struct FlightCommand {
    pub header: Header,
    pub action: FlightAction,
    /// Who sent it, as in [`VelocityCommand::sender`].
    pub sender: String,
}

impl Validate for FlightCommand {
    fn validate(&self) -> Result<(), InvalidField> {
        sender_name(&self.sender)
    }
}

/// Most waypoints one reference message may carry.
pub const MAX_REFERENCE_WAYPOINTS: usize = 4096;

/// Where the payload should be: waypoints one control step apart.
#[derive(Serialize, Deserialize, Debug, Clone, PartialEq)]
pub struct Reference {
    pub header: Header,
    /// Human-readable name of the path (`circle`, `square`, `figure8`, `waypoints`, `live`), of
    /// a mission's leg (`<mission>/<leg>`), or of the mission once it is over (`<mission>`).
    pub path_name: String,
    /// Tick at which `waypoints[0]` applies; 0 = "once the first waypoint is reached".
    pub start_tick: u64,
    pub waypoints: Vec<PayloadState>,
    /// Whether this is a reference being followed or the end of a mission.
    pub status: ReferenceStatus,
}

/// What a [`Reference`] is: one being followed, or the point a finished mission holds.
#[derive(Serialize, Deserialize, Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum ReferenceStatus {
    /// A path, waypoints, or a mission's leg, being followed.
    #[default]
    Following,
    /// The mission's last leg ended as it should; the planner holds its last waypoint.
    MissionComplete,
    /// A leg's end did not come within its timeout; the planner holds its last waypoint.
    MissionAborted,
}

impl ReferenceStatus {
    /// Whether the mission is over (complete or aborted).
    pub fn mission_over(self) -> bool {
        self != Self::Following
    }
}

impl Validate for Reference {
    fn validate(&self) -> Result<(), InvalidField> {
        length_within("path_name", self.path_name.len(), 1, 64)?;
        length_within(
            "waypoints",
            self.waypoints.len(),
            1,
            MAX_REFERENCE_WAYPOINTS,
        )?;
        for (i, w) in self.waypoints.iter().enumerate() {
            w.validate()
                .map_err(|e| e.within(&format!("waypoints[{i}]")))?;
        }
        Ok(())
    }
}

/// A change of task phase; the adapter flushes its test-time data on every one.
#[derive(Serialize, Deserialize, Debug, Clone, Copy, PartialEq, Eq)]
pub enum Phase {
    PayloadAttached,
    PayloadDetached,
    /// Forget the test-time data without a physical change (e.g. a new episode).
    Flush,
}

/// Longest [`PhaseEvent::evidence`], bytes.
pub const MAX_PHASE_EVIDENCE_BYTES: usize = 256;

/// A phase change: decided from the camera by vision's phase detector (on `phase`), or the
/// simulator's own record of what its physics did (on `sim/phase`, for scoring only).
#[derive(Serialize, Deserialize, Debug, Clone, PartialEq)]
pub struct PhaseEvent {
    pub header: Header,
    /// Tick of the frame the change was decided on (a detector), or of the control period
    /// whose physics it happened in (the simulator).
    pub tick: u64,
    pub phase: Phase,
    /// How sure the publisher is, 0..=1: the share of the detector's recent frames that show
    /// the new phase; 1 for the simulator and an operator.
    pub confidence: f64,
    /// What the decision rests on, for people and logs: at most
    /// [`MAX_PHASE_EVIDENCE_BYTES`] bytes of UTF-8.
    pub evidence: String,
}

impl Validate for PhaseEvent {
    fn validate(&self) -> Result<(), InvalidField> {
        if !(self.confidence.is_finite() && (0.0..=1.0).contains(&self.confidence)) {
            return Err(InvalidField::new(
                "confidence",
                format!("{} is not within 0..=1", self.confidence),
            ));
        }
        length_within("evidence", self.evidence.len(), 0, MAX_PHASE_EVIDENCE_BYTES)
    }
}

/// How long one decoded video frame took to reach the bus (the Tello's own camera).
#[derive(Serialize, Deserialize, Debug, Clone, Copy, PartialEq)]
pub struct FrameLatency {
    pub header: Header,
    /// Frames decoded since the stream (re)opened, counting from 1.
    pub frame: u64,
    /// From the first datagram of the frame's picture reaching this host to its decoded image
    /// being handed to the bus.
    pub latency_ms: f64,
    /// Pictures given up on so far because the decoder fell behind or dropped them.
    pub resynchronised: u64,
}

impl Validate for FrameLatency {
    fn validate(&self) -> Result<(), InvalidField> {
        if !(self.latency_ms.is_finite() && self.latency_ms >= 0.0) {
            return Err(InvalidField::new(
                "latency_ms",
                format!("{} is not a finite, non-negative duration", self.latency_ms),
            ));
        }
        Ok(())
    }
}

/// State of the link to the drone.
#[derive(Serialize, Deserialize, Debug, Clone, Copy, PartialEq, Eq)]
pub enum LinkState {
    /// The drone is the simulator.
    Simulated,
    Connected,
    /// No state packet within the bridge's timeout.
    Lost,
}

/// What the drone reports about itself (the Tello state string, or the simulator's equivalent).
#[derive(Serialize, Deserialize, Debug, Clone, PartialEq)]
pub struct Telemetry {
    pub header: Header,
    pub link: LinkState,
    pub flying: bool,
    pub pitch_deg: f64,
    pub roll_deg: f64,
    pub yaw_deg: f64,
    pub velocity: Velocity3,
    /// Height above the take-off point (Tello `h`).
    pub height_m: f64,
    /// Time-of-flight sensor distance to the floor (Tello `tof`).
    pub tof_m: f64,
    pub flight_time_s: f64,
    pub battery_pct: u8,
    pub temperature_c: f64,
}

impl Validate for Telemetry {
    fn validate(&self) -> Result<(), InvalidField> {
        finite("pitch_deg", self.pitch_deg)?;
        finite("roll_deg", self.roll_deg)?;
        finite("yaw_deg", self.yaw_deg)?;
        self.velocity.validate().map_err(|e| e.within("velocity"))?;
        finite("height_m", self.height_m)?;
        finite("tof_m", self.tof_m)?;
        finite("flight_time_s", self.flight_time_s)?;
        finite("temperature_c", self.temperature_c)?;
        if self.battery_pct > 100 {
            return Err(InvalidField::new(
                "battery_pct",
                format!("{} > 100", self.battery_pct),
            ));
        }
        Ok(())
    }
}

/// The payload's exact projection into the camera, computed by the simulator.
#[derive(Serialize, Deserialize, Debug, Clone, Copy, PartialEq, Default)]
pub struct PayloadProjection {
    /// False when the payload's centre is outside the image or behind the camera.
    pub in_view: bool,
    pub u_px: f64,
    pub v_px: f64,
    /// Area of the payload's image disc, square pixels.
    pub area_px2: f64,
    pub state: PayloadState,
}

/// Everything the simulator knows at one instant; for tests, scoring and plots only.
#[derive(Serialize, Deserialize, Debug, Clone, PartialEq)]
pub struct SimGroundTruth {
    pub header: Header,
    pub tick: u64,
    /// `header.seq` of the camera frame published at this instant (a camera with capture
    /// latency shows in it the scene of that much earlier; this message is the world now).
    pub frame_seq: u64,
    pub drone_position_m: [f64; 3],
    pub drone_velocity_mps: [f64; 3],
    /// The tracked body's centre: the first payload, or the magnet when the scenario tracks it.
    pub payload_position_m: [f64; 3],
    pub payload_velocity_mps: [f64; 3],
    pub cable_length_m: f64,
    pub cable_taut: bool,
    /// Whether the first payload hangs from the magnet (false while it rests or falls).
    pub payload_attached: bool,
    pub projection: PayloadProjection,
}

impl Validate for SimGroundTruth {
    fn validate(&self) -> Result<(), InvalidField> {
        all_finite("drone_position_m", &self.drone_position_m)?;
        all_finite("drone_velocity_mps", &self.drone_velocity_mps)?;
        all_finite("payload_position_m", &self.payload_position_m)?;
        all_finite("payload_velocity_mps", &self.payload_velocity_mps)?;
        finite("cable_length_m", self.cable_length_m)?;
        finite("projection.u_px", self.projection.u_px)?;
        finite("projection.v_px", self.projection.v_px)?;
        finite("projection.area_px2", self.projection.area_px2)?;
        self.projection
            .state
            .validate()
            .map_err(|e| e.within("projection.state"))
    }
}

/// The simulator's clock, published once per control tick in simulation-time mode.
/// The time itself is `header.stamp.sim_time_ns`.
#[derive(Serialize, Deserialize, Debug, Clone, PartialEq)]
pub struct Clock {
    pub header: Header,
    pub tick: u64,
    pub control_period_ns: u64,
}

impl Validate for Clock {
    fn validate(&self) -> Result<(), InvalidField> {
        if self.control_period_ns == 0 {
            return Err(InvalidField::new("control_period_ns", "must be positive"));
        }
        Ok(())
    }
}

/// Longest horizon a [`PlanPreview`] may carry, steps.
pub const MAX_PLAN_HORIZON: usize = 256;

/// What the planner decided at one tick, for people watching (the view draws it on the
/// image): the goals of its horizon and where its controller expects the payload to go.
/// Published after the tick's command, only at ticks planned from a fresh observation.
#[derive(Serialize, Deserialize, Debug, Clone, PartialEq)]
pub struct PlanPreview {
    pub header: Header,
    pub tick: u64,
    /// `header.stamp` of the camera frame whose observation the plan starts from.
    pub frame_stamp: Stamp,
    /// The observed state the plan starts from.
    pub state: PayloadState,
    /// The reference points of the horizon: `goals[0]` is this tick's goal, which the next
    /// state is scored against (as the experiments score tracking); `goals[k]` is the goal of
    /// `predicted[k]`.
    pub goals: Vec<PayloadState>,
    /// The controller's expectation of the chosen action sequence: `predicted[k]` is the state
    /// `k + 1` control steps ahead. For the learned models the ensemble's mean prediction with
    /// the dynamics variable at the posterior mean; for the oracle the simulator's physics,
    /// ending where the payload would leave the view. Empty for controllers that predict
    /// nothing (PID, random).
    pub predicted: Vec<PayloadState>,
}

impl Validate for PlanPreview {
    fn validate(&self) -> Result<(), InvalidField> {
        self.state.validate().map_err(|e| e.within("state"))?;
        length_within("goals", self.goals.len(), 1, MAX_PLAN_HORIZON)?;
        length_within("predicted", self.predicted.len(), 0, self.goals.len())?;
        for (name, states) in [("goals", &self.goals), ("predicted", &self.predicted)] {
            for (i, s) in states.iter().enumerate() {
                s.validate()
                    .map_err(|e| e.within(&format!("{name}[{i}]")))?;
            }
        }
        Ok(())
    }
}

/// The simulated camera (simulated deployments only), for viewers: where it is and what it
/// sees. Published when the simulator starts and once a second of simulation time after.
#[derive(Serialize, Deserialize, Debug, Clone, PartialEq)]
pub struct SimCamera {
    pub header: Header,
    pub width_px: u32,
    pub height_px: u32,
    pub fx_px: f64,
    pub fy_px: f64,
    pub cx_px: f64,
    pub cy_px: f64,
    /// The optical centre in the world frame, metres.
    pub position_m: [f64; 3],
    /// The camera's orientation in the world frame, a unit quaternion `[x, y, z, w]` taking
    /// camera-frame vectors to world-frame ones; the camera frame is OpenCV's (x right, y down,
    /// z along the optical axis).
    pub orientation_xyzw: [f64; 4],
}

impl Validate for SimCamera {
    fn validate(&self) -> Result<(), InvalidField> {
        for (field, side) in [("width_px", self.width_px), ("height_px", self.height_px)] {
            if side == 0 {
                return Err(InvalidField::new(field, "the image must not be empty"));
            }
        }
        for (field, f) in [("fx_px", self.fx_px), ("fy_px", self.fy_px)] {
            if !(f.is_finite() && f > 0.0) {
                return Err(InvalidField::new(
                    field,
                    format!("must be positive, got {f}"),
                ));
            }
        }
        finite("cx_px", self.cx_px)?;
        finite("cy_px", self.cy_px)?;
        all_finite("position_m", &self.position_m)?;
        all_finite("orientation_xyzw", &self.orientation_xyzw)?;
        let norm = self
            .orientation_xyzw
            .iter()
            .map(|q| q * q)
            .sum::<f64>()
            .sqrt();
        if (norm - 1.0).abs() > 1e-6 {
            return Err(InvalidField::new(
                "orientation_xyzw",
                format!("must be a unit quaternion, its norm is {norm}"),
            ));
        }
        Ok(())
    }
}

macro_rules! impl_message {
    ($($ty:ident),* $(,)?) => {
        $(
            impl Message for $ty {
                const NAME: &'static str = stringify!($ty);
                fn header(&self) -> &Header {
                    &self.header
                }
                fn header_mut(&mut self) -> &mut Header {
                    &mut self.header
                }
            }
        )*
    };
}

impl_message!(
    CameraFrame,
    PayloadObservation,
    Transition,
    LatentPosterior,
    VelocityCommand,
    FlightCommand,
    Reference,
    PhaseEvent,
    Telemetry,
    FrameLatency,
    SimGroundTruth,
    Clock,
    PlanPreview,
    SimCamera,
);
