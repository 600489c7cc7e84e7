//! The live view: one drone's keys from the bus, served to Foxglove over its WebSocket
//! protocol (`ws://127.0.0.1:8765` unless told otherwise).
//!
//! What it costs the flight: the view is one more subscriber. Camera frames (the only heavy
//! key: 640 × 480 × 3 bytes at 30 Hz) are subscribed only while a client watches
//! `/camera/image`, and JPEG-encoded on the view's own thread; while two frames wait for the
//! encoder, newly arriving ones are dropped (the view's copies only, never the flight's), so a
//! lagging view shows fewer images, not a growing backlog. Every other key is small. A client
//! that sends garbage or goes away mid-message is the WebSocket server's business: it answers
//! garbage with an error status, forgets a client that is gone, and serves the others.

use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::mpsc::{Receiver, RecvTimeoutError, SyncSender, TrySendError};
use std::sync::Arc;
use std::time::Duration;

use foxglove::{Context, WebSocketServer};
use skyhook_bus::{unix_time_ns, Bus, RateLimited};
use skyhook_msgs::keys::{self, ALL_TOPICS};

use crate::republisher::Republisher;

/// Where the view listens and how it draws.
#[derive(Debug, Clone)]
pub struct ViewOptions {
    pub host: String,
    /// 0 picks a free port (the log says which).
    pub port: u16,
    /// JPEG quality of the camera image, 1–100.
    pub jpeg_quality: i32,
    /// About this many camera images a second at most (0: every frame): a frame closer than
    /// ¾ of the period to the last one shown is skipped, so a 30 Hz camera gives 15 at 15,
    /// and a camera up to 4/3 of the cap is shown whole. Encoding is the view's main cost,
    /// and it shares the machine with the planner.
    pub max_image_hz: f64,
}

impl Default for ViewOptions {
    fn default() -> Self {
        Self {
            host: "127.0.0.1".into(),
            port: 8765,
            jpeg_quality: 80,
            max_image_hz: 15.0,
        }
    }
}

/// Why the view could not start.
#[derive(Debug, thiserror::Error)]
pub enum LiveError {
    #[error("starting the Foxglove WebSocket server on {host}:{port}: {source}")]
    Server {
        host: String,
        port: u16,
        #[source]
        source: foxglove::FoxgloveError,
    },
    #[error("subscribing to {key}: {message}")]
    Subscribe { key: String, message: String },
}

/// At most this many camera frames wait for the encoder; newer ones are dropped meanwhile.
const FRAMES_QUEUED: usize = 2;
/// Everything else that may wait (a few seconds of every small key).
const QUEUE: usize = 1024;
/// How often the view looks whether anyone watches the image, and publishes the summary.
const POLL: Duration = Duration::from_millis(200);

enum Input {
    Sample {
        suffix: String,
        bytes: Vec<u8>,
        log_time_ns: u64,
    },
    Presence {
        node: String,
        present: bool,
        log_time_ns: u64,
    },
}

/// A running view; [`LiveView::stop`] ends it.
pub struct LiveView {
    /// Owns the channels: dropping it closes them.
    _context: Arc<Context>,
    port: u16,
    server: foxglove::WebSocketServerHandle,
    bus: Bus,
    subscribers: Vec<zenoh::pubsub::Subscriber<()>>,
    liveliness: zenoh::pubsub::Subscriber<()>,
    sender: SyncSender<Input>,
    frames_queued: Arc<AtomicUsize>,
    wants_images: Arc<AtomicBool>,
    frame_subscriber: Option<zenoh::pubsub::Subscriber<()>>,
    worker: std::thread::JoinHandle<()>,
}

impl LiveView {
    /// Starts the WebSocket server and subscribes to `bus`'s drone.
    pub async fn start(bus: Bus, options: &ViewOptions) -> Result<Self, LiveError> {
        let ctx = Context::new();
        let server = WebSocketServer::new()
            .name(format!("skyhook view of {}", bus.drone().as_str()))
            .bind(options.host.clone(), options.port)
            .context(&ctx)
            .start()
            .await
            .map_err(|source| LiveError::Server {
                host: options.host.clone(),
                port: options.port,
                source,
            })?;
        match Self::join(ctx, server, bus, options).await {
            Ok(view) => Ok(view),
            Err((server, e)) => {
                server.stop().wait().await;
                Err(e)
            }
        }
    }

    /// Everything after the server is up; on failure the server is handed back to be stopped.
    async fn join(
        ctx: Arc<Context>,
        server: foxglove::WebSocketServerHandle,
        bus: Bus,
        options: &ViewOptions,
    ) -> Result<Self, (foxglove::WebSocketServerHandle, LiveError)> {
        let port = server.port();
        let republisher = Republisher::new(
            &ctx,
            bus.drone().as_str(),
            options.jpeg_quality,
            options.max_image_hz,
        );
        let (sender, receiver) = std::sync::mpsc::sync_channel(QUEUE);
        let frames_queued = Arc::new(AtomicUsize::new(0));
        let wants_images = Arc::new(AtomicBool::new(false));
        let worker = {
            let (frames_queued, wants_images) = (frames_queued.clone(), wants_images.clone());
            std::thread::Builder::new()
                .name("view".into())
                .spawn(move || republish(republisher, receiver, &frames_queued, &wants_images))
                .expect("spawning the view's thread")
        };

        let mut subscribers = Vec::new();
        for topic in ALL_TOPICS {
            if topic.message == "CameraFrame" {
                continue;
            }
            let key = format!("{}/{}", keys::ROOT, bus.drone().as_str()) + "/" + topic.suffix;
            match subscribe(&bus, &key, sender.clone(), None).await {
                Ok(s) => subscribers.push(s),
                Err(e) => return Err((server, e)),
            }
        }
        let alive_key = format!(
            "{}/{}/{}/*",
            keys::ROOT,
            bus.drone().as_str(),
            keys::ALIVE_PLANE
        );
        let presence = sender.clone();
        let declared = bus
            .session()
            .liveliness()
            .declare_subscriber(alive_key.clone())
            .history(true)
            .callback(move |sample| {
                let key = sample.key_expr().as_str();
                let _ = presence.try_send(Input::Presence {
                    node: key.rsplit('/').next().unwrap_or(key).to_owned(),
                    present: sample.kind() == zenoh::sample::SampleKind::Put,
                    log_time_ns: unix_time_ns(),
                });
            })
            .await;
        let liveliness = match declared {
            Ok(l) => l,
            Err(e) => {
                let e = LiveError::Subscribe {
                    key: alive_key,
                    message: e.to_string(),
                };
                return Err((server, e));
            }
        };
        tracing::info!(
            "serving Foxglove on ws://{}:{port} (open Foxglove, \"Open connection\", Foxglove WebSocket)",
            options.host
        );
        Ok(Self {
            _context: ctx,
            port,
            server,
            bus,
            subscribers,
            liveliness,
            sender,
            frames_queued,
            wants_images,
            frame_subscriber: None,
            worker,
        })
    }

    /// The port the server listens on.
    pub fn port(&self) -> u16 {
        self.port
    }

    /// Runs until `shutdown` resolves, following whether anyone watches the image.
    pub async fn run(mut self, shutdown: impl std::future::Future<Output = ()>) {
        tokio::pin!(shutdown);
        let mut poll = tokio::time::interval(POLL);
        loop {
            tokio::select! {
                _ = &mut shutdown => break,
                _ = poll.tick() => {
                    if self.worker.is_finished() {
                        tracing::error!("the view's thread stopped: nothing more is shown; stopping");
                        break;
                    }
                    self.follow_image_interest().await;
                }
            }
        }
        self.stop().await;
    }

    /// Camera frames are subscribed to only while someone watches the image.
    async fn follow_image_interest(&mut self) {
        let wanted = self.wants_images.load(Ordering::Relaxed);
        match (wanted, self.frame_subscriber.is_some()) {
            (true, false) => {
                let key = keys::CAMERA_FRAME.key(self.bus.drone());
                match subscribe(
                    &self.bus,
                    &key,
                    self.sender.clone(),
                    Some(self.frames_queued.clone()),
                )
                .await
                {
                    Ok(s) => {
                        tracing::info!("a client watches the image: subscribed to {key}");
                        self.frame_subscriber = Some(s);
                    }
                    Err(e) => tracing::warn!("{e}"),
                }
            }
            (false, true) => {
                tracing::info!("nobody watches the image: camera frames unsubscribed");
                self.frame_subscriber = None;
            }
            _ => {}
        }
    }

    /// Stops serving and leaves the bus.
    pub async fn stop(self) {
        drop(self.frame_subscriber);
        drop(self.subscribers);
        drop(self.liveliness);
        drop(self.sender);
        let _ = tokio::task::spawn_blocking(move || self.worker.join()).await;
        self.server.stop().wait().await;
        self.bus.close().await;
    }
}

/// Serves the view until `shutdown` resolves.
pub async fn serve(
    bus: Bus,
    options: &ViewOptions,
    shutdown: impl std::future::Future<Output = ()>,
) -> Result<(), LiveError> {
    LiveView::start(bus, options).await?.run(shutdown).await;
    Ok(())
}

/// A subscriber that queues every sample of `key` for the view's thread, or, for camera frames
/// (`frames` given), at most [`FRAMES_QUEUED`] at a time.
async fn subscribe(
    bus: &Bus,
    key: &str,
    sender: SyncSender<Input>,
    frames: Option<Arc<AtomicUsize>>,
) -> Result<zenoh::pubsub::Subscriber<()>, LiveError> {
    let dropped = std::sync::Mutex::new(RateLimited::default());
    bus.session()
        .declare_subscriber(key.to_owned())
        .callback(move |sample| {
            let Some((_, suffix)) = keys::parse_key(sample.key_expr().as_str()) else {
                return;
            };
            // A place in the frame queue, reserved atomically (callbacks may run concurrently).
            if let Some(queued) = &frames {
                let reserved = queued.fetch_update(Ordering::AcqRel, Ordering::Acquire, |n| {
                    (n < FRAMES_QUEUED).then_some(n + 1)
                });
                if reserved.is_err() {
                    return;
                }
            }
            let input = Input::Sample {
                suffix: suffix.to_owned(),
                bytes: sample.payload().to_bytes().into_owned(),
                log_time_ns: unix_time_ns(),
            };
            if let Err(TrySendError::Full(_)) = sender.try_send(input) {
                if let Some(queued) = &frames {
                    queued.fetch_sub(1, Ordering::Relaxed);
                }
                let due = dropped.lock().ok().and_then(|mut d| d.note());
                if let Some(due) = due {
                    tracing::warn!(
                        "the view falls behind: {} samples dropped ({} since the last warning)",
                        due.total,
                        due.since_last
                    );
                }
            }
        })
        .await
        .map_err(|e| LiveError::Subscribe {
            key: key.to_owned(),
            message: e.to_string(),
        })
}

/// The view's thread: everything queued, converted in arrival order.
fn republish(
    mut republisher: Republisher,
    receiver: Receiver<Input>,
    frames_queued: &AtomicUsize,
    wants_images: &AtomicBool,
) {
    let mut rejected = RateLimited::default();
    loop {
        wants_images.store(republisher.wants_images(), Ordering::Relaxed);
        match receiver.recv_timeout(POLL) {
            Ok(Input::Sample {
                suffix,
                bytes,
                log_time_ns,
            }) => {
                let frame = suffix == keys::CAMERA_FRAME.suffix;
                if let Err(e) = republisher.offer(&suffix, &bytes, log_time_ns) {
                    if let Some(due) = rejected.note() {
                        tracing::warn!(
                            "not shown: {e} ({} so far, {} since the last warning)",
                            due.total,
                            due.since_last
                        );
                    }
                }
                if frame {
                    frames_queued.fetch_sub(1, Ordering::Relaxed);
                }
            }
            Ok(Input::Presence {
                node,
                present,
                log_time_ns,
            }) => republisher.node_presence(&node, present, log_time_ns),
            Err(RecvTimeoutError::Timeout) => {}
            Err(RecvTimeoutError::Disconnected) => return,
        }
        republisher.summarise_if_due(unix_time_ns());
    }
}
