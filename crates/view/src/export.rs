//! A recording (`skyhook record`) as an MCAP file Foxglove decodes: the same channels as the
//! live view, with the recorder's receive times as log times, so a flight can be stepped
//! through frame by frame. The recording itself is only read: its postcard channels, which
//! replay needs bit for bit, stay as they are.
//!
//! The file is written beside the target under a `.partial` name and renamed when complete:
//! an export that fails or is killed leaves no file that looks finished (a failed one removes
//! its `.partial`; the next export to the same target clears one a killed export left).

use std::path::{Path, PathBuf};

use foxglove::Context;
use skyhook_msgs::keys;

use crate::republisher::{Republisher, ViewError};

/// Why an export failed.
#[derive(Debug, thiserror::Error)]
pub enum ExportError {
    #[error(transparent)]
    Read(#[from] skyhook_record::RecordError),
    #[error(transparent)]
    View(#[from] ViewError),
    #[error("{path}: {source}")]
    Write {
        path: PathBuf,
        #[source]
        source: foxglove::FoxgloveError,
    },
    #[error("{path}: {source}")]
    File {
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
    let (rejected, first_rejection) = write_view_mcap(output, &drone, jpeg_quality, |view| {
        let (mut rejected, mut first_rejection) = (0, None);
        for m in &read.messages {
            match keys::parse_key(&m.key) {
                Some((d, suffix)) if d == drone => {
                    if let Err(e) = view.offer(suffix, &m.data, m.log_time_ns) {
                        rejected += 1;
                        first_rejection.get_or_insert_with(|| e.to_string());
                    }
                }
                _ => {}
            }
            view.summarise_if_due(m.log_time_ns);
        }
        Ok((rejected, first_rejection))
    })?;
    Ok(ExportSummary {
        drone,
        messages_read: read.messages.len(),
        rejected,
        first_rejection,
        truncated: read.truncated,
    })
}

/// Writes the view's channels for `drone` to `output` (overwritten), whatever `feed` offers
/// them; every frame is kept (an export is for stepping through a flight frame by frame).
/// The file is written as `<output>.mcap.partial` and renamed when complete; a failure
/// (`feed`'s included) removes it, and one a killed export left is cleared first.
pub fn write_view_mcap<T>(
    output: &Path,
    drone: &str,
    jpeg_quality: i32,
    feed: impl FnOnce(&mut Republisher) -> Result<T, ViewError>,
) -> Result<T, ExportError> {
    let partial = fresh_partial(output).map_err(|source| ExportError::File {
        path: output.to_path_buf(),
        source,
    })?;
    let written = (|| {
        let ctx = Context::new();
        let writer = ctx
            .mcap_writer()
            .create_new_buffered_file(&partial)
            .map_err(|source| ExportError::Write {
                path: partial.clone(),
                source,
            })?;
        let mut republisher = Republisher::new(&ctx, drone, jpeg_quality, 0.0);
        let fed = feed(&mut republisher)?;
        drop(republisher);
        writer.close().map_err(|source| ExportError::Write {
            path: partial.clone(),
            source,
        })?;
        std::fs::rename(&partial, output).map_err(|source| ExportError::File {
            path: output.to_path_buf(),
            source,
        })?;
        Ok(fed)
    })();
    if written.is_err() {
        let _ = std::fs::remove_file(&partial);
    }
    written
}

/// Where an export to `output` is written until complete (`<output>.mcap.partial`), cleared of
/// what a killed or failed export left there.
fn fresh_partial(output: &Path) -> std::io::Result<PathBuf> {
    let partial = output.with_extension("mcap.partial");
    match std::fs::remove_file(&partial) {
        Err(e) if e.kind() != std::io::ErrorKind::NotFound => Err(e),
        _ => Ok(partial),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_partial_file_left_by_a_killed_export_is_cleared_and_a_missing_one_is_fine() {
        let dir = std::env::temp_dir().join(format!("skyhook-partial-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let output = dir.join("flight.foxglove.mcap");
        let partial = fresh_partial(&output).unwrap();
        assert_eq!(partial, dir.join("flight.foxglove.mcap.partial"));
        std::fs::write(&partial, b"half an export").unwrap();
        assert_eq!(fresh_partial(&output).unwrap(), partial);
        assert!(!partial.exists(), "the stale partial file is gone");
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn a_recording_that_is_not_there_is_named_in_the_error() {
        let missing = std::path::Path::new("/nonexistent/flight.mcap");
        let e = export_recording(missing, Path::new("/tmp/never.mcap"), 80).unwrap_err();
        assert!(e.to_string().contains("/nonexistent/flight.mcap"), "{e}");
    }
}
