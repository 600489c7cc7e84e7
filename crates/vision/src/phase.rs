//! Phase detection from the camera: has the magnet picked the cargo up, or let it go?
//!
//! The tracker follows the magnet (the state every model and controller works on); a second
//! tracker follows the cargo's colour. Carried, the cargo hangs straight beneath the magnet,
//! the two touching: its image centre lies below the magnet's by the sum of the two image
//! radii (radius = √(area / π)), at the same u. Geometry alone cannot tell a carried cargo
//! from one resting right under a hovering magnet, so a pick-up also needs the cargo's image
//! to have **left the place it rested** while hanging there — a magnet that catches it pulls
//! it up to itself, a climbing drone lifts it — with its area whole (a magnet passing in front
//! of a resting cargo hides part of it, which also moves its centroid). A release is the cargo
//! seen away from beneath the magnet, or gone from there while the magnet is in view and the
//! place it would hang is inside the image (a cargo hanging below the image's bottom edge is
//! out of sight, not released).
//!
//! A phase is declared after [`PhaseDetectorConfig::confirm_frames`] consecutive frames show
//! it; frames that show nothing either way (the magnet not freshly tracked) neither count nor
//! break the streak. At most one event per change of state.

use std::collections::VecDeque;

use serde::Deserialize;
use skyhook_msgs::Phase;

use crate::tracker::Blob;

#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PhaseDetectorConfig {
    /// How far the cargo's centre may be from where it would hang (beneath the magnet, the two
    /// touching), in u and in v, as a share of the two image radii summed.
    pub hang_tolerance: f64,
    /// How far the cargo's image must have moved from where it rested, as a share of its
    /// image radius, for a hanging cargo to count as picked up.
    pub lifted_share_of_radius: f64,
    /// How far the hanging cargo's area may be from its area at rest, as a share of the latter.
    pub area_tolerance: f64,
    /// Consecutive frames that must show a new phase before it is declared.
    pub confirm_frames: u32,
    /// Frames the confidence is judged over.
    pub confidence_window_frames: u32,
    /// The cargo missing counts as released only while the place it would hang is at least
    /// this many of its radii inside the image.
    pub edge_margin_radii: f64,
    /// The deployment starts with the cargo on the magnet.
    pub initially_attached: bool,
}

impl Default for PhaseDetectorConfig {
    fn default() -> Self {
        Self {
            hang_tolerance: 0.6,
            lifted_share_of_radius: 0.75,
            area_tolerance: 0.35,
            confirm_frames: 2,
            confidence_window_frames: 8,
            edge_margin_radii: 1.5,
            initially_attached: false,
        }
    }
}

impl PhaseDetectorConfig {
    /// Refuses settings that make no sense, naming the setting.
    pub fn validate(&self) -> Result<(), String> {
        let positive = [
            ("hang_tolerance", self.hang_tolerance),
            ("lifted_share_of_radius", self.lifted_share_of_radius),
            ("area_tolerance", self.area_tolerance),
        ];
        for (name, value) in positive {
            if !(value.is_finite() && value > 0.0) {
                return Err(format!("{name} = {value} must be a positive number"));
            }
        }
        if !(self.edge_margin_radii.is_finite() && self.edge_margin_radii >= 0.0) {
            return Err(format!(
                "edge_margin_radii = {} must be a non-negative number",
                self.edge_margin_radii
            ));
        }
        if self.confirm_frames == 0 || self.confirm_frames > 300 {
            return Err(format!(
                "confirm_frames = {} must be within 1..=300",
                self.confirm_frames
            ));
        }
        if self.confidence_window_frames < self.confirm_frames {
            return Err(format!(
                "confidence_window_frames = {} must be at least confirm_frames ({})",
                self.confidence_window_frames, self.confirm_frames
            ));
        }
        Ok(())
    }
}

/// What one frame shows.
#[derive(Debug, Clone, PartialEq)]
pub enum FrameEvidence {
    /// The cargo hangs beneath the magnet and has left where it rested: carried.
    Carried { lifted_px: f64, area_ratio: f64 },
    /// The cargo is where it would hang, but has not moved (or its area is not whole):
    /// touching, perhaps, not yet shown to be carried.
    Touching,
    /// The cargo is seen away from beneath the magnet.
    Apart { offset_px: f64 },
    /// The magnet is in view, the cargo is not, though where it would hang is in the image.
    GoneFromMagnet,
    /// Nothing to judge by (no fresh magnet, or the cargo out of sight below it).
    Nothing,
}

impl FrameEvidence {
    /// Does this frame show the cargo on the magnet (`Some(true)`), off it (`Some(false)`)?
    fn shows_attached(&self) -> Option<bool> {
        match self {
            FrameEvidence::Carried { .. } | FrameEvidence::Touching => Some(true),
            FrameEvidence::Apart { .. } | FrameEvidence::GoneFromMagnet => Some(false),
            FrameEvidence::Nothing => None,
        }
    }
}

/// A phase change the detector is sure of.
#[derive(Debug, Clone, PartialEq)]
pub struct Detection {
    pub phase: Phase,
    /// Share of the recent frames with evidence that show the new phase.
    pub confidence: f64,
    pub evidence: String,
}

/// The blobs of one frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FrameBlobs {
    /// The magnet, freshly detected in this frame (a held track value is no evidence).
    pub magnet: Option<Blob>,
    pub cargo: Option<Blob>,
    pub image_width_px: f64,
    pub image_height_px: f64,
}

fn radius_px(blob: &Blob) -> f64 {
    (blob.area_px2 / std::f64::consts::PI).sqrt()
}

fn distance_px(a: &Blob, b: &Blob) -> f64 {
    (a.u_px - b.u_px).hypot(a.v_px - b.v_px)
}

/// The phase detector's state, frame after frame.
#[derive(Debug, Clone)]
pub struct PhaseDetector {
    config: PhaseDetectorConfig,
    attached: bool,
    /// Where the cargo last rested while free (seen apart from the magnet).
    rest: Option<Blob>,
    /// Where the cargo was in the first frame of the current touching run, when it was never
    /// seen resting.
    first_touch: Option<Blob>,
    /// Consecutive frames with evidence showing the other phase.
    streak: u32,
    /// The last frames with evidence: did each show the cargo attached?
    recent: VecDeque<bool>,
    /// What the first frame of the current streak showed (the event's evidence).
    streak_evidence: Option<FrameEvidence>,
}

impl PhaseDetector {
    pub fn new(config: PhaseDetectorConfig) -> Self {
        Self {
            attached: config.initially_attached,
            config,
            rest: None,
            first_touch: None,
            streak: 0,
            recent: VecDeque::new(),
            streak_evidence: None,
        }
    }

    /// Whether the cargo is on the magnet, as last declared.
    pub fn attached(&self) -> bool {
        self.attached
    }

    /// What `frame` shows, against what the detector remembers.
    pub fn evidence(&self, frame: &FrameBlobs) -> FrameEvidence {
        let Some(magnet) = frame.magnet else {
            return FrameEvidence::Nothing;
        };
        let r_magnet = radius_px(&magnet);
        let Some(cargo) = frame.cargo else {
            // Where the cargo would hang, with a cargo as large as the one last seen (or as
            // the magnet).
            let r_cargo = self.rest.as_ref().map_or(r_magnet, radius_px);
            let hang_v = magnet.v_px + r_magnet + r_cargo;
            let margin = self.config.edge_margin_radii * r_cargo;
            let inside = magnet.u_px >= margin
                && magnet.u_px <= frame.image_width_px - margin
                && hang_v >= margin
                && hang_v <= frame.image_height_px - margin;
            return if inside {
                FrameEvidence::GoneFromMagnet
            } else {
                FrameEvidence::Nothing
            };
        };
        let r_cargo = radius_px(&cargo);
        let reach = r_magnet + r_cargo;
        let du = cargo.u_px - magnet.u_px;
        let dv = cargo.v_px - (magnet.v_px + reach);
        let tolerance = self.config.hang_tolerance * reach;
        if du.abs() > tolerance || dv.abs() > tolerance {
            return FrameEvidence::Apart {
                offset_px: du.hypot(dv),
            };
        }
        let Some(reference) = self.rest.or(self.first_touch) else {
            return FrameEvidence::Touching;
        };
        let lifted_px = distance_px(&cargo, &reference);
        let area_ratio = cargo.area_px2 / reference.area_px2;
        if lifted_px >= self.config.lifted_share_of_radius * radius_px(&reference)
            && (area_ratio - 1.0).abs() <= self.config.area_tolerance
        {
            FrameEvidence::Carried {
                lifted_px,
                area_ratio,
            }
        } else {
            FrameEvidence::Touching
        }
    }

    /// Takes one frame; returns the phase change it completes, if any.
    pub fn update(&mut self, frame: &FrameBlobs) -> Option<Detection> {
        let evidence = self.evidence(frame);
        if let Some(shows) = evidence.shows_attached() {
            self.recent.push_back(shows);
            while self.recent.len() > self.config.confidence_window_frames as usize {
                self.recent.pop_front();
            }
        }
        // What the detector remembers of where the cargo rests.
        match &evidence {
            FrameEvidence::Apart { .. } if !self.attached => {
                self.rest = frame.cargo;
                self.first_touch = None;
            }
            FrameEvidence::Touching if self.rest.is_none() && self.first_touch.is_none() => {
                self.first_touch = frame.cargo;
            }
            _ => {}
        }
        let toward_other = match (&evidence, self.attached) {
            (FrameEvidence::Nothing, _) => return None,
            (FrameEvidence::Carried { .. }, false) => true,
            (FrameEvidence::Apart { .. } | FrameEvidence::GoneFromMagnet, true) => true,
            _ => false,
        };
        if !toward_other {
            self.streak = 0;
            self.streak_evidence = None;
            return None;
        }
        if self.streak == 0 {
            self.streak_evidence = Some(evidence.clone());
        }
        self.streak += 1;
        if self.streak < self.config.confirm_frames {
            return None;
        }
        self.attached = !self.attached;
        self.streak = 0;
        let first = self.streak_evidence.take().unwrap_or(evidence.clone());
        let frames = self.config.confirm_frames;
        let (phase, evidence) = if self.attached {
            (Phase::PayloadAttached, describe(&first, frames))
        } else {
            // Free again: where it rests now is learnt afresh.
            self.rest = None;
            self.first_touch = None;
            (Phase::PayloadDetached, describe(&first, frames))
        };
        let agreeing = self
            .recent
            .iter()
            .filter(|&&shows| shows == self.attached)
            .count();
        Some(Detection {
            phase,
            confidence: agreeing as f64 / self.recent.len().max(1) as f64,
            evidence,
        })
    }
}

fn describe(first: &FrameEvidence, frames: u32) -> String {
    let what = match first {
        FrameEvidence::Carried {
            lifted_px,
            area_ratio,
        } => format!(
            "cargo hanging beneath the magnet, {lifted_px:.1} px from where it rested, area x{area_ratio:.2}"
        ),
        FrameEvidence::Apart { offset_px } => {
            format!("cargo seen {offset_px:.1} px from where it would hang on the magnet")
        }
        FrameEvidence::GoneFromMagnet => "cargo gone from beneath the magnet".to_owned(),
        FrameEvidence::Touching => "cargo touching the magnet".to_owned(),
        FrameEvidence::Nothing => "no evidence".to_owned(),
    };
    format!("{what}; {frames} frames in a row")
}

#[cfg(test)]
mod tests {
    use super::*;

    const W: f64 = 640.0;
    const H: f64 = 480.0;
    /// Image radius of both bodies, pixels: 1.25 cm at 0.9 m with a 576 px focal length.
    const R: f64 = 8.0;

    fn blob(u: f64, v: f64) -> Blob {
        Blob {
            u_px: u,
            v_px: v,
            area_px2: std::f64::consts::PI * R * R,
        }
    }

    fn frame(magnet: Option<Blob>, cargo: Option<Blob>) -> FrameBlobs {
        FrameBlobs {
            magnet,
            cargo,
            image_width_px: W,
            image_height_px: H,
        }
    }

    fn detector() -> PhaseDetector {
        PhaseDetector::new(PhaseDetectorConfig::default())
    }

    /// The magnet comes down on a cargo resting at (400, 380).
    fn approach(d: &mut PhaseDetector) -> Vec<Detection> {
        let rest = blob(400.0, 380.0);
        (0..40)
            .filter_map(|k| {
                let v = 300.0 + k as f64 * 1.4; // down to 354.6: 25 px above the cargo
                d.update(&frame(Some(blob(400.0, v)), Some(rest)))
            })
            .collect()
    }

    #[test]
    fn a_cargo_pulled_up_to_the_magnet_is_picked_up_after_the_confirming_frames() {
        let mut d = detector();
        assert!(approach(&mut d).is_empty(), "nothing while it comes down");
        // Caught: the cargo jumps up beneath the magnet (8 px, more than 0.75 of its radius).
        let magnet = blob(400.0, 356.0);
        let hanging = blob(400.5, 356.0 + 2.0 * R);
        assert_eq!(d.update(&frame(Some(magnet), Some(hanging))), None);
        let e = d
            .update(&frame(Some(magnet), Some(hanging)))
            .expect("picked up on the second frame");
        assert_eq!(e.phase, Phase::PayloadAttached);
        assert!(
            e.evidence.contains("from where it rested"),
            "{}",
            e.evidence
        );
        assert!(d.attached());
        // Carried on: nothing more.
        for k in 0..20 {
            let m = blob(400.0 - k as f64, 356.0 - k as f64);
            let c = blob(400.0 - k as f64, 356.0 - k as f64 + 2.0 * R);
            assert_eq!(d.update(&frame(Some(m), Some(c))), None, "frame {k}");
        }
    }

    #[test]
    fn a_magnet_hovering_on_a_resting_cargo_or_passing_in_front_of_it_picks_nothing_up() {
        let mut d = detector();
        approach(&mut d);
        // Right where it would hang, but the cargo never left its place.
        let rest = blob(400.0, 380.0);
        for _ in 0..20 {
            assert_eq!(
                d.update(&frame(Some(blob(400.0, 380.0 - 2.0 * R)), Some(rest))),
                None
            );
        }
        // A magnet nearer the camera hides the cargo's top: its centroid moves down 7 px, as
        // far as a lift would, but its area shrinks by half.
        let hidden = Blob {
            u_px: 400.0,
            v_px: 387.0,
            area_px2: rest.area_px2 * 0.5,
        };
        let in_front = blob(400.0, 387.0 - R - R / 2f64.sqrt());
        for _ in 0..20 {
            assert_eq!(d.update(&frame(Some(in_front), Some(hidden))), None);
        }
        assert!(!d.attached());
    }

    #[test]
    fn a_release_is_the_cargo_falling_away_or_gone_but_not_the_cargo_out_of_the_image() {
        let mut d = detector();
        approach(&mut d);
        let magnet = blob(300.0, 360.0);
        let hanging = blob(300.0, 360.0 + 2.0 * R);
        d.update(&frame(Some(magnet), Some(hanging)));
        d.update(&frame(Some(magnet), Some(hanging)));
        assert!(d.attached());
        // Missing frames of the magnet are no evidence.
        for _ in 0..10 {
            assert_eq!(d.update(&frame(None, None)), None);
        }
        // Hanging below the image's bottom edge: out of sight, not released.
        let low = blob(300.0, H - R);
        for _ in 0..10 {
            assert_eq!(d.update(&frame(Some(low), None)), None);
        }
        // Falling away: 30 px below where it would hang, then gone.
        assert_eq!(
            d.update(&frame(
                Some(magnet),
                Some(blob(300.0, 360.0 + 2.0 * R + 30.0))
            )),
            None
        );
        let e = d.update(&frame(Some(magnet), None)).expect("released");
        assert_eq!(e.phase, Phase::PayloadDetached);
        assert!(e.evidence.contains("would hang"), "{}", e.evidence);
        assert!(!d.attached());
        // Once: nothing more while it stays off.
        for _ in 0..10 {
            assert_eq!(d.update(&frame(Some(magnet), None)), None);
        }
    }

    #[test]
    fn one_stray_frame_is_not_a_phase_change() {
        let mut d = detector();
        approach(&mut d);
        let magnet = blob(400.0, 356.0);
        let hanging = blob(400.0, 356.0 + 2.0 * R);
        let rest = blob(400.0, 380.0);
        // One frame shows it carried, the next resting again: no pick-up.
        for _ in 0..10 {
            assert_eq!(d.update(&frame(Some(magnet), Some(hanging))), None);
            assert_eq!(d.update(&frame(Some(magnet), Some(rest))), None);
        }
        assert!(!d.attached());
    }

    #[test]
    fn a_cargo_never_seen_resting_is_picked_up_once_lifted_with_the_magnet() {
        let mut d = detector();
        let magnet = |v: f64| blob(320.0, v);
        let hanging = |v: f64| blob(320.0, v + 2.0 * R);
        // Already beneath the magnet when first seen: touching, not carried.
        for _ in 0..10 {
            assert_eq!(
                d.update(&frame(Some(magnet(300.0)), Some(hanging(300.0)))),
                None
            );
        }
        // The drone climbs and the cargo comes with it.
        let mut found = None;
        for k in 1..10 {
            let v = 300.0 - 2.0 * k as f64;
            if let Some(e) = d.update(&frame(Some(magnet(v)), Some(hanging(v)))) {
                found = Some((k, e));
                break;
            }
        }
        let (k, e) = found.expect("picked up");
        assert_eq!(e.phase, Phase::PayloadAttached);
        // 6 px (0.75 R) of lift is reached on frame 3; one more to confirm.
        assert_eq!(k, 4);
    }

    #[test]
    fn bad_settings_are_refused_by_name() {
        let bad = PhaseDetectorConfig {
            confirm_frames: 0,
            ..Default::default()
        };
        assert!(bad.validate().unwrap_err().contains("confirm_frames"));
        let bad = PhaseDetectorConfig {
            hang_tolerance: f64::NAN,
            ..Default::default()
        };
        assert!(bad.validate().unwrap_err().contains("hang_tolerance"));
        assert!(PhaseDetectorConfig::default().validate().is_ok());
    }
}
