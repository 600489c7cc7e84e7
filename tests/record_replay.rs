//! `skyhook record`, `skyhook replay` and `skyhook dataset build` against a real lockstep
//! flight: the recording holds every key, replays bit for bit onto another drone's keys, and
//! builds into the same transitions the planner published.

use std::time::Duration;

use skyhook_bus::{ClockMode, Delivery};
use skyhook_integration_tests::*;
use skyhook_model::Dataset;
use skyhook_msgs::keys::TRANSITION;
use skyhook_planner::command_line::{ControllerKind, PlannerArgs};
use skyhook_sim::command_line::SimArgs;
use skyhook_vision::command_line::VisionArgs;
use tokio::process::Command;

const TICKS: u64 = 40;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
#[allow(
    clippy::too_many_lines,
    reason = "one scenario (record, replay, rebuild) read top to bottom"
)]
async fn a_recorded_flight_replays_and_builds_into_the_planners_transitions() {
    let dir = std::env::temp_dir().join(format!("skyhook-record-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let file = dir.join("flight.mcap");

    let hub = Hub::start().await;
    let drone = unique_drone("rec");
    let bus = hub.join(&drone, ClockMode::Sim).await;
    let mut seen = bus.subscriber(TRANSITION, Delivery::FIFO).await.unwrap();
    let recorder = NodeProcess::start(
        "skyhook",
        &["record", "--out", file.to_str().unwrap()],
        &hub,
        &drone,
        ClockMode::Sim,
    );
    wait_alive(&bus, &drone, "recorder", Duration::from_secs(10)).await;
    let vision = NodeProcess::of(&VisionArgs::default(), &hub, &drone, ClockMode::Sim);
    let planner = NodeProcess::of(
        &PlannerArgs {
            controller: ControllerKind::Random,
            seed: 5,
            ..PlannerArgs::default()
        },
        &hub,
        &drone,
        ClockMode::Sim,
    );
    wait_alive(&bus, &drone, "vision", Duration::from_secs(10)).await;
    wait_alive(&bus, &drone, "planner", Duration::from_secs(10)).await;
    let mut sim = NodeProcess::of(
        &SimArgs {
            ticks: Some(TICKS),
            seed: Some(5),
            ..SimArgs::default()
        },
        &hub,
        &drone,
        ClockMode::Sim,
    );
    let status = tokio::time::timeout(Duration::from_secs(60), sim.child.wait())
        .await
        .unwrap()
        .unwrap();
    assert!(status.success());
    let mut published = Vec::new();
    while let Some(r) = seen.recv_timeout(Duration::from_millis(500)).await {
        published.push(r.message);
    }
    assert!(
        published.len() >= (TICKS - 5) as usize,
        "{} transitions",
        published.len()
    );
    recorder.interrupt();
    let (status, _) = {
        let r = recorder;
        let mut child = r.child;
        (
            tokio::time::timeout(Duration::from_secs(10), child.wait())
                .await
                .unwrap()
                .unwrap(),
            (),
        )
    };
    assert!(status.success(), "recorder exited with {status}");
    vision.stop().await;
    planner.stop().await;

    // Every key of the flight is in the file, with a schema per message type.
    let recording = skyhook_record::read(&file).unwrap();
    assert_eq!(recording.truncated, None);
    let suffixes: std::collections::BTreeSet<&str> =
        recording.messages.iter().map(|m| m.suffix()).collect();
    for key in [
        "camera/frame",
        "state",
        "cmd/vel",
        "transition",
        "clock",
        "sim/truth",
    ] {
        assert!(suffixes.contains(key), "no {key} in {suffixes:?}");
    }

    // The dataset built from it is what the planner published.
    let out = dir.join("dataset");
    skyhook(&[
        "dataset",
        "build",
        file.to_str().unwrap(),
        "--cable",
        "0.24",
        "--out",
        out.to_str().unwrap(),
    ])
    .await;
    let dataset = Dataset::load_dir(&out).unwrap();
    let steps = &dataset.tasks[0].steps;
    assert_eq!(steps.len(), published.len());
    for (step, t) in steps.iter().zip(&published) {
        assert_eq!(step.tick, t.tick);
        assert_eq!(step.state, t.state.to_array());
        assert_eq!(step.action, t.action.to_array());
        assert_eq!(step.next_state, t.next_state.to_array());
    }

    // Exported for Foxglove: the view's channels, each decoding with the schema it carries,
    // read back with the `mcap` crate (not the writer's code).
    let exported = dir.join("flight.foxglove.mcap");
    skyhook(&[
        "export",
        file.to_str().unwrap(),
        "--foxglove",
        exported.to_str().unwrap(),
    ])
    .await;
    check_foxglove_export(&exported, &recording);

    // Replayed as fast as possible onto another drone's keys: every message, byte for byte.
    let other = unique_drone("replayed");
    let listener = hub.join(&other, ClockMode::Wall).await;
    let (tx, mut rx) = tokio::sync::mpsc::unbounded_channel();
    let _sub = listener
        .session()
        .declare_subscriber(other.everything())
        .callback(move |s| {
            let _ = tx.send((
                s.key_expr().as_str().to_owned(),
                s.payload().to_bytes().into_owned(),
            ));
        })
        .await
        .unwrap();
    let replay = NodeProcess::start_logged(
        "skyhook",
        &["replay", file.to_str().unwrap(), "--fast", "--retarget"],
        &hub,
        &other,
        ClockMode::Wall,
    );
    let (status, log) = replay.finish(Duration::from_secs(60)).await;
    assert!(status.success(), "{log}");
    let mut received = Vec::new();
    while let Ok(Some(m)) = tokio::time::timeout(Duration::from_millis(500), rx.recv()).await {
        received.push(m);
    }
    let expected: Vec<(String, Vec<u8>)> = recording
        .messages
        .iter()
        .map(|m| {
            (
                format!("skyhook/{}/{}", other.as_str(), m.suffix()),
                m.data.clone(),
            )
        })
        .collect();
    let count = |v: &[(String, Vec<u8>)]| {
        let mut c = std::collections::BTreeMap::new();
        v.iter()
            .for_each(|m| *c.entry(m.0.clone()).or_insert(0) += 1);
        c
    };
    assert_eq!(count(&received), count(&expected));
    // Per key, order is kept.
    for key in suffixes {
        let k = format!("skyhook/{}/{key}", other.as_str());
        let a: Vec<_> = received.iter().filter(|m| m.0 == k).collect();
        let b: Vec<_> = expected.iter().filter(|m| m.0 == k).collect();
        assert!(a == b, "replay of {key} differs");
    }
    listener.close().await;
    bus.close().await;
    hub.close().await;
    // The recording holds every camera frame (≈ 280 MB): never leave it behind.
    let _ = std::fs::remove_dir_all(&dir);
}

/// Runs `skyhook ARGS` to completion; it must succeed.
async fn skyhook(args: &[&str]) {
    let status = Command::new(bin_path("skyhook"))
        .args(args)
        .status()
        .await
        .unwrap();
    assert!(status.success(), "skyhook {args:?}: {status}");
}

/// The export opens as MCAP; its image, annotation, scene and event channels carry Foxglove's
/// published protobuf schemas (a `FileDescriptorSet` naming the message) and decode with them;
/// its JSON channels carry JSON schemas and parse; the images are the recorded frames' size;
/// each drawn detection is where the recorded `state` saw it.
#[allow(
    clippy::too_many_lines,
    reason = "each of the export's channels checked in turn"
)]
fn check_foxglove_export(path: &std::path::Path, recording: &skyhook_record::Recording) {
    use foxglove::messages::{CompressedImage, ImageAnnotations, Log, SceneUpdate};
    use opencv::core::MatTraitConst;
    use prost::Message as _;
    use std::collections::BTreeMap;

    let bytes = std::fs::read(path).unwrap();
    let mut by_topic: BTreeMap<String, Vec<Vec<u8>>> = BTreeMap::new();
    let mut schemas = BTreeMap::new();
    for m in mcap::MessageStream::new(&bytes).unwrap() {
        let m = m.unwrap();
        let schema = m
            .channel
            .schema
            .as_ref()
            .expect("every channel has a schema");
        schemas.insert(
            m.channel.topic.clone(),
            (
                m.channel.message_encoding.clone(),
                schema.name.clone(),
                schema.encoding.clone(),
                schema.data.to_vec(),
            ),
        );
        by_topic
            .entry(m.channel.topic.clone())
            .or_default()
            .push(m.data.to_vec());
    }
    for (topic, name) in [
        ("/camera/image", "foxglove.CompressedImage"),
        ("/camera/annotations", "foxglove.ImageAnnotations"),
        ("/scene", "foxglove.SceneUpdate"),
    ] {
        let (encoding, schema_name, schema_encoding, data) =
            schemas.get(topic).unwrap_or_else(|| panic!("no {topic}"));
        assert_eq!(
            (
                encoding.as_str(),
                schema_name.as_str(),
                schema_encoding.as_str()
            ),
            ("protobuf", name, "protobuf"),
            "{topic}"
        );
        let descriptors = prost_types::FileDescriptorSet::decode(data.as_slice()).unwrap();
        let short = name.trim_start_matches("foxglove.");
        assert!(
            descriptors
                .file
                .iter()
                .any(|f| f.package() == "foxglove"
                    && f.message_type.iter().any(|d| d.name() == short)),
            "{topic}: the schema does not describe {name}"
        );
    }
    for topic in ["/payload", "/cmd/vel", "/truth", "/bus"] {
        let (encoding, _, schema_encoding, data) =
            schemas.get(topic).unwrap_or_else(|| panic!("no {topic}"));
        assert_eq!(
            (encoding.as_str(), schema_encoding.as_str()),
            ("json", "jsonschema")
        );
        let schema: serde_json::Value = serde_json::from_slice(data).unwrap();
        assert_eq!(schema["type"], "object", "{topic}");
        for message in &by_topic[topic] {
            let value: serde_json::Value = serde_json::from_slice(message).unwrap();
            for field in schema["required"].as_array().unwrap() {
                assert!(
                    value.get(field.as_str().unwrap()).is_some(),
                    "{topic}: no {field}"
                );
            }
        }
    }

    let frames: Vec<_> = recording
        .messages
        .iter()
        .filter(|m| m.suffix() == "camera/frame")
        .collect();
    let first_frame: skyhook_msgs::CameraFrame = skyhook_msgs::decode(&frames[0].data).unwrap();
    let images = &by_topic["/camera/image"];
    assert_eq!(images.len(), frames.len(), "one image per recorded frame");
    for jpeg in images.iter().step_by(50) {
        let image = CompressedImage::decode(jpeg.as_slice()).unwrap();
        let mat = skyhook_view::scene::decode_jpeg(&image.data).unwrap();
        assert_eq!(
            (mat.cols() as u32, mat.rows() as u32),
            (first_frame.width, first_frame.height)
        );
    }
    let states: Vec<skyhook_msgs::PayloadObservation> = recording
        .messages
        .iter()
        .filter(|m| m.suffix() == "state")
        .map(|m| skyhook_msgs::decode(&m.data).unwrap())
        .collect();
    let annotations = &by_topic["/camera/annotations"];
    assert_eq!(
        annotations.len(),
        states.len(),
        "one annotation per observation"
    );
    for (a, o) in annotations.iter().zip(&states) {
        let a = ImageAnnotations::decode(a.as_slice()).unwrap();
        if o.valid {
            let p = a.circles[0].position.as_ref().unwrap();
            assert!((p.x - o.u_px).hypot(p.y - o.v_px) <= 2.0);
        }
    }
    let scenes = &by_topic["/scene"];
    let scene = SceneUpdate::decode(scenes[scenes.len() / 2].as_slice()).unwrap();
    let ids: Vec<_> = scene.entities.iter().map(|e| e.id.as_str()).collect();
    // The camera's frustum once `sim/camera` (published at the sim's first frame) was read.
    assert_eq!(ids, ["drone", "cable", "payload", "camera"]);
    if let Some(events) = by_topic.get("/events") {
        for e in events {
            Log::decode(e.as_slice()).unwrap();
        }
    }
}
