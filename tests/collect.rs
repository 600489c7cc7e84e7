//! `skyhook collect`: a data-collection flight through the real sim, vision and planner
//! processes, recorded crash-safely as a dataset a model can train on.

use std::path::Path;
use std::process::Stdio;
use std::time::Duration;

use skyhook_integration_tests::*;
use skyhook_model::{Dataset, Recording};
use tokio::process::Command;

fn collect_command(dir: &Path, minutes: f64, seed: u64) -> Command {
    let mut c = Command::new(bin_path("skyhook"));
    c.args([
        "collect",
        "--cable",
        "0.18",
        "--minutes",
        &minutes.to_string(),
        "--seed",
        &seed.to_string(),
    ])
    .arg("--out")
    .arg(dir)
    .args(["--drone", unique_drone("collect").as_str()])
    .current_dir(workspace_root())
    .env("RUST_LOG", "warn")
    .stdin(Stdio::null())
    .stdout(Stdio::null())
    .kill_on_drop(true);
    c
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_collection_flight_through_the_nodes_writes_consistent_transitions() {
    let dir = fresh_temp_dir("collect");
    let status = tokio::time::timeout(
        Duration::from_secs(120),
        collect_command(&dir, 0.5, 3).status(),
    )
    .await
    .expect("collect finished within 2 minutes")
    .unwrap();
    assert!(status.success(), "skyhook collect failed: {status}");

    let recording = Recording::load(&dir.join("cable-0.18m-seed3.npz")).unwrap();
    assert_eq!(recording.task.name, "cable-0.18m");
    assert_eq!(recording.task.cable_length_m, Some(0.18));
    assert_eq!(recording.control_period_s, 0.25);
    // 30 s at 4 Hz is 120 transitions requested; the flight goes on until they are in.
    let n = recording.steps.len();
    assert_eq!(n, 120, "{n} transitions");
    for w in recording.steps.windows(2) {
        if w[0].segment == w[1].segment {
            assert_eq!(w[0].tick + 1, w[1].tick);
            // s_{t+1} of one transition is s_t of the next: one observation, two roles.
            assert_eq!(w[0].next_state, w[1].state, "at tick {}", w[1].tick);
        }
    }
    // The pilot flew: commands vary, within the ±0.8 m/s bound.
    let speeds: Vec<f64> = recording.steps.iter().map(|s| s.action[0]).collect();
    assert!(speeds.iter().all(|v| v.abs() <= 0.8));
    let spread = speeds.iter().cloned().fold(f64::MIN, f64::max)
        - speeds.iter().cloned().fold(f64::MAX, f64::min);
    assert!(spread > 0.4, "lateral commands span only {spread} m/s");
    assert_eq!(Dataset::load_dir(&dir).unwrap().transitions(), n);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_killed_collection_leaves_a_readable_recording() {
    let dir = fresh_temp_dir("collect-killed");
    let path = dir.join("cable-0.18m-seed4.npz");
    let mut command = collect_command(&dir, 10.0, 4);
    // Its own process group, so the kill takes the nodes it started too.
    command.process_group(0);
    let child = command.spawn().unwrap();
    let group = nix::unistd::Pid::from_raw(-(child.id().unwrap() as i32));
    let rows = |p: &Path| Recording::load(p).map(|r| r.steps.len()).unwrap_or(0);
    let deadline = tokio::time::Instant::now() + Duration::from_secs(60);
    let seen = loop {
        let n = rows(&path);
        if n >= 40 {
            break n;
        }
        assert!(
            tokio::time::Instant::now() < deadline,
            "no 40 transitions within a minute"
        );
        tokio::time::sleep(Duration::from_millis(200)).await;
    };
    nix::sys::signal::kill(group, nix::sys::signal::Signal::SIGKILL).unwrap();
    drop(child);
    tokio::time::sleep(Duration::from_millis(300)).await;
    // Whatever instant the kill hit, the file is whole and holds at least what was seen.
    let recording = Recording::load(&path).expect("a killed writer leaves a readable file");
    assert!(recording.steps.len() >= seen);
    assert_eq!(
        Dataset::load_dir(&dir).unwrap().transitions(),
        recording.steps.len()
    );
}

/// A flight that cannot bring back what was asked (a camera looking away from the drone: no
/// transition at all) says so with the count against the request and exits non-zero, keeping
/// its recording; with `--accept-short` it exits 0 and still says so.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_flight_short_of_its_transitions_fails_loudly_unless_accepted() {
    let dir = fresh_temp_dir("collect-short");
    let scenario = dir.join("away.toml");
    std::fs::write(
        &scenario,
        "base = \"realistic\"\nseed = 1\n[camera]\nlook_at_m = [0.0, -1.0, 1.0]\n",
    )
    .unwrap();
    for (accept, seed) in [(false, 5u64), (true, 6)] {
        let mut command = collect_command(&dir, 0.25, seed);
        command.arg("--scenario").arg(&scenario);
        if accept {
            command.arg("--accept-short");
        }
        command.stderr(Stdio::piped());
        let output = tokio::time::timeout(Duration::from_secs(120), command.output())
            .await
            .expect("collect finished within 2 minutes")
            .unwrap();
        let stderr = String::from_utf8_lossy(&output.stderr);
        assert_eq!(output.status.success(), accept, "accept {accept}: {stderr}");
        assert!(
            stderr.contains("SHORT: 0 of 60 requested transitions"),
            "accept {accept}: {stderr}"
        );
        let path = dir.join(format!("cable-0.18m-seed{seed}.npz"));
        assert!(Recording::load(&path).is_ok(), "the recording is kept");
    }
}

/// `skyhook experiment` stops on SIGTERM whatever it is doing, here in the middle of a
/// collection flight, with the status of an interrupted command, and the nodes it started stop
/// with it. A collection flight takes the signal for itself (it ends "interrupted" and keeps
/// its recording): without the experiment's own watcher the run would go on, write its table
/// and exit 0.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_experiment_stops_on_sigterm_and_its_nodes_with_it() {
    let dir = fresh_temp_dir("experiment-sigterm");
    let mut command = Command::new(bin_path("skyhook"));
    command
        .args([
            "experiment",
            "collection",
            "--seeds",
            "1",
            "--cables",
            "0.18",
            "--minutes",
            "10",
            "--jobs",
            "1",
        ])
        .arg("--out")
        .arg(&dir)
        .current_dir(workspace_root())
        .env("RUST_LOG", "warn")
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .kill_on_drop(true)
        // Its own process group, to see that the nodes it started are gone afterwards.
        .process_group(0);
    let child = command.spawn().unwrap();
    let pid = nix::unistd::Pid::from_raw(child.id().unwrap() as i32);
    let path = dir.join("data").join("cable-0.18m-seed1.npz");
    let deadline = tokio::time::Instant::now() + Duration::from_secs(60);
    while Recording::load(&path).map_or(0, |r| r.steps.len()) < 20 {
        assert!(
            tokio::time::Instant::now() < deadline,
            "the collection flight recorded no 20 transitions within a minute"
        );
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
    // The experiment's own process only, as a service manager stops it.
    nix::sys::signal::kill(pid, nix::sys::signal::Signal::SIGTERM).unwrap();
    let output = tokio::time::timeout(Duration::from_secs(15), child.wait_with_output())
        .await
        .expect("the experiment stopped within 15 s of SIGTERM")
        .unwrap();
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert_eq!(
        output.status.code(),
        Some(130),
        "{}\n{stderr}",
        output.status
    );
    assert!(stderr.contains("interrupted"), "{stderr}");
    assert!(
        !dir.join("table.md").exists(),
        "an interrupted run wrote its table"
    );
    // The nodes see their launcher gone (one 100 ms poll) and stop within the orphans'
    // deadline. Exited nodes may stay zombies until init reaps them: those do not count.
    let gone_by = tokio::time::Instant::now()
        + skyhook_bus::node::ORPHAN_EXIT_DEADLINE
        + Duration::from_secs(5);
    loop {
        let running: Vec<i32> = processes()
            .into_iter()
            .filter(|p| p.group == pid.as_raw() && p.running())
            .map(|p| p.pid)
            .collect();
        if running.is_empty() {
            break;
        }
        assert!(
            tokio::time::Instant::now() < gone_by,
            "nodes of the interrupted experiment are still running: {running:?}"
        );
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
    // What was recorded before the signal is still readable.
    assert!(Recording::load(&path).unwrap().steps.len() >= 20);
}
