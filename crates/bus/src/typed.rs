//! Typed publishers and subscribers.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use skyhook_msgs::{decode, encode, Message, Stamp};
use tokio::sync::{mpsc, watch};
use zenoh::qos::{CongestionControl, Priority};

use crate::clock::Clock;
use crate::error::BusError;
use crate::fault::{FaultInjection, Injector};

/// How a subscriber queues what arrives.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Delivery {
    /// Every message in order, up to `capacity` waiting; beyond that new ones are dropped and
    /// counted (a slow reader never blocks Zenoh's own threads).
    Fifo { capacity: usize },
    /// Only the newest message is kept: for "freshest state" readers such as a 4 Hz planner.
    /// Newest by the sender's stamp: a message that arrives late, after one stamped later
    /// (delayed, reordered), does not replace it and is counted in
    /// [`SubscriberStats::superseded`]. One stamped more than [`REORDER_WINDOW`] earlier is
    /// taken as a new stream (a replay started over, a sender whose clock was reset).
    Latest,
}

impl Delivery {
    pub const FIFO: Delivery = Delivery::Fifo { capacity: 1024 };
}

/// How much earlier than the newest message a late one may be stamped and still be refused by
/// a [`Delivery::Latest`] reader.
pub const REORDER_WINDOW: Duration = Duration::from_secs(2);

/// Whether a message stamped `incoming` should replace the newest one held, stamped `held`
/// (wall time, ns): not if it is older by less than the reorder window.
fn replaces(held: Stamp, incoming: Stamp) -> bool {
    let behind_ns = i128::from(held.wall_time_ns) - i128::from(incoming.wall_time_ns);
    behind_ns <= 0 || behind_ns > REORDER_WINDOW.as_nanos() as i128
}

/// A decoded, validated message and the key it came on.
#[derive(Debug, Clone)]
pub struct Received<T> {
    pub key: String,
    pub message: T,
    /// When it was handed to this reader (after any injected delay): how a reader tells that a
    /// sender has gone silent, whatever the latency its stamps carry.
    pub received_at: Instant,
}

/// Counters of one subscriber, shared with its Zenoh callback.
#[derive(Debug, Default)]
pub struct SubscriberStats {
    accepted: AtomicU64,
    rejected: AtomicU64,
    overflowed: AtomicU64,
    injected_drops: AtomicU64,
    superseded: AtomicU64,
    warned: Mutex<Option<(Instant, u64)>>,
}

/// At most one warning per this interval per subscriber.
const WARN_INTERVAL: Duration = Duration::from_secs(5);

impl SubscriberStats {
    /// Messages decoded and delivered.
    pub fn accepted(&self) -> u64 {
        self.accepted.load(Ordering::Relaxed)
    }
    /// Payloads refused because they did not decode or validate.
    pub fn rejected(&self) -> u64 {
        self.rejected.load(Ordering::Relaxed)
    }
    /// Valid messages dropped because the reader's FIFO was full.
    pub fn overflowed(&self) -> u64 {
        self.overflowed.load(Ordering::Relaxed)
    }
    /// Valid messages dropped on purpose by fault injection ([`crate::fault`]).
    pub fn injected_drops(&self) -> u64 {
        self.injected_drops.load(Ordering::Relaxed)
    }

    /// Messages a [`Delivery::Latest`] reader did not keep because a later-stamped one had
    /// already arrived.
    pub fn superseded(&self) -> u64 {
        self.superseded.load(Ordering::Relaxed)
    }

    fn reject(&self, key: &str, reason: &dyn std::fmt::Display) {
        let total = self.rejected.fetch_add(1, Ordering::Relaxed) + 1;
        let mut warned = self.warned.lock().unwrap_or_else(|p| p.into_inner());
        let now = Instant::now();
        let due = match *warned {
            None => true,
            Some((at, _)) => now.duration_since(at) >= WARN_INTERVAL,
        };
        if due {
            let since = warned.map(|(_, count)| total - count).unwrap_or(total);
            tracing::warn!(
                key,
                rejected_total = total,
                rejected_since_last_warning = since,
                "dropped a message that failed to decode: {reason}"
            );
            *warned = Some((now, total));
        }
    }
}

/// Publishes one message type on one key, numbering and stamping each message.
pub struct Publisher<T> {
    inner: zenoh::pubsub::Publisher<'static>,
    key: String,
    seq: AtomicU64,
    clock: Clock,
    _message: std::marker::PhantomData<fn(T)>,
}

impl<T: Message> Publisher<T> {
    pub(crate) async fn declare(
        session: &zenoh::Session,
        key: String,
        clock: Clock,
        lossless: bool,
    ) -> Result<Self, BusError> {
        let builder = session
            .declare_publisher(key.clone())
            .express(true)
            .priority(Priority::InteractiveHigh);
        // Lossless publishers wait for congested links instead of dropping: simulation time
        // depends on every frame and command arriving.
        let builder = if lossless {
            builder.congestion_control(CongestionControl::Block)
        } else {
            builder.congestion_control(CongestionControl::Drop)
        };
        let inner = builder.await.map_err(|source| BusError::Declare {
            key: key.clone(),
            source,
        })?;
        Ok(Self {
            inner,
            key,
            seq: AtomicU64::new(0),
            clock,
            _message: std::marker::PhantomData,
        })
    }

    pub fn key(&self) -> &str {
        &self.key
    }

    /// Sequence number the next published message will carry.
    pub fn next_seq(&self) -> u64 {
        self.seq.load(Ordering::Relaxed)
    }

    /// Numbers the message, stamps it with the clock's current time and publishes it.
    pub async fn publish(&self, message: T) -> Result<(), BusError> {
        let stamp = self.clock.stamp();
        self.publish_stamped(message, stamp).await
    }

    /// Numbers the message and publishes it with the given stamp (replay, or a frame whose
    /// capture time is known better than "now").
    pub async fn publish_stamped(&self, mut message: T, stamp: Stamp) -> Result<(), BusError> {
        let header = message.header_mut();
        header.schema_version = skyhook_msgs::SCHEMA_VERSION;
        header.seq = self.seq.fetch_add(1, Ordering::Relaxed);
        header.stamp = stamp;
        let bytes = encode(&message).map_err(|source| BusError::Encode {
            message: T::NAME,
            source,
        })?;
        self.put_bytes(bytes).await
    }

    /// Publishes raw bytes on this key: for tests that must send malformed payloads.
    pub async fn put_bytes(&self, bytes: Vec<u8>) -> Result<(), BusError> {
        self.inner.put(bytes).await.map_err(|source| BusError::Put {
            key: self.key.clone(),
            source,
        })
    }

    /// Whether at least one subscriber currently matches this key.
    pub async fn has_subscribers(&self) -> bool {
        matches!(self.inner.matching_status().await, Ok(s) if s.matching())
    }

    /// Waits until a subscriber matches, so the first messages are not lost to declaration
    /// propagation; gives up after `timeout`.
    pub async fn wait_for_subscribers(&self, timeout: Duration) -> bool {
        let deadline = Instant::now() + timeout;
        while Instant::now() < deadline {
            if self.has_subscribers().await {
                return true;
            }
            tokio::time::sleep(Duration::from_millis(5)).await;
        }
        false
    }
}

/// What the Zenoh callback does with a decoded message.
type Push<T> = Box<dyn Fn(Received<T>) + Send + Sync>;

enum Queue<T> {
    Fifo(mpsc::Receiver<Received<T>>),
    Latest(watch::Receiver<Option<Received<T>>>),
}

/// Receives one message type from a key expression, dropping (and counting) what is invalid.
pub struct TypedSubscriber<T> {
    queue: Queue<T>,
    stats: Arc<SubscriberStats>,
    key_expr: String,
    _inner: zenoh::pubsub::Subscriber<()>,
}

impl<T: Message> TypedSubscriber<T> {
    pub(crate) async fn declare(
        session: &zenoh::Session,
        key_expr: String,
        delivery: Delivery,
    ) -> Result<Self, BusError> {
        let stats = Arc::new(SubscriberStats::default());
        let (queue, push): (Queue<T>, Push<T>) = match delivery {
            Delivery::Fifo { capacity } => {
                let (tx, rx) = mpsc::channel(capacity.max(1));
                let stats = stats.clone();
                let push = move |mut r: Received<T>| {
                    r.received_at = Instant::now();
                    if tx.try_send(r).is_err() {
                        stats.overflowed.fetch_add(1, Ordering::Relaxed);
                    }
                };
                (Queue::Fifo(rx), Box::new(push))
            }
            Delivery::Latest => {
                let (tx, rx) = watch::channel(None::<Received<T>>);
                let stats = stats.clone();
                let push = move |mut r: Received<T>| {
                    r.received_at = Instant::now();
                    tx.send_if_modified(|held| {
                        let keep = held.as_ref().is_none_or(|h| {
                            replaces(h.message.header().stamp, r.message.header().stamp)
                        });
                        if keep {
                            *held = Some(r);
                        } else {
                            stats.superseded.fetch_add(1, Ordering::Relaxed);
                        }
                        keep
                    });
                };
                (Queue::Latest(rx), Box::new(push))
            }
        };
        let callback_stats = stats.clone();
        let push: Arc<Push<T>> = Arc::new(push);
        // Tests of the whole system may ask every node to lose or delay what it receives.
        let injector = FaultInjection::current().map(|faults| {
            let push = push.clone();
            Injector::new(faults, &key_expr, move |r| push(r))
        });
        let inner = session
            .declare_subscriber(key_expr.clone())
            .callback(move |sample: zenoh::sample::Sample| {
                let key = sample.key_expr().as_str().to_owned();
                let bytes = sample.payload().to_bytes();
                match decode::<T>(&bytes) {
                    Ok(message) => {
                        let received = Received {
                            key,
                            message,
                            received_at: Instant::now(),
                        };
                        let received = match &injector {
                            Some(injector) if injector.drops() => {
                                callback_stats
                                    .injected_drops
                                    .fetch_add(1, Ordering::Relaxed);
                                return;
                            }
                            Some(injector) => injector.delay(received),
                            None => Some(received),
                        };
                        callback_stats.accepted.fetch_add(1, Ordering::Relaxed);
                        if let Some(received) = received {
                            push(received);
                        }
                    }
                    Err(e) => callback_stats.reject(&key, &e),
                }
            })
            .await
            .map_err(|source| BusError::Declare {
                key: key_expr.clone(),
                source,
            })?;
        Ok(Self {
            queue,
            stats,
            key_expr,
            _inner: inner,
        })
    }

    pub fn key_expr(&self) -> &str {
        &self.key_expr
    }

    pub fn stats(&self) -> &SubscriberStats {
        &self.stats
    }

    /// The next valid message; `None` once the session is gone.
    ///
    /// With [`Delivery::Latest`] this waits for a message newer than the last one returned.
    pub async fn recv(&mut self) -> Option<Received<T>> {
        match &mut self.queue {
            Queue::Fifo(rx) => rx.recv().await,
            Queue::Latest(rx) => {
                rx.changed().await.ok()?;
                rx.borrow_and_update().clone()
            }
        }
    }

    /// The next valid message, or `None` if none arrives within `timeout`.
    pub async fn recv_timeout(&mut self, timeout: Duration) -> Option<Received<T>> {
        tokio::time::timeout(timeout, self.recv())
            .await
            .ok()
            .flatten()
    }

    /// Whatever is waiting, without blocking. With [`Delivery::Latest`], the newest message
    /// if one arrived since the last read.
    pub fn try_recv(&mut self) -> Option<Received<T>> {
        match &mut self.queue {
            Queue::Fifo(rx) => rx.try_recv().ok(),
            Queue::Latest(rx) => {
                if rx.has_changed().unwrap_or(false) {
                    rx.borrow_and_update().clone()
                } else {
                    None
                }
            }
        }
    }

    /// The newest message seen so far (only for [`Delivery::Latest`]), read or not.
    pub fn latest(&self) -> Option<Received<T>> {
        match &self.queue {
            Queue::Latest(rx) => rx.borrow().clone(),
            Queue::Fifo(_) => None,
        }
    }
}
