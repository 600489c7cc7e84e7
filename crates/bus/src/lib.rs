//! Skyhook's bus: a Zenoh session opened from a config file in `deploy/`, typed publishers and
//! subscribers over the wire contract in `skyhook-msgs`, a liveliness token per node, and the
//! [`Clock`] that follows wall or simulation time.
//!
//! A payload that fails to decode — garbage, truncated, another schema version, a NaN where a
//! number must be finite — is counted, logged at a rate-limited warning and dropped. A
//! subscriber never panics or stops on bad input.

pub mod clock;
pub mod command_line;
pub mod envelope;
pub mod error;
pub mod fault;
pub mod lockstep;
pub mod node;
pub mod staleness;
mod typed;
pub mod warning;
pub mod zenoh_noise;

pub use clock::{unix_time_ns, Clock, ClockMode};
pub use envelope::{DroneFix, Envelope, EnvelopeArgs, EnvelopeGuard, Geofence, Limit};
pub use error::BusError;
pub use lockstep::ResendTimer;
pub use node::{init_tracing, read_zenoh_config, shutdown_signal, Bus, BusArgs, ClockRole};
pub use staleness::{CommandGate, Rejected};
pub use typed::{Delivery, Publisher, Received, SubscriberStats, TypedSubscriber};
pub use warning::RateLimited;
