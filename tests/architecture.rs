//! The crate graph is the architecture (docs/ARCHITECTURE.md, "Crates"): crates stand on
//! floors, and an edge (a normal, dev or build dependency alike) may only go down a floor;
//! the node crates, side by side on one floor, never import one another — they meet on keys.
//! Read from `cargo metadata`, so a `Cargo.toml` that adds an edge fails here, naming it.

use std::collections::{BTreeMap, BTreeSet};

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
    // Tools on top, which may use one another: recording, the viewer, the command line.
    ("skyhook-record", TOOLS),
    ("skyhook-view", TOOLS),
    ("skyhook-cli", TOOLS),
    // The integration tests, which start everything.
    ("skyhook-integration-tests", TOOLS + 1),
];
const NODES: u8 = 3;
const TOOLS: u8 = 4;

/// Edges that break the layering today, each with what removing it takes. The test fails
/// when one of them is gone (take it off this list) as much as when a new one appears.
const KNOWN_VIOLATIONS: &[(&str, &str, &str)] = &[];

/// (from, to) for every dependency between workspace crates, of any kind.
fn workspace_edges() -> (BTreeSet<String>, BTreeSet<(String, String)>) {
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
    let packages = metadata["packages"].as_array().unwrap();
    let names: BTreeSet<String> = packages
        .iter()
        .map(|p| p["name"].as_str().unwrap().to_owned())
        .collect();
    let mut edges = BTreeSet::new();
    for p in packages {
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
    } else if b > a || (b == a && a < TOOLS) {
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
    assert_eq!(violation(&floors, "skyhook-view", "skyhook-record"), None);
    assert_eq!(violation(&floors, "skyhook-planner", "skyhook-model"), None);
}
