//! The crate graph is the architecture (docs/ARCHITECTURE.md, "Crates"): crates stand on
//! floors, and an edge (a normal, dev or build dependency alike) may only go down a floor;
//! the node crates, side by side on one floor, never import one another — they meet on keys.
//! Read from `cargo metadata`, so a `Cargo.toml` that adds an edge fails here, naming it.
//! Inside a crate the modules import one way too: no circle of modules naming one another
//! (`modules.rs` says how the source is read).

use std::collections::{BTreeMap, BTreeSet};
use std::path::PathBuf;

#[path = "architecture/modules.rs"]
mod modules;

use modules::ModuleGraph;

/// Every workspace crate and its floor. A crate not named here fails the test: place it.
const FLOORS: &[(&str, u8)] = &[
    // The ground: the wire contract, the build's feature choices, dense maths.
    ("skyhook-msgs", 0),
    ("skyhook-feature-unification", 0),
    ("skyhook-dense", 0),
    // The bus, camera frames with their capture sources, the simulated lab's physics.
    ("skyhook-bus", 1),
    ("skyhook-frames", 1),
    ("skyhook-physics", 1),
    // The learned dynamics model.
    ("skyhook-model", 2),
    // The nodes.
    ("skyhook-sim", NODES),
    ("skyhook-vision", NODES),
    ("skyhook-adapter", NODES),
    ("skyhook-planner", NODES),
    ("skyhook-tello-bridge", NODES),
    // What the tools are built from: flight recordings; starting a deployment's processes.
    ("skyhook-record", NODES + 1),
    ("skyhook-launch", NODES + 1),
    // The live view and its exports (it reads recordings).
    ("skyhook-view", NODES + 2),
    // The paper's experiments: training flights, trials through the launched processes,
    // scoring, figures (flight records export to the view's MCAP).
    ("skyhook-experiments", NODES + 3),
    // The command line over all of it.
    ("skyhook-cli", NODES + 4),
    // The integration tests, which start everything.
    ("skyhook-integration-tests", NODES + 5),
];
const NODES: u8 = 3;

/// Edges that break the layering today, each with what removing it takes. The test fails
/// when one of them is gone (take it off this list) as much as when a new one appears.
const KNOWN_VIOLATIONS: &[(&str, &str, &str)] = &[];

/// The workspace's packages, as `cargo metadata` describes them.
fn workspace_packages() -> Vec<serde_json::Value> {
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    let output = std::process::Command::new(cargo)
        .args([
            "metadata",
            "--format-version",
            "1",
            "--no-deps",
            "--offline",
        ])
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .output()
        .expect("cargo metadata runs");
    assert!(
        output.status.success(),
        "cargo metadata: {}",
        String::from_utf8_lossy(&output.stderr)
    );
    let metadata: serde_json::Value = serde_json::from_slice(&output.stdout).unwrap();
    metadata["packages"].as_array().unwrap().clone()
}

/// (from, to) for every dependency between workspace crates, of any kind.
fn workspace_edges() -> (BTreeSet<String>, BTreeSet<(String, String)>) {
    let packages = workspace_packages();
    let names: BTreeSet<String> = packages
        .iter()
        .map(|p| p["name"].as_str().unwrap().to_owned())
        .collect();
    let mut edges = BTreeSet::new();
    for p in &packages {
        let from = p["name"].as_str().unwrap();
        for d in p["dependencies"].as_array().unwrap() {
            let to = d["name"].as_str().unwrap();
            if names.contains(to) {
                edges.insert((from.to_owned(), to.to_owned()));
            }
        }
    }
    (names, edges)
}

/// Why an edge breaks the layering, if it does.
fn violation(floors: &BTreeMap<&str, u8>, from: &str, to: &str) -> Option<String> {
    let (a, b) = (floors[from], floors[to]);
    if a == NODES && b == NODES {
        Some(format!(
            "{from} → {to}: node crates never import one another"
        ))
    } else if b >= a {
        Some(format!(
            "{from} (floor {a}) → {to} (floor {b}): an edge must go down a floor"
        ))
    } else {
        None
    }
}

#[test]
fn every_edge_goes_down_a_floor_and_node_crates_never_meet() {
    let floors: BTreeMap<&str, u8> = FLOORS.iter().copied().collect();
    let (names, edges) = workspace_edges();
    let unplaced: Vec<_> = names
        .iter()
        .filter(|n| !floors.contains_key(n.as_str()))
        .collect();
    assert!(unplaced.is_empty(), "crates on no floor: {unplaced:?}");
    let found: BTreeMap<(String, String), String> = edges
        .iter()
        .filter_map(|(a, b)| violation(&floors, a, b).map(|why| ((a.clone(), b.clone()), why)))
        .collect();
    let known: BTreeSet<(String, String)> = KNOWN_VIOLATIONS
        .iter()
        .map(|(a, b, _)| (a.to_string(), b.to_string()))
        .collect();
    let new: Vec<_> = found
        .iter()
        .filter(|(edge, _)| !known.contains(*edge))
        .map(|(_, why)| why.clone())
        .collect();
    assert!(
        new.is_empty(),
        "the crate graph breaks the layering:\n{}",
        new.join("\n")
    );
    let gone: Vec<_> = known.iter().filter(|e| !found.contains_key(*e)).collect();
    assert!(
        gone.is_empty(),
        "no longer an edge, take it off KNOWN_VIOLATIONS: {gone:?}"
    );
    println!(
        "{} edges between {} crates; breaking the layering still: {:?}",
        edges.len(),
        names.len(),
        found.values().collect::<Vec<_>>()
    );
}

#[test]
fn the_rule_names_an_edge_between_nodes_and_one_going_up() {
    let floors: BTreeMap<&str, u8> = FLOORS.iter().copied().collect();
    assert!(violation(&floors, "skyhook-tello-bridge", "skyhook-vision")
        .unwrap()
        .contains("never import one another"));
    assert!(violation(&floors, "skyhook-model", "skyhook-planner")
        .unwrap()
        .contains("go down a floor"));
    assert!(violation(&floors, "skyhook-bus", "skyhook-frames").is_some());
    assert!(violation(&floors, "skyhook-record", "skyhook-view").is_some());
    assert!(violation(&floors, "skyhook-experiments", "skyhook-cli").is_some());
    assert!(violation(&floors, "skyhook-launch", "skyhook-record").is_some());
    assert_eq!(violation(&floors, "skyhook-view", "skyhook-record"), None);
    assert_eq!(
        violation(&floors, "skyhook-experiments", "skyhook-launch"),
        None
    );
    assert_eq!(violation(&floors, "skyhook-planner", "skyhook-model"), None);
}

/// Every library and binary target of the workspace: (crate, target kind, root file).
fn workspace_targets() -> Vec<(String, String, PathBuf)> {
    let mut targets = Vec::new();
    for p in workspace_packages() {
        for t in p["targets"].as_array().unwrap() {
            let kind = t["kind"][0].as_str().unwrap();
            if matches!(kind, "lib" | "bin") {
                targets.push((
                    p["name"].as_str().unwrap().to_owned(),
                    format!("{kind} {}", t["name"].as_str().unwrap()),
                    PathBuf::from(t["src_path"].as_str().unwrap()),
                ));
            }
        }
    }
    targets
}

#[test]
fn no_crate_has_modules_that_import_one_another_in_a_circle() {
    let mut circles = Vec::new();
    let mut modules = 0;
    for (krate, target, root) in workspace_targets() {
        let graph = ModuleGraph::read(&root);
        modules += graph.files.len();
        for circle in graph.circles() {
            let names: Vec<String> = circle.iter().map(modules::display).collect();
            circles.push(format!("{krate} ({target}): {}", names.join(" → ")));
        }
    }
    assert!(
        circles.is_empty(),
        "modules importing one another in a circle (move what both need to a module both \
         import):\n{}",
        circles.join("\n")
    );
    assert!(
        modules > 100,
        "only {modules} modules read: the reading is broken"
    );
    println!("{modules} modules, no circle");
}

#[test]
fn a_circle_is_found_and_named() {
    let dir = std::env::temp_dir().join(format!("skyhook-circle-{}", std::process::id()));
    std::fs::create_dir_all(dir.join("experiment")).unwrap();
    let write = |file: &str, text: &str| std::fs::write(dir.join(file), text).unwrap();
    // The experiments' circle as it stood: flight ↔ mission, and mission → report → flight.
    write(
        "lib.rs",
        "pub mod experiment;\npub use experiment::flight::Record;\n",
    );
    write(
        "experiment/mod.rs",
        "pub mod flight;\npub mod mission;\npub mod report;\nfn run() { flight::fly(); }\n",
    );
    write(
        "experiment/flight.rs",
        "use super::mission::Task; // crate::experiment::report in a comment\n\
         pub fn fly() { let _ = \"crate::experiment::report\"; }\n",
    );
    write(
        "experiment/mission.rs",
        "use crate::{Record, experiment::{report::score as s}};\n",
    );
    write(
        "experiment/report.rs",
        "pub fn score() {}\n#[cfg(test)]\nuse super::flight::fly;\n",
    );
    let graph = ModuleGraph::read(&dir.join("lib.rs"));
    let e = |a: &str, b: &str| -> (Vec<String>, Vec<String>) {
        let p = |s: &str| {
            s.split("::")
                .filter(|x| !x.is_empty())
                .map(String::from)
                .collect()
        };
        (p(a), p(b))
    };
    assert_eq!(
        graph.edges,
        [
            e("experiment", "experiment::flight"),
            e("experiment::flight", "experiment::mission"),
            // `crate::Record` is the root's re-export of flight's Record.
            e("experiment::mission", "experiment::flight"),
            e("experiment::mission", "experiment::report"),
        ]
        .into_iter()
        .collect(),
        "the root's own `pub use`, comments, strings and tests are not edges"
    );
    let circles = graph.circles();
    assert_eq!(circles.len(), 1, "{circles:?}");
    let names: Vec<String> = circles[0].iter().map(modules::display).collect();
    assert_eq!(
        names,
        [
            "experiment::flight",
            "experiment::mission",
            "experiment::flight"
        ]
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

/// The workspace crate a name in docs/ARCHITECTURE.md stands for.
fn package_of(short: &str) -> String {
    match short {
        "tests" => "skyhook-integration-tests".into(),
        other => format!("skyhook-{other}"),
    }
}

#[test]
fn the_architecture_doc_draws_the_floors_and_imports_there_are() {
    let doc = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../docs/ARCHITECTURE.md"
    ))
    .unwrap();
    // The picture: " floor N   a   b ── what they are".
    let mut drawn: BTreeMap<String, u8> = BTreeMap::new();
    for line in doc.lines() {
        let Some(rest) = line.strip_prefix(" floor ") else {
            continue;
        };
        let (floor, names) = rest.split_once(' ').unwrap();
        let names = names.split(['─', '(']).next().unwrap();
        for name in names.split_whitespace() {
            drawn.insert(package_of(name), floor.parse().unwrap());
        }
    }
    let floors: BTreeMap<String, u8> = FLOORS.iter().map(|(n, f)| (n.to_string(), *f)).collect();
    assert_eq!(drawn, floors, "the picture's floors are not the test's");
    // The table: "| `crate` | owns | imports |".
    let (_, edges) = workspace_edges();
    let mut rows = 0;
    for line in doc.lines().filter(|l| l.starts_with("| `")) {
        let cells: Vec<&str> = line.trim_matches('|').split(" | ").collect();
        let krate = package_of(cells[0].trim().trim_matches('`'));
        let listed: BTreeSet<String> = cells
            .last()
            .unwrap()
            .trim()
            .split(", ")
            .filter(|n| *n != "—")
            .map(package_of)
            .collect();
        let actual: BTreeSet<String> = edges
            .iter()
            .filter(|(from, _)| *from == krate)
            .map(|(_, to)| to.clone())
            .collect();
        assert_eq!(listed, actual, "docs/ARCHITECTURE.md: what {krate} imports");
        rows += 1;
    }
    assert_eq!(
        rows,
        FLOORS.len(),
        "one row per crate in docs/ARCHITECTURE.md's table"
    );
}
