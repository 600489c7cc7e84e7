//! One drone's bus traffic in, Foxglove channels out.

use std::collections::{BTreeMap, BTreeSet, VecDeque};
use std::sync::Arc;

use foxglove::messages::{CompressedImage, ImageAnnotations, Log, SceneUpdate};
use foxglove::{Channel, Context};
use skyhook_msgs::{
    decode_any, keys, AnyMessage, DecodeError, Phase, PlanPreview, Reference, ReferenceStatus,
    SimCamera,
};

use crate::scene::{self, ImageError, Severity};
use crate::topics;
use crate::views::{
    BusView, CommandView, KeyRate, LatencyView, PayloadView, PlanView, PosteriorView,
    TelemetryView, TruthView,
};

/// Window over which key rates are measured (as `skyhook monitor` does).
pub const RATE_WINDOW_NS: u64 = 2_000_000_000;
/// How often the bus summary (`/bus`) is published.
pub const BUS_SUMMARY_EVERY_NS: u64 = 1_000_000_000;

/// What a message could not be made into.
#[derive(Debug, thiserror::Error)]
pub enum ViewError {
    #[error("{key}: {source}")]
    Decode {
        key: String,
        #[source]
        source: DecodeError,
    },
    #[error("{key}: {source}")]
    Image {
        key: String,
        #[source]
        source: ImageError,
    },
}

#[derive(Default)]
struct KeyStats {
    arrivals_ns: VecDeque<u64>,
    total: u64,
    rejected: u64,
}

/// The channels and what they are drawn from. Feed it messages in arrival order with
/// [`offer`](Self::offer) and nodes' presence with [`node_presence`](Self::node_presence);
/// every `log_time_ns` is nanoseconds since the UNIX epoch (the arrival time live, the
/// recorder's receive time in an export).
pub struct Republisher {
    drone: String,
    jpeg_quality: i32,
    /// Frames closer than this to the last one shown are not encoded (0: every frame).
    image_interval_ns: u64,
    last_image_ns: Option<u64>,
    image: Channel<CompressedImage>,
    annotations: Channel<ImageAnnotations>,
    plan_annotations: Channel<ImageAnnotations>,
    plan: Channel<PlanView>,
    payload: Channel<PayloadView>,
    posterior: Channel<PosteriorView>,
    command: Channel<CommandView>,
    telemetry: Channel<TelemetryView>,
    latency: Channel<LatencyView>,
    truth: Channel<TruthView>,
    scene: Channel<SceneUpdate>,
    bus: Channel<BusView>,
    events: Channel<Log>,
    reference: Option<Reference>,
    /// The image's size by the newest observation (plans are drawn and measured in it).
    image_size_px: Option<(u32, u32)>,
    /// The newest plan, for the next one's tracking error.
    last_plan: Option<PlanPreview>,
    /// The simulated camera, for the frustum.
    camera: Option<SimCamera>,
    keys: BTreeMap<String, KeyStats>,
    alive: BTreeSet<String>,
    next_summary_ns: u64,
}

impl Republisher {
    /// Declares every channel of [`topics::ALL`] on `ctx` for `drone`'s traffic; camera frames
    /// become JPEGs of `jpeg_quality` (1–100), about `max_image_hz` of them a second at most by
    /// their log time (a frame closer than ¾ of the period to the last one shown is skipped;
    /// 0 or less: every frame).
    pub fn new(ctx: &Arc<Context>, drone: &str, jpeg_quality: i32, max_image_hz: f64) -> Self {
        Self {
            drone: drone.to_owned(),
            jpeg_quality: jpeg_quality.clamp(1, 100),
            // Three quarters of the period: frames arrive with jitter, and a 30 Hz camera under
            // a 15 Hz cap must give every other frame, not every third.
            image_interval_ns: if max_image_hz > 0.0 {
                (0.75e9 / max_image_hz) as u64
            } else {
                0
            },
            last_image_ns: None,
            image: ctx.channel_builder(topics::IMAGE).build(),
            annotations: ctx.channel_builder(topics::ANNOTATIONS).build(),
            plan_annotations: ctx.channel_builder(topics::PLAN_ANNOTATIONS).build(),
            plan: ctx.channel_builder(topics::PLAN).build(),
            payload: ctx.channel_builder(topics::PAYLOAD).build(),
            posterior: ctx.channel_builder(topics::POSTERIOR).build(),
            command: ctx.channel_builder(topics::COMMAND).build(),
            telemetry: ctx.channel_builder(topics::TELEMETRY).build(),
            latency: ctx.channel_builder(topics::LATENCY).build(),
            truth: ctx.channel_builder(topics::TRUTH).build(),
            scene: ctx.channel_builder(topics::SCENE).build(),
            bus: ctx.channel_builder(topics::BUS).build(),
            events: ctx.channel_builder(topics::EVENTS).build(),
            reference: None,
            image_size_px: None,
            last_plan: None,
            camera: None,
            keys: BTreeMap::new(),
            alive: BTreeSet::new(),
            next_summary_ns: 0,
        }
    }

    /// Whether anyone (a connected client that subscribed, a file) takes the image: a frame
    /// is only JPEG-encoded when so. Callers that queue frames can drop them early on this.
    pub fn wants_images(&self) -> bool {
        self.image.has_sinks()
    }

    /// One sample received on `skyhook/<drone>/<suffix>`. A sample that does not decode or
    /// validate is counted as rejected on its key and returned as the error; nothing is
    /// published for it.
    pub fn offer(&mut self, suffix: &str, bytes: &[u8], log_time_ns: u64) -> Result<(), ViewError> {
        let stats = self.keys.entry(suffix.to_owned()).or_default();
        stats.total += 1;
        stats.arrivals_ns.push_back(log_time_ns);
        let message = match decode_any(suffix, bytes) {
            Ok(m) => m,
            Err(source) => {
                stats.rejected += 1;
                return Err(ViewError::Decode {
                    key: suffix.to_owned(),
                    source,
                });
            }
        };
        self.publish(suffix, &message, log_time_ns)
    }

    /// A decoded message of `suffix` (an export reads them decoded already).
    pub fn publish(&mut self, suffix: &str, message: &AnyMessage, t: u64) -> Result<(), ViewError> {
        match message {
            AnyMessage::CameraFrame(frame) if suffix == keys::CAMERA_FRAME.suffix => {
                let due = self
                    .last_image_ns
                    .is_none_or(|last| t.saturating_sub(last) >= self.image_interval_ns);
                if due && self.image.has_sinks() {
                    self.last_image_ns = Some(t);
                    let image =
                        scene::compressed_image(frame, self.jpeg_quality).map_err(|source| {
                            ViewError::Image {
                                key: suffix.to_owned(),
                                source,
                            }
                        })?;
                    self.image.log_with_time(&image, t);
                }
            }
            // Vision's debug overlay is not republished (the live view does not subscribe to it;
            // in an export it is counted on the bus summary).
            AnyMessage::CameraFrame(_) => {}
            AnyMessage::PayloadObservation(o) => {
                self.image_size_px = Some((o.image_width, o.image_height));
                self.payload.log_with_time(&PayloadView::of(o), t);
                self.annotations
                    .log_with_time(&scene::annotations(o, self.reference.as_ref()), t);
            }
            AnyMessage::LatentPosterior(p) => {
                self.posterior.log_with_time(&PosteriorView::of(p), t)
            }
            AnyMessage::VelocityCommand(c) => self.command.log_with_time(&CommandView::of(c), t),
            AnyMessage::Telemetry(m) => self.telemetry.log_with_time(&TelemetryView::of(m), t),
            AnyMessage::FrameLatency(l) => self.latency.log_with_time(&LatencyView::of(l), t),
            AnyMessage::SimGroundTruth(g) => {
                self.truth.log_with_time(&TruthView::of(g), t);
                self.scene
                    .log_with_time(&scene::scene(g, self.camera.as_ref()), t);
            }
            AnyMessage::SimCamera(c) => self.camera = Some(c.clone()),
            AnyMessage::PlanPreview(p) => {
                // Drawn in the image vision measured; a plan always follows an observation.
                if let Some(size) = self.image_size_px {
                    self.plan
                        .log_with_time(&PlanView::of(p, self.last_plan.as_ref(), size), t);
                    self.plan_annotations
                        .log_with_time(&scene::plan_annotations(p, size), t);
                }
                self.last_plan = Some(p.clone());
            }
            AnyMessage::Reference(r) if suffix == keys::REFERENCE.suffix => {
                let (severity, text) = reference_event(r);
                self.event(t, severity, suffix, text);
                self.reference = Some(r.clone());
            }
            // A request to change it (`reference/set`): the planner's answer comes on `reference`.
            AnyMessage::Reference(_) => {}
            AnyMessage::PhaseEvent(p) => {
                let what = match p.phase {
                    Phase::PayloadAttached => "payload attached",
                    Phase::PayloadDetached => "payload detached",
                    Phase::Flush => "flush",
                };
                let source = if suffix == keys::SIM_PHASE.suffix {
                    "the simulator's truth"
                } else {
                    "detected"
                };
                self.event(
                    t,
                    Severity::Info,
                    suffix,
                    format!(
                        "{what} at tick {} ({source}, confidence {:.2}: {})",
                        p.tick, p.confidence, p.evidence
                    ),
                );
            }
            AnyMessage::FlightCommand(c) => self.event(
                t,
                Severity::Warning,
                suffix,
                format!("{:?} from {}", c.action, c.sender),
            ),
            AnyMessage::Transition(_) | AnyMessage::Clock(_) => {}
        }
        Ok(())
    }

    /// A node of this drone joined (`present`) or left the bus.
    pub fn node_presence(&mut self, node: &str, present: bool, log_time_ns: u64) {
        let changed = if present {
            self.alive.insert(node.to_owned())
        } else {
            self.alive.remove(node)
        };
        if changed {
            let (severity, what) = if present {
                (Severity::Info, "joined")
            } else {
                (Severity::Warning, "left")
            };
            self.event(
                log_time_ns,
                severity,
                "bus",
                format!("node {node} {what} the bus"),
            );
        }
    }

    /// Publishes the bus summary when one is due at `now_ns` (call it often: once a second
    /// at least).
    pub fn summarise_if_due(&mut self, now_ns: u64) {
        if now_ns < self.next_summary_ns {
            return;
        }
        self.next_summary_ns = now_ns + BUS_SUMMARY_EVERY_NS;
        let summary = self.summary(now_ns);
        self.bus.log_with_time(&summary, now_ns);
    }

    /// The nodes alive and every key's rate over the last [`RATE_WINDOW_NS`] before `now_ns`.
    pub fn summary(&mut self, now_ns: u64) -> BusView {
        let keys = self
            .keys
            .iter_mut()
            .map(|(key, s)| {
                while s
                    .arrivals_ns
                    .front()
                    .is_some_and(|&t| now_ns.saturating_sub(t) > RATE_WINDOW_NS)
                {
                    s.arrivals_ns.pop_front();
                }
                KeyRate {
                    key: key.clone(),
                    rate_hz: s.arrivals_ns.len() as f64 / (RATE_WINDOW_NS as f64 * 1e-9),
                    messages: s.total,
                    rejected: s.rejected,
                }
            })
            .collect();
        BusView {
            drone: self.drone.clone(),
            nodes_alive: self.alive.iter().cloned().collect(),
            keys,
        }
    }

    fn event(&self, t: u64, severity: Severity, name: &str, message: String) {
        self.events
            .log_with_time(&scene::event(t, severity, name, message), t);
    }
}

/// The event line a reference on `reference` makes: a new one followed, or a mission's end
/// (an abort as a warning).
fn reference_event(r: &Reference) -> (Severity, String) {
    match r.status {
        ReferenceStatus::Following => (
            Severity::Info,
            format!(
                "reference {} ({} waypoints from tick {})",
                r.path_name,
                r.waypoints.len(),
                r.start_tick
            ),
        ),
        ReferenceStatus::MissionComplete => (
            Severity::Info,
            format!(
                "mission {} complete at tick {}: holding its last waypoint",
                r.path_name, r.start_tick
            ),
        ),
        ReferenceStatus::MissionAborted => (
            Severity::Warning,
            format!(
                "mission {} aborted at tick {}: holding its last waypoint",
                r.path_name, r.start_tick
            ),
        ),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use skyhook_msgs::{encode, CameraFrame, Header, PixelEncoding};

    /// Counts what reaches an MCAP sink: the image cap keeps every other frame of a 30 Hz
    /// camera at 15 Hz, with arrival jitter, and every frame uncapped.
    fn images_shown(max_image_hz: f64, jitter_ns: i64) -> usize {
        let ctx = Context::new();
        let file = std::env::temp_dir().join(format!(
            "skyhook-view-cap-{}-{max_image_hz}-{jitter_ns}.mcap",
            std::process::id()
        ));
        let writer = ctx.mcap_writer().create_new_buffered_file(&file).unwrap();
        let mut r = Republisher::new(&ctx, "cap", 50, max_image_hz);
        let frame = CameraFrame {
            header: Header::default(),
            tick: 0,
            width: 8,
            height: 8,
            encoding: PixelEncoding::Bgr8,
            stride_bytes: 24,
            data: vec![128; 192],
        };
        let bytes = encode(&frame).unwrap();
        for k in 0..30i64 {
            let jitter = if k % 2 == 0 { jitter_ns } else { -jitter_ns };
            let t = (1_000_000_000 + k * 33_333_333 + jitter) as u64;
            r.offer("camera/frame", &bytes, t).unwrap();
        }
        drop(r);
        writer.close().unwrap();
        let data = std::fs::read(&file).unwrap();
        let _ = std::fs::remove_file(&file);
        mcap::MessageStream::new(&data)
            .unwrap()
            .filter(|m| m.as_ref().unwrap().channel.topic == topics::IMAGE)
            .count()
    }

    #[test]
    fn the_image_cap_halves_a_30_hz_camera_at_15_hz_and_keeps_every_frame_uncapped() {
        assert_eq!(images_shown(0.0, 0), 30);
        assert_eq!(images_shown(15.0, 0), 15);
        assert_eq!(images_shown(15.0, 4_000_000), 15);
        assert_eq!(images_shown(30.0, 4_000_000), 30);
    }
}
