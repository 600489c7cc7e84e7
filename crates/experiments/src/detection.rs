//! How well a deployment detected the task's phases: its `phase` events (vision's phase
//! detector) against the simulator's `sim/phase` truth.
//!
//! Each true event is matched with the first detection of the same phase at or after it and
//! before the next true event; its latency is the detection's frame time minus the physics
//! step the event happened in. A true event without one is missed (also when the flight ended
//! first); a detection matched with no true event is false.

use serde::Serialize;

use crate::flight_record::{FlightRecord, PhaseMark};

/// One flight's detections, scored.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct DetectionScore {
    /// (phase, latency in seconds) of each true event detected.
    pub latencies_s: Vec<(String, f64)>,
    /// The true events never detected.
    pub missed: Vec<PhaseMark>,
    /// The detections with no true event behind them.
    pub false_detections: Vec<PhaseMark>,
}

impl DetectionScore {
    pub fn of(record: &FlightRecord) -> Self {
        score(&record.true_phases, &record.detected_phases)
    }

    /// Latencies of the detected events of `phase`.
    pub fn latencies_of<'a>(&'a self, phase: &'a str) -> impl Iterator<Item = f64> + 'a {
        self.latencies_s
            .iter()
            .filter(move |(p, _)| p == phase)
            .map(|(_, l)| *l)
    }
}

pub fn score(truth: &[PhaseMark], detected: &[PhaseMark]) -> DetectionScore {
    let mut truth: Vec<&PhaseMark> = truth.iter().collect();
    truth.sort_by(|a, b| a.sim_time_s.total_cmp(&b.sim_time_s));
    let mut used = vec![false; detected.len()];
    let mut result = DetectionScore::default();
    for (i, t) in truth.iter().enumerate() {
        let until = truth.get(i + 1).map_or(f64::INFINITY, |n| n.sim_time_s);
        let found = detected
            .iter()
            .enumerate()
            .filter(|(j, d)| {
                !used[*j]
                    && d.phase == t.phase
                    && d.sim_time_s >= t.sim_time_s
                    && d.sim_time_s < until
            })
            .min_by(|a, b| a.1.sim_time_s.total_cmp(&b.1.sim_time_s));
        match found {
            Some((j, d)) => {
                used[j] = true;
                result
                    .latencies_s
                    .push((t.phase.clone(), d.sim_time_s - t.sim_time_s));
            }
            None => result.missed.push((*t).clone()),
        }
    }
    result.false_detections = detected
        .iter()
        .zip(&used)
        .filter(|(_, &u)| !u)
        .map(|(d, _)| d.clone())
        .collect();
    result
}

/// The `q`-quantile (0..=1) of `values`, linearly interpolated; `None` when empty.
pub fn quantile(values: &[f64], q: f64) -> Option<f64> {
    if values.is_empty() {
        return None;
    }
    let mut v = values.to_vec();
    v.sort_by(f64::total_cmp);
    let at = q.clamp(0.0, 1.0) * (v.len() - 1) as f64;
    let (lo, hi) = (at.floor() as usize, at.ceil() as usize);
    Some(v[lo] + (v[hi] - v[lo]) * (at - lo as f64))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn mark(phase: &str, t: f64) -> PhaseMark {
        PhaseMark {
            tick: (t * 4.0) as u64,
            phase: phase.into(),
            sim_time_s: t,
            confidence: 1.0,
            evidence: String::new(),
        }
    }

    #[test]
    fn detections_are_matched_in_order_and_the_rest_are_missed_or_false() {
        let truth = [mark("attached", 10.0), mark("detached", 20.0)];
        // The attach detected 0.2 s late; a second attach and a detach before any release are
        // false; the release never detected.
        let detected = [
            mark("attached", 10.2),
            mark("attached", 12.0),
            mark("detached", 15.0),
        ];
        let s = score(&truth, &detected);
        assert_eq!(s.latencies_s.len(), 1);
        assert!((s.latencies_s[0].1 - 0.2).abs() < 1e-9);
        assert_eq!(s.missed, vec![mark("detached", 20.0)]);
        assert_eq!(s.false_detections.len(), 2);
        // A detection before its event is not that event's.
        let s = score(&truth[..1], &[mark("attached", 9.9)]);
        assert_eq!((s.missed.len(), s.false_detections.len()), (1, 1));
        // No truth, no detection: nothing either way.
        assert_eq!(score(&[], &[]), DetectionScore::default());
    }

    #[test]
    fn quantiles_interpolate() {
        assert_eq!(quantile(&[], 0.5), None);
        assert_eq!(quantile(&[3.0, 1.0, 2.0], 0.5), Some(2.0));
        assert_eq!(quantile(&[1.0, 2.0], 0.95), Some(1.95));
    }
}
