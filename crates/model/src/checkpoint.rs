//! Saved models. One file: a magic line, the length of a JSON manifest (u64 little-endian),
//! the manifest (schema version, variant, configuration, normalisation, tasks and their
//! posteriors, training summary), then burn's record of the weights (burnpack bytes).
//! Written atomically (temporary file, fsync, rename).

use std::io::Write;
use std::path::Path;

pub use crate::error::CheckpointError;
use burn::module::Module;
use burn::prelude::*;
use burn::store::ModuleRecord;
use burn::tensor::Bytes;
use serde::{Deserialize, Serialize};

use crate::dataset::STATE_DIM;
use crate::model::{DynamicsModel, TaskSummary, TrainingSummary};
use crate::net::EnsembleNet;
use crate::normalize::Standardizer;
use crate::spec::{ModelConfig, Variant};

pub const MAGIC: &[u8] = b"SKYHOOK-DYNAMICS-MODEL\n";
/// Version of the manifest and of the weights' layout.
pub const CHECKPOINT_SCHEMA_VERSION: u32 = 1;

#[derive(Serialize, Deserialize, Debug, Clone)]
struct Manifest {
    schema_version: u32,
    variant: Variant,
    config: ModelConfig,
    input_dim: usize,
    output_dim: usize,
    input_norm: Standardizer,
    target_norm: Standardizer,
    control_period_s: f64,
    tasks: Vec<TaskSummary>,
    training: TrainingSummary,
    skyhook_version: String,
}

impl DynamicsModel {
    /// Writes the model to `path` atomically.
    pub fn save(&self, path: &Path) -> Result<(), CheckpointError> {
        let io = |source| CheckpointError::Io {
            path: path.to_path_buf(),
            source,
        };
        let manifest = Manifest {
            schema_version: CHECKPOINT_SCHEMA_VERSION,
            variant: self.config.variant,
            config: self.config.clone(),
            input_dim: self.layout().input_dim(),
            output_dim: STATE_DIM,
            input_norm: self.input_norm.clone(),
            target_norm: self.target_norm.clone(),
            control_period_s: self.control_period_s,
            tasks: self.tasks.clone(),
            training: self.training.clone(),
            skyhook_version: env!("CARGO_PKG_VERSION").to_string(),
        };
        let json = serde_json::to_vec_pretty(&manifest).expect("manifest serialises");
        let weights =
            self.net
                .clone()
                .into_record()
                .into_bytes()
                .map_err(|e| CheckpointError::Weights {
                    path: path.to_path_buf(),
                    reason: e.to_string(),
                })?;
        let mut name = path.file_name().unwrap_or_default().to_os_string();
        name.push(".partial");
        let tmp = path.with_file_name(name);
        {
            let mut f = std::fs::File::create(&tmp).map_err(io)?;
            f.write_all(MAGIC).map_err(io)?;
            f.write_all(&(json.len() as u64).to_le_bytes())
                .map_err(io)?;
            f.write_all(&json).map_err(io)?;
            f.write_all(&weights).map_err(io)?;
            f.sync_all().map_err(io)?;
        }
        std::fs::rename(&tmp, path).map_err(io)?;
        Ok(())
    }

    /// Loads a model of any variant.
    pub fn load(path: &Path) -> Result<Self, CheckpointError> {
        Self::load_checked(path, None)
    }

    /// Loads a model and refuses one of another variant.
    pub fn load_expecting(path: &Path, variant: Variant) -> Result<Self, CheckpointError> {
        Self::load_checked(path, Some(variant))
    }

    fn load_checked(path: &Path, expected: Option<Variant>) -> Result<Self, CheckpointError> {
        let p = || path.to_path_buf();
        let bytes =
            std::fs::read(path).map_err(|source| CheckpointError::Io { path: p(), source })?;
        let rest = bytes
            .strip_prefix(MAGIC)
            .ok_or_else(|| CheckpointError::NotACheckpoint { path: p() })?;
        if rest.len() < 8 {
            return Err(CheckpointError::Manifest {
                path: p(),
                reason: "truncated before the manifest".into(),
            });
        }
        let len = u64::from_le_bytes(rest[..8].try_into().expect("8 bytes")) as usize;
        let json =
            rest.get(8..8usize.saturating_add(len))
                .ok_or_else(|| CheckpointError::Manifest {
                    path: p(),
                    reason: format!("truncated: manifest of {len} bytes announced"),
                })?;
        // The version first, so that a future layout gets a version error, not a parse error.
        let value: serde_json::Value =
            serde_json::from_slice(json).map_err(|e| CheckpointError::Manifest {
                path: p(),
                reason: e.to_string(),
            })?;
        let found = value
            .get("schema_version")
            .and_then(|v| v.as_u64())
            .unwrap_or(0) as u32;
        if found != CHECKPOINT_SCHEMA_VERSION {
            return Err(CheckpointError::Version {
                path: p(),
                found,
                expected: CHECKPOINT_SCHEMA_VERSION,
            });
        }
        let manifest: Manifest =
            serde_json::from_value(value).map_err(|e| CheckpointError::Manifest {
                path: p(),
                reason: e.to_string(),
            })?;
        if let Some(expected) = expected {
            if manifest.variant != expected {
                return Err(CheckpointError::WrongVariant {
                    path: p(),
                    found: manifest.variant,
                    expected,
                });
            }
        }
        let config = &manifest.config;
        config
            .check()
            .map_err(|reason| CheckpointError::Manifest { path: p(), reason })?;
        let layout = config.layout();
        if manifest.variant != config.variant
            || manifest.input_dim != layout.input_dim()
            || manifest.input_norm.dim() != layout.observed_dim()
            || manifest.target_norm.dim() != STATE_DIM
            || manifest.output_dim != STATE_DIM
        {
            return Err(CheckpointError::Manifest {
                path: p(),
                reason: "dimensions disagree with the configuration".into(),
            });
        }
        let weights = &rest[8 + len..];
        let device = Device::flex();
        // The template's values are overwritten by the record; its seed does not matter.
        let mut rng = <rand_chacha::ChaCha8Rng as rand::SeedableRng>::seed_from_u64(0);
        let template = EnsembleNet::new(config, layout.input_dim(), STATE_DIM, &mut rng, &device);
        let record =
            ModuleRecord::from_bytes(Bytes::from_bytes_vec(weights.to_vec())).map_err(|e| {
                CheckpointError::Weights {
                    path: p(),
                    reason: e.to_string(),
                }
            })?;
        let net = template
            .try_load_record(record)
            .map_err(|e| CheckpointError::Weights {
                path: p(),
                reason: e.to_string(),
            })?;
        Ok(DynamicsModel::from_parts(
            manifest.config,
            manifest.input_norm,
            manifest.target_norm,
            manifest.tasks,
            manifest.training,
            manifest.control_period_s,
            net,
        ))
    }
}
