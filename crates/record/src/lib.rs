//! Flight recordings in MCAP (<https://mcap.dev>, the log format ROS 2 and Foxglove read).
//!
//! One channel per key (`skyhook/<drone>/<suffix>`), each with its message's schema: the
//! schema is named after the message (`PayloadObservation`, ...), its encoding is
//! `skyhook-messages-toml` and its data the wire contract `schemas/messages.toml`, in which
//! the message is `[structs.<name>]`. Message payloads are the exact postcard bytes seen on
//! the bus (message encoding `postcard`), so a replay is bit-identical. Log time is the
//! recorder's receive time, publish time the sender's header stamp (wall clock).
//! Foxglove shows such a file's channels but cannot decode postcard: `skyhook export --foxglove`
//! (`skyhook-view`) writes a copy it draws.
//!
//! Crash safety: records are written unchunked and the file is flushed at least every
//! [`Recorder::FLUSH_EVERY`], so a killed recorder leaves a file whose every complete record
//! reads back; [`read`] stops at a truncated tail and says so. A finished recording also has
//! MCAP's summary section (channel and message statistics).

use std::collections::HashMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use skyhook_msgs::keys::{self, ALL_TOPICS};
use thiserror::Error;

pub mod replay;
pub mod transitions;

pub const SCHEMA_ENCODING: &str = "skyhook-messages-toml";
pub const MESSAGE_ENCODING: &str = "postcard";
const CONTRACT: &str = include_str!("../../../schemas/messages.toml");

#[derive(Debug, Error)]
pub enum RecordError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: MCAP: {source}")]
    Mcap {
        path: PathBuf,
        source: mcap::McapError,
    },
    #[error("{path}: channel {channel:?} is not a Skyhook key")]
    ForeignChannel { path: PathBuf, channel: String },
}

/// One recorded message.
#[derive(Debug, Clone, PartialEq)]
pub struct RecordedMessage {
    /// Full key, `skyhook/<drone>/<suffix>`.
    pub key: String,
    /// When the recorder received it, ns since the UNIX epoch.
    pub log_time_ns: u64,
    /// The sender's wall-clock stamp, ns since the UNIX epoch (0 if unknown).
    pub publish_time_ns: u64,
    pub data: Vec<u8>,
}

impl RecordedMessage {
    /// The key's suffix (`state`, `cmd/vel`, ...).
    pub fn suffix(&self) -> &str {
        keys::parse_key(&self.key).map(|(_, s)| s).unwrap_or("")
    }
}

/// Writes messages to an MCAP file as they come.
pub struct Recorder {
    path: PathBuf,
    writer: mcap::Writer<BufWriter<File>>,
    channels: HashMap<String, u16>,
    schemas: HashMap<&'static str, u16>,
    last_flush: Instant,
    messages: u64,
}

impl Recorder {
    pub const FLUSH_EVERY: Duration = Duration::from_secs(1);

    pub fn create(path: &Path) -> Result<Self, RecordError> {
        let file = File::create(path).map_err(|source| RecordError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        let writer = mcap::WriteOptions::new()
            .use_chunks(false)
            .compression(None)
            .profile("")
            .library(concat!("skyhook-record ", env!("CARGO_PKG_VERSION")))
            .create(BufWriter::new(file))
            .map_err(|source| RecordError::Mcap {
                path: path.to_path_buf(),
                source,
            })?;
        Ok(Self {
            path: path.to_path_buf(),
            writer,
            channels: HashMap::new(),
            schemas: HashMap::new(),
            last_flush: Instant::now(),
            messages: 0,
        })
    }

    fn mcap_err(&self, source: mcap::McapError) -> RecordError {
        RecordError::Mcap {
            path: self.path.clone(),
            source,
        }
    }

    fn channel(&mut self, key: &str) -> Result<Option<u16>, RecordError> {
        if let Some(id) = self.channels.get(key) {
            return Ok(Some(*id));
        }
        let Some((_, suffix)) = keys::parse_key(key) else {
            return Ok(None);
        };
        let Some(topic) = ALL_TOPICS.iter().find(|t| t.suffix == suffix) else {
            return Ok(None);
        };
        let schema = match self.schemas.get(topic.message) {
            Some(id) => *id,
            None => {
                let id = self
                    .writer
                    .add_schema(topic.message, SCHEMA_ENCODING, CONTRACT.as_bytes())
                    .map_err(|e| self.mcap_err(e))?;
                self.schemas.insert(topic.message, id);
                id
            }
        };
        let id = self
            .writer
            .add_channel(schema, key, MESSAGE_ENCODING, &Default::default())
            .map_err(|e| self.mcap_err(e))?;
        self.channels.insert(key.to_string(), id);
        Ok(Some(id))
    }

    /// Appends one message; keys outside the Skyhook key table are skipped (returns false).
    pub fn write(&mut self, message: &RecordedMessage) -> Result<bool, RecordError> {
        let Some(channel) = self.channel(&message.key)? else {
            return Ok(false);
        };
        let header = mcap::records::MessageHeader {
            channel_id: channel,
            sequence: self.messages as u32,
            log_time: message.log_time_ns,
            publish_time: message.publish_time_ns,
        };
        self.writer
            .write_to_known_channel(&header, &message.data)
            .map_err(|e| self.mcap_err(e))?;
        self.messages += 1;
        if self.last_flush.elapsed() >= Self::FLUSH_EVERY {
            self.flush()?;
        }
        Ok(true)
    }

    /// Pushes everything written so far to the file.
    pub fn flush(&mut self) -> Result<(), RecordError> {
        self.writer.flush().map_err(|e| self.mcap_err(e))?;
        self.last_flush = Instant::now();
        Ok(())
    }

    pub fn messages(&self) -> u64 {
        self.messages
    }

    /// Writes the summary and closes the file.
    pub fn finish(mut self) -> Result<u64, RecordError> {
        self.writer.finish().map_err(|e| self.mcap_err(e))?;
        Ok(self.messages)
    }
}

/// What [`read`] found.
#[derive(Debug, Clone, PartialEq)]
pub struct Recording {
    pub messages: Vec<RecordedMessage>,
    /// Set when the file ends in the middle of a record (the recorder was killed); every
    /// message before that point is in `messages`.
    pub truncated: Option<String>,
}

/// Reads every message of a recording, in file order.
pub fn read(path: &Path) -> Result<Recording, RecordError> {
    let bytes = std::fs::read(path).map_err(|source| RecordError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    let mut messages = Vec::new();
    let mut truncated = None;
    let stream = mcap::MessageStream::new(&bytes).map_err(|source| RecordError::Mcap {
        path: path.to_path_buf(),
        source,
    })?;
    for item in stream {
        match item {
            Ok(m) => {
                let key = m.channel.topic.clone();
                if keys::parse_key(&key).is_none() {
                    return Err(RecordError::ForeignChannel {
                        path: path.to_path_buf(),
                        channel: key,
                    });
                }
                messages.push(RecordedMessage {
                    key,
                    log_time_ns: m.log_time,
                    publish_time_ns: m.publish_time,
                    data: m.data.into_owned(),
                });
            }
            Err(e) => {
                truncated = Some(format!("{e} after {} messages", messages.len()));
                break;
            }
        }
    }
    Ok(Recording {
        messages,
        truncated,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn message(i: u64, suffix: &str) -> RecordedMessage {
        RecordedMessage {
            key: format!("skyhook/sim0/{suffix}"),
            log_time_ns: 1_000 + i,
            publish_time_ns: 900 + i,
            data: vec![i as u8; 10 + i as usize],
        }
    }

    fn temp(name: &str) -> PathBuf {
        std::env::temp_dir().join(format!("skyhook-record-{}-{name}", std::process::id()))
    }

    #[test]
    fn messages_round_trip_with_a_schema_per_message_type() {
        let path = temp("round-trip.mcap");
        let mut r = Recorder::create(&path).unwrap();
        let written: Vec<_> = (0..20)
            .map(|i| message(i, if i % 2 == 0 { "state" } else { "cmd/vel" }))
            .collect();
        for m in &written {
            assert!(r.write(m).unwrap());
        }
        assert!(!r.write(&message(0, "not/a/topic")).unwrap());
        assert_eq!(r.finish().unwrap(), 20);
        let back = read(&path).unwrap();
        assert_eq!(back.truncated, None);
        assert_eq!(back.messages, written);

        let bytes = std::fs::read(&path).unwrap();
        let summary = mcap::Summary::read(&bytes).unwrap().expect("a summary");
        let schemas: Vec<_> = summary.schemas.values().map(|s| s.name.clone()).collect();
        assert!(
            schemas.contains(&"PayloadObservation".to_string()),
            "{schemas:?}"
        );
        assert!(
            schemas.contains(&"VelocityCommand".to_string()),
            "{schemas:?}"
        );
        assert_eq!(summary.stats.unwrap().message_count, 20);
    }

    #[test]
    fn a_recording_cut_short_reads_up_to_the_cut() {
        let path = temp("cut.mcap");
        let mut r = Recorder::create(&path).unwrap();
        for i in 0..30 {
            r.write(&message(i, "state")).unwrap();
        }
        r.flush().unwrap();
        // Killed here: no summary, no footer. Then a partial record.
        let mut bytes = std::fs::read(&path).unwrap();
        drop(r);
        bytes.truncate(
            bytes
                .len()
                .min(std::fs::metadata(&path).unwrap().len() as usize),
        );
        let whole = bytes.len();
        bytes.extend_from_slice(&[0x05, 0x40, 0x00]);
        std::fs::write(&path, &bytes[..whole + 3]).unwrap();
        let back = read(&path).unwrap();
        assert_eq!(back.messages.len(), 30);
        assert!(back.truncated.is_some());
    }
}
