//! `skyhook experiment table1 --quick`: the user's whole pipeline, end to end, and a check of
//! the paper's method that fails when the method is broken.
//!
//! One run collects training flights through the processes as `skyhook collect` does (the sim
//! in the realistic lab, the renderer, vision and the data-collection pilot), trains the
//! paper-size models on them, and flies every trial through the real processes (latent with
//! its adapter, the same latent model with z held at the prior, history, PID on the circle
//! with 18 and 30 cm cables, 5 trials each). Its verdict: on the all-trials figure (failures
//! at their penalty) latent beats itself at the prior (adaptation pays), latent and history
//! beat the PID; the latent posteriors of the two cables end separated and narrowed from the
//! prior; at most one failed latent trial per cell; no missing cell. Latent against history is
//! shown, not asserted: in the realistic lab the two are within the trials' noise
//! (docs/RESULTS.md: in the full Table I latent's mean is lower on 3 of 6 columns, none outside
//! the paired 95 % interval, history's outside it on 2). The test asserts that the verdict is
//! the table's and that it passes; then that the same seeds give the same flights; then that
//! the verdict is *fail*, for the reason the break causes, when the latent controller ignores
//! its posterior and when no adapter runs (one trial per cell is enough: broken that way latent flies exactly as
//! latent-prior does). That training is a pure function of its data and seed is
//! `tests/model_reproducible.rs`.

use std::path::Path;
use std::process::Stdio;
use std::time::Duration;

use skyhook_integration_tests::*;

/// How long a quick Table I from scratch may take: 18 min measured on a 2-core AMD EPYC
/// (collecting the data 8.4 min, training 4, the 40 flights about 5.5), about 12 on a 2-core
/// Intel Xeon (from its parts' times there), with room for a slower machine.
const FROM_SCRATCH: Duration = Duration::from_secs(45 * 60);
/// A rerun on the first run's data and models: a few flights.
const RERUN: Duration = Duration::from_secs(10 * 60);

/// Runs the quick Table I into `out` with `extra` arguments, allowing it `limit`; its exit
/// status and output.
async fn quick_table1(out: &Path, extra: &[&str], limit: Duration) -> (bool, String) {
    let mut args: Vec<std::ffi::OsString> = vec!["--quick".into()];
    args.extend(extra.iter().map(Into::into));
    args.extend(["--out".into(), out.into()]);
    table1(&args, limit).await
}

fn read_summary(dir: &Path, log: &str) -> serde_json::Value {
    let text = std::fs::read_to_string(dir.join("table.json"))
        .unwrap_or_else(|e| panic!("no table.json in {}: {e}\n{log}", dir.display()));
    serde_json::from_str(&text).unwrap()
}

fn cells(summary: &serde_json::Value) -> &serde_json::Value {
    &summary["table"]["cells"]
}

/// Copies the files of `from/sub` into `to/sub`.
fn copy_dir(from: &Path, to: &Path, sub: &str) {
    let (from, to) = (from.join(sub), to.join(sub));
    std::fs::create_dir_all(&to).unwrap();
    for entry in std::fs::read_dir(&from).unwrap() {
        let path = entry.unwrap().path();
        if path.is_file() {
            std::fs::copy(&path, to.join(path.file_name().unwrap())).unwrap();
        }
    }
}

fn failed_claims(summary: &serde_json::Value) -> Vec<String> {
    summary["claims_failed"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| c.as_str().unwrap().to_owned())
        .collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
#[allow(
    clippy::too_many_lines,
    reason = "one scenario (shipped, reproduced, sabotaged twice) read top to bottom"
)]
async fn quick_table1_passes_as_shipped_reproduces_and_fails_when_adaptation_is_broken() {
    let first = fresh_temp_dir("table1-a");
    let (ok, log) = quick_table1(&first, &[], FROM_SCRATCH).await;
    let summary = read_summary(&first, &log);
    println!(
        "{}",
        std::fs::read_to_string(first.join("table.md")).unwrap()
    );

    // The training data went through the processes, as `skyhook collect` records it.
    let data: Vec<_> = std::fs::read_dir(first.join("data"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "npz"))
        .collect();
    // Three battery flights per cable (13 minutes a battery: 33.3 minutes in three, 8,000
    // transitions), seeds 1-3 at 18 cm and 4-6 at 30 cm. A flight whose payload stayed lost
    // comes back short and is followed by make-up flights (`…-seed<1000000 + 10 seed + n>`,
    // n = 1..3) for the transitions it is missing, as a user flies another battery: each
    // flight with its make-ups has the battery's share, and a make-up follows a short flight.
    let requested = (8000.0f64 / 3.0).round() as usize;
    let mut flights: std::collections::BTreeMap<(String, u64), Vec<(u64, usize)>> =
        Default::default();
    for path in &data {
        let stem = path.file_stem().unwrap().to_string_lossy().into_owned();
        let (cable, seed) = stem.split_once("-seed").expect("<cable>-seed<seed>.npz");
        let seed: u64 = seed.parse().unwrap_or_else(|e| panic!("{stem}: {e}"));
        let recording = skyhook_model::Recording::load(path).unwrap();
        assert!(
            recording.source.starts_with("skyhook collect"),
            "{}: {}",
            path.display(),
            recording.source
        );
        let (planned, make_up) = match seed.checked_sub(1_000_000) {
            Some(m) => (m / 10, m % 10),
            None => (seed, 0),
        };
        assert!(make_up <= 3, "{stem}: more than three make-up flights");
        flights
            .entry((cable.to_owned(), planned))
            .or_default()
            .push((make_up, recording.steps.len()));
    }
    let planned: Vec<_> = flights.keys().cloned().collect();
    let expected: Vec<_> = [(1, "cable-0.18m"), (2, "cable-0.18m"), (3, "cable-0.18m")]
        .into_iter()
        .chain([(4, "cable-0.30m"), (5, "cable-0.30m"), (6, "cable-0.30m")])
        .map(|(seed, cable)| (cable.to_owned(), seed))
        .collect();
    assert_eq!(planned, expected, "{data:?}");
    for ((cable, seed), mut parts) in flights {
        parts.sort();
        let steps: Vec<_> = parts.iter().map(|&(_, n)| n).collect();
        assert_eq!(
            parts[0].0, 0,
            "{cable} seed {seed}: make-ups without their flight"
        );
        assert!(
            steps.iter().sum::<usize>() >= requested,
            "{cable} seed {seed}: {steps:?} transitions, fewer than {requested}"
        );
        // Every flight but the last came back short: that is what a make-up is flown for.
        assert!(
            steps[..steps.len() - 1].iter().all(|&n| n < requested),
            "{cable} seed {seed}: a make-up after a full flight: {steps:?}"
        );
    }
    assert_eq!(summary["lab"], "realistic");
    assert_eq!(summary["data"]["source"], "tracked");

    // Every method on the circle with both cables, five trials each, each trial scored.
    for method in ["latent", "latent-prior", "history", "pid"] {
        for column in ["circle-18cm", "circle-30cm"] {
            let cell = &cells(&summary)[method][column];
            assert_eq!(cell["trials"], 5, "{method} {column}: {cell}");
            let outcomes = cell["outcomes"].as_array().unwrap();
            assert_eq!(outcomes.len(), 5);
            let succeeded = outcomes.iter().filter(|o| o["ending"] == "flown").count();
            assert_eq!(cell["succeeded"], succeeded, "{method} {column}");
            // The headline counts every trial: it is at least the successes' mean when a
            // trial failed (a failure scores no better than the penalty or what it flew).
            let headline = cell["all_trials_pixel_error"]["mean"].as_f64().unwrap();
            if let Some(flown) = cell["pixel_error"]["mean"].as_f64() {
                if succeeded < 5 {
                    assert!(headline >= flown, "{method} {column}: {headline} < {flown}");
                } else {
                    assert!((headline - flown).abs() < 1e-9, "{method} {column}");
                }
            }
        }
    }
    // The command's verdict is the table's, and it is the paper's.
    let failed = failed_claims(&summary);
    assert_eq!(ok, failed.is_empty(), "exit status vs {failed:?}\n{log}");
    for claim in &failed {
        assert!(log.contains(claim.as_str()), "{claim} not reported\n{log}");
    }
    assert!(ok, "the quick check fails as shipped: {failed:?}\n{log}");
    for figure in ["paths.png", "test-time.png", "circle-thumbnail.png"] {
        let bytes = std::fs::read(first.join(figure)).unwrap();
        assert!(bytes.starts_with(b"\x89PNG"), "{figure} is not a PNG");
    }
    // Vision watched for a cargo in every flight, as the pick-up deployment does, and saw no
    // pick-up where none happens (a false one would also fail the verdict above).
    let watched = std::fs::read_dir(first.join("flights"))
        .unwrap()
        .filter(|e| {
            e.as_ref()
                .unwrap()
                .file_name()
                .to_string_lossy()
                .ends_with(".cargo.toml")
        })
        .count();
    assert_eq!(watched, 40, "every flight's vision ran the cargo detector");
    let table = std::fs::read_to_string(first.join("table.md")).unwrap();
    assert!(
        table.contains("0 false detections over 40 flights"),
        "{table}"
    );

    // The same seeds give the same flights: the latent model flies its first trial of each
    // column again through fresh processes, identically.
    let second = fresh_temp_dir("table1-b");
    copy_dir(&first, &second, "data");
    copy_dir(&first, &second, "models");
    let (_, log) = quick_table1(
        &second,
        &["--methods", "latent", "--trials", "1", "--reuse-models"],
        RERUN,
    )
    .await;
    let again = read_summary(&second, &log);
    for column in ["circle-18cm", "circle-30cm"] {
        assert_eq!(
            cells(&again)["latent"][column]["outcomes"][0],
            cells(&summary)["latent"][column]["outcomes"][0],
            "latent {column} not reproducible\n{log}"
        );
    }

    // Broken on purpose, on the same models: the check must say so.
    // Only the methods each break needs fly (the cells of the others are missing, which the
    // verdict counts as failures too): what is asserted is the failure the break causes.
    for (sabotage, methods, expect) in [
        (
            "posterior-at-prior",
            "latent,latent-prior",
            "is not below latent-prior",
        ),
        ("adapter-dead", "latent", "published no posterior"),
    ] {
        let broken = fresh_temp_dir(&format!("table1-{sabotage}"));
        copy_dir(&first, &broken, "data");
        copy_dir(&first, &broken, "models");
        let (ok, log) = quick_table1(
            &broken,
            &[
                "--methods",
                methods,
                "--trials",
                "1",
                "--reuse-models",
                "--sabotage",
                sabotage,
            ],
            RERUN,
        )
        .await;
        let summary = read_summary(&broken, &log);
        let failed = failed_claims(&summary);
        println!("{sabotage}: {failed:?}");
        assert!(
            !ok && !failed.is_empty(),
            "the quick check passed with the adaptation broken ({sabotage})\n{log}"
        );
        assert!(
            failed.iter().any(|f| f.contains(expect)),
            "{sabotage}: not failed for its reason ({expect:?}): {failed:?}"
        );
        let _ = std::fs::remove_dir_all(&broken);
    }
    let _ = std::fs::remove_dir_all(&first);
    let _ = std::fs::remove_dir_all(&second);
}

/// Runs `skyhook experiment table1` (not the quick check) with `args`, allowing it `limit`;
/// its exit status and output.
async fn table1(args: &[std::ffi::OsString], limit: Duration) -> (bool, String) {
    let output = tokio::time::timeout(
        limit,
        tokio::process::Command::new(bin_path("skyhook"))
            .args(["experiment", "table1"])
            .args(args)
            .current_dir(workspace_root())
            .env("RUST_LOG", "warn")
            .stdin(Stdio::null())
            .kill_on_drop(true)
            .output(),
    )
    .await
    .unwrap_or_else(|_| panic!("the Table I run did not finish within {limit:?}"))
    .unwrap();
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&output.stdout),
        String::from_utf8_lossy(&output.stderr)
    );
    (output.status.success(), text)
}

/// `--models DIR` flies the checkpoints it is given and collects and trains nothing (the
/// shipped latent model and the PID, one trial of the 30 cm circle each); a directory without
/// the model a method flies, or with another variant under its name, is refused by name
/// before anything flies.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_table_flies_the_models_it_is_given_and_collects_nothing() {
    let models = workspace_root().join("deploy/models");
    let out = fresh_temp_dir("experiment-models");
    let one_trial = [
        "--paths",
        "circle",
        "--test-cables-cm",
        "30",
        "--trials",
        "1",
    ];
    let args = |methods: &str, models: &Path, out: &Path| -> Vec<std::ffi::OsString> {
        let mut a: Vec<std::ffi::OsString> = vec!["--methods".into(), methods.into()];
        a.extend(one_trial.iter().map(Into::into));
        a.extend(["--models".into(), models.into(), "--out".into(), out.into()]);
        a
    };

    let given = args("latent,pid", &models, &out);
    let (ok, log) = table1(&given, RERUN).await;
    assert!(ok, "{log}");
    assert!(log.contains("nothing is collected or trained"), "{log}");
    for absent in ["data", "models"] {
        assert!(
            !out.join(absent).exists(),
            "the run made {absent}/ although it was given its models\n{log}"
        );
    }
    for method in ["latent", "pid"] {
        let record = out.join(format!("flights/{method}-circle-30cm-seed100.json"));
        assert!(record.exists(), "{} is missing\n{log}", record.display());
    }
    let summary = read_summary(&out, &log);
    assert_eq!(summary["models_from"], models.display().to_string());

    // No history.skm in deploy/models: refused, naming the file, before a flight.
    let refused = fresh_temp_dir("experiment-models-missing");
    let (ok, log) = table1(&args("history", &models, &refused), RERUN).await;
    assert!(!ok, "a missing checkpoint was flown\n{log}");
    let wanted = models.join("history.skm").display().to_string();
    assert!(
        log.contains(&wanted),
        "the error does not name {wanted}\n{log}"
    );
    assert!(!refused
        .join("flights/history-circle-30cm-seed100.json")
        .exists());

    // A latent checkpoint under history's name: refused, naming both variants.
    let mislabelled = fresh_temp_dir("experiment-models-mislabelled");
    std::fs::copy(models.join("latent.skm"), mislabelled.join("history.skm")).unwrap();
    let (ok, log) = table1(&args("history", &mislabelled, &refused), RERUN).await;
    assert!(!ok, "a latent model was flown as history's\n{log}");
    assert!(
        log.contains("is a latent model; history flies a history one"),
        "{log}"
    );
    for dir in [out, refused, mislabelled] {
        std::fs::remove_dir_all(dir).ok();
    }
}
