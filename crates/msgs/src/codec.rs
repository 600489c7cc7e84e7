//! postcard encoding with strict decoding: the schema version is checked before the body is
//! read, trailing bytes are refused, and every decoded message is validated.

use crate::keys;
use crate::messages::*;
use crate::validate::InvalidField;
use crate::{Message, SCHEMA_VERSION};

/// Why a payload was not accepted as a message.
#[derive(Debug, thiserror::Error)]
pub enum DecodeError {
    #[error("{message}: not a valid encoding ({source})")]
    Malformed {
        message: &'static str,
        #[source]
        source: postcard::Error,
    },
    #[error("{message}: schema version {got}, this build speaks {SCHEMA_VERSION}")]
    SchemaVersion { message: &'static str, got: u16 },
    #[error("{message}: {count} trailing bytes after the message")]
    TrailingBytes { message: &'static str, count: usize },
    #[error("{message}: {field}")]
    Invalid {
        message: &'static str,
        field: InvalidField,
    },
    #[error("no Skyhook topic `{0}`")]
    UnknownTopic(String),
}

/// Encodes a message. Fails only on a message whose fields serde cannot write, which the
/// types in this crate never produce.
pub fn encode<T: Message>(message: &T) -> Result<Vec<u8>, postcard::Error> {
    postcard::to_allocvec(message)
}

/// Decodes and validates one message of type `T`.
pub fn decode<T: Message>(bytes: &[u8]) -> Result<T, DecodeError> {
    let message = T::NAME;
    // The header leads every message, so its version can be read before trusting the rest.
    let (header, _) = postcard::take_from_bytes::<Header>(bytes)
        .map_err(|source| DecodeError::Malformed { message, source })?;
    if header.schema_version != SCHEMA_VERSION {
        return Err(DecodeError::SchemaVersion {
            message,
            got: header.schema_version,
        });
    }
    let (value, rest) = postcard::take_from_bytes::<T>(bytes)
        .map_err(|source| DecodeError::Malformed { message, source })?;
    if !rest.is_empty() {
        return Err(DecodeError::TrailingBytes {
            message,
            count: rest.len(),
        });
    }
    value
        .validate()
        .map_err(|field| DecodeError::Invalid { message, field })?;
    Ok(value)
}

/// The header at the front of any message's bytes, without decoding the rest (recorders
/// read stamps this way). `None` if the bytes do not start with a header.
pub fn peek_header(bytes: &[u8]) -> Option<Header> {
    postcard::take_from_bytes::<Header>(bytes)
        .ok()
        .map(|(h, _)| h)
}

/// A decoded message of any Skyhook topic.
#[derive(Debug, Clone, PartialEq)]
pub enum AnyMessage {
    CameraFrame(Box<CameraFrame>),
    PayloadObservation(PayloadObservation),
    Transition(Transition),
    LatentPosterior(LatentPosterior),
    VelocityCommand(VelocityCommand),
    FlightCommand(FlightCommand),
    Reference(Reference),
    PhaseEvent(PhaseEvent),
    FrameLatency(FrameLatency),
    Telemetry(Telemetry),
    SimGroundTruth(SimGroundTruth),
    Clock(Clock),
    PlanPreview(PlanPreview),
    SimCamera(SimCamera),
}

/// Serialises as the message it holds: postcard gives that message's wire bytes, JSON its
/// fields (what the golden `.json` files and the Python client's output are).
impl serde::Serialize for AnyMessage {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        match self {
            AnyMessage::CameraFrame(m) => m.serialize(s),
            AnyMessage::PayloadObservation(m) => m.serialize(s),
            AnyMessage::Transition(m) => m.serialize(s),
            AnyMessage::LatentPosterior(m) => m.serialize(s),
            AnyMessage::VelocityCommand(m) => m.serialize(s),
            AnyMessage::FlightCommand(m) => m.serialize(s),
            AnyMessage::Reference(m) => m.serialize(s),
            AnyMessage::PhaseEvent(m) => m.serialize(s),
            AnyMessage::FrameLatency(m) => m.serialize(s),
            AnyMessage::Telemetry(m) => m.serialize(s),
            AnyMessage::SimGroundTruth(m) => m.serialize(s),
            AnyMessage::Clock(m) => m.serialize(s),
            AnyMessage::PlanPreview(m) => m.serialize(s),
            AnyMessage::SimCamera(m) => m.serialize(s),
        }
    }
}

/// Decodes a payload received on `skyhook/<drone>/<suffix>` by the message its topic carries.
pub fn decode_any(suffix: &str, bytes: &[u8]) -> Result<AnyMessage, DecodeError> {
    use keys::*;
    let topic = ALL_TOPICS
        .iter()
        .find(|t| t.suffix == suffix)
        .ok_or_else(|| DecodeError::UnknownTopic(suffix.to_owned()))?;
    Ok(match topic.message {
        CameraFrame::NAME => AnyMessage::CameraFrame(Box::new(decode(bytes)?)),
        PayloadObservation::NAME => AnyMessage::PayloadObservation(decode(bytes)?),
        Transition::NAME => AnyMessage::Transition(decode(bytes)?),
        LatentPosterior::NAME => AnyMessage::LatentPosterior(decode(bytes)?),
        VelocityCommand::NAME => AnyMessage::VelocityCommand(decode(bytes)?),
        FlightCommand::NAME => AnyMessage::FlightCommand(decode(bytes)?),
        Reference::NAME => AnyMessage::Reference(decode(bytes)?),
        PhaseEvent::NAME => AnyMessage::PhaseEvent(decode(bytes)?),
        FrameLatency::NAME => AnyMessage::FrameLatency(decode(bytes)?),
        Telemetry::NAME => AnyMessage::Telemetry(decode(bytes)?),
        SimGroundTruth::NAME => AnyMessage::SimGroundTruth(decode(bytes)?),
        Clock::NAME => AnyMessage::Clock(decode(bytes)?),
        PlanPreview::NAME => AnyMessage::PlanPreview(decode(bytes)?),
        SimCamera::NAME => AnyMessage::SimCamera(decode(bytes)?),
        other => {
            return Err(DecodeError::UnknownTopic(format!(
                "{suffix} (message {other})"
            )))
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn command() -> VelocityCommand {
        VelocityCommand {
            header: Header::default(),
            tick: 3,
            velocity: Velocity3 {
                x_mps: 0.2,
                y_mps: 0.0,
                z_mps: -0.1,
            },
            yaw_rate_radps: 0.0,
            ttl_ms: 500,
            sender: "planner/0".to_owned(),
        }
    }

    #[test]
    fn round_trip() {
        let bytes = encode(&command()).unwrap();
        assert_eq!(decode::<VelocityCommand>(&bytes).unwrap(), command());
    }

    #[test]
    fn every_truncation_is_refused() {
        let bytes = encode(&command()).unwrap();
        for len in 0..bytes.len() {
            let err = decode::<VelocityCommand>(&bytes[..len]).unwrap_err();
            assert!(matches!(err, DecodeError::Malformed { .. }), "{len}: {err}");
        }
    }

    #[test]
    fn trailing_bytes_are_refused() {
        let mut bytes = encode(&command()).unwrap();
        bytes.push(0);
        let err = decode::<VelocityCommand>(&bytes).unwrap_err();
        assert!(
            matches!(err, DecodeError::TrailingBytes { count: 1, .. }),
            "{err}"
        );
    }

    #[test]
    fn other_schema_versions_are_refused_by_name() {
        let mut msg = command();
        msg.header.schema_version = SCHEMA_VERSION + 1;
        let err = decode::<VelocityCommand>(&encode(&msg).unwrap()).unwrap_err();
        assert!(matches!(err, DecodeError::SchemaVersion { got, .. } if got == SCHEMA_VERSION + 1));
        assert!(err.to_string().contains("schema version"));
    }

    #[test]
    fn non_finite_numbers_name_the_field() {
        for bad in [f64::NAN, f64::INFINITY, f64::NEG_INFINITY] {
            let mut msg = command();
            msg.velocity.y_mps = bad;
            let err = decode::<VelocityCommand>(&encode(&msg).unwrap()).unwrap_err();
            match err {
                DecodeError::Invalid { field, .. } => assert_eq!(field.field, "velocity.y_mps"),
                other => panic!("expected Invalid, got {other}"),
            }
        }
    }

    #[test]
    fn frame_with_wrong_byte_count_is_refused() {
        let frame = CameraFrame {
            header: Header::default(),
            tick: 0,
            width: 4,
            height: 2,
            encoding: PixelEncoding::Bgr8,
            stride_bytes: 12,
            data: vec![0; 23],
        };
        let err = decode::<CameraFrame>(&encode(&frame).unwrap()).unwrap_err();
        assert!(err.to_string().contains("`data`"), "{err}");
    }

    #[test]
    fn huge_declared_lengths_do_not_allocate() {
        // A posterior header followed by a sequence claiming u32::MAX elements.
        let mut bytes = postcard::to_allocvec(&Header::default()).unwrap();
        bytes.push(0); // tick
        bytes.extend_from_slice(&[0xff, 0xff, 0xff, 0xff, 0x0f]); // mean.len() = u32::MAX
        let err = decode::<LatentPosterior>(&bytes).unwrap_err();
        assert!(matches!(err, DecodeError::Malformed { .. }), "{err}");
    }

    #[test]
    fn garbage_never_panics() {
        // A deterministic xorshift stream of garbage through every decoder.
        let mut x: u64 = 0x9e37_79b9_7f4a_7c15;
        for _ in 0..2000 {
            let len = (x % 64) as usize;
            let mut bytes = Vec::with_capacity(len);
            for _ in 0..len {
                x ^= x << 13;
                x ^= x >> 7;
                x ^= x << 17;
                bytes.push(x as u8);
            }
            for topic in keys::ALL_TOPICS {
                let _ = decode_any(topic.suffix, &bytes);
            }
        }
    }
}
