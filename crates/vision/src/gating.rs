//! The authors' temporal gating (`StableTrack` in `external_camera.py`): a detection is
//! consistent when it is within a jump gate of the previous one; a track becomes stable after
//! more than `stable_after_frames` consistent detections; a stable track bridges up to
//! `hold_frames` missing or jumping detections by holding its last value; beyond that, or
//! before it is stable, the output is invalid.

use serde::Deserialize;

use crate::tracker::Blob;

#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GatingConfig {
    /// Consistent detections needed (strictly more than this) before the track is trusted.
    pub stable_after_frames: u32,
    /// Largest move between consecutive detections that still counts as the same payload.
    pub jump_gate_px: f64,
    /// Bad frames a stable track bridges by holding its last value.
    pub hold_frames: u32,
}

impl Default for GatingConfig {
    fn default() -> Self {
        Self {
            stable_after_frames: 6,
            jump_gate_px: 50.0,
            hold_frames: 6,
        }
    }
}

/// What the gate makes of one frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Gated {
    /// A fresh detection of a stable track.
    Tracked(Blob),
    /// No trustworthy detection this frame; the track's last value, held.
    Held(Blob),
    /// No trustworthy payload position.
    Invalid,
}

impl Gated {
    pub fn blob(&self) -> Option<Blob> {
        match *self {
            Gated::Tracked(b) | Gated::Held(b) => Some(b),
            Gated::Invalid => None,
        }
    }
}

#[derive(Debug, Clone)]
pub struct StableTrack {
    config: GatingConfig,
    last: Option<Blob>,
    consistent: u32,
    stable: bool,
    held: u32,
}

impl StableTrack {
    pub fn new(config: GatingConfig) -> Self {
        Self {
            config,
            last: None,
            consistent: 0,
            stable: false,
            held: 0,
        }
    }

    fn is_consistent(&self, d: &Blob) -> bool {
        self.last
            .is_some_and(|l| (l.u_px - d.u_px).hypot(l.v_px - d.v_px) < self.config.jump_gate_px)
    }

    /// Feeds one frame's detection (or its absence) through the gate.
    pub fn update(&mut self, detection: Option<Blob>) -> Gated {
        match detection {
            Some(d) if self.stable && self.is_consistent(&d) => {
                self.last = Some(d);
                self.held = 0;
                Gated::Tracked(d)
            }
            Some(d) if self.stable => self.bad_frame(Some(d)),
            None if self.stable => self.bad_frame(None),
            Some(d) => {
                self.consistent = if self.is_consistent(&d) {
                    self.consistent + 1
                } else {
                    1
                };
                self.last = Some(d);
                if self.consistent > self.config.stable_after_frames {
                    self.stable = true;
                    self.held = 0;
                    Gated::Tracked(d)
                } else {
                    Gated::Invalid
                }
            }
            None => {
                self.consistent = 0;
                self.last = None;
                Gated::Invalid
            }
        }
    }

    /// A stable track sees nothing, or something too far away.
    fn bad_frame(&mut self, detection: Option<Blob>) -> Gated {
        self.held += 1;
        if self.held <= self.config.hold_frames {
            return Gated::Held(self.last.expect("a stable track has a last value"));
        }
        // Lost: start again from whatever is seen now.
        self.stable = false;
        self.held = 0;
        self.last = detection;
        self.consistent = u32::from(detection.is_some());
        Gated::Invalid
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn blob(u: f64) -> Option<Blob> {
        Some(Blob {
            u_px: u,
            v_px: 100.0,
            area_px2: 200.0,
        })
    }

    #[test]
    fn track_is_trusted_after_more_than_six_consistent_frames() {
        let mut t = StableTrack::new(GatingConfig::default());
        for i in 0..6 {
            assert_eq!(
                t.update(blob(100.0 + i as f64)),
                Gated::Invalid,
                "frame {i}"
            );
        }
        assert!(matches!(t.update(blob(106.0)), Gated::Tracked(_)));
    }

    #[test]
    fn stable_track_holds_six_bad_frames_then_goes_invalid() {
        let mut t = StableTrack::new(GatingConfig::default());
        for _ in 0..7 {
            t.update(blob(100.0));
        }
        for i in 0..6 {
            assert_eq!(
                t.update(None),
                Gated::Held(blob(100.0).unwrap()),
                "bad frame {i}"
            );
        }
        assert_eq!(t.update(None), Gated::Invalid);
    }

    #[test]
    fn a_jump_beyond_the_gate_is_not_followed() {
        let mut t = StableTrack::new(GatingConfig::default());
        for _ in 0..7 {
            t.update(blob(100.0));
        }
        assert_eq!(t.update(blob(300.0)), Gated::Held(blob(100.0).unwrap()));
        assert!(
            matches!(t.update(blob(102.0)), Gated::Tracked(_)),
            "back near the track"
        );
    }
}
