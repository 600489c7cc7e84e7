//! An experiment's flight record (`flights/*.json`) as an MCAP file Foxglove opens, so a failed
//! trial can be stepped through tick by tick: the payload as the planner saw it and where the
//! simulator says it was, drawn on a blank 640 × 480 image with the reference path; the drone,
//! cable and payload in 3-D; the posterior; the phase events.
//!
//! A record keeps one sample per control tick (4 Hz), so the file has one per tick, at
//! `tick × 250 ms` from the UNIX epoch (simulation time). What a record does not keep is not
//! made up: the posterior's transition and step counts and ELBO are absent from it and are 0
//! here, velocities are 0, the payload counts as attached between the simulator's own attach
//! and detach events (always, in a flight without them), the cable is drawn taut when the
//! payload is attached and hangs within 2 % of the cable's length from the drone, and phase
//! events are placed at their tick (their own time is in the event's text).

use std::path::Path;

use anyhow::Context as _;
use skyhook_msgs::{
    AnyMessage, CameraFrame, Header, LatentPosterior, PayloadObservation, PayloadProjection,
    PayloadState, Phase, PhaseEvent, PixelEncoding, Reference, ReferenceStatus, SimGroundTruth,
    Stamp,
};

use crate::flight_record::{FlightRecord, LegFlown, PhaseMark, TruthSample};
use crate::report::{IMAGE_HEIGHT_PX, IMAGE_WIDTH_PX};

const TICK_NS: u64 = 250_000_000;

fn stamp(t_ns: u64) -> Stamp {
    Stamp {
        wall_time_ns: t_ns,
        sim_time_ns: t_ns,
    }
}

fn header(t_ns: u64, seq: u64) -> Header {
    Header {
        seq,
        stamp: stamp(t_ns),
        ..Header::default()
    }
}

fn phase_of(mark: &PhaseMark) -> Option<Phase> {
    match mark.phase.as_str() {
        "attached" => Some(Phase::PayloadAttached),
        "detached" => Some(Phase::PayloadDetached),
        "flush" => Some(Phase::Flush),
        _ => None,
    }
}

/// A message at its time: (nanoseconds from the UNIX epoch, key suffix, message).
type TimedMessage = (u64, &'static str, AnyMessage);

/// Every message the record stands for, in time order, as (time, key suffix, message).
pub fn messages_of(record: &FlightRecord) -> Vec<TimedMessage> {
    let mut out = reference_messages(record);
    out.extend(tick_messages(record));
    out.extend(posterior_messages(record));
    out.extend(phase_messages(record));
    out.sort_by_key(|(t, _, _)| *t);
    out
}

/// The reference path of each leg (the record's one path when it has no legs), at the leg's
/// start.
fn reference_messages(record: &FlightRecord) -> Vec<TimedMessage> {
    let legs: Vec<LegFlown> = if record.legs.is_empty() {
        vec![LegFlown {
            name: record.path.clone(),
            start_tick: 0,
            waypoints: record.waypoints.clone(),
            status: ReferenceStatus::Following,
        }]
    } else {
        record.legs.clone()
    };
    let mut out = Vec::new();
    for (i, leg) in legs.into_iter().enumerate() {
        let (tick, waypoints) = (leg.start_tick, leg.waypoints);
        if waypoints.is_empty() {
            continue;
        }
        out.push((
            tick * TICK_NS,
            "reference",
            AnyMessage::Reference(Reference {
                header: header(tick * TICK_NS, i as u64),
                path_name: leg.name,
                start_tick: tick,
                waypoints,
                status: leg.status,
            }),
        ));
    }
    out
}

/// Whether the payload is attached at a tick: between the simulator's own attach and detach
/// events, always in a flight without them.
struct Attachment {
    /// (tick, attached from then on), in tick order.
    changes: Vec<(u64, bool)>,
}

impl Attachment {
    fn of(record: &FlightRecord) -> Self {
        let mut changes: Vec<(u64, bool)> = record
            .true_phases
            .iter()
            .filter_map(|m| match phase_of(m)? {
                Phase::PayloadAttached => Some((m.tick, true)),
                Phase::PayloadDetached => Some((m.tick, false)),
                Phase::Flush => None,
            })
            .collect();
        changes.sort();
        Self { changes }
    }

    fn attached_at(&self, tick: u64) -> bool {
        match self.changes.iter().rev().find(|(t, _)| *t <= tick) {
            Some((_, attached)) => *attached,
            // Before the first event: the opposite of it (a pick-up starts detached).
            None => self.changes.first().is_none_or(|(_, first)| !first),
        }
    }
}

/// For every tick with a state or a truth sample: a blank camera frame, the simulator's
/// truth and the planner's observation, those the record has.
fn tick_messages(record: &FlightRecord) -> Vec<TimedMessage> {
    let (w, h) = (IMAGE_WIDTH_PX, IMAGE_HEIGHT_PX);
    let attachment = Attachment::of(record);
    let blank = CameraFrame {
        header: Header::default(),
        tick: 0,
        width: w as u32,
        height: h as u32,
        encoding: PixelEncoding::Bgr8,
        stride_bytes: w as u32 * 3,
        data: vec![48; (w * h) as usize * 3],
    };
    let ticks: std::collections::BTreeSet<u64> = record
        .states
        .keys()
        .chain(record.truth.keys())
        .copied()
        .collect();
    let mut out = Vec::new();
    for tick in ticks {
        let t = tick * TICK_NS;
        let mut frame = blank.clone();
        frame.header = header(t, tick);
        frame.tick = tick;
        out.push((t, "camera/frame", AnyMessage::CameraFrame(Box::new(frame))));
        if let Some(s) = record.truth.get(&tick) {
            let attached = attachment.attached_at(tick);
            out.push((t, "sim/truth", truth_message(record, tick, s, attached)));
        }
        if let Some(state) = record.states.get(&tick) {
            out.push((t, "state", observation_message(tick, state)));
        }
    }
    out
}

/// The simulator's truth at `tick` from the record's sample `s`, the payload `attached` or
/// not: velocities 0, the cable taut when attached and within 2 % of its length from the drone.
fn truth_message(record: &FlightRecord, tick: u64, s: &TruthSample, attached: bool) -> AnyMessage {
    let (w, h) = (IMAGE_WIDTH_PX, IMAGE_HEIGHT_PX);
    let t = tick * TICK_NS;
    let gap_m = (0..3)
        .map(|k| (s.drone_position_m[k] - s.body_position_m[k]).powi(2))
        .sum::<f64>()
        .sqrt();
    AnyMessage::SimGroundTruth(SimGroundTruth {
        header: header(t, tick),
        tick,
        frame_seq: tick,
        drone_position_m: s.drone_position_m,
        drone_velocity_mps: [0.0; 3],
        payload_position_m: s.body_position_m,
        payload_velocity_mps: [0.0; 3],
        cable_length_m: record.cable_length_m,
        cable_taut: attached && gap_m >= 0.98 * record.cable_length_m,
        payload_attached: attached,
        projection: PayloadProjection {
            in_view: s.in_view,
            u_px: s.u_px,
            v_px: s.v_px,
            area_px2: s.area_px2,
            state: PayloadState {
                u_frac: s.u_px / w,
                v_frac: s.v_px / h,
                area_frac: s.area_px2 / (w * h),
            },
        },
    })
}

/// The planner's observation of the payload at `tick`, `state` in pixels of the blank image.
fn observation_message(tick: u64, state: &PayloadState) -> AnyMessage {
    let (w, h) = (IMAGE_WIDTH_PX, IMAGE_HEIGHT_PX);
    let t = tick * TICK_NS;
    AnyMessage::PayloadObservation(PayloadObservation {
        header: header(t, tick),
        tick,
        frame_seq: tick,
        frame_stamp: stamp(t),
        valid: true,
        state: *state,
        u_px: state.u_frac * w,
        v_px: state.v_frac * h,
        area_px2: state.area_frac * w * h,
        image_width: w as u32,
        image_height: h as u32,
    })
}

/// The posteriors, at their ticks; what a record does not keep of them (the transitions and
/// steps used, the ELBO) is 0.
fn posterior_messages(record: &FlightRecord) -> Vec<TimedMessage> {
    record
        .posteriors
        .iter()
        .enumerate()
        .map(|(seq, (tick, mean, variance))| {
            (
                tick * TICK_NS,
                "posterior",
                AnyMessage::LatentPosterior(LatentPosterior {
                    header: header(tick * TICK_NS, seq as u64),
                    tick: *tick,
                    mean: mean.clone(),
                    variance: variance.clone(),
                    transitions_used: 0,
                    elbo: 0.0,
                    steps: 0,
                }),
            )
        })
        .collect()
}

/// The detected phase events (`phase`), then the simulator's (`sim/phase`), each at its tick.
fn phase_messages(record: &FlightRecord) -> Vec<TimedMessage> {
    let mut out = Vec::new();
    for (suffix, marks) in [
        ("phase", &record.detected_phases),
        ("sim/phase", &record.true_phases),
    ] {
        for (seq, m) in marks.iter().enumerate() {
            let Some(phase) = phase_of(m) else { continue };
            // At its tick, as everything else here (its own time, `sim_time_s`, is in the text).
            let t = m.tick * TICK_NS;
            out.push((
                t,
                suffix,
                AnyMessage::PhaseEvent(PhaseEvent {
                    header: header(t, seq as u64),
                    tick: m.tick,
                    phase,
                    confidence: m.confidence,
                    evidence: format!("{} (at {:.3} s)", m.evidence, m.sim_time_s),
                }),
            ));
        }
    }
    out
}

/// Writes `record_path`'s flight to `output` (via a `.partial` file renamed when complete).
pub fn export(record_path: &Path, output: &Path, jpeg_quality: i32) -> anyhow::Result<usize> {
    let text = std::fs::read_to_string(record_path)
        .with_context(|| format!("reading {}", record_path.display()))?;
    let record: FlightRecord = serde_json::from_str(&text)
        .with_context(|| format!("{} is not a flight record", record_path.display()))?;
    let messages = messages_of(&record);
    let drone = format!(
        "{}-{}-seed{}",
        record.method.name(),
        record.path,
        record.seed
    );
    skyhook_view::export::write_view_mcap(output, &drone, jpeg_quality, |view| {
        messages
            .iter()
            .try_for_each(|(t, suffix, message)| view.publish(suffix, message, *t))
    })
    .with_context(|| {
        format!(
            "exporting {} to {}",
            record_path.display(),
            output.display()
        )
    })?;
    Ok(messages.len())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn record() -> FlightRecord {
        serde_json::from_value(serde_json::json!({
            "method": "latent",
            "path": "pickup",
            "cable_length_m": 0.3,
            "seed": 7,
            "states": {
                "0": {"u_frac": 0.5, "v_frac": 0.5, "area_frac": 0.001},
                "1": {"u_frac": 0.25, "v_frac": 0.75, "area_frac": 0.001}
            },
            "truth": {
                "0": {"drone_position_m": [0.0, 1.0, 1.0], "u_px": 320.0, "v_px": 240.0,
                      "area_px2": 300.0, "in_view": true, "body_position_m": [0.0, 1.0, 0.7]},
                "1": {"drone_position_m": [0.0, 1.0, 1.3], "u_px": 160.0, "v_px": 360.0,
                      "area_px2": 300.0, "in_view": true, "body_position_m": [0.0, 1.0, 1.0]}
            },
            "posteriors": [[1, [0.5], [0.25]]],
            "started_at": 0,
            "left_view_at": null,
            "finished": true,
            "wall_s": 1.0,
            "waypoints": [{"u_frac": 0.5, "v_frac": 0.5, "area_frac": 0.001}],
            "time_indexed_from_zero": false,
            "true_phases": [{"tick": 1, "phase": "attached", "sim_time_s": 0.3,
                             "confidence": 1.0, "evidence": "magnet"}]
        }))
        .unwrap()
    }

    #[test]
    fn a_flight_record_becomes_time_ordered_messages_without_made_up_figures() {
        let messages = messages_of(&record());
        assert!(messages.windows(2).all(|w| w[0].0 <= w[1].0), "time order");
        let truths: Vec<&SimGroundTruth> = messages
            .iter()
            .filter_map(|(_, _, m)| match m {
                AnyMessage::SimGroundTruth(g) => Some(g),
                _ => None,
            })
            .collect();
        // Tick 0: a cable's length below the drone but before the attach event: detached,
        // so not taut; tick 1: 0.3 m below, attached from the event on: taut.
        assert_eq!(
            truths
                .iter()
                .map(|g| (g.tick, g.cable_taut, g.payload_attached))
                .collect::<Vec<_>>(),
            [(0, false, false), (1, true, true)]
        );
        let observation = messages
            .iter()
            .find_map(|(t, _, m)| match m {
                AnyMessage::PayloadObservation(o) if o.tick == 1 => Some((*t, o.clone())),
                _ => None,
            })
            .unwrap();
        assert_eq!(observation.0, TICK_NS);
        assert_eq!(
            (observation.1.u_px, observation.1.v_px),
            (0.25 * IMAGE_WIDTH_PX, 0.75 * IMAGE_HEIGHT_PX)
        );
        let posterior = messages
            .iter()
            .find_map(|(_, _, m)| match m {
                AnyMessage::LatentPosterior(p) => Some(p),
                _ => None,
            })
            .unwrap();
        assert_eq!(
            (posterior.mean.as_slice(), posterior.variance.as_slice()),
            (&[0.5][..], &[0.25][..])
        );
        assert_eq!(posterior.steps, 0, "not kept by a record: not invented");
        let suffixes: std::collections::BTreeSet<&str> =
            messages.iter().map(|(_, s, _)| *s).collect();
        for s in [
            "reference",
            "camera/frame",
            "state",
            "sim/truth",
            "posterior",
            "sim/phase",
        ] {
            assert!(suffixes.contains(s), "no {s}");
        }
    }

    #[test]
    fn every_message_of_a_flight_validates_as_the_bus_would_require() {
        for (_, suffix, m) in messages_of(&record()) {
            let bytes = match &m {
                AnyMessage::CameraFrame(f) => skyhook_msgs::encode(f.as_ref()),
                AnyMessage::SimGroundTruth(g) => skyhook_msgs::encode(g),
                AnyMessage::PayloadObservation(o) => skyhook_msgs::encode(o),
                AnyMessage::LatentPosterior(p) => skyhook_msgs::encode(p),
                AnyMessage::Reference(r) => skyhook_msgs::encode(r),
                AnyMessage::PhaseEvent(p) => skyhook_msgs::encode(p),
                other => panic!("unexpected {other:?}"),
            }
            .unwrap();
            skyhook_msgs::decode_any(suffix, &bytes).unwrap_or_else(|e| panic!("{suffix}: {e}"));
        }
    }
}
