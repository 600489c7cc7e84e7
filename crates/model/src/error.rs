//! What can go wrong building, training, saving or loading a model: [`ModelError`], which
//! every module returns, and [`CheckpointError`] for the files, which it wraps.

use std::path::PathBuf;

use thiserror::Error;

use crate::dataset::DatasetError;
use crate::spec::Variant;

/// A model operation that failed, and why.
#[derive(Debug, Error)]
pub enum ModelError {
    #[error("bad model configuration: {0}")]
    Config(String),
    #[error("bad training data: {0}")]
    Data(String),
    #[error(transparent)]
    Dataset(#[from] DatasetError),
    #[error("shape mismatch: {0}")]
    Shape(String),
    #[error("training diverged: {0}")]
    Diverged(String),
    #[error("tensor backend: {0}")]
    Backend(String),
    #[error(transparent)]
    Checkpoint(#[from] CheckpointError),
}

/// A checkpoint that cannot be written or read, naming the file.
#[derive(Debug, Error)]
pub enum CheckpointError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: not a Skyhook model checkpoint")]
    NotACheckpoint { path: PathBuf },
    #[error("{path}: checkpoint schema version {found}, this build reads version {expected}; retrain or convert it")]
    Version {
        path: PathBuf,
        found: u32,
        expected: u32,
    },
    #[error("{path}: this is a `{found}` model, but a `{expected}` model is needed here")]
    WrongVariant {
        path: PathBuf,
        found: Variant,
        expected: Variant,
    },
    #[error("{path}: bad manifest: {reason}")]
    Manifest { path: PathBuf, reason: String },
    #[error("{path}: weights: {reason}")]
    Weights { path: PathBuf, reason: String },
}
