//! Feature unification only; see `Cargo.toml`. Every node binary depends on it through
//! `skyhook-bus`.
