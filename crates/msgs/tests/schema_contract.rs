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

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct FieldSchema {
    name: String,
    #[serde(rename = "type")]
    ty: String,
    #[allow(dead_code)]
    unit: String,
    #[allow(dead_code)]
    doc: String,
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
    rate_hz: toml::Value,
    reliability: String,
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

#[test]
fn schema_file_describes_exactly_the_rust_types() {
    let schema: MessagesFile = read_schema("messages.toml");
    assert_eq!(schema.schema_version, SCHEMA_VERSION, "schema_version");
    let registry = traced_registry();

    let mut mismatches = Vec::new();
    for (name, container) in &registry {
        match container {
            ContainerFormat::Struct(fields) => {
                let code: Vec<(String, String)> = fields
                    .iter()
                    .map(|f| (f.name.clone(), format_name(&f.value)))
                    .collect();
                match schema.structs.get(name) {
                    None => mismatches.push(format!("struct {name} is missing from messages.toml")),
                    Some(s) => {
                        let file: Vec<(String, String)> = s
                            .fields
                            .iter()
                            .map(|f| (f.name.clone(), f.ty.clone()))
                            .collect();
                        if file != code {
                            mismatches.push(format!(
                                "struct {name}: code has {code:?}, messages.toml has {file:?}"
                            ));
                        }
                    }
                }
            }
            ContainerFormat::Enum(variants) => {
                let code: Vec<String> = variants.values().map(|v| v.name.clone()).collect();
                match schema.enums.get(name) {
                    None => mismatches.push(format!("enum {name} is missing from messages.toml")),
                    Some(e) if e.variants != code => mismatches.push(format!(
                        "enum {name}: code has {code:?}, messages.toml has {:?}",
                        e.variants
                    )),
                    Some(_) => {}
                }
            }
            other => mismatches.push(format!("{name}: unexpected container {other:?}")),
        }
    }
    for name in schema.structs.keys().chain(schema.enums.keys()) {
        if !registry.contains_key(name) {
            mismatches.push(format!(
                "messages.toml describes {name}, which the code does not have"
            ));
        }
    }
    assert!(
        mismatches.is_empty(),
        "schemas/messages.toml disagrees with the code:\n{}",
        mismatches.join("\n")
    );
}

#[test]
fn key_table_lists_exactly_the_keys_in_code() {
    let file: KeysFile = read_schema("keys.toml");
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

fn encode_any(message: &AnyMessage) -> Vec<u8> {
    match message {
        AnyMessage::CameraFrame(m) => encode(m.as_ref()),
        AnyMessage::PayloadObservation(m) => encode(m),
        AnyMessage::Transition(m) => encode(m),
        AnyMessage::LatentPosterior(m) => encode(m),
        AnyMessage::VelocityCommand(m) => encode(m),
        AnyMessage::FlightCommand(m) => encode(m),
        AnyMessage::Reference(m) => encode(m),
        AnyMessage::PhaseEvent(m) => encode(m),
        AnyMessage::FrameLatency(m) => encode(m),
        AnyMessage::Telemetry(m) => encode(m),
        AnyMessage::SimGroundTruth(m) => encode(m),
        AnyMessage::Clock(m) => encode(m),
        AnyMessage::PlanPreview(m) => encode(m),
        AnyMessage::SimCamera(m) => encode(m),
    }
    .unwrap()
}

fn suffix_of(message_name: &str) -> &'static str {
    ALL_TOPICS
        .iter()
        .find(|t| t.message == message_name)
        .map(|t| t.suffix)
        .unwrap()
}

#[test]
fn golden_bytes_match_both_ways() {
    let bless = std::env::var_os("SKYHOOK_BLESS").is_some();
    let samples = samples();
    let mut names: Vec<_> = samples.iter().map(|(n, _)| *n).collect();
    names.sort_unstable();
    names.dedup();
    let mut in_topics: Vec<_> = ALL_TOPICS.iter().map(|t| t.message).collect();
    in_topics.sort_unstable();
    in_topics.dedup();
    assert_eq!(
        names, in_topics,
        "every message needs exactly one golden sample"
    );

    for (name, message) in samples {
        let path = schemas_dir().join("golden").join(format!("{name}.hex"));
        let bytes = encode_any(&message);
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
            "{name}: encoding differs from {}",
            path.display()
        );
        let decoded = decode_any(suffix_of(name), &golden).unwrap();
        assert_eq!(
            decoded, message,
            "{name}: golden bytes decode to something else"
        );
    }
}

#[test]
fn python_reference_decoder_reads_the_golden_observation() {
    let script = schemas_dir().join("decode_state.py");
    let output = std::process::Command::new("python3")
        .arg(&script)
        .arg("--golden")
        .output()
        .expect("python3 runs (it is part of every supported machine)");
    assert!(
        output.status.success(),
        "{}",
        String::from_utf8_lossy(&output.stderr)
    );
    let decoded: serde_json::Value = serde_json::from_slice(&output.stdout).unwrap();
    let AnyMessage::PayloadObservation(expected) = samples()
        .into_iter()
        .find(|(n, _)| *n == PayloadObservation::NAME)
        .unwrap()
        .1
    else {
        unreachable!()
    };
    assert_eq!(decoded["tick"], expected.tick);
    assert_eq!(decoded["valid"], expected.valid);
    assert_eq!(
        decoded["state"]["area_frac"].as_f64().unwrap(),
        expected.state.area_frac
    );
    assert_eq!(decoded["u_px"].as_f64().unwrap(), expected.u_px);
    assert_eq!(
        decoded["header"]["stamp"]["wall_time_ns"],
        expected.header.stamp.wall_time_ns
    );
    assert_eq!(decoded["image_height"], expected.image_height);
}
