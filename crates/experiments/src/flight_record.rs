//! What is kept of a flight (`flights/*.json`): the states the planner saw, the simulator's
//! truth, the posteriors, the phase events and the legs, tick by tick. Scoring
//! ([`crate::report`], [`crate::detection`]) reads records; flying ([`crate::flight`],
//! [`crate::mission`]) writes them.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};
use skyhook_model::{Recording, TaskLabel};
use skyhook_msgs::{PayloadState, ReferenceStatus};

use crate::trial::{Course, FlightSpec, Method};

/// The sim's exact view of one control tick (its first frame).
#[derive(Debug, Clone, Copy, Serialize, Deserialize)]
pub struct TruthSample {
    pub drone_position_m: [f64; 3],
    pub u_px: f64,
    pub v_px: f64,
    pub area_px2: f64,
    pub in_view: bool,
    /// The tracked body's centre, metres (world frame).
    #[serde(default)]
    pub body_position_m: [f64; 3],
}

/// One phase event as a flight record keeps it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PhaseMark {
    pub tick: u64,
    /// `attached`, `detached` or `flush`.
    pub phase: String,
    /// When: the frame it was decided on (a detection), the physics step (the truth).
    pub sim_time_s: f64,
    pub confidence: f64,
    pub evidence: String,
}

impl PhaseMark {
    pub fn of(p: &skyhook_msgs::PhaseEvent) -> Self {
        use skyhook_msgs::Phase;
        Self {
            tick: p.tick,
            phase: match p.phase {
                Phase::PayloadAttached => "attached",
                Phase::PayloadDetached => "detached",
                Phase::Flush => "flush",
            }
            .into(),
            sim_time_s: p.header.stamp.sim_time_ns as f64 * 1e-9,
            confidence: p.confidence,
            evidence: p.evidence.clone(),
        }
    }
}

/// A leg as the planner announced it on `reference`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct LegFlown {
    pub name: String,
    pub start_tick: u64,
    pub waypoints: Vec<PayloadState>,
    /// A leg followed, or the mission's end (the point held after it).
    #[serde(default)]
    pub status: ReferenceStatus,
}

impl LegFlown {
    /// Whether this is a leg the planner followed (not the point a finished mission holds).
    pub fn followed(&self) -> bool {
        !self.status.mission_over()
    }
}

/// Everything kept from a flight.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct FlightRecord {
    pub method: Method,
    pub path: String,
    pub cable_length_m: f64,
    pub seed: u64,
    /// The payload state the planner saw at each tick.
    pub states: BTreeMap<u64, PayloadState>,
    /// The velocity the planner commanded at each tick of a transition, `[x, y, z]` m/s: with
    /// `states`, the flight's transitions, which [`FlightRecord::recording`] turns into
    /// training data (empty in records written before they were kept).
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub actions: BTreeMap<u64, [f64; 3]>,
    pub truth: BTreeMap<u64, TruthSample>,
    /// (tick of the newest transition behind it, mean, variance) of each posterior published.
    pub posteriors: Vec<(u64, Vec<f64>, Vec<f64>)>,
    /// Tick at which the path's first waypoint was reached.
    pub started_at: Option<u64>,
    /// First tick with the payload's centre outside the image.
    pub left_view_at: Option<u64>,
    /// Whether the whole path was flown.
    pub finished: bool,
    pub wall_s: f64,
    /// The waypoints followed (a path's, or the moving target's positions by tick).
    pub waypoints: Vec<PayloadState>,
    /// True for a moving target: waypoint k applies at tick k, whatever the payload does.
    pub time_indexed_from_zero: bool,
    /// The goal aimed at each tick, for a course whose reference changes during the flight (a
    /// mission); empty otherwise, the goals then follow from `waypoints`.
    #[serde(default)]
    pub goals: BTreeMap<u64, PayloadState>,
    /// The phase events the deployment acted on (`phase`: vision's phase detector).
    #[serde(default)]
    pub detected_phases: Vec<PhaseMark>,
    /// What the simulator's physics did (`sim/phase`): the truth the detections are scored
    /// against.
    #[serde(default)]
    pub true_phases: Vec<PhaseMark>,
    /// A mission's legs as the planner announced them.
    #[serde(default)]
    pub legs: Vec<LegFlown>,
}

impl FlightRecord {
    /// An empty record of `spec`'s flight.
    pub fn new(spec: &FlightSpec) -> Self {
        Self {
            method: spec.method,
            path: spec.course.name().into(),
            cable_length_m: spec.cable_length_m,
            seed: spec.seed,
            states: BTreeMap::new(),
            actions: BTreeMap::new(),
            truth: BTreeMap::new(),
            posteriors: Vec::new(),
            started_at: None,
            left_view_at: None,
            finished: false,
            wall_s: 0.0,
            waypoints: spec.course.waypoints(),
            time_indexed_from_zero: matches!(spec.course, Course::MovingTarget { .. }),
            goals: BTreeMap::new(),
            detected_phases: Vec::new(),
            true_phases: Vec::new(),
            legs: Vec::new(),
        }
    }

    /// Keeps a phase event: one the deployment detected (`phase`), or the simulator's truth
    /// (`sim/phase`).
    pub fn take_phase(&mut self, p: &skyhook_msgs::PhaseEvent, detected: bool) {
        let mark = PhaseMark::of(p);
        if detected {
            self.detected_phases.push(mark);
        } else {
            self.true_phases.push(mark);
        }
    }

    /// Keeps a transition's two states.
    /// Whether `t` was taken already: the planner sends a transition again while the adapter's
    /// answer is late (simulation time), and a flight must not count it twice (transitions
    /// come in tick order, so only a repeat finds its next state recorded).
    pub fn is_repeat(&self, t: &skyhook_msgs::Transition) -> bool {
        self.states.contains_key(&(t.tick + 1))
    }

    pub fn take_transition(&mut self, t: &skyhook_msgs::Transition) {
        self.states.insert(t.tick, t.state);
        self.states.insert(t.tick + 1, t.next_state);
        self.actions.insert(t.tick, t.action.to_array());
    }

    /// Reads a record `flights/*.json` holds.
    pub fn read(path: &std::path::Path) -> anyhow::Result<Self> {
        use anyhow::Context;
        let text =
            std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
        serde_json::from_str(&text)
            .with_context(|| format!("{} is not a flight record", path.display()))
    }

    /// The flight's transitions as a dataset recording of its cable's task: (s_t, a_t,
    /// s_{t+1}) for every tick with a command and both states, in tick order, a gap (the
    /// payload out of view) starting a new segment. Training data from a controller's own
    /// flights (the on-policy rounds of [`crate::on_policy`]).
    pub fn recording(&self, control_period_s: f64, source: impl Into<String>) -> Recording {
        let mut recording = Recording::new(
            TaskLabel::for_cable(self.cable_length_m),
            control_period_s,
            source,
        );
        for (&tick, action) in &self.actions {
            if let (Some(s), Some(next)) = (self.states.get(&tick), self.states.get(&(tick + 1))) {
                recording.push_transition(tick, s.to_array(), *action, next.to_array());
            }
        }
        recording
    }

    /// Keeps the sim's view of a tick (its first frame). Returns false when the flight is
    /// over by the sim's account: the tracked body has left the image, or the sim has flown
    /// past `last_tick`, the last tick scored (even if no transition closed it: the planner
    /// hovers without transitions while vision sees nothing).
    pub fn take_truth(&mut self, g: &skyhook_msgs::SimGroundTruth, last_tick: u64) -> bool {
        let projection = g.projection;
        self.truth.entry(g.tick).or_insert(TruthSample {
            drone_position_m: g.drone_position_m,
            u_px: projection.u_px,
            v_px: projection.v_px,
            area_px2: projection.area_px2,
            in_view: projection.in_view,
            body_position_m: g.payload_position_m,
        });
        if !projection.in_view && self.left_view_at.is_none() {
            self.left_view_at = Some(g.tick);
        }
        projection.in_view && g.tick <= last_tick
    }

    pub fn take_posterior(&mut self, p: &skyhook_msgs::LatentPosterior) {
        self.posteriors
            .push((p.tick, p.mean.clone(), p.variance.clone()));
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use skyhook_msgs::{Header, Transition, Velocity3};

    fn spec() -> FlightSpec {
        FlightSpec {
            method: Method::Latent,
            course: Course::Path(skyhook_planner::reference::PathShape::Circle),
            cable_length_m: 0.3,
            seed: 500,
            model: None,
            cem: None,
            lead_in_ticks: 60,
            scenario: None,
            pid: None,
            sabotage: None,
            adapter_args: Vec::new(),
            audit: false,
            log: "flight.log".into(),
        }
    }

    fn state(tick: u64) -> PayloadState {
        PayloadState {
            u_frac: 0.5 + 0.01 * tick as f64,
            v_frac: 0.4,
            area_frac: 0.001,
        }
    }

    fn transition(tick: u64) -> Transition {
        Transition {
            header: Header::default(),
            tick,
            state: state(tick),
            action: Velocity3 {
                x_mps: 0.1 * tick as f64,
                y_mps: -0.2,
                z_mps: 0.0,
            },
            next_state: state(tick + 1),
            history: Vec::new(),
        }
    }

    #[test]
    fn a_flight_becomes_its_cables_transitions_with_a_new_segment_after_a_gap() {
        let mut record = FlightRecord::new(&spec());
        // Ticks 3-5, the payload out of view at 6, then 8-9.
        for tick in [3, 4, 5, 8, 9] {
            record.take_transition(&transition(tick));
        }
        let r = record.recording(0.25, "test");
        assert_eq!(r.task.name, "cable-0.30m");
        assert_eq!(r.task.cable_length_m, Some(0.3));
        let ticks: Vec<u64> = r.steps.iter().map(|s| s.tick).collect();
        assert_eq!(ticks, [3, 4, 5, 8, 9]);
        let segments: Vec<u64> = r.steps.iter().map(|s| s.segment).collect();
        assert_eq!(segments, [0, 0, 0, 1, 1]);
        for step in &r.steps {
            // Each step pairs the command of its own tick with the states around it.
            assert_eq!(step.action, [0.1 * step.tick as f64, -0.2, 0.0]);
            assert_eq!(step.state, state(step.tick).to_array());
            assert_eq!(step.next_state, state(step.tick + 1).to_array());
        }
        // A record without commands (written before they were kept) gives nothing.
        record.actions.clear();
        assert!(record.recording(0.25, "test").steps.is_empty());
    }
}
