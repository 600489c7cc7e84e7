//! Zenoh's log lines that say nothing a Skyhook user can act on, kept off the nodes' logs.
//!
//! Two messages of zenoh 1.x fill every flight's log without a fault behind them:
//! - `WARN Scouting delay elapsed before start conditions are met.`
//!   (`net/runtime/orchestrator.rs`): a peer's session open waits up to the scouting delay for
//!   the peers gossip names (`open.return_conditions.connect_scouted`); when the wait runs out
//!   the session goes on with the hub it is already connected to, and routes through it.
//! - `ERROR Received Data for unknown expr_id` (`api/session.rs`): a sample still in flight for
//!   a key expression the session has already undeclared, which happens while a session shuts
//!   down.
//!
//! The first is dropped always; the second, and the teardown's `WARN Unable to find transport
//! for link event`, only within [`TEARDOWN_WINDOW`] of this process beginning to shut down or
//! close a bus ([`teardown_began`]), so that one in mid-flight still shows. Everything else
//! Zenoh says passes through the `RUST_LOG` filter as before.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

use tracing::{Event, Level, Metadata, Subscriber};
use tracing_subscriber::layer::{Context, Filter};

/// How long after a teardown began its messages are expected.
pub const TEARDOWN_WINDOW: Duration = Duration::from_secs(5);

const SCOUTING_DELAY: &str = "Scouting delay elapsed before start conditions are met.";
const UNKNOWN_EXPR_ID: &str = "Received Data for unknown expr_id";
const NO_TRANSPORT_FOR_LINK: &str = "Unable to find transport for link event";

/// The process's reference instant: teardown times are kept as nanoseconds since it.
fn epoch() -> Instant {
    static EPOCH: OnceLock<Instant> = OnceLock::new();
    *EPOCH.get_or_init(Instant::now)
}

/// When the latest teardown began (nanoseconds since [`epoch`], plus one; 0 = never).
static TEARDOWN_BEGAN_NS: AtomicU64 = AtomicU64::new(0);

/// Marks that this process has begun to shut down, or to close a bus: Zenoh's teardown
/// messages are expected for [`TEARDOWN_WINDOW`] from now.
pub fn teardown_began() {
    let since = u64::try_from(epoch().elapsed().as_nanos()).unwrap_or(u64::MAX - 1);
    TEARDOWN_BEGAN_NS.store(since + 1, Ordering::Relaxed);
}

fn in_teardown() -> bool {
    match TEARDOWN_BEGAN_NS.load(Ordering::Relaxed) {
        0 => false,
        began => {
            let now = u64::try_from(epoch().elapsed().as_nanos()).unwrap_or(u64::MAX);
            now.saturating_sub(began - 1) <= TEARDOWN_WINDOW.as_nanos() as u64
        }
    }
}

/// Whether a Zenoh event at `level` with `message` is one of the known lines above.
pub fn is_noise(level: Level, message: &str, teardown: bool) -> bool {
    match level {
        Level::WARN => {
            message == SCOUTING_DELAY || (teardown && message.starts_with(NO_TRANSPORT_FOR_LINK))
        }
        Level::ERROR => teardown && message.starts_with(UNKNOWN_EXPR_ID),
        _ => false,
    }
}

/// The per-layer filter that drops [`is_noise`]'s lines, asking `in_teardown` whether a
/// teardown is under way ([`teardown_began`]'s window by default).
pub struct ZenohNoise {
    pub in_teardown: fn() -> bool,
}

impl Default for ZenohNoise {
    fn default() -> Self {
        Self { in_teardown }
    }
}

impl<S: Subscriber> Filter<S> for ZenohNoise {
    fn enabled(&self, _meta: &Metadata<'_>, _cx: &Context<'_, S>) -> bool {
        true
    }

    fn event_enabled(&self, event: &Event<'_>, _cx: &Context<'_, S>) -> bool {
        let meta = event.metadata();
        if !meta.target().starts_with("zenoh") || *meta.level() > Level::WARN {
            return true;
        }
        let mut message = MessageText::default();
        event.record(&mut message);
        !is_noise(*meta.level(), &message.0, (self.in_teardown)())
    }
}

/// An event's `message` field as text.
#[derive(Default)]
struct MessageText(String);

impl tracing::field::Visit for MessageText {
    fn record_str(&mut self, field: &tracing::field::Field, value: &str) {
        if field.name() == "message" {
            value.clone_into(&mut self.0);
        }
    }

    fn record_debug(&mut self, field: &tracing::field::Field, value: &dyn std::fmt::Debug) {
        if field.name() == "message" {
            self.0 = format!("{value:?}");
        }
    }
}

#[cfg(test)]
mod tests {
    use std::sync::{Arc, Mutex};

    use tracing_subscriber::layer::SubscriberExt;
    use tracing_subscriber::Layer;

    use super::*;

    /// Collects the lines a subscriber with [`ZenohNoise`] writes.
    #[derive(Clone, Default)]
    struct Lines(Arc<Mutex<Vec<u8>>>);

    impl std::io::Write for Lines {
        fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
            self.0.lock().unwrap().extend_from_slice(buf);
            Ok(buf.len())
        }
        fn flush(&mut self) -> std::io::Result<()> {
            Ok(())
        }
    }

    /// The test's own teardown, apart from the process's (other tests close buses).
    static TEARDOWN: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);

    #[test]
    fn the_known_lines_are_dropped_and_every_other_line_of_zenoh_passes() {
        let lines = Lines::default();
        let writer = lines.clone();
        let layer = tracing_subscriber::fmt::layer()
            .with_writer(move || writer.clone())
            .with_ansi(false)
            .with_filter(ZenohNoise {
                in_teardown: || TEARDOWN.load(Ordering::Relaxed),
            });
        let subscriber = tracing_subscriber::registry().with(layer);
        tracing::subscriber::with_default(subscriber, || {
            tracing::warn!(target: "zenoh::net::runtime::orchestrator", "{SCOUTING_DELAY}");
            tracing::error!(target: "zenoh::api::session", "{UNKNOWN_EXPR_ID}: 7 (mid-flight)");
            tracing::warn!(target: "zenoh::net::runtime", "a warning of its own");
            tracing::warn!(target: "skyhook_planner", "{SCOUTING_DELAY} (not Zenoh's)");
            TEARDOWN.store(true, Ordering::Relaxed);
            tracing::error!(target: "zenoh::api::session", "{UNKNOWN_EXPR_ID}: 7 (teardown)");
            tracing::warn!(target: "zenoh_transport", "{NO_TRANSPORT_FOR_LINK}: 3ebf (teardown)");
        });
        let text = String::from_utf8(lines.0.lock().unwrap().clone()).unwrap();
        assert!(text.contains("(mid-flight)"), "{text}");
        assert!(text.contains("a warning of its own"), "{text}");
        assert!(text.contains("(not Zenoh's)"), "{text}");
        assert!(!text.contains("(teardown)"), "{text}");
        assert_eq!(text.matches(SCOUTING_DELAY).count(), 1, "{text}");
    }

    #[test]
    fn a_teardown_opens_the_window() {
        teardown_began();
        assert!(in_teardown());
    }

    #[test]
    fn outside_a_teardown_only_the_scouting_delay_is_noise() {
        assert!(is_noise(Level::WARN, SCOUTING_DELAY, false));
        assert!(!is_noise(
            Level::ERROR,
            "Received Data for unknown expr_id: 2",
            false
        ));
        assert!(is_noise(
            Level::ERROR,
            "Received Data for unknown expr_id: 2",
            true
        ));
        assert!(!is_noise(Level::ERROR, SCOUTING_DELAY, true));
        assert!(!is_noise(Level::INFO, SCOUTING_DELAY, false));
    }
}
