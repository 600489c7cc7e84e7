//! Ties the Rust message types to the language-neutral contract in `schemas/`:
//! - the serde layout of every type, traced from the code, equals `schemas/messages.toml`;
//! - the keys in `schemas/keys.toml` are exactly the keys the code defines;
//! - golden byte vectors in `schemas/golden/` decode to the canonical samples and the samples
//!   encode to them, byte for byte.
//!
//! After an intentional layout change, bump `SCHEMA_VERSION`, edit `schemas/messages.toml`
//! and rewrite the golden files with `SKYHOOK_BLESS=1 cargo test --workspace --test schema_contract`.

use std::collections::BTreeMap;
use std::path::PathBuf;

use serde::Deserialize;
use serde_reflection::{ContainerFormat, Format, Samples, Tracer, TracerConfig};
use skyhook_msgs::keys::ALL_TOPICS;
use skyhook_msgs::*;

/// This package's directory, as cargo gives it when running the test (read at run time: a
/// test binary reused from a clone at another path would otherwise look in that clone).
fn manifest_dir() -> std::path::PathBuf {
    std::env::var_os("CARGO_MANIFEST_DIR")
        .map(std::path::PathBuf::from)
        .unwrap_or_else(|| env!("CARGO_MANIFEST_DIR").into())
}

fn schemas_dir() -> PathBuf {
    manifest_dir().join("../../schemas")
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct MessagesFile {
    schema_version: u16,
    structs: BTreeMap<String, StructSchema>,
    enums: BTreeMap<String, EnumSchema>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct StructSchema {
    #[allow(dead_code)]
    doc: String,
    fields: Vec<FieldSchema>,
}

/// One field; the constraints are read by the Python client and checked against the Rust
/// decoder by [`every_constraint_is_the_decoders`] (named here so a misspelt one fails).
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
#[allow(dead_code)]
struct FieldSchema {
    name: String,
    #[serde(rename = "type")]
    ty: String,
    unit: String,
    doc: String,
    min: Option<toml::Value>,
    max: Option<toml::Value>,
    above: Option<toml::Value>,
    each_above: Option<f64>,
    len: Option<[u64; 2]>,
    len_as: Option<String>,
    len_at_most: Option<String>,
    len_is: Option<Vec<String>>,
    at_least_pixels_of: Option<[String; 2]>,
    text: Option<String>,
    unit_norm: Option<f64>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct EnumSchema {
    #[allow(dead_code)]
    doc: String,
    variants: Vec<String>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct KeysFile {
    keys: BTreeMap<String, KeySchema>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
#[allow(dead_code)]
struct KeySchema {
    message: String,
    publishers: Vec<String>,
    cadence: String,
    rate_hz: Option<f64>,
    reliability: String,
    congestion_control: String,
    priority: String,
    express: bool,
    encoding: String,
    doc: String,
}

fn read_schema<T: for<'de> Deserialize<'de>>(file: &str) -> T {
    let path = schemas_dir().join(file);
    let text = std::fs::read_to_string(&path)
        .unwrap_or_else(|e| panic!("cannot read {}: {e}", path.display()));
    toml::from_str(&text).unwrap_or_else(|e| panic!("{} is not valid: {e}", path.display()))
}

fn format_name(format: &Format) -> String {
    match format {
        Format::TypeName(name) => name.clone(),
        Format::Unit => "unit".into(),
        Format::Bool => "bool".into(),
        Format::U8 => "u8".into(),
        Format::U16 => "u16".into(),
        Format::U32 => "u32".into(),
        Format::U64 => "u64".into(),
        Format::I64 => "i64".into(),
        Format::F32 => "f32".into(),
        Format::F64 => "f64".into(),
        Format::Str => "string".into(),
        Format::Bytes => "bytes".into(),
        Format::Option(inner) => format!("option<{}>", format_name(inner)),
        Format::Seq(inner) => format!("seq<{}>", format_name(inner)),
        Format::TupleArray { content, size } => format!("[{}; {size}]", format_name(content)),
        other => format!("unsupported({other:?})"),
    }
}

/// The layout of every message type as serde sees it.
fn traced_registry() -> serde_reflection::Registry {
    let mut tracer = Tracer::new(TracerConfig::default());
    // Enums must be traced on their own first so every variant is known.
    tracer.trace_simple_type::<PixelEncoding>().unwrap();
    tracer.trace_simple_type::<FlightAction>().unwrap();
    tracer.trace_simple_type::<Phase>().unwrap();
    tracer.trace_simple_type::<LinkState>().unwrap();
    tracer.trace_simple_type::<ReferenceStatus>().unwrap();
    let samples = Samples::new();
    tracer.trace_type::<CameraFrame>(&samples).unwrap();
    tracer.trace_type::<PayloadObservation>(&samples).unwrap();
    tracer.trace_type::<Transition>(&samples).unwrap();
    tracer.trace_type::<LatentPosterior>(&samples).unwrap();
    tracer.trace_type::<VelocityCommand>(&samples).unwrap();
    tracer.trace_type::<FlightCommand>(&samples).unwrap();
    tracer.trace_type::<Reference>(&samples).unwrap();
    tracer.trace_type::<PhaseEvent>(&samples).unwrap();
    tracer.trace_type::<FrameLatency>(&samples).unwrap();
    tracer.trace_type::<Telemetry>(&samples).unwrap();
    tracer.trace_type::<SimGroundTruth>(&samples).unwrap();
    tracer.trace_type::<Clock>(&samples).unwrap();
    tracer.trace_type::<PlanPreview>(&samples).unwrap();
    tracer.trace_type::<SimCamera>(&samples).unwrap();
    tracer.registry().unwrap()
}

/// Where the traced layout of the code and messages.toml's `(name, type)` lists differ.
fn layout_mismatches(
    registry: &serde_reflection::Registry,
    structs: &StructLayouts,
    enums: &EnumLayouts,
) -> Vec<String> {
    let mut mismatches = Vec::new();
    for (name, container) in registry {
        match container {
            ContainerFormat::Struct(fields) => {
                let code: Vec<(String, String)> = fields
                    .iter()
                    .map(|f| (f.name.clone(), format_name(&f.value)))
                    .collect();
                match structs.get(name) {
                    None => mismatches.push(format!("struct {name} is missing from messages.toml")),
                    Some(file) if *file != code => mismatches.push(format!(
                        "struct {name}: code has {code:?}, messages.toml has {file:?}"
                    )),
                    Some(_) => {}
                }
            }
            ContainerFormat::Enum(variants) => {
                let code: Vec<String> = variants.values().map(|v| v.name.clone()).collect();
                match enums.get(name) {
                    None => mismatches.push(format!("enum {name} is missing from messages.toml")),
                    Some(e) if *e != code => mismatches.push(format!(
                        "enum {name}: code has {code:?}, messages.toml has {e:?}"
                    )),
                    Some(_) => {}
                }
            }
            other => mismatches.push(format!("{name}: unexpected container {other:?}")),
        }
    }
    for name in structs.keys().chain(enums.keys()) {
        if !registry.contains_key(name) {
            mismatches.push(format!(
                "messages.toml describes {name}, which the code does not have"
            ));
        }
    }
    mismatches
}

/// Each struct's fields as `(name, type)`, by struct name.
type StructLayouts = BTreeMap<String, Vec<(String, String)>>;
/// Each enum's variants, by enum name.
type EnumLayouts = BTreeMap<String, Vec<String>>;

/// messages.toml's structs and enums as `(name, type)` lists.
fn file_layout(schema: &MessagesFile) -> (StructLayouts, EnumLayouts) {
    let structs = schema
        .structs
        .iter()
        .map(|(name, s)| {
            let fields = s.fields.iter().map(|f| (f.name.clone(), f.ty.clone()));
            (name.clone(), fields.collect())
        })
        .collect();
    let enums = schema
        .enums
        .iter()
        .map(|(name, e)| (name.clone(), e.variants.clone()))
        .collect();
    (structs, enums)
}

#[test]
fn schema_file_describes_exactly_the_rust_types() {
    let schema: MessagesFile = read_schema("messages.toml");
    assert_eq!(schema.schema_version, SCHEMA_VERSION, "schema_version");
    let (structs, enums) = file_layout(&schema);
    let mismatches = layout_mismatches(&traced_registry(), &structs, &enums);
    assert!(
        mismatches.is_empty(),
        "schemas/messages.toml disagrees with the code:\n{}",
        mismatches.join("\n")
    );
}

#[test]
fn key_table_lists_exactly_the_keys_in_code() {
    let file: KeysFile = read_schema("keys.toml");
    for (suffix, k) in &file.keys {
        match (k.cadence.as_str(), k.rate_hz) {
            ("periodic", Some(hz)) if hz > 0.0 => {}
            ("event", None) => {}
            (cadence, rate) => panic!("{suffix}: cadence {cadence} with rate_hz {rate:?}"),
        }
        assert!(
            ["block", "drop"].contains(&k.congestion_control.as_str()) || suffix == "camera/frame",
            "{suffix}: congestion_control {}",
            k.congestion_control
        );
        assert_eq!(
            (k.priority.as_str(), k.express, k.encoding.as_str()),
            ("interactive_high", true, "none"),
            "{suffix}: what every Skyhook publisher declares (crates/bus/src/typed.rs)"
        );
    }
    let from_file: BTreeMap<String, String> = file
        .keys
        .into_iter()
        .map(|(suffix, k)| (suffix, k.message))
        .collect();
    let from_code: BTreeMap<String, String> = ALL_TOPICS
        .iter()
        .map(|t| (t.suffix.to_owned(), t.message.to_owned()))
        .collect();
    assert_eq!(
        from_file, from_code,
        "schemas/keys.toml disagrees with keys.rs"
    );
}

fn header(seq: u64) -> Header {
    Header {
        schema_version: SCHEMA_VERSION,
        seq,
        stamp: Stamp {
            wall_time_ns: 1_765_000_000_123_456_789,
            sim_time_ns: 2_500_000_000,
        },
    }
}

const STATE_A: PayloadState = PayloadState {
    u_frac: 0.5,
    v_frac: 0.35,
    area_frac: 0.0007459,
};
const STATE_B: PayloadState = PayloadState {
    u_frac: 0.75,
    v_frac: 0.6,
    area_frac: 0.001,
};
const ACTION: Velocity3 = Velocity3 {
    x_mps: 0.25,
    y_mps: -0.5,
    z_mps: 0.125,
};

/// One canonical example of every message; the golden files are these, encoded.
#[allow(
    clippy::too_many_lines,
    reason = "the list of every message's example, one entry each"
)]
fn samples() -> Vec<(&'static str, AnyMessage)> {
    vec![
        (
            CameraFrame::NAME,
            AnyMessage::CameraFrame(Box::new(CameraFrame {
                header: header(1),
                tick: 10,
                width: 2,
                height: 2,
                encoding: PixelEncoding::Bgr8,
                stride_bytes: 6,
                data: (0u8..12).collect(),
            })),
        ),
        (
            PayloadObservation::NAME,
            AnyMessage::PayloadObservation(PayloadObservation {
                header: header(2),
                tick: 10,
                frame_seq: 1,
                frame_stamp: header(1).stamp,
                valid: true,
                state: STATE_A,
                u_px: 320.0,
                v_px: 168.0,
                area_px2: 229.14,
                image_width: 640,
                image_height: 480,
            }),
        ),
        (
            Transition::NAME,
            AnyMessage::Transition(Transition {
                header: header(3),
                tick: 10,
                state: STATE_A,
                action: ACTION,
                next_state: STATE_B,
                history: vec![HistoryStep {
                    state: STATE_B,
                    action: Velocity3::ZERO,
                }],
            }),
        ),
        (
            LatentPosterior::NAME,
            AnyMessage::LatentPosterior(LatentPosterior {
                header: header(4),
                tick: 9,
                mean: vec![-1.25],
                variance: vec![0.0625],
                transitions_used: 20,
                elbo: -3.5,
                steps: 120,
            }),
        ),
        (
            VelocityCommand::NAME,
            AnyMessage::VelocityCommand(VelocityCommand {
                header: header(5),
                tick: 10,
                velocity: ACTION,
                yaw_rate_radps: 0.0,
                ttl_ms: 500,
                sender: "planner/5f1c0e2a".to_owned(),
            }),
        ),
        (
            FlightCommand::NAME,
            AnyMessage::FlightCommand(FlightCommand {
                header: header(6),
                action: FlightAction::ReleasePayload,
                sender: "planner/5f1c0e2a".to_owned(),
            }),
        ),
        (
            Reference::NAME,
            AnyMessage::Reference(Reference {
                header: header(7),
                path_name: "circle".into(),
                start_tick: 0,
                waypoints: vec![STATE_A, STATE_B],
                status: ReferenceStatus::Following,
            }),
        ),
        (
            PhaseEvent::NAME,
            AnyMessage::PhaseEvent(PhaseEvent {
                header: header(8),
                tick: 11,
                phase: Phase::PayloadAttached,
                confidence: 0.75,
                evidence: "cargo 14 px below the magnet, 11 px from where it rested".into(),
            }),
        ),
        (
            FrameLatency::NAME,
            AnyMessage::FrameLatency(FrameLatency {
                header: header(13),
                frame: 42,
                latency_ms: 38.5,
                resynchronised: 1,
            }),
        ),
        (
            Telemetry::NAME,
            AnyMessage::Telemetry(Telemetry {
                header: header(9),
                link: LinkState::Connected,
                flying: true,
                pitch_deg: 1.0,
                roll_deg: -2.0,
                yaw_deg: 90.0,
                velocity: ACTION,
                height_m: 1.2,
                tof_m: 1.25,
                flight_time_s: 42.0,
                battery_pct: 87,
                temperature_c: 61.5,
            }),
        ),
        (
            SimGroundTruth::NAME,
            AnyMessage::SimGroundTruth(SimGroundTruth {
                header: header(10),
                tick: 10,
                frame_seq: 1,
                drone_position_m: [0.0, 1.5, 1.2],
                drone_velocity_mps: [0.25, 0.0, 0.0],
                payload_position_m: [0.0, 1.5, 0.96],
                payload_velocity_mps: [0.25, 0.0, 0.0],
                cable_length_m: 0.24,
                cable_taut: true,
                payload_attached: true,
                projection: PayloadProjection {
                    in_view: true,
                    u_px: 320.0,
                    v_px: 168.0,
                    area_px2: 229.14,
                    state: STATE_A,
                },
            }),
        ),
        (
            Clock::NAME,
            AnyMessage::Clock(Clock {
                header: header(11),
                tick: 10,
                control_period_ns: 250_000_000,
            }),
        ),
        (
            PlanPreview::NAME,
            AnyMessage::PlanPreview(PlanPreview {
                header: header(12),
                tick: 10,
                frame_stamp: header(3).stamp,
                state: STATE_A,
                goals: vec![STATE_B, STATE_A],
                predicted: vec![STATE_A],
            }),
        ),
        (
            SimCamera::NAME,
            AnyMessage::SimCamera(SimCamera {
                header: header(13),
                width_px: 640,
                height_px: 480,
                fx_px: 500.0,
                fy_px: 500.0,
                cx_px: 320.0,
                cy_px: 240.0,
                position_m: [0.0, -1.5, 1.0],
                orientation_xyzw: [-0.5, 0.5, -0.5, 0.5],
            }),
        ),
    ]
}

/// Distinct values at the edges of each type, drawn in turn, so that a field read with the
/// wrong width or signedness, or two fields of one type read in each other's place, decode
/// to something else.
struct Edges {
    ints: std::cell::Cell<u64>,
    floats: std::cell::Cell<u64>,
}

impl Edges {
    fn new() -> Self {
        Self {
            ints: std::cell::Cell::new(0),
            floats: std::cell::Cell::new(0),
        }
    }
    fn next(counter: &std::cell::Cell<u64>) -> u64 {
        let k = counter.get();
        counter.set(k + 1);
        k
    }
    /// The largest u64s, one apart.
    fn u64(&self) -> u64 {
        u64::MAX - Self::next(&self.ints)
    }
    /// The largest u32s, one apart (five-byte varints).
    fn u32(&self) -> u32 {
        u32::MAX - Self::next(&self.ints) as u32
    }
    /// Finite doubles at the ends of the range first, then distinct ones of both signs and
    /// far-apart magnitudes.
    fn f64(&self) -> f64 {
        let k = Self::next(&self.floats);
        match k {
            0 => f64::MAX,
            1 => -5e-324,
            2 => -1.5e300,
            3 => f64::MIN_POSITIVE,
            4 => 0.1 + 0.2,
            5 => -f64::MAX,
            _ if k.is_multiple_of(2) => (k as f64 + 0.5) * 1e10,
            _ => -(k as f64 + 0.25) * 1e-10,
        }
    }
    /// A non-negative double.
    fn non_negative(&self) -> f64 {
        self.f64().abs()
    }
    fn f64x3(&self) -> [f64; 3] {
        [self.f64(), self.f64(), self.f64()]
    }
    fn header(&self) -> Header {
        Header {
            schema_version: SCHEMA_VERSION,
            seq: self.u64(),
            stamp: Stamp {
                wall_time_ns: self.u64(),
                sim_time_ns: self.u64(),
            },
        }
    }
    fn state(&self) -> PayloadState {
        PayloadState {
            u_frac: self.f64(),
            v_frac: self.f64(),
            area_frac: self.non_negative(),
        }
    }
    fn velocity(&self) -> Velocity3 {
        Velocity3::from_array(self.f64x3())
    }
}

/// Text of exactly `bytes` bytes, mostly outside ASCII (two- and three-byte UTF-8).
fn text_of(bytes: usize) -> String {
    let mut s = String::new();
    for c in "ñ→ü€ö".chars().cycle() {
        if s.len() + c.len_utf8() > bytes {
            break;
        }
        s.push(c);
    }
    while s.len() < bytes {
        s.push('x');
    }
    s
}

/// A second example of every message, at the edges the first does not reach: the largest
/// integers the constraints allow in every width, `false` bools, bytes ≥ 128, empty and full
/// sequences, non-ASCII text, the last enum variants, every value of a type distinct. Their
/// golden files are `<Message>.edge.hex`.
#[allow(
    clippy::too_many_lines,
    reason = "the list of every message's edge example, one entry each"
)]
fn edge_samples() -> Vec<(&'static str, AnyMessage)> {
    let e = Edges::new();
    let sender = text_of(MAX_SENDER_BYTES);
    vec![
        (
            CameraFrame::NAME,
            AnyMessage::CameraFrame(Box::new(CameraFrame {
                header: e.header(),
                tick: e.u64(),
                width: MAX_FRAME_SIDE_PX,
                height: 1,
                encoding: PixelEncoding::Mono8,
                // A padded row: one byte beyond the pixels.
                stride_bytes: MAX_FRAME_SIDE_PX + 1,
                data: (0..MAX_FRAME_SIDE_PX + 1)
                    .map(|i| (255 - i % 256) as u8)
                    .collect(),
            })),
        ),
        (
            PayloadObservation::NAME,
            AnyMessage::PayloadObservation(PayloadObservation {
                header: e.header(),
                tick: e.u64(),
                frame_seq: e.u64(),
                frame_stamp: e.header().stamp,
                valid: false,
                state: e.state(),
                u_px: e.f64(),
                v_px: e.f64(),
                area_px2: e.f64(),
                image_width: e.u32(),
                image_height: e.u32(),
            }),
        ),
        (
            Transition::NAME,
            AnyMessage::Transition(Transition {
                header: e.header(),
                tick: e.u64(),
                state: e.state(),
                action: e.velocity(),
                next_state: e.state(),
                history: (0..MAX_HISTORY_STEPS)
                    .map(|_| HistoryStep {
                        state: e.state(),
                        action: e.velocity(),
                    })
                    .collect(),
            }),
        ),
        (
            LatentPosterior::NAME,
            AnyMessage::LatentPosterior(LatentPosterior {
                header: e.header(),
                tick: e.u64(),
                mean: (0..MAX_LATENT_DIM).map(|_| e.f64()).collect(),
                variance: (0..MAX_LATENT_DIM)
                    .map(|_| e.non_negative().max(5e-324))
                    .collect(),
                transitions_used: e.u32(),
                elbo: e.f64(),
                steps: e.u64(),
            }),
        ),
        (
            VelocityCommand::NAME,
            AnyMessage::VelocityCommand(VelocityCommand {
                header: e.header(),
                tick: e.u64(),
                velocity: e.velocity(),
                yaw_rate_radps: e.f64(),
                ttl_ms: MAX_COMMAND_TTL_MS,
                sender: sender.clone(),
            }),
        ),
        (
            FlightCommand::NAME,
            AnyMessage::FlightCommand(FlightCommand {
                header: e.header(),
                action: FlightAction::ReleaseControl,
                sender: sender.clone(),
            }),
        ),
        (
            Reference::NAME,
            AnyMessage::Reference(Reference {
                header: e.header(),
                path_name: text_of(64),
                start_tick: e.u64(),
                waypoints: (0..MAX_REFERENCE_WAYPOINTS).map(|_| e.state()).collect(),
                status: ReferenceStatus::MissionAborted,
            }),
        ),
        (
            PhaseEvent::NAME,
            AnyMessage::PhaseEvent(PhaseEvent {
                header: e.header(),
                tick: e.u64(),
                phase: Phase::Flush,
                confidence: 1.0,
                evidence: text_of(MAX_PHASE_EVIDENCE_BYTES),
            }),
        ),
        (
            FrameLatency::NAME,
            AnyMessage::FrameLatency(FrameLatency {
                header: e.header(),
                frame: e.u64(),
                latency_ms: f64::MAX,
                resynchronised: e.u64(),
            }),
        ),
        (
            Telemetry::NAME,
            AnyMessage::Telemetry(Telemetry {
                header: e.header(),
                link: LinkState::Lost,
                flying: false,
                pitch_deg: e.f64(),
                roll_deg: e.f64(),
                yaw_deg: e.f64(),
                velocity: e.velocity(),
                height_m: e.f64(),
                tof_m: e.f64(),
                flight_time_s: e.f64(),
                // The only u8 on the wire; its range ends at 100, below 128.
                battery_pct: 100,
                temperature_c: e.f64(),
            }),
        ),
        (
            SimGroundTruth::NAME,
            AnyMessage::SimGroundTruth(SimGroundTruth {
                header: e.header(),
                tick: e.u64(),
                frame_seq: e.u64(),
                drone_position_m: e.f64x3(),
                drone_velocity_mps: e.f64x3(),
                payload_position_m: e.f64x3(),
                payload_velocity_mps: e.f64x3(),
                cable_length_m: e.f64(),
                // Unlike each other, so that swapping them shows (a slack cable with the
                // payload hanging is a swing's top).
                cable_taut: false,
                payload_attached: true,
                projection: PayloadProjection {
                    in_view: false,
                    u_px: e.f64(),
                    v_px: e.f64(),
                    area_px2: e.f64(),
                    state: e.state(),
                },
            }),
        ),
        (
            Clock::NAME,
            AnyMessage::Clock(Clock {
                header: e.header(),
                tick: e.u64(),
                control_period_ns: e.u64(),
            }),
        ),
        (
            PlanPreview::NAME,
            AnyMessage::PlanPreview(PlanPreview {
                header: e.header(),
                tick: e.u64(),
                frame_stamp: e.header().stamp,
                state: e.state(),
                goals: (0..MAX_PLAN_HORIZON).map(|_| e.state()).collect(),
                predicted: Vec::new(),
            }),
        ),
        (
            SimCamera::NAME,
            AnyMessage::SimCamera(SimCamera {
                header: e.header(),
                width_px: e.u32(),
                height_px: e.u32(),
                fx_px: f64::MAX,
                fy_px: 5e-324,
                cx_px: e.f64(),
                cy_px: e.f64(),
                position_m: e.f64x3(),
                orientation_xyzw: [0.0, -0.6, 0.0, 0.8],
            }),
        ),
    ]
}

fn encode_any(message: &AnyMessage) -> Vec<u8> {
    postcard::to_allocvec(message).unwrap()
}

fn suffix_of(message_name: &str) -> &'static str {
    ALL_TOPICS
        .iter()
        .find(|t| t.message == message_name)
        .map(|t| t.suffix)
        .unwrap()
}

/// `schemas/golden/<name>.<variant>.hex` (`canonical` has no variant in the name).
fn golden_path(name: &str, variant: &str) -> PathBuf {
    let file = if variant == "canonical" {
        format!("{name}.hex")
    } else {
        format!("{name}.{variant}.hex")
    };
    schemas_dir().join("golden").join(file)
}

#[test]
fn golden_bytes_and_values_match_both_ways() {
    let bless = std::env::var_os("SKYHOOK_BLESS").is_some();
    let mut in_topics: Vec<_> = ALL_TOPICS.iter().map(|t| t.message).collect();
    in_topics.sort_unstable();
    in_topics.dedup();
    let mut expected_values: BTreeMap<&str, serde_json::Map<String, serde_json::Value>> =
        BTreeMap::new();
    for (variant, samples) in [("canonical", samples()), ("edge", edge_samples())] {
        let mut names: Vec<_> = samples.iter().map(|(n, _)| *n).collect();
        names.sort_unstable();
        names.dedup();
        assert_eq!(
            names, in_topics,
            "every message needs exactly one {variant} golden sample"
        );
        for (name, message) in samples {
            let path = golden_path(name, variant);
            let bytes = encode_any(&message);
            let value = serde_json::to_value(&message).unwrap();
            expected_values
                .entry(name)
                .or_default()
                .insert(variant.to_owned(), value.clone());
            if bless {
                std::fs::write(&path, format!("{}\n", hex::encode(&bytes))).unwrap();
                continue;
            }
            let text = std::fs::read_to_string(&path)
                .unwrap_or_else(|e| panic!("{}: {e} (bless with SKYHOOK_BLESS=1)", path.display()));
            let golden = hex::decode(text.trim()).unwrap();
            assert_eq!(
                hex::encode(&bytes),
                hex::encode(&golden),
                "{name} ({variant}): encoding differs from {}",
                path.display()
            );
            let decoded = decode_any(suffix_of(name), &golden).unwrap();
            assert_eq!(
                decoded, message,
                "{name} ({variant}): golden bytes decode to something else"
            );
        }
    }
    // The expected values a stranger compares with: each file is, to the character, what the
    // samples serialise to (every f64 in its shortest round-trip form). Reading them back is
    // the Python client's side of the test (Python parses floats exactly; serde_json without
    // its `float_roundtrip` feature may not).
    for (name, values) in expected_values {
        let path = schemas_dir().join("golden").join(format!("{name}.json"));
        let text = serde_json::to_string(&serde_json::Value::Object(values)).unwrap() + "\n";
        if bless {
            std::fs::write(&path, text).unwrap();
            continue;
        }
        let file = std::fs::read_to_string(&path)
            .unwrap_or_else(|e| panic!("{}: {e} (bless with SKYHOOK_BLESS=1)", path.display()));
        assert!(
            file == text,
            "golden/{name}.json is not the samples' values (bless with SKYHOOK_BLESS=1)"
        );
    }
}

fn python_client(args: &[&str]) -> std::process::Output {
    let script = schemas_dir().join("python/skyhook_wire.py");
    let output = std::process::Command::new("python3")
        .arg(&script)
        .args(args)
        .output()
        .expect("python3 runs (it is part of every supported machine)");
    assert!(
        output.status.success(),
        "skyhook_wire.py {args:?}: {}\n{}",
        String::from_utf8_lossy(&output.stdout),
        String::from_utf8_lossy(&output.stderr)
    );
    output
}

fn json_lines(output: &std::process::Output) -> Vec<serde_json::Value> {
    String::from_utf8_lossy(&output.stdout)
        .lines()
        .map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("{l}: {e}")))
        .collect()
}

/// The Python reference client, written from messages.toml alone, decodes every golden file
/// (canonical and edge) to its expected values and encodes them back byte for byte.
#[test]
fn the_python_client_decodes_and_reencodes_every_golden_file() {
    let output = python_client(&["check"]);
    let text = String::from_utf8_lossy(&output.stdout);
    let checked = text.lines().filter(|l| l.starts_with("ok ")).count();
    let files = std::fs::read_dir(schemas_dir().join("golden"))
        .unwrap()
        .filter(|e| e.as_ref().unwrap().path().extension() == Some("hex".as_ref()))
        .count();
    assert_eq!(checked, files, "{text}");
    let mut messages: Vec<_> = ALL_TOPICS.iter().map(|t| t.message).collect();
    messages.sort_unstable();
    messages.dedup();
    assert_eq!(
        files,
        2 * messages.len(),
        "canonical and edge, for each message"
    );
}

/// Each constraint in messages.toml is the Rust decoder's: the Python client breaks each one
/// in a golden message (and sets every unconstrained number to its type's extremes, and each
/// bound to its limit), and the Rust decoder refuses exactly the broken ones, naming the same
/// field. A check in the code the table does not state fails an "accepted" case; a constraint
/// the code does not keep fails a "refused" one.
#[test]
fn every_constraint_is_the_decoders() {
    let cases = json_lines(&python_client(&["violations"]));
    let (mut refused, mut accepted) = (0, 0);
    let mut wrong = Vec::new();
    for c in &cases {
        let message = c["message"].as_str().unwrap();
        let bytes = hex::decode(c["hex"].as_str().unwrap()).unwrap();
        let field = c["field"].as_str().unwrap();
        let what = format!("{message}, {}", c["case"].as_str().unwrap());
        match (
            c["expect"].as_str().unwrap(),
            decode_any(suffix_of(message), &bytes),
        ) {
            ("accepted", Ok(_)) => accepted += 1,
            ("refused", Err(DecodeError::Invalid { field: f, .. })) if f.field == field => {
                refused += 1
            }
            (expect, got) => wrong.push(format!("{what}: expected {expect}, got {got:?}")),
        }
    }
    assert!(
        wrong.is_empty(),
        "messages.toml and the decoder disagree:\n{}",
        wrong.join("\n")
    );
    assert!(
        refused >= 100 && accepted >= 100,
        "{refused} refused, {accepted} accepted"
    );
    println!("{refused} violations refused naming their field, {accepted} edge values accepted");
}

/// One change to messages.toml's field list of struct `name`.
struct Mutant {
    id: String,
    name: String,
    fields: Vec<(String, String)>,
    kind: &'static str,
}

/// Every width and signedness change of every integer field, and every swap of two fields of
/// the same type in one struct.
fn mutants(structs: &StructLayouts) -> Vec<Mutant> {
    let others = |t: &str| -> Vec<(&'static str, &'static str)> {
        let widths = ["u8", "u16", "u32", "u64"];
        let mut out: Vec<_> = widths
            .iter()
            .filter(|w| **w != t)
            .map(|w| (*w, "width"))
            .collect();
        if let Some(i) = widths.iter().position(|w| *w == t) {
            out.push((["i8", "i16", "i32", "i64"][i], "signedness"));
        }
        out
    };
    let mut out = Vec::new();
    for (name, fields) in structs {
        for (i, (field, ty)) in fields.iter().enumerate() {
            for (to, kind) in others(ty) {
                if !ty.starts_with('u') {
                    continue;
                }
                let mut changed = fields.clone();
                changed[i].1 = to.to_owned();
                out.push(Mutant {
                    id: format!("{name}.{field}-{ty}-to-{to}"),
                    name: name.clone(),
                    fields: changed,
                    kind,
                });
            }
            for j in i + 1..fields.len() {
                if fields[j].1 == *ty {
                    let mut changed = fields.clone();
                    changed.swap(i, j);
                    out.push(Mutant {
                        id: format!("{name}.{field}-swapped-with-{}", fields[j].0),
                        name: name.clone(),
                        fields: changed,
                        kind: "swap",
                    });
                }
            }
        }
    }
    out
}

/// messages.toml with struct `name`'s fields (names and types, in order) replaced.
fn mutated_file(text: &str, name: &str, fields: &[(String, String)]) -> String {
    let header = format!("[structs.{name}]");
    let at = text.find(&header).unwrap();
    let open = at + text[at..].find("fields = [").unwrap() + "fields = [".len();
    let close = open + text[open..].find("\n]").unwrap();
    let list: String = fields
        .iter()
        .map(|(n, t)| format!("\n  {{ name = \"{n}\", type = \"{t}\", unit = \"\", doc = \"\" }},"))
        .collect();
    format!("{}{list}{}", &text[..open], &text[close..])
}

/// The contract catches a field's type changed in width or signedness, or two same-typed
/// fields swapped, made to messages.toml alone or to the code alone: on mutated copies of
/// each, the layout comparison fails, and for messages.toml the golden files themselves
/// (read by the Python client with the mutated copy) catch every swap and every change the
/// wire can show. The one change bytes cannot show: a varint widened (u16 → u32, u32 → u64),
/// whose shortest encoding is the same for every value the narrower type holds, a narrowing
/// where the field's constraint keeps its values small (`width` ≤ 4096 fits a u16), and a u8
/// made i8 where its constraint keeps it below 128 (`battery_pct` ≤ 100).
#[test]
fn a_type_changed_or_two_fields_swapped_in_either_place_is_caught() {
    let text = std::fs::read_to_string(schemas_dir().join("messages.toml")).unwrap();
    let schema: MessagesFile = toml::from_str(&text).unwrap();
    let (structs, enums) = file_layout(&schema);
    let registry = traced_registry();
    let mutants = mutants(&structs);
    assert!(mutants.len() > 100, "{} mutants", mutants.len());

    // In the code alone: the traced layout changed, messages.toml not.
    for m in &mutants {
        let mut code = registry.clone();
        let Some(ContainerFormat::Struct(fields)) = code.get_mut(&m.name) else {
            panic!("{} is not a traced struct", m.name)
        };
        for (f, (name, ty)) in fields.iter_mut().zip(&m.fields) {
            f.name = name.clone();
            f.value = match ty.as_str() {
                "u8" => Format::U8,
                "u16" => Format::U16,
                "u32" => Format::U32,
                "u64" => Format::U64,
                "i8" => Format::I8,
                "i16" => Format::I16,
                "i32" => Format::I32,
                "i64" => Format::I64,
                _ => f.value.clone(),
            };
        }
        assert!(
            !layout_mismatches(&code, &structs, &enums).is_empty(),
            "{} in the code went unnoticed",
            m.id
        );
    }

    // In messages.toml alone: the layout comparison, and the goldens through a client that
    // trusts the mutated copy.
    let dir = std::env::temp_dir().join(format!("skyhook-mutants-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    for m in &mutants {
        let mut file = structs.clone();
        file.insert(m.name.clone(), m.fields.clone());
        assert!(
            !layout_mismatches(&registry, &file, &enums).is_empty(),
            "{} in messages.toml went unnoticed",
            m.id
        );
        let mutated = mutated_file(&text, &m.name, &m.fields);
        std::fs::write(dir.join(format!("{}.toml", m.id)), mutated).unwrap();
    }
    let results = json_lines(&python_client(&["mutants", dir.to_str().unwrap()]));
    let _ = std::fs::remove_dir_all(&dir);
    assert_eq!(results.len(), mutants.len());
    let caught: BTreeMap<String, bool> = results
        .iter()
        .map(|r| {
            (
                r["mutant"].as_str().unwrap().to_owned(),
                r["caught"].as_bool().unwrap(),
            )
        })
        .collect();
    let mut missed = Vec::new();
    let mut invisible = Vec::new();
    for m in &mutants {
        if caught[&m.id] {
            continue;
        }
        // Only a varint made another width (the same bytes for every value both hold), or a
        // u8 made i8 where the constraint keeps it below 128, may pass the goldens.
        let small_u8 = schema.structs[&m.name].fields.iter().any(|f| {
            m.id.starts_with(&format!("{}.{}-u8-", m.name, f.name))
                && f.max
                    .as_ref()
                    .and_then(|v| v.as_integer())
                    .is_some_and(|max| max < 128)
        });
        if m.kind == "width" || (m.kind == "signedness" && small_u8) {
            invisible.push(m.id.clone());
        } else {
            missed.push(m.id.clone());
        }
    }
    assert!(
        missed.is_empty(),
        "the golden files did not catch:\n{}",
        missed.join("\n")
    );
    println!(
        "{} mutants, each caught by the layout comparison in either place; the goldens caught \
         {} of them; changes the wire cannot show: {invisible:?}",
        mutants.len(),
        mutants.len() - invisible.len()
    );
}
