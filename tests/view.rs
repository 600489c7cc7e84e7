//! `skyhook view` against a real deployment in simulation time: a Foxglove WebSocket client
//! (`skyhook_view::client`, written from the protocol) sees the advertised channels with
//! their schemas, and decodes the camera JPEG, the detection drawn where vision saw it, and
//! the posterior exactly as the bus carried it. Clients that send garbage, leave
//! mid-message or subscribe to everything at once disturb neither the flight nor the others.

use std::collections::BTreeMap;
use std::time::Duration;

use foxglove::messages::{CompressedImage, ImageAnnotations, SceneUpdate};
use opencv::core::MatTraitConst;
use prost::Message as _;
use skyhook_bus::{ClockMode, Delivery};
use skyhook_integration_tests::*;
use skyhook_msgs::keys::{PLAN, POSTERIOR, SIM_CAMERA, STATE};
use skyhook_msgs::PlanPreview;
use skyhook_sim::command_line::SimArgs;
use skyhook_view::client::FoxgloveClient;
use skyhook_view::topics;
use skyhook_view::views::{PlanView, PosteriorView};
use tokio::io::AsyncWriteExt;
use tokio_tungstenite::tungstenite::Message;

const TICKS: u64 = 60;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
#[allow(
    clippy::too_many_lines,
    reason = "one scenario (each channel, then each bad client) read top to bottom"
)]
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
    let [vision, adapter, planner] = start_latent_deployment(&hub, &drone);
    for node in ["view", "vision", "adapter", "planner"] {
        wait_alive(&bus, &drone, node, Duration::from_secs(30)).await;
    }
    let mut states = bus.subscriber(STATE, Delivery::FIFO).await.unwrap();
    let mut posteriors = bus.subscriber(POSTERIOR, Delivery::FIFO).await.unwrap();
    let mut plans = bus.subscriber(PLAN, Delivery::FIFO).await.unwrap();
    let mut cameras = bus.subscriber(SIM_CAMERA, Delivery::FIFO).await.unwrap();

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
        (topics::PLAN_ANNOTATIONS, "foxglove.ImageAnnotations"),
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
        topics::PLAN,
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

    let sim = start_sim_episode(
        &hub,
        &drone,
        SimArgs {
            seed: Some(11),
            ticks: Some(TICKS),
            command_timeout_s: 20.0,
            ..SimArgs::default()
        },
    );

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
    let mut served = Served::default();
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
                _ => served.take(&m.topic, &m.payload),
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
            _ => served.take(&m.topic, &m.payload),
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

    // The planner's horizon, drawn on the frame it planned from and measured in pixels.
    let mut on_bus = Vec::new();
    while let Some(r) = plans.try_recv() {
        on_bus.push(r.message);
    }
    let camera = cameras
        .try_recv()
        .expect("the sim published its camera")
        .message;
    let plan_figures = check_plans(&served, &on_bus, &camera);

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
         {plan_figures}, greedy {greedy_messages}, bystander {bystander_messages}",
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

/// What the view served of the plan and the scene.
#[derive(Default)]
struct Served {
    plan_annotations: Vec<ImageAnnotations>,
    plans: Vec<PlanView>,
    scenes: Vec<SceneUpdate>,
}

impl Served {
    fn take(&mut self, topic: &str, payload: &[u8]) {
        match topic {
            t if t == topics::PLAN_ANNOTATIONS => self
                .plan_annotations
                .push(ImageAnnotations::decode(payload).unwrap()),
            t if t == topics::PLAN => self.plans.push(serde_json::from_slice(payload).unwrap()),
            // A few are enough; every one is the same shape.
            t if t == topics::SCENE && self.scenes.len() < 20 => {
                self.scenes.push(SceneUpdate::decode(payload).unwrap())
            }
            _ => {}
        }
    }
}

fn stamp_ns(t: &foxglove::messages::Timestamp) -> u64 {
    u64::from(t.sec()) * 1_000_000_000 + u64::from(t.nsec())
}

/// The plans the view drew and measured against the plans on the bus, and the frustum
/// against the sim's camera. Returns a summary for the log.
fn check_plans(
    served: &Served,
    on_bus: &[PlanPreview],
    camera: &skyhook_msgs::SimCamera,
) -> String {
    let size = (640.0, 480.0);
    let px = |s: &skyhook_msgs::PayloadState| (s.u_frac * size.0, s.v_frac * size.1);
    assert!(on_bus.len() >= 20, "{} plans on the bus", on_bus.len());
    // The latent controller predicts its whole horizon.
    for p in on_bus {
        assert!(
            p.goals.len() > 1,
            "tick {}: {} goals",
            p.tick,
            p.goals.len()
        );
        assert_eq!(p.predicted.len(), p.goals.len(), "tick {}", p.tick);
    }
    // Drawn on the frame it started from: the predicted path (the thick magenta strip) from
    // the observed payload through every predicted state, the goals as points.
    let mut drawn = 0;
    for a in &served.plan_annotations {
        let at = stamp_ns(a.timestamp.as_ref().unwrap());
        let Some(p) = on_bus.iter().find(|p| p.frame_stamp.wall_time_ns == at) else {
            continue;
        };
        let path = a
            .points
            .iter()
            .find(|q| q.thickness == 2.0)
            .expect("a predicted path");
        let want: Vec<(f64, f64)> = std::iter::once(&p.state)
            .chain(&p.predicted)
            .map(px)
            .collect();
        let got: Vec<(f64, f64)> = path.points.iter().map(|q| (q.x, q.y)).collect();
        assert_eq!(got.len(), want.len());
        for (g, w) in got.iter().zip(&want) {
            assert!(
                (g.0 - w.0).abs() < 1e-9 && (g.1 - w.1).abs() < 1e-9,
                "tick {}: drawn {g:?}, planned {w:?}",
                p.tick
            );
        }
        let goal = a.circles[0].position.as_ref().unwrap();
        assert_eq!((goal.x, goal.y), px(&p.goals[0]));
        drawn += 1;
    }
    assert!(drawn >= 20, "{drawn} plans drawn on their frames");
    // The tracking error as the experiments score it: this tick's payload against the goal
    // the tick before aimed at.
    let by_tick: BTreeMap<u64, &PlanPreview> = on_bus.iter().map(|p| (p.tick, p)).collect();
    // The viewer scores a tick only when it saw the tick before itself: one it served. (This
    // test's own subscriber may have a plan the viewer missed, under load.)
    let served_ticks: std::collections::BTreeSet<u64> =
        served.plans.iter().map(|v| v.tick).collect();
    let mut measured = 0;
    for v in &served.plans {
        let (Some(p), Some(before)) = (by_tick.get(&v.tick), by_tick.get(&(v.tick - 1))) else {
            continue;
        };
        if !served_ticks.contains(&(v.tick - 1)) {
            continue;
        }
        let (a, b) = (px(&p.state), px(&before.goals[0]));
        let want = (a.0 - b.0).hypot(a.1 - b.1);
        let got = v
            .tracking_error_px
            .expect("the tick before planned and served");
        assert!(
            (got - want).abs() < 1e-9,
            "tick {}: {got} vs {want}",
            v.tick
        );
        measured += 1;
    }
    assert!(measured >= 20, "{measured} tracking errors checked");
    // A prediction, not a copy: one step ahead it is nearer the payload the next tick
    // planned from than the payload's last position is (the drone flies a circle).
    let (mut predicted_px, mut held_px, mut n) = (0.0, 0.0, 0.0);
    for p in on_bus {
        if let Some(next) = by_tick.get(&(p.tick + 1)) {
            let seen = px(&next.state);
            let (a, b) = (px(&p.predicted[0]), px(&p.state));
            predicted_px += (a.0 - seen.0).hypot(a.1 - seen.1);
            held_px += (b.0 - seen.0).hypot(b.1 - seen.1);
            n += 1.0;
        }
    }
    assert!(n >= 20.0, "{n} one-step predictions checked");
    let (predicted_px, held_px) = (predicted_px / n, held_px / n);
    assert!(
        predicted_px < held_px,
        "one step ahead the prediction is {predicted_px:.2} px off, the last position {held_px:.2} px"
    );
    // The camera's frustum from the sim's own pose: rays from its optical centre.
    let frustum = served
        .scenes
        .iter()
        .flat_map(|s| &s.entities)
        .find(|e| e.id == "camera")
        .expect("a frustum in the scene");
    let lines = &frustum.lines[0].points;
    assert_eq!(lines.len(), 16);
    let centre = &lines[0];
    assert_eq!([centre.x, centre.y, centre.z], camera.position_m);
    format!(
        "{} plans ({drawn} drawn, {measured} tracking errors), one step ahead {predicted_px:.2} px off \
         against {held_px:.2} px for the last position",
        on_bus.len()
    )
}
