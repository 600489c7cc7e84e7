# Skyhook recipes. `just` lists them. All builds share one target directory outside the
# clone (override with CARGO_TARGET_DIR), so repeated runs are incremental.

set shell := ["bash", "-euo", "pipefail", "-c"]

export CARGO_TARGET_DIR := env_var_or_default("CARGO_TARGET_DIR", home_directory() / ".cache" / "skyhook" / "target")
bin := CARGO_TARGET_DIR / "debug"

# List the recipes.
default:
    @just --list

# Build every node binary and the `skyhook` tool.
build:
    cargo build --workspace --bins

# Start every node of a deployment (deploy/<name>.toml); Ctrl-C stops them all.
up deployment="sim": build
    {{bin}}/skyhook up deploy/{{deployment}}.toml

# Watch every key of a drone: rates and decoded messages (e.g. `just monitor --drone sim0`).
monitor *args: build
    {{bin}}/skyhook monitor {{args}}

# Serve a live Foxglove view of a drone on ws://127.0.0.1:8765 (layout: deploy/foxglove/skyhook-layout.json).
view *args: build
    {{bin}}/skyhook view {{args}}

# Convert a recording into an MCAP file Foxglove decodes (e.g. `just foxglove-export flight.mcap --foxglove flight.foxglove.mcap`).
foxglove-export recording *args: build
    {{bin}}/skyhook export {{recording}} {{args}}

# Run the whole test suite: unit, contract, physics and cross-process tests.
test: build
    cargo test --workspace

# Performance figures of one part: bus, sim, vision, model, planner, view.
bench part *args: build
    {{bin}}/skyhook bench {{part}} {{args}}

# The paper's experiments in simulation (e.g. `just experiment table1`, `just experiment table1 --quick`).
experiment which *args: build
    {{bin}}/skyhook experiment {{which}} {{args}}

# Criterion micro-benchmarks, in the same profile as everything else (no second build).
criterion *args:
    cargo bench --profile dev --workspace {{args}}

# Formatting and lints, as CI would want them.
lint:
    cargo fmt --all --check
    cargo clippy --workspace --all-targets -- -D warnings

# Run any `skyhook` command (e.g. `just skyhook --help`).
skyhook *args: build
    {{bin}}/skyhook {{args}}

# Skyhook's planner and model benchmarks beside the same computations in PyTorch, with ratios
# (`just bench-compare --install` first creates PyTorch's virtual environment).
bench-compare *args: build
    python3 bench/reference/compare.py --skyhook {{bin}}/skyhook {{args}}
