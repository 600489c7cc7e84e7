//! `skyhook view` against a real deployment in simulation time: a Foxglove WebSocket client
//! (`skyhook_view::client`, written from the protocol) sees the advertised channels with
//! their schemas, and decodes the camera JPEG, the detection drawn where vision saw it, and
//! the posterior exactly as the bus carried it. Clients that send garbage, leave
//! mid-message or subscribe to everything at once disturb neither the flight nor the others.

use std::collections::BTreeMap;
use std::time::Duration;

use foxglove::messages::{CompressedImage, ImageAnnotations};
use opencv::core::MatTraitConst;
use prost::Message as _;
use skyhook_bus::{ClockMode, Delivery};
use skyhook_integration_tests::*;
use skyhook_msgs::keys::{POSTERIOR, STATE};
use skyhook_view::client::FoxgloveClient;
use skyhook_view::topics;
use skyhook_view::views::PosteriorView;
use tokio::io::AsyncWriteExt;
use tokio_tungstenite::tungstenite::Message;

const MODEL: &str = "deploy/models/latent.skm";
const TICKS: u64 = 60;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn foxglove_sees_the_camera_the_detection_and_the_posterior_and_bad_clients_change_nothing() {
    let hub = Hub::start().await;
    let drone = unique_drone("view");
    let bus = hub.join(&drone, ClockMode::Sim).await;
    let port = free_port();
    let port_arg = port.to_string();
    let view = NodeProcess::start_logged(
        "skyhook",
        &["view", "--port", &port_arg],
        &hub,
        &drone,
        ClockMode::Sim,
    );
    let vision = NodeProcess::start("skyhook-vision", &[], &hub, &drone, ClockMode::Sim);
    let adapter = NodeProcess::start(
        "skyhook-adapter",
        &["--model", MODEL, "--seed", "3"],
        &hub,
        &drone,
        ClockMode::Sim,
    );
    let planner = NodeProcess::start(
        "skyhook-planner",
        &[
            "--controller",
            "latent",
            "--model",
            MODEL,
            "--path",
            "circle",
        ],
        &hub,
        &drone,
        ClockMode::Sim,
    );
    for node in ["view", "vision", "adapter", "planner"] {
        wait_alive(&bus, &drone, node, Duration::from_secs(30)).await;
    }
    let mut states = bus.subscriber(STATE, Delivery::FIFO).await.unwrap();
    let mut posteriors = bus.subscriber(POSTERIOR, Delivery::FIFO).await.unwrap();

    // The channels, each with its schema.
    let url = format!("ws://127.0.0.1:{port}");
    let mut client = FoxgloveClient::connect(&url).await.unwrap();
    client
        .wait_for_channels(&topics::ALL, Duration::from_secs(10))
        .await
        .unwrap();
    assert!(client
        .server_name
        .as_deref()
        .is_some_and(|n| n.contains(drone.as_str())));
    let by_topic: BTreeMap<&str, _> = client
        .channels
        .values()
        .map(|c| (c.topic.as_str(), c.clone()))
        .collect();
    for (topic, schema) in [
        (topics::IMAGE, "foxglove.CompressedImage"),
        (topics::ANNOTATIONS, "foxglove.ImageAnnotations"),
        (topics::SCENE, "foxglove.SceneUpdate"),
        (topics::EVENTS, "foxglove.Log"),
    ] {
        let c = &by_topic[topic];
        assert_eq!(
            (c.encoding.as_str(), c.schema_name.as_str()),
            ("protobuf", schema),
            "{topic}"
        );
        assert!(!c.schema.is_empty(), "{topic}: no schema");
    }
    for topic in [
        topics::PAYLOAD,
        topics::POSTERIOR,
        topics::COMMAND,
        topics::TELEMETRY,
        topics::TRUTH,
        topics::BUS,
    ] {
        let c = &by_topic[topic];
        assert_eq!(c.encoding, "json", "{topic}");
        assert_eq!(c.schema_encoding.as_deref(), Some("jsonschema"), "{topic}");
        let schema: serde_json::Value = serde_json::from_str(&c.schema).unwrap();
        assert_eq!(schema["type"], "object", "{topic}: {schema}");
    }
    let posterior_schema: serde_json::Value =
        serde_json::from_str(&by_topic[topics::POSTERIOR].schema).unwrap();
    for field in ["mean", "variance", "dims", "transitions_used", "steps"] {
        assert!(
            posterior_schema["properties"].get(field).is_some(),
            "the posterior's schema has no {field}"
        );
    }
    client.subscribe_all().await.unwrap();

    // A second, well-behaved client, and the bad ones.
    let mut bystander = FoxgloveClient::connect(&url).await.unwrap();
    bystander
        .wait_for_channels(&[topics::PAYLOAD], Duration::from_secs(10))
        .await
        .unwrap();
    bystander.subscribe(topics::PAYLOAD).await.unwrap();
    let mut greedy = FoxgloveClient::connect(&url).await.unwrap();
    greedy
        .wait_for_channels(&topics::ALL, Duration::from_secs(10))
        .await
        .unwrap();
    greedy.subscribe_all().await.unwrap();
    // The view subscribes to camera frames once someone watches the image (polled at 5 Hz).
    tokio::time::sleep(Duration::from_millis(600)).await;

    let sim = start_sim_episode(&hub, &drone, 11, TICKS, 20, &[]);

    // Bad clients while the drone flies: garbage text and binary, an unknown op, a
    // subscription to a channel that does not exist, then gone mid-frame.
    let mut rude = FoxgloveClient::connect(&url).await.unwrap();
    for m in [
        Message::Text("this is not json".into()),
        Message::Text(r#"{"op":"subscribe","subscriptions":[{"id":1,"channelId":999999}]}"#.into()),
        Message::Text(r#"{"op":"launchMissiles"}"#.into()),
        Message::Binary(vec![0xFF; 4096].into()),
        Message::Binary(vec![].into()),
    ] {
        let _ = rude.send_raw(m).await;
    }
    drop(rude);
    // A raw TCP peer: a valid upgrade, then half of a frame, then gone.
    let mut raw = tokio::net::TcpStream::connect(("127.0.0.1", port))
        .await
        .unwrap();
    raw.write_all(
        format!(
            "GET / HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n\
             Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n\
             Sec-WebSocket-Protocol: foxglove.sdk.v1\r\n\r\n"
        )
        .as_bytes(),
    )
    .await
    .unwrap();
    tokio::time::sleep(Duration::from_millis(100)).await;
    // A masked text frame that announces 200 bytes and sends 10.
    let _ = raw
        .write_all(&[0x81, 0x80 | 126, 0, 200, 1, 2, 3, 4, b'{', b'"', b'o', b'p'])
        .await;
    drop(raw);

    // Collect what the view serves while the episode runs.
    let mut images = Vec::new();
    let mut annotations = Vec::new();
    let mut served_posteriors = Vec::new();
    let mut greedy_messages = 0usize;
    let mut bystander_messages = 0usize;
    let deadline = tokio::time::Instant::now() + Duration::from_secs(120);
    let mut sim = sim;
    let mut sim_status = None;
    while sim_status.is_none() {
        assert!(
            tokio::time::Instant::now() < deadline,
            "the episode did not end in 120 s"
        );
        if let Some(m) = client
            .next_message(Duration::from_millis(20))
            .await
            .unwrap()
        {
            match m.topic.as_str() {
                t if t == topics::IMAGE && images.len() < 5 => {
                    images.push(CompressedImage::decode(m.payload.as_slice()).unwrap())
                }
                t if t == topics::ANNOTATIONS => {
                    annotations.push(ImageAnnotations::decode(m.payload.as_slice()).unwrap())
                }
                t if t == topics::POSTERIOR => served_posteriors
                    .push(serde_json::from_slice::<PosteriorView>(&m.payload).unwrap()),
                _ => {}
            }
        }
        while let Ok(Some(_)) = greedy.next_message(Duration::ZERO).await {
            greedy_messages += 1;
        }
        while let Ok(Some(_)) = bystander.next_message(Duration::ZERO).await {
            bystander_messages += 1;
        }
        sim_status = sim.child.try_wait().unwrap();
    }
    // The flight finished every tick: no command was missing for the sim's timeout.
    assert!(sim_status.unwrap().success(), "the episode failed");
    // Drain what was still under way.
    while let Ok(Some(m)) = client.next_message(Duration::from_millis(500)).await {
        match m.topic.as_str() {
            t if t == topics::ANNOTATIONS => {
                annotations.push(ImageAnnotations::decode(m.payload.as_slice()).unwrap())
            }
            t if t == topics::POSTERIOR => {
                served_posteriors.push(serde_json::from_slice::<PosteriorView>(&m.payload).unwrap())
            }
            _ => {}
        }
    }

    // The camera image: a JPEG of the frame's size.
    assert!(!images.is_empty(), "no image came");
    for image in &images {
        assert_eq!(image.format, "jpeg");
        let mat = skyhook_view::scene::decode_jpeg(&image.data).unwrap();
        assert_eq!((mat.cols(), mat.rows()), (640, 480));
    }

    // The detection drawn where vision saw it: matched to `state` by the frame's stamp.
    let mut seen = Vec::new();
    while let Some(r) = states.try_recv() {
        seen.push(r.message);
    }
    let mut matched = 0;
    for a in &annotations {
        let Some(circle) = a.circles.first() else {
            continue;
        };
        let at = a.timestamp.unwrap();
        let stamp_ns = u64::from(at.sec()) * 1_000_000_000 + u64::from(at.nsec());
        let Some(o) = seen
            .iter()
            .find(|o| o.valid && o.frame_stamp.wall_time_ns == stamp_ns)
        else {
            continue;
        };
        let p = circle.position.as_ref().unwrap();
        let off_px = ((p.x - o.u_px).powi(2) + (p.y - o.v_px).powi(2)).sqrt();
        assert!(
            off_px <= 2.0,
            "detection drawn {off_px:.2} px from vision's"
        );
        matched += 1;
    }
    assert!(
        matched >= 20,
        "{matched} annotated detections matched a state ({} annotations, {} states)",
        annotations.len(),
        seen.len()
    );

    // The posterior exactly as on the bus, matched by sequence number.
    let mut on_bus = BTreeMap::new();
    while let Some(r) = posteriors.try_recv() {
        on_bus.insert(r.message.header.seq, r.message);
    }
    assert!(!served_posteriors.is_empty(), "no posterior was served");
    let mut equal = 0;
    for p in &served_posteriors {
        if let Some(b) = on_bus.get(&p.seq) {
            assert_eq!((&p.mean, &p.variance), (&b.mean, &b.variance));
            assert_eq!(
                (p.tick, p.transitions_used, p.steps),
                (b.tick, b.transitions_used, b.steps)
            );
            equal += 1;
        }
    }
    assert!(equal > 0, "no served posterior matched one on the bus");

    // The others were served all along.
    assert!(
        greedy_messages > 100,
        "the greedy client got {greedy_messages}"
    );
    assert!(
        bystander_messages > 20,
        "the bystander got {bystander_messages} payload messages"
    );
    // And the view is still up, serving a newcomer.
    let mut late = FoxgloveClient::connect(&url).await.unwrap();
    late.wait_for_channels(&topics::ALL, Duration::from_secs(5))
        .await
        .unwrap();
    println!(
        "view: {} images, {} annotations ({matched} matched), {} posteriors ({equal} matched), \
         greedy {greedy_messages}, bystander {bystander_messages}",
        images.len(),
        annotations.len(),
        served_posteriors.len()
    );

    view.interrupt();
    let (status, log) = view.finish(Duration::from_secs(10)).await;
    assert!(status.success(), "the view exited with {status}:\n{log}");
    assert!(!log.contains("panicked"), "{log}");
    for node in [vision, adapter, planner] {
        node.stop().await;
    }
    bus.close().await;
    hub.close().await;
}
