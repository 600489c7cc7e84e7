//! What can go wrong on the bus: its config, its session, declaring, encoding and publishing.
//! Shared by the session ([`crate::node`]) and the typed publishers and subscribers.

use std::path::PathBuf;

/// A bus operation that failed, naming what it was on.
#[derive(Debug, thiserror::Error)]
pub enum BusError {
    #[error("cannot read Zenoh config {path}: {source}")]
    ReadConfig {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("invalid Zenoh config {origin}: {source}")]
    Config {
        origin: String,
        #[source]
        source: zenoh::Error,
    },
    #[error("Zenoh config {origin}: {key} names {path}, which cannot be read: {source}")]
    ConfigFile {
        origin: String,
        key: String,
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("cannot open the Zenoh session: {0}")]
    Open(#[source] zenoh::Error),
    #[error("cannot declare on `{key}`: {source}")]
    Declare {
        key: String,
        #[source]
        source: zenoh::Error,
    },
    #[error("cannot publish on `{key}`: {source}")]
    Put {
        key: String,
        #[source]
        source: zenoh::Error,
    },
    #[error("cannot encode {message}: {source}")]
    Encode {
        message: &'static str,
        #[source]
        source: postcard::Error,
    },
}
