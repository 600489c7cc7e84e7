//! Where frames come from: the bus's camera key, or OpenCV's `VideoCapture` (a webcam, a video
//! file, or a stream URL such as the Tello's `udp://0.0.0.0:11111` through the FFmpeg backend).

use std::str::FromStr;
use std::time::Duration;

use opencv::core::Mat;
use opencv::prelude::*;
use opencv::videoio::{self, VideoCapture};

/// A frame source, as given on the command line.
#[derive(Debug, Clone, PartialEq)]
pub enum SourceSpec {
    /// `skyhook/<drone>/camera/frame`.
    Bus,
    /// `bus:OTHER`: `skyhook/<OTHER>/camera/frame`, a camera on the bus under a drone id of its
    /// own (the simulator standing in for the lab's webcam beside a bridged drone).
    BusOf(skyhook_msgs::DroneId),
    /// `device:N`: a V4L2 camera.
    Device(i32),
    /// `file:PATH`: a video file; the node stops at its end.
    File(String),
    /// `url:URL`: a network stream (`url:udp://0.0.0.0:11111` for the Tello's camera).
    Url(String),
}

impl std::fmt::Display for SourceSpec {
    /// The form [`FromStr`] reads: `bus`, `bus:DRONE`, `device:N`, `file:PATH`, `url:URL`.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            SourceSpec::Bus => f.write_str("bus"),
            SourceSpec::BusOf(drone) => write!(f, "bus:{drone}"),
            SourceSpec::Device(index) => write!(f, "device:{index}"),
            SourceSpec::File(path) => write!(f, "file:{path}"),
            SourceSpec::Url(url) => write!(f, "url:{url}"),
        }
    }
}

impl FromStr for SourceSpec {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        if s == "bus" {
            return Ok(SourceSpec::Bus);
        }
        let (kind, rest) = s.split_once(':').ok_or_else(|| {
            format!("source `{s}`: expected bus, bus:DRONE, device:N, file:PATH or url:URL")
        })?;
        match kind {
            "bus" => rest
                .parse()
                .map(SourceSpec::BusOf)
                .map_err(|e| format!("source `{s}`: {e}")),
            "device" => rest
                .parse()
                .map(SourceSpec::Device)
                .map_err(|_| format!("source `{s}`: device index must be a number")),
            "file" if !rest.is_empty() => Ok(SourceSpec::File(rest.to_owned())),
            "url" if !rest.is_empty() => Ok(SourceSpec::Url(rest.to_owned())),
            _ => Err(format!(
                "source `{s}`: expected bus, bus:DRONE, device:N, file:PATH or url:URL"
            )),
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum SourceError {
    #[error("cannot open {0:?}")]
    CannotOpen(SourceSpec),
    #[error("end of {0}")]
    EndOfFile(String),
    #[error(transparent)]
    OpenCv(#[from] opencv::Error),
}

/// Longest wait between attempts to reopen a source that dropped.
const MAX_REOPEN_BACKOFF: Duration = Duration::from_secs(5);
const FIRST_REOPEN_BACKOFF: Duration = Duration::from_millis(100);

/// A `VideoCapture` that reopens itself, with back-off, when a device or stream drops.
pub struct CaptureSource {
    spec: SourceSpec,
    capture: Option<VideoCapture>,
    backoff: Duration,
    frame: Mat,
    /// Times the source was (re)opened.
    pub opens: u32,
    /// Times opening was tried.
    pub attempts: u32,
    /// Called before every attempt at opening (a stream reader that must know when a new
    /// decoder starts: the Tello bridge's latency pairing).
    before_open: Option<Box<dyn FnMut() + Send>>,
}

impl CaptureSource {
    pub fn new(spec: SourceSpec) -> Self {
        Self {
            spec,
            capture: None,
            backoff: FIRST_REOPEN_BACKOFF,
            frame: Mat::default(),
            opens: 0,
            attempts: 0,
            before_open: None,
        }
    }

    /// Calls `hook` before every attempt at (re)opening the source, including those
    /// [`Self::next_frame`] makes by itself after a drop.
    pub fn before_open(&mut self, hook: impl FnMut() + Send + 'static) {
        self.before_open = Some(Box::new(hook));
    }

    /// How long the next failure will wait before retrying.
    pub fn backoff(&self) -> Duration {
        self.backoff
    }

    fn open(&mut self) -> Result<VideoCapture, SourceError> {
        self.attempts += 1;
        if let Some(hook) = &mut self.before_open {
            hook();
        }
        let capture = match &self.spec {
            SourceSpec::Device(i) => VideoCapture::new(*i, videoio::CAP_ANY)?,
            SourceSpec::File(path) => VideoCapture::from_file(path, videoio::CAP_ANY)?,
            SourceSpec::Url(url) => VideoCapture::from_file(url, videoio::CAP_FFMPEG)?,
            SourceSpec::Bus | SourceSpec::BusOf(_) => {
                return Err(SourceError::CannotOpen(self.spec.clone()))
            }
        };
        if capture.is_opened()? {
            Ok(capture)
        } else {
            Err(SourceError::CannotOpen(self.spec.clone()))
        }
    }

    /// The next frame, blocking. A file ends with [`SourceError::EndOfFile`]; a device or a
    /// stream that fails is reopened, waiting longer after each failure (up to 5 s), and
    /// `give_up` is asked between attempts.
    pub fn next_frame(&mut self, give_up: &dyn Fn() -> bool) -> Result<&Mat, SourceError> {
        loop {
            if self.capture.is_none() {
                match self.open() {
                    Ok(c) => {
                        self.capture = Some(c);
                        self.opens += 1;
                        tracing::info!(source = ?self.spec, opens = self.opens, "source opened");
                    }
                    Err(e) if matches!(self.spec, SourceSpec::File(_)) => return Err(e),
                    Err(e) => {
                        tracing::warn!("{e}; retrying in {:?}", self.backoff);
                        self.wait_backoff(give_up)?;
                        continue;
                    }
                }
            }
            let capture = self.capture.as_mut().expect("opened above");
            let ok = capture.read(&mut self.frame).unwrap_or(false);
            if ok && !self.frame.empty() {
                self.backoff = FIRST_REOPEN_BACKOFF;
                return Ok(&self.frame);
            }
            self.capture = None;
            if let SourceSpec::File(path) = &self.spec {
                return Err(SourceError::EndOfFile(path.clone()));
            }
            tracing::warn!(source = ?self.spec, "source dropped; reopening in {:?}", self.backoff);
            self.wait_backoff(give_up)?;
        }
    }

    fn wait_backoff(&mut self, give_up: &dyn Fn() -> bool) -> Result<(), SourceError> {
        let until = std::time::Instant::now() + self.backoff;
        while std::time::Instant::now() < until {
            if give_up() {
                return Err(SourceError::CannotOpen(self.spec.clone()));
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        self.backoff = (self.backoff * 2).min(MAX_REOPEN_BACKOFF);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn source_specs_parse_and_bad_ones_say_what_is_expected() {
        assert_eq!("bus".parse(), Ok(SourceSpec::Bus));
        assert_eq!(
            "bus:lab-camera".parse(),
            Ok(SourceSpec::BusOf(
                skyhook_msgs::DroneId::new("lab-camera").unwrap()
            ))
        );
        let e = "bus:Lab".parse::<SourceSpec>().unwrap_err();
        assert!(e.contains("lowercase"), "{e}");
        assert_eq!("device:0".parse(), Ok(SourceSpec::Device(0)));
        assert_eq!(
            "file:/tmp/a.avi".parse(),
            Ok(SourceSpec::File("/tmp/a.avi".into()))
        );
        assert_eq!(
            "url:udp://0.0.0.0:11111".parse(),
            Ok(SourceSpec::Url("udp://0.0.0.0:11111".into()))
        );
        assert!("camera"
            .parse::<SourceSpec>()
            .unwrap_err()
            .contains("expected"));
        assert!("device:x".parse::<SourceSpec>().is_err());
    }

    #[test]
    fn a_stream_that_cannot_be_opened_is_retried_with_growing_back_off() {
        // Nothing listens on port 1: every attempt fails at once.
        let mut source = CaptureSource::new(SourceSpec::Url("tcp://127.0.0.1:1".into()));
        let deadline = std::time::Instant::now() + Duration::from_millis(800);
        let err = source
            .next_frame(&|| std::time::Instant::now() > deadline)
            .unwrap_err();
        assert!(matches!(err, SourceError::CannotOpen(_)), "{err}");
        assert!(
            source.attempts >= 3,
            "{} attempts in 0.8 s",
            source.attempts
        );
        assert_eq!(source.opens, 0);
        assert!(
            source.backoff() >= FIRST_REOPEN_BACKOFF * 4,
            "back-off grew to {:?}",
            source.backoff()
        );
    }

    #[test]
    fn unreadable_file_is_a_clear_error() {
        let mut source = CaptureSource::new(SourceSpec::File("/nonexistent/video.avi".into()));
        let err = source.next_frame(&|| false).unwrap_err();
        assert!(err.to_string().contains("cannot open"), "{err}");
    }
}
