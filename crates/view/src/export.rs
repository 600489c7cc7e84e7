//! A recording (`skyhook record`) as an MCAP file Foxglove decodes: the same channels as the
//! live view, with the recorder's receive times as log times, so a flight can be stepped
//! through frame by frame. The recording itself is only read: its postcard channels, which
//! replay needs bit for bit, stay as they are.
//!
//! The file is written beside the target under a `.partial` name and renamed when complete:
//! an export that fails or is killed leaves no file that looks finished.

use std::path::{Path, PathBuf};

use foxglove::Context;
use skyhook_msgs::keys;

use crate::republisher::Republisher;

/// Why an export failed.
#[derive(Debug, thiserror::Error)]
pub enum ExportError {
    #[error(transparent)]
    Read(#[from] skyhook_record::RecordError),
    #[error("{path}: {source}")]
    Write {
        path: PathBuf,
        #[source]
        source: foxglove::FoxgloveError,
    },
    #[error("{path}: {source}")]
    Rename {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{0} holds no message of a Skyhook key")]
    Empty(PathBuf),
}

/// What an export read and wrote.
#[derive(Debug, Clone, PartialEq)]
pub struct ExportSummary {
    pub drone: String,
    pub messages_read: usize,
    /// Messages that did not decode (counted on `/bus`, not drawn), with the first reason.
    pub rejected: usize,
    pub first_rejection: Option<String>,
    /// Set when the recording ended mid-record (its recorder was killed).
    pub truncated: Option<String>,
}

/// Converts `recording` into `output` (overwritten). Camera frames become JPEGs of
/// `jpeg_quality`.
pub fn export_recording(
    recording: &Path,
    output: &Path,
    jpeg_quality: i32,
) -> Result<ExportSummary, ExportError> {
    let read = skyhook_record::read(recording)?;
    let drone = read
        .messages
        .iter()
        .find_map(|m| keys::parse_key(&m.key).map(|(d, _)| d.to_owned()))
        .ok_or_else(|| ExportError::Empty(recording.to_path_buf()))?;
    let partial = output.with_extension("mcap.partial");
    let ctx = Context::new();
    let writer = ctx
        .mcap_writer()
        .create_new_buffered_file(&partial)
        .map_err(|source| ExportError::Write {
            path: partial.clone(),
            source,
        })?;
    // Every frame: an export is for stepping through a flight frame by frame.
    let mut republisher = Republisher::new(&ctx, &drone, jpeg_quality, 0.0);
    let (mut rejected, mut first_rejection) = (0, None);
    for m in &read.messages {
        match keys::parse_key(&m.key) {
            Some((d, suffix)) if d == drone => {
                if let Err(e) = republisher.offer(suffix, &m.data, m.log_time_ns) {
                    rejected += 1;
                    first_rejection.get_or_insert_with(|| e.to_string());
                }
            }
            _ => {}
        }
        republisher.summarise_if_due(m.log_time_ns);
    }
    drop(republisher);
    writer.close().map_err(|source| ExportError::Write {
        path: partial.clone(),
        source,
    })?;
    std::fs::rename(&partial, output).map_err(|source| ExportError::Rename {
        path: output.to_path_buf(),
        source,
    })?;
    Ok(ExportSummary {
        drone,
        messages_read: read.messages.len(),
        rejected,
        first_rejection,
        truncated: read.truncated,
    })
}
