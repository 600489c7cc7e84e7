//! The Python reference client (`schemas/python/skyhook_wire.py`, written from `schemas/`
//! alone) on a live deployment: a simulation-time flight of sim, vision, adapter and planner.
//! The client subscribes itself (`listen`, Zenoh's Python binding, which `deploy/quickstart`
//! installs) and decodes every message of the flight's keys that a Rust subscriber beside it
//! received; then every sample the Rust subscriber took (camera frames too) is handed to the
//! client with the Rust decoder's value (`stream`), and the client's decoding equals it field
//! by field and re-encodes to the same bytes.

use std::collections::BTreeMap;
use std::io::{BufRead, Write};
use std::time::Duration;

use skyhook_bus::ClockMode;
use skyhook_integration_tests::*;
use skyhook_msgs::{decode_any, keys};
use skyhook_sim::command_line::SimArgs;

const TICKS: u64 = 24;
/// Camera frames are 900 kB each; a few are enough to show they decode.
const FRAMES_CHECKED: usize = 3;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
#[allow(
    clippy::too_many_lines,
    reason = "one scenario (a live deployment decoded twice) read top to bottom"
)]
async fn the_python_client_reads_a_live_deployment_as_the_rust_decoder_does() {
    let hub = Hub::start().await;
    let drone = unique_drone("py");
    let bus = hub.join(&drone, ClockMode::Sim).await;
    let (tx, mut rx) = tokio::sync::mpsc::unbounded_channel::<(String, Vec<u8>)>();
    let _everything = bus
        .session()
        .declare_subscriber(drone.everything())
        .callback(move |sample| {
            let _ = tx.send((
                sample.key_expr().as_str().to_owned(),
                sample.payload().to_bytes().into_owned(),
            ));
        })
        .await
        .unwrap();
    let [vision, adapter, planner] = start_latent_deployment(&hub, &drone);
    // The client listening by itself, on every key of the flight but the camera's frames
    // (900 kB each, as JSON lists of bytes).
    let listened = [
        "state",
        "transition",
        "posterior",
        "cmd/vel",
        "reference",
        "telemetry",
        "plan",
        "clock",
        "sim/truth",
        "sim/camera",
    ];
    let mut listen_args = vec![
        workspace_root()
            .join("schemas/python/skyhook_wire.py")
            .display()
            .to_string(),
        "listen".into(),
        drone.as_str().into(),
        "--connect".into(),
        hub.endpoint.clone(),
    ];
    listen_args.extend(listened.iter().map(|s| s.to_string()));
    let mut listener = std::process::Command::new("python3")
        .args(&listen_args)
        .stdin(std::process::Stdio::piped())
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("python3 runs");
    let listener_stdout = listener.stdout.take().unwrap();
    let heard = std::thread::spawn(move || {
        std::io::BufReader::new(listener_stdout)
            .lines()
            .map(|l| {
                let l = l.unwrap();
                serde_json::from_str::<serde_json::Value>(&l)
                    .unwrap_or_else(|e| panic!("not one JSON message per line ({e}): {l}"))
            })
            .collect::<Vec<_>>()
    });
    for node in ["vision", "adapter", "planner", "python-client"] {
        wait_alive(&bus, &drone, node, Duration::from_secs(30)).await;
    }
    // What came before the client's subscriptions surely reached the hub (the adapter's
    // first posterior, the nodes' start) is not compared with what it heard.
    tokio::time::sleep(Duration::from_millis(500)).await;
    let mut early = Vec::new();
    while let Ok(sample) = rx.try_recv() {
        early.push(sample);
    }
    let early_count = early.len();
    let mut sim = start_sim_episode(
        &hub,
        &drone,
        SimArgs {
            seed: Some(5),
            ticks: Some(TICKS),
            command_timeout_s: 20.0,
            ..SimArgs::default()
        },
    );
    let status = tokio::time::timeout(Duration::from_secs(120), async {
        loop {
            if let Some(s) = sim.child.try_wait().unwrap() {
                return s;
            }
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    })
    .await
    .expect("the episode ended");
    assert!(status.success(), "the episode failed");
    tokio::time::sleep(Duration::from_millis(500)).await;
    let mut samples = Vec::new();
    let mut frames = 0;
    let late: Vec<_> = std::iter::from_fn(|| rx.try_recv().ok()).collect();
    let mut surely_heard = std::collections::BTreeSet::new();
    for (i, (key, bytes)) in early.into_iter().chain(late).enumerate() {
        let (_, suffix) = keys::parse_key(&key).unwrap();
        if i >= early_count && listened.contains(&suffix) {
            let seq = skyhook_msgs::codec::peek_header(&bytes).unwrap().seq;
            surely_heard.insert((key.clone(), seq));
        }
        if suffix == keys::CAMERA_FRAME.suffix {
            frames += 1;
            if frames > FRAMES_CHECKED {
                continue;
            }
        }
        samples.push((key, bytes));
    }

    // What the client heard by itself: every message of its keys the Rust subscriber took
    // once the client was listening, and nothing else, matched by key and sequence number
    // (each key has one publisher here).
    drop(listener.stdin.take());
    let give_up = std::time::Instant::now() + Duration::from_secs(15);
    let status = loop {
        if let Some(status) = listener.try_wait().unwrap() {
            break status;
        }
        if std::time::Instant::now() > give_up {
            let _ = listener.kill();
            panic!("the Python listener did not stop within 15 s of its stdin closing");
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    let mut stderr = String::new();
    std::io::Read::read_to_string(&mut listener.stderr.take().unwrap(), &mut stderr).unwrap();
    assert!(status.success(), "listen: {stderr}");
    assert!(!stderr.contains("dropped"), "listen: {stderr}");
    let heard: std::collections::BTreeSet<(String, u64)> = heard
        .join()
        .unwrap()
        .iter()
        .map(|l| {
            let seq = l["value"]["header"]["seq"].as_u64().unwrap();
            (l["key"].as_str().unwrap().to_owned(), seq)
        })
        .collect();
    let sent: std::collections::BTreeSet<(String, u64)> = samples
        .iter()
        .filter(|(k, _)| listened.contains(&keys::parse_key(k).unwrap().1))
        .map(|(k, b)| (k.clone(), skyhook_msgs::codec::peek_header(b).unwrap().seq))
        .collect();
    assert!(
        sent.len() > 100,
        "{} samples on the listened keys",
        sent.len()
    );
    // Keys whose publishers drop rather than wait (keys.toml: congestion_control = "drop")
    // may lose a sample to either subscriber; every other key arrives whole to both.
    let lossy = |key: &str| matches!(keys::parse_key(key).unwrap().1, "telemetry" | "plan");
    let only_rust: Vec<_> = surely_heard.difference(&heard).collect();
    let only_client: Vec<_> = heard.difference(&sent).collect();
    for missed in [&only_rust, &only_client] {
        assert!(
            missed.iter().all(|(k, _)| lossy(k)) && missed.len() * 10 <= sent.len(),
            "the client and the Rust subscriber heard different messages: only the client \
             {only_client:?}, only Rust {only_rust:?}"
        );
    }

    let mut client = std::process::Command::new("python3")
        .arg(workspace_root().join("schemas/python/skyhook_wire.py"))
        .arg("stream")
        .stdin(std::process::Stdio::piped())
        .stdout(std::process::Stdio::piped())
        .spawn()
        .expect("python3 runs");
    let mut stdin = client.stdin.take().unwrap();
    // Each line carries the Rust decoder's value as JSON (floats written in their shortest
    // round-trip form); the client compares it with its own decoding, parsing floats exactly.
    let input: Vec<String> = samples
        .iter()
        .map(|(k, b)| {
            let (_, suffix) = keys::parse_key(k).unwrap();
            let rust = decode_any(suffix, b).unwrap_or_else(|e| panic!("{k}: {e}"));
            format!(
                "{k} {} {}\n",
                hex::encode(b),
                serde_json::to_value(&rust).unwrap()
            )
        })
        .collect();
    let writer = std::thread::spawn(move || {
        for line in input {
            stdin.write_all(line.as_bytes()).unwrap();
        }
    });
    let stdout = std::io::BufReader::new(client.stdout.take().unwrap());
    let mut per_key: BTreeMap<String, usize> = BTreeMap::new();
    let mut lines = stdout.lines();
    for (key, bytes) in &samples {
        let line = lines.next().expect("one line per sample").unwrap();
        let out: serde_json::Value = serde_json::from_str(&line).unwrap();
        assert_eq!(out["key"], key.as_str());
        let (_, suffix) = keys::parse_key(key).unwrap();
        assert!(out.get("error").is_none(), "{key}: {}", out["error"]);
        assert_eq!(
            out["as_expected"], true,
            "{key}: Python and Rust decode differently"
        );
        assert_eq!(
            out["reencodes"], true,
            "{key}: Python does not re-encode the bytes"
        );
        assert!(!bytes.is_empty());
        *per_key.entry(suffix.to_owned()).or_default() += 1;
    }
    writer.join().unwrap();
    assert!(client.wait().unwrap().success());
    println!(
        "the client heard {} messages by itself; decoded alike: {per_key:?}",
        heard.len()
    );
    for suffix in listened.into_iter().chain(["camera/frame"]) {
        assert!(
            per_key.contains_key(suffix),
            "nothing on {suffix}: {per_key:?}"
        );
    }
    for node in [vision, adapter, planner] {
        node.stop().await;
    }
    bus.close().await;
    hub.close().await;
}
