//! One observation per camera frame, on `skyhook/<drone>/state`.

use anyhow::Context;
use opencv::core::Mat;
use skyhook_bus::{Bus, Delivery, Publisher, TypedSubscriber};
use skyhook_msgs::keys::{CAMERA_DEBUG, CAMERA_FRAME, PHASE, STATE};
use skyhook_msgs::{CameraFrame, Header, PayloadObservation, PayloadState, PhaseEvent};

use crate::annotate::annotate;
use crate::gating::{Gated, GatingConfig, StableTrack};
use crate::phase::{FrameBlobs, PhaseDetector, PhaseDetectorConfig};
use crate::tracker::{Blob, TrackError, Tracker, TrackerConfig};
use skyhook_frames::capture::{CaptureSource, SourceError, SourceSpec};
use skyhook_frames::mat_to_frame;

/// An OpenCV copy of a bus frame, as the tracker takes it.
pub fn frame_as_mat(frame: &CameraFrame) -> Result<Mat, TrackError> {
    Ok(skyhook_frames::frame_to_mat(frame)?)
}

/// The observation of one frame: the blob if there is one, invalid otherwise.
pub fn observe(frame: &CameraFrame, blob: Option<Blob>) -> PayloadObservation {
    let (w, h) = (f64::from(frame.width), f64::from(frame.height));
    let (valid, u_px, v_px, area_px2) = match blob {
        Some(b) => (true, b.u_px, b.v_px, b.area_px2),
        None => (false, 0.0, 0.0, 0.0),
    };
    PayloadObservation {
        header: Header::default(),
        tick: frame.tick,
        frame_seq: frame.header.seq,
        frame_stamp: frame.header.stamp,
        valid,
        state: PayloadState {
            u_frac: u_px / w,
            v_frac: v_px / h,
            area_frac: area_px2 / (w * h),
        },
        u_px,
        v_px,
        area_px2,
        image_width: frame.width,
        image_height: frame.height,
    }
}

/// Where the node's frames come from and what else it publishes.
#[derive(Debug, Clone)]
pub struct VisionOptions {
    pub source: SourceSpec,
    pub gating: GatingConfig,
    /// Publish annotated frames on `camera/debug`.
    pub debug_frames: bool,
    /// With a `VideoCapture` source, also publish its frames on `camera/frame`.
    pub publish_frames: bool,
}

impl Default for VisionOptions {
    fn default() -> Self {
        Self {
            source: SourceSpec::Bus,
            gating: GatingConfig::default(),
            debug_frames: false,
            publish_frames: false,
        }
    }
}

/// Detection then gating, frame after frame.
pub struct Pipeline {
    pub tracker: Tracker,
    pub gate: StableTrack,
}

impl Pipeline {
    pub fn new(tracker: Tracker, gating: GatingConfig) -> Self {
        Self {
            tracker,
            gate: StableTrack::new(gating),
        }
    }

    /// The gated observation of one frame. A frame that cannot be tracked counts as one
    /// without a payload.
    pub fn process(
        &mut self,
        frame: &CameraFrame,
        mat: Result<&Mat, &TrackError>,
    ) -> (PayloadObservation, Gated, Option<String>) {
        let (detection, error) = match mat {
            Ok(m) => match self.tracker.detect(m) {
                Ok(d) => (d, None),
                Err(e) => (None, Some(e.to_string())),
            },
            Err(e) => (None, Some(e.to_string())),
        };
        let gated = self.gate.update(detection);
        (observe(frame, gated.blob()), gated, error)
    }
}

/// The cargo's tracker and the phase detector that watches it beside the magnet; from a
/// TOML file with a `[tracker]` table (as `--tracker`'s) and a `[detector]` table
/// ([`PhaseDetectorConfig`]).
#[derive(Debug, Clone, PartialEq, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CargoConfig {
    pub tracker: TrackerConfig,
    #[serde(default)]
    pub detector: PhaseDetectorConfig,
}

/// Detects pick-ups and releases from the magnet's and the cargo's blobs.
pub struct CargoWatch {
    tracker: Tracker,
    detector: PhaseDetector,
    untrackable: u64,
}

impl CargoWatch {
    pub fn new(config: CargoConfig) -> anyhow::Result<Self> {
        config
            .detector
            .validate()
            .map_err(|e| anyhow::anyhow!("cargo detector settings: {e}"))?;
        Ok(Self {
            tracker: Tracker::new(config.tracker)?,
            detector: PhaseDetector::new(config.detector),
            untrackable: 0,
        })
    }

    /// The phase event `frame` completes, if any; `magnet` is the tracker that has just
    /// looked at the frame, `gated` the magnet's track this frame.
    pub fn watch(
        &mut self,
        frame: &CameraFrame,
        mat: Result<&Mat, &TrackError>,
        magnet: &Tracker,
        gated: &Gated,
    ) -> Option<PhaseEvent> {
        let cargo = match mat.map(|m| self.tracker.detect_after(magnet, m)) {
            Ok(Ok(blob)) => blob,
            // The frame itself could not be read: the magnet's pipeline has said so already.
            Err(_) => return None,
            Ok(Err(e)) => {
                self.untrackable += 1;
                if self.untrackable % 100 == 1 {
                    tracing::warn!(frame = frame.header.seq, "cannot track the cargo: {e}");
                }
                return None;
            }
        };
        let magnet = match gated {
            Gated::Tracked(b) => Some(*b),
            Gated::Held(_) | Gated::Invalid => None,
        };
        let detection = self.detector.update(&FrameBlobs {
            magnet,
            cargo,
            image_width_px: f64::from(frame.width),
            image_height_px: f64::from(frame.height),
        })?;
        tracing::info!(
            tick = frame.tick,
            frame = frame.header.seq,
            phase = ?detection.phase,
            confidence = detection.confidence,
            "{}",
            detection.evidence
        );
        Some(PhaseEvent {
            header: Header::default(),
            tick: frame.tick,
            phase: detection.phase,
            confidence: detection.confidence,
            evidence: detection.evidence,
        })
    }
}

/// Tracks every frame of the source until `shutdown`; with `cargo`, also decides from each
/// frame whether the magnet holds the cargo, and publishes each change on `phase` before the
/// frame's observation (so a subscriber that has a frame's observation has its phase event).
pub async fn run(
    bus: Bus,
    tracker: Tracker,
    cargo: Option<CargoWatch>,
    options: VisionOptions,
    shutdown: impl std::future::Future<Output = ()>,
) -> anyhow::Result<()> {
    let mut tracking = Tracking::declare(&bus, tracker, cargo, &options).await?;
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let mut frames = Frames::open(&bus, &options, stop.clone()).await?;
    tokio::pin!(shutdown);
    loop {
        let frame = tokio::select! {
            f = frames.next() => match f {
                Some(f) => f,
                None => break,
            },
            _ = &mut shutdown => break,
        };
        if tracking.on_frame(frame).await? && tracking.tracked.is_multiple_of(300) {
            let (tracked, rejected) = (tracking.tracked, frames.rejected());
            tracing::info!(tracked, rejected, "frames tracked");
        }
    }
    stop.store(true, std::sync::atomic::Ordering::SeqCst);
    if let Some(handle) = frames.capture {
        let _ = handle.await;
    }
    bus.close().await;
    Ok(())
}

/// Where the frames come from: the bus, or a capture thread (a webcam, a file, a stream)
/// feeding a channel.
struct Frames {
    bus: Option<TypedSubscriber<CameraFrame>>,
    captured: tokio::sync::mpsc::Receiver<CameraFrame>,
    capture: Option<tokio::task::JoinHandle<()>>,
}

impl Frames {
    async fn open(
        bus: &Bus,
        options: &VisionOptions,
        stop: std::sync::Arc<std::sync::atomic::AtomicBool>,
    ) -> anyhow::Result<Self> {
        let (frames_tx, captured) = tokio::sync::mpsc::channel::<CameraFrame>(4);
        let mut frames = Self {
            bus: None,
            captured,
            capture: None,
        };
        match &options.source {
            SourceSpec::Bus => {
                let subscriber = bus
                    .subscriber(CAMERA_FRAME, Delivery::Fifo { capacity: 64 })
                    .await;
                frames.bus = Some(subscriber.context("subscribing to camera frames")?);
            }
            SourceSpec::BusOf(camera) => {
                let subscriber = bus
                    .subscriber_of(camera, CAMERA_FRAME, Delivery::Fifo { capacity: 64 })
                    .await;
                frames.bus = Some(
                    subscriber
                        .with_context(|| format!("subscribing to {camera}'s camera frames"))?,
                );
            }
            spec => {
                let republish = if options.publish_frames {
                    Some(bus.lossy_publisher(CAMERA_FRAME).await?)
                } else {
                    None
                };
                let clock = bus.clock().clone();
                frames.capture = Some(spawn_capture(
                    spec.clone(),
                    frames_tx,
                    clock,
                    republish,
                    stop,
                ));
            }
        }
        Ok(frames)
    }

    /// The next frame; `None` once the source has ended.
    async fn next(&mut self) -> Option<CameraFrame> {
        match &mut self.bus {
            Some(subscriber) => subscriber.recv().await.map(|f| f.message),
            None => self.captured.recv().await,
        }
    }

    /// Frames from the bus refused by the decoder so far.
    fn rejected(&self) -> u64 {
        self.bus.as_ref().map(|f| f.stats().rejected()).unwrap_or(0)
    }
}

/// The per-frame work and what it publishes: the observation, the phase events (with a
/// cargo to watch), the annotated debug frame (`--debug-frames`).
struct Tracking {
    state: Publisher<PayloadObservation>,
    phase: Option<Publisher<PhaseEvent>>,
    debug: Option<Publisher<CameraFrame>>,
    pipeline: Pipeline,
    cargo: Option<CargoWatch>,
    clock: skyhook_bus::Clock,
    tracked: u64,
    untrackable: u64,
    /// The stamp of the last frame tracked and what was published for it: in simulation time
    /// the sim publishes a tick's frame again when its command is late (a message may have
    /// been lost), and the repeat is answered with the same observation, not tracked a second
    /// time (the track's consistency count would then depend on how often frames were resent).
    last: Option<(skyhook_msgs::Stamp, PayloadObservation)>,
}

impl Tracking {
    async fn declare(
        bus: &Bus,
        tracker: Tracker,
        cargo: Option<CargoWatch>,
        options: &VisionOptions,
    ) -> anyhow::Result<Self> {
        let state = bus.publisher(STATE).await?;
        let phase = match cargo {
            Some(_) => Some(bus.publisher(PHASE).await?),
            None => None,
        };
        let debug = if options.debug_frames {
            Some(bus.lossy_publisher(CAMERA_DEBUG).await?)
        } else {
            None
        };
        Ok(Self {
            state,
            phase,
            debug,
            pipeline: Pipeline::new(tracker, options.gating),
            cargo,
            clock: bus.clock().clone(),
            tracked: 0,
            untrackable: 0,
            last: None,
        })
    }

    /// Tracks `frame` and publishes what it saw; true if the frame was new (not a repeat).
    async fn on_frame(&mut self, frame: CameraFrame) -> anyhow::Result<bool> {
        // In simulation time the observation belongs to the frame's instant; in wall-clock
        // mode it is stamped when it was made (its age is frame_stamp's).
        let clock = &self.clock;
        let made_now = || match clock.mode() {
            skyhook_bus::ClockMode::Sim => skyhook_msgs::Stamp {
                wall_time_ns: skyhook_bus::unix_time_ns(),
                sim_time_ns: frame.header.stamp.sim_time_ns,
            },
            skyhook_bus::ClockMode::Wall => clock.stamp(),
        };
        if let Some((_, observation)) = self
            .last
            .as_ref()
            .filter(|(seen, _)| *seen == frame.header.stamp)
        {
            tracing::debug!(
                tick = frame.tick,
                "a repeated frame: publishing its observation again"
            );
            self.state
                .publish_stamped(observation.clone(), made_now())
                .await?;
            return Ok(false);
        }
        let mat = frame_as_mat(&frame);
        let (observation, gated, error) = self.pipeline.process(&frame, mat.as_ref());
        if let Some(e) = error {
            self.untrackable += 1;
            // The first, then every 100th: a broken source must not flood the log.
            if self.untrackable % 100 == 1 {
                tracing::warn!(
                    frame = frame.header.seq,
                    untrackable = self.untrackable,
                    "cannot track this frame: {e}"
                );
            }
        }
        if let (Some(watch), Some(phase)) = (self.cargo.as_mut(), self.phase.as_ref()) {
            if let Some(event) = watch.watch(&frame, mat.as_ref(), &self.pipeline.tracker, &gated) {
                phase.publish_stamped(event, made_now()).await?;
            }
        }
        self.last = Some((frame.header.stamp, observation.clone()));
        self.state.publish_stamped(observation, made_now()).await?;
        if let (Some(debug), Ok(mat)) = (&self.debug, &mat) {
            let annotated = annotate(mat, &gated)?;
            debug
                .publish_stamped(mat_to_frame(&annotated, frame.tick)?, frame.header.stamp)
                .await?;
        }
        self.tracked += 1;
        Ok(true)
    }
}

/// Reads a `VideoCapture` source on a blocking thread, stamping each frame when captured.
fn spawn_capture(
    spec: SourceSpec,
    frames: tokio::sync::mpsc::Sender<CameraFrame>,
    clock: skyhook_bus::Clock,
    republish: Option<skyhook_bus::Publisher<CameraFrame>>,
    stop: std::sync::Arc<std::sync::atomic::AtomicBool>,
) -> tokio::task::JoinHandle<()> {
    let runtime = tokio::runtime::Handle::current();
    tokio::task::spawn_blocking(move || {
        let is_file = matches!(spec, SourceSpec::File(_));
        let mut source = CaptureSource::new(spec);
        let mut seq = 0u64;
        let give_up = || stop.load(std::sync::atomic::Ordering::SeqCst);
        while !give_up() {
            let mat = match source.next_frame(&give_up) {
                Ok(m) => m,
                Err(SourceError::EndOfFile(path)) => {
                    tracing::info!(path, frames = seq, "end of the video file");
                    break;
                }
                Err(e) => {
                    tracing::error!("frame source: {e}");
                    break;
                }
            };
            let stamp = clock.stamp();
            let mut frame = match mat_to_frame(mat, 0) {
                Ok(f) => f,
                Err(e) => {
                    tracing::warn!("cannot convert a captured frame: {e}");
                    continue;
                }
            };
            frame.header.seq = seq;
            frame.header.stamp = stamp;
            seq += 1;
            if let Some(publisher) = &republish {
                let _ = runtime.block_on(publisher.publish_stamped(frame.clone(), stamp));
            }
            // A file is read as fast as it is tracked; a live source drops frames the tracker
            // cannot keep up with rather than fall behind.
            let delivered = if is_file {
                runtime.block_on(frames.send(frame)).is_ok()
            } else {
                frames.try_send(frame).is_ok() || !frames.is_closed()
            };
            if !delivered {
                break;
            }
        }
    })
}
