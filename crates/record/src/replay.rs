//! Recording a drone's keys from the bus, and playing a recording back onto it.

use std::collections::HashMap;
use std::future::Future;
use std::time::Duration;

use skyhook_msgs::keys::{self, ROOT};
use skyhook_msgs::DroneId;
use zenoh::qos::CongestionControl;

use crate::{RecordError, RecordedMessage, Recorder};

/// Records every key of `drone` (`skyhook/<drone>/**`, liveliness aside) until `stop`
/// completes, then finishes the file. Returns the number of messages written.
pub async fn record_bus(
    session: &zenoh::Session,
    drone: &DroneId,
    mut recorder: Recorder,
    stop: impl Future<Output = ()>,
) -> Result<u64, RecordBusError> {
    let key_expr = drone.everything();
    let (tx, mut rx) = tokio::sync::mpsc::unbounded_channel::<RecordedMessage>();
    let _subscriber = session
        .declare_subscriber(key_expr.clone())
        .callback(move |sample| {
            let data = sample.payload().to_bytes().into_owned();
            let publish_time_ns = skyhook_msgs::codec::peek_header(&data)
                .map(|h| h.stamp.wall_time_ns)
                .unwrap_or(0);
            let _ = tx.send(RecordedMessage {
                key: sample.key_expr().as_str().to_owned(),
                log_time_ns: skyhook_bus::unix_time_ns(),
                publish_time_ns,
                data,
            });
        })
        .await
        .map_err(|e| RecordBusError::Bus(format!("subscribing to {key_expr}: {e}")))?;
    let mut flush = tokio::time::interval(Recorder::FLUSH_EVERY);
    tokio::pin!(stop);
    loop {
        tokio::select! {
            Some(m) = rx.recv() => {
                recorder.write(&m)?;
            }
            _ = flush.tick() => recorder.flush()?,
            _ = &mut stop => break,
        }
    }
    // What already arrived is kept.
    while let Ok(m) = rx.try_recv() {
        recorder.write(&m)?;
    }
    Ok(recorder.finish()?)
}

#[derive(Debug, thiserror::Error)]
pub enum RecordBusError {
    #[error(transparent)]
    Record(#[from] RecordError),
    #[error("bus: {0}")]
    Bus(String),
}

/// Time for new publishers to learn their subscribers before the first message.
const PUBLISHER_SETTLE: Duration = Duration::from_millis(500);

/// How fast to play back.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Pace {
    /// With the recorded gaps between messages (by log time), scaled by `speed` (2 = twice
    /// as fast).
    Recorded { speed: f64 },
    /// Back to back. Publishers block on congestion, so nothing is dropped.
    AsFastAsPossible,
}

/// Publishes `messages` in order, onto the keys of `drone` (the recorded drone's keys
/// rewritten) when given. Returns how many were published.
pub async fn replay(
    session: &zenoh::Session,
    messages: &[RecordedMessage],
    drone: Option<&DroneId>,
    pace: Pace,
) -> Result<u64, RecordBusError> {
    let target = |m: &RecordedMessage| match (drone, keys::parse_key(&m.key)) {
        (Some(d), Some((_, suffix))) => format!("{ROOT}/{}/{suffix}", d.as_str()),
        _ => m.key.clone(),
    };
    // Every publisher first, then a pause: a publisher's first messages are dropped until the
    // hub has told it who subscribes (Zenoh's write-side filtering), which takes a round trip.
    let mut publishers: HashMap<String, zenoh::pubsub::Publisher<'static>> = HashMap::new();
    for m in messages {
        if let std::collections::hash_map::Entry::Vacant(slot) = publishers.entry(target(m)) {
            let p = session
                .declare_publisher(slot.key().clone())
                .congestion_control(CongestionControl::Block)
                // Unbatched, as the bus's own publishers: batched, the first camera frame of
                // a fast replay was lost in 3 of 4 runs (record_replay test).
                .express(true)
                .await
                .map_err(|e| RecordBusError::Bus(format!("declaring {}: {e}", slot.key())))?;
            slot.insert(p);
        }
    }
    tokio::time::sleep(PUBLISHER_SETTLE).await;
    let start = tokio::time::Instant::now();
    let first = messages.first().map(|m| m.log_time_ns).unwrap_or(0);
    let mut published = 0u64;
    for m in messages {
        let key = target(m);
        if let Pace::Recorded { speed } = pace {
            let offset_ns = m.log_time_ns.saturating_sub(first) as f64 / speed.max(1e-6);
            tokio::time::sleep_until(start + Duration::from_nanos(offset_ns as u64)).await;
        }
        publishers[&key]
            .put(m.data.clone())
            .await
            .map_err(|e| RecordBusError::Bus(format!("publishing on {key}: {e}")))?;
        published += 1;
    }
    Ok(published)
}
