//! The Tello's camera: its H.264 stream relayed to OpenCV's FFmpeg decoder, with the latency of
//! every decoded frame measured.
//!
//! The Tello sends an H.264 elementary stream (Annex B: NAL units behind `00 00 01` start
//! codes) in UDP datagrams of at most 1460 bytes to port 11111. FFmpeg reading the port itself
//! would hide when each frame arrived, so the bridge owns the port: every datagram is
//! timestamped, scanned for the start of each picture ([`PictureScanner`]) and forwarded to a
//! loopback port FFmpeg reads. Decoded frame *n* is picture *n* counted from the first key
//! frame (the decoder outputs nothing before it), so its latency is the time from its picture's
//! first datagram reaching this host to its image being published.
//!
//! That pairing holds while the decoder emits one frame per picture, in order: true for the
//! Tello's baseline-profile stream (no B-frames, one slice per picture). A datagram lost on
//! Wi-Fi can make FFmpeg drop a picture; later frames are then paired with pictures too early and
//! their latency reads high by a frame period per drop, until [`LatencyClock`] resynchronises
//! (its queue is bounded, so the error is too).

use std::collections::VecDeque;
use std::net::SocketAddr;
use std::time::{Duration, Instant};

/// What [`PictureScanner`] found at the start of a picture.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PictureStart {
    /// An IDR (key) picture: decoding can start here.
    pub key_frame: bool,
}

/// Finds the first slice of each picture in an Annex-B H.264 byte stream fed in arbitrary
/// chunks (start codes and headers may straddle datagrams).
///
/// A picture starts at a coded slice (NAL type 1, or 5 for IDR) whose `first_mb_in_slice` is
/// 0, the first field of the slice header, Exp-Golomb coded, so 0 is a single `1` bit: the
/// slice header's first byte has its top bit set.
#[derive(Debug, Default, Clone)]
pub struct PictureScanner {
    /// Consecutive zero bytes just seen (a start code is ≥ 2 zeros then 1).
    zeros: u8,
    state: ScanState,
}

#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
enum ScanState {
    #[default]
    Payload,
    /// A start code ended; the next byte is a NAL header.
    NalHeader,
    /// A slice NAL header of this type was read; the next byte starts the slice header.
    SliceHeader { nal_type: u8 },
}

impl PictureScanner {
    /// Feeds bytes; calls `found` once per picture start in them, in order.
    pub fn feed(&mut self, bytes: &[u8], mut found: impl FnMut(PictureStart)) {
        for &byte in bytes {
            match self.state {
                ScanState::NalHeader => {
                    let nal_type = byte & 0x1f;
                    self.state = if nal_type == 1 || nal_type == 5 {
                        ScanState::SliceHeader { nal_type }
                    } else {
                        ScanState::Payload
                    };
                }
                ScanState::SliceHeader { nal_type } => {
                    if byte & 0x80 != 0 {
                        found(PictureStart {
                            key_frame: nal_type == 5,
                        });
                    }
                    self.state = ScanState::Payload;
                }
                ScanState::Payload => {}
            }
            // Start codes are recognised in any state: emulation prevention keeps `00 00 01`
            // out of NAL payloads.
            if byte == 0 {
                self.zeros = self.zeros.saturating_add(1);
            } else {
                if byte == 1 && self.zeros >= 2 {
                    self.state = ScanState::NalHeader;
                }
                self.zeros = 0;
            }
        }
    }
}

/// Pairs decoded frames with the arrival times of their pictures.
#[derive(Debug, Clone)]
pub struct LatencyClock {
    scanner: PictureScanner,
    /// Arrival of pictures not yet decoded, oldest first; empty until the first key frame.
    arrivals: VecDeque<Instant>,
    seen_key_frame: bool,
    /// Frames decoded since the decoder (re)opened.
    frames: u64,
    /// Pictures that fell off a full queue (the decoder stalled or dropped pictures).
    pub resynchronised: u64,
}

impl LatencyClock {
    /// Pictures waiting for their frame before the oldest is given up: one second at 30 fps.
    pub const MAX_PENDING: usize = 30;

    pub fn new() -> Self {
        Self {
            scanner: PictureScanner::default(),
            arrivals: VecDeque::new(),
            seen_key_frame: false,
            frames: 0,
            resynchronised: 0,
        }
    }

    /// Forgets pending pictures: a newly opened decoder starts at the next key frame.
    pub fn restart(&mut self) {
        self.arrivals.clear();
        self.seen_key_frame = false;
        self.frames = 0;
        self.scanner = PictureScanner::default();
    }

    /// Frames decoded since the decoder (re)opened.
    pub fn frames(&self) -> u64 {
        self.frames
    }

    /// A datagram of the stream arrived at `at`.
    pub fn datagram(&mut self, bytes: &[u8], at: Instant) {
        let Self {
            scanner,
            arrivals,
            seen_key_frame,
            resynchronised,
            ..
        } = self;
        scanner.feed(bytes, |picture| {
            *seen_key_frame |= picture.key_frame;
            if !*seen_key_frame {
                return;
            }
            if arrivals.len() == Self::MAX_PENDING {
                arrivals.pop_front();
                *resynchronised += 1;
            }
            arrivals.push_back(at);
        });
    }

    /// A frame came out of the decoder at `at`: the time since its picture arrived, or `None`
    /// when no picture is waiting (the decoder is ahead of the scanner: should not happen).
    pub fn decoded(&mut self, at: Instant) -> Option<Duration> {
        self.frames += 1;
        let arrived = self.arrivals.pop_front()?;
        Some(at.saturating_duration_since(arrived))
    }
}

impl Default for LatencyClock {
    fn default() -> Self {
        Self::new()
    }
}

/// Largest datagram the Tello sends (and a bit more): anything longer is not its video.
pub const MAX_DATAGRAM_BYTES: usize = 2048;

/// A free UDP port on loopback for FFmpeg to listen on. (Found by binding and releasing it:
/// another process could take it in between, which only makes the decoder fail to open and
/// the relay is restarted by the bridge's video thread back-off.)
pub fn free_loopback_port() -> std::io::Result<u16> {
    let socket = std::net::UdpSocket::bind("127.0.0.1:0")?;
    Ok(socket.local_addr()?.port())
}

/// The relay's forwarding target as FFmpeg's input URL: `fifo_size` in 188-byte packets,
/// `overrun_nonfatal` so a slow decoder drops data instead of failing, and a read `timeout`
/// (µs) so a stopped stream ends the read and the decoder is reopened, not waited on forever.
pub fn decoder_url(port: u16) -> String {
    format!("udp://127.0.0.1:{port}?overrun_nonfatal=1&fifo_size=50000&timeout=2000000")
}

/// Receives the drone's stream on `socket`, timestamps each datagram into `clock` and forwards
/// it to `decoder`. Runs until the socket fails.
pub async fn relay(
    socket: tokio::net::UdpSocket,
    decoder: SocketAddr,
    clock: std::sync::Arc<std::sync::Mutex<LatencyClock>>,
) -> std::io::Result<()> {
    let forward = tokio::net::UdpSocket::bind("127.0.0.1:0").await?;
    let mut buf = vec![0u8; MAX_DATAGRAM_BYTES];
    let mut oversized = 0u64;
    loop {
        let (n, _) = socket.recv_from(&mut buf).await?;
        let at = Instant::now();
        if n == buf.len() {
            oversized += 1;
            if oversized % 100 == 1 {
                tracing::warn!(
                    oversized,
                    "video datagram longer than the Tello sends: dropped"
                );
            }
            continue;
        }
        clock
            .lock()
            .unwrap_or_else(|poisoned| poisoned.into_inner())
            .datagram(&buf[..n], at);
        // The decoder not listening yet (still opening) is not an error.
        let _ = forward.send_to(&buf[..n], decoder).await;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    /// SPS, PPS, an IDR picture of two slices, then a P picture: Annex-B bytes.
    fn stream() -> Vec<u8> {
        let mut s = Vec::new();
        s.extend([0, 0, 0, 1, 0x67, 0x42, 0x00, 0x1e]); // SPS
        s.extend([0, 0, 0, 1, 0x68, 0xce, 0x38, 0x80]); // PPS
        s.extend([0, 0, 0, 1, 0x65, 0x88, 0x84, 0x00, 0x33]); // IDR, first_mb 0
        s.extend([0, 0, 1, 0x65, 0x40, 0x12, 0x00, 0x00, 0x03, 0x01]); // IDR, second slice
        s.extend([0, 0, 0, 1, 0x41, 0x9a, 0x02, 0x04]); // P, first_mb 0
        s
    }

    fn pictures(chunks: &[&[u8]]) -> Vec<PictureStart> {
        let mut scanner = PictureScanner::default();
        let mut found = Vec::new();
        for chunk in chunks {
            scanner.feed(chunk, |p| found.push(p));
        }
        found
    }

    #[test]
    fn one_start_per_picture_not_per_slice_or_parameter_set() {
        let s = stream();
        assert_eq!(
            pictures(&[&s]),
            [
                PictureStart { key_frame: true },
                PictureStart { key_frame: false }
            ]
        );
    }

    proptest! {
        #[test]
        fn datagram_boundaries_do_not_change_what_is_found(cuts in proptest::collection::vec(0usize..40, 0..6)) {
            let s = stream();
            let mut cuts: Vec<usize> = cuts.into_iter().map(|c| c.min(s.len())).collect();
            cuts.sort_unstable();
            let mut chunks = Vec::new();
            let mut from = 0;
            for c in cuts {
                chunks.push(&s[from..c]);
                from = c;
            }
            chunks.push(&s[from..]);
            prop_assert_eq!(pictures(&chunks), pictures(&[&s]));
        }

        #[test]
        fn random_bytes_never_panic(bytes in proptest::collection::vec(any::<u8>(), 0..4096)) {
            let mut clock = LatencyClock::new();
            clock.datagram(&bytes, Instant::now());
            prop_assert!(clock.arrivals.len() <= LatencyClock::MAX_PENDING);
        }
    }

    #[test]
    fn frames_are_paired_with_pictures_from_the_first_key_frame() {
        let t0 = Instant::now();
        let mut clock = LatencyClock::new();
        // A P picture before any key frame cannot be decoded: not counted.
        clock.datagram(&[0, 0, 1, 0x41, 0x80], t0);
        clock.datagram(&stream(), t0 + Duration::from_millis(10));
        assert_eq!(
            clock.decoded(t0 + Duration::from_millis(40)),
            Some(Duration::from_millis(30))
        );
        assert_eq!(
            clock.decoded(t0 + Duration::from_millis(50)),
            Some(Duration::from_millis(40))
        );
        assert_eq!(clock.decoded(t0 + Duration::from_millis(60)), None);
        assert_eq!(clock.frames(), 3);
        clock.restart();
        assert_eq!(clock.frames(), 0);
    }

    #[test]
    fn a_stalled_decoder_bounds_the_queue() {
        let mut clock = LatencyClock::new();
        let t0 = Instant::now();
        for i in 0..100u64 {
            clock.datagram(&[0, 0, 1, 0x65, 0x80], t0 + Duration::from_millis(33 * i));
        }
        assert_eq!(clock.arrivals.len(), LatencyClock::MAX_PENDING);
        assert_eq!(clock.resynchronised, 70);
    }
}
