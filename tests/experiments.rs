//! `skyhook experiment table1 --quick`: Table I's machinery end to end (training flights,
//! models, every trial through the real processes, the table and the figures), and the
//! latent model's part of it once more on the same seeds to show it is reproducible.
//!
//! The paper's ordering is checked by the command itself: it exits non-zero, naming the
//! columns, when latent does not beat history or history does not beat PID on the circle
//! with either cable. This test asserts that the verdict matches the table and that it holds
//! (5 trials per cell on seed 0; docs/RESULTS.md has the margins and the other seeds).

use std::path::Path;
use std::process::Stdio;
use std::time::Duration;

use skyhook_integration_tests::*;

/// Runs the quick Table I into `out` with `extra` arguments; its exit status and stdout.
async fn quick_table1(out: &Path, extra: &[&str]) -> (bool, String) {
    let output = tokio::time::timeout(
        Duration::from_secs(300),
        tokio::process::Command::new(bin_path("skyhook"))
            .args(["experiment", "table1", "--quick"])
            .args(extra)
            .arg("--out")
            .arg(out)
            .current_dir(workspace_root())
            .env("RUST_LOG", "warn")
            .stdin(Stdio::null())
            .kill_on_drop(true)
            .output(),
    )
    .await
    .expect("the quick Table I finished within 5 minutes")
    .unwrap();
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&output.stdout),
        String::from_utf8_lossy(&output.stderr)
    );
    (output.status.success(), text)
}

fn cells(summary: &serde_json::Value) -> &serde_json::Value {
    &summary["table"]["cells"]
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn quick_table1_is_complete_reproducible_and_its_verdict_matches_the_table() {
    let first = fresh_temp_dir("table1-a");
    let second = fresh_temp_dir("table1-b");
    let (ok, log) = quick_table1(&first, &[]).await;
    let read = |dir: &Path| -> serde_json::Value {
        let text = std::fs::read_to_string(dir.join("table.json"))
            .unwrap_or_else(|e| panic!("no table.json in {}: {e}\n{log}", dir.display()));
        serde_json::from_str(&text).unwrap()
    };
    let summary = read(&first);
    println!(
        "{}",
        std::fs::read_to_string(first.join("table.md")).unwrap()
    );

    // Every method on the circle with both cables, five trials each.
    for method in ["latent", "history", "pid"] {
        for column in ["circle-18cm", "circle-30cm"] {
            let cell = &cells(&summary)[method][column];
            assert_eq!(cell["trials"], 5, "{method} {column}: {cell}");
            for outcome in cell["outcomes"].as_array().unwrap() {
                if let Some(px) = outcome["flown"]["pixel_error"].as_f64() {
                    // Between a perfect track and the image's diagonal.
                    assert!(px > 0.0 && px < 800.0, "{method} {column}: {px} px");
                } else {
                    assert!(
                        outcome == "left_view" || outcome == "never_started",
                        "{outcome}"
                    );
                }
            }
        }
    }
    // The command's verdict is the table's.
    let failed = summary["claims_failed"].as_array().unwrap();
    assert_eq!(
        ok,
        failed.is_empty(),
        "exit status vs claims {failed:?}\n{log}"
    );
    for claim in failed {
        assert!(
            log.contains(claim.as_str().unwrap()),
            "{claim} not reported\n{log}"
        );
    }
    // And it is the paper's: latent beats history, history beats PID, both cables.
    assert!(ok, "the paper's ordering does not hold: {failed:?}\n{log}");
    // The figures, as PNG.
    for figure in ["paths.png", "test-time.png", "circle-thumbnail.png"] {
        let bytes = std::fs::read(first.join(figure)).unwrap();
        assert!(bytes.starts_with(b"\x89PNG"), "{figure} is not a PNG");
    }

    // The same seeds give the same table: the latent model trained again from the same data
    // seed flies its first trial of each column identically (a cheaper second run than the
    // whole table: one model, two flights).
    let (_, log) = quick_table1(&second, &["--methods", "latent", "--trials", "1"]).await;
    let again = read(&second);
    for column in ["circle-18cm", "circle-30cm"] {
        assert_eq!(
            cells(&again)["latent"][column]["outcomes"][0],
            cells(&summary)["latent"][column]["outcomes"][0],
            "latent {column} not reproducible\n{log}"
        );
    }
}
