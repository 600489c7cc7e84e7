//! Missions: a task flown as legs, each a reference followed until its end condition, with an
//! action at its end — the paper's pick-up task is "fly to the payload until it is attached;
//! carry it to the goal until the goal is reached, then release it; fly back".
//!
//! The planner owns the mission, so what happens at a leg's end happens on the control tick:
//! a leg's end is judged on the tick's fresh state (and on the phase events the simulator or
//! the drone published before it), the action goes out before that tick's velocity command,
//! and the tick already plans toward the next leg. The first leg is held at its first waypoint
//! until that is reached, as a path is; every later leg is time-indexed from the tick it
//! begins. A leg whose end has not come `timeout_s` after its waypoints ran out aborts the
//! mission: the planner then holds the last waypoint and says so on the log and on
//! `reference` (status `MissionAborted`; `MissionComplete` when the last leg ends as it
//! should).

use std::path::{Path, PathBuf};

use serde::Deserialize;
use skyhook_msgs::{Header, PayloadState, Phase, Reference, ReferenceStatus};

use crate::reference::{checked_waypoints, reached, ReferenceFollower};

/// What ends a leg.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LegEnd {
    /// Its waypoints have all been flown.
    Flown,
    /// Its waypoints have run out and the payload is at the last one (the authors' rule for
    /// reaching a path's start).
    Reached,
    /// A payload attached to the magnet.
    Attached,
    /// The payload came off.
    Detached,
}

/// What is done when a leg ends.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LegAction {
    /// Open the detacher: drop the payload.
    Release,
}

/// One leg as the mission file gives it.
#[derive(Debug, Clone, PartialEq)]
pub struct Leg {
    pub name: String,
    pub waypoints: Vec<PayloadState>,
    pub until: LegEnd,
    pub then: Option<LegAction>,
    /// Control ticks the end may take after the waypoints ran out.
    pub timeout_ticks: u64,
}

/// A mission: legs flown in order.
#[derive(Debug, Clone, PartialEq)]
pub struct Mission {
    pub name: String,
    pub legs: Vec<Leg>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct MissionToml {
    name: String,
    legs: Vec<LegToml>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct LegToml {
    name: String,
    waypoints: Vec<[f64; 3]>,
    until: LegEnd,
    #[serde(default)]
    then: Option<LegAction>,
    #[serde(default = "default_timeout_s")]
    timeout_s: f64,
}

fn default_timeout_s() -> f64 {
    15.0
}

/// Most legs a mission may have.
pub const MAX_LEGS: usize = 64;

/// A mission file that cannot be flown.
#[derive(Debug, thiserror::Error)]
pub enum MissionFileError {
    #[error("reading mission {path}: {source}")]
    Read {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("mission {path}: {reason}")]
    Invalid { path: PathBuf, reason: String },
}

impl Mission {
    /// Reads a TOML mission file: `name`, and `[[legs]]` with `name`, `waypoints = [[u, v,
    /// area], ...]` (one per control step), `until` (`flown`, `reached`, `attached`,
    /// `detached`), optionally `then = "release"` and `timeout_s` (default 15).
    pub fn load(path: &Path, control_period_s: f64) -> Result<Self, MissionFileError> {
        let text = std::fs::read_to_string(path).map_err(|source| MissionFileError::Read {
            path: path.to_owned(),
            source,
        })?;
        Self::parse(&text, control_period_s).map_err(|reason| MissionFileError::Invalid {
            path: path.to_owned(),
            reason,
        })
    }

    pub fn parse(text: &str, control_period_s: f64) -> Result<Self, String> {
        let file: MissionToml = toml::from_str(text).map_err(|e| e.to_string())?;
        if file.name.is_empty() || file.name.len() > 64 {
            return Err("name must have 1 to 64 characters".into());
        }
        if file.legs.is_empty() || file.legs.len() > MAX_LEGS {
            return Err(format!(
                "{} legs; between 1 and {MAX_LEGS} are allowed",
                file.legs.len()
            ));
        }
        let mut legs = Vec::with_capacity(file.legs.len());
        for (i, leg) in file.legs.into_iter().enumerate() {
            if leg.name.is_empty() || leg.name.len() > 64 {
                return Err(format!("legs[{i}].name must have 1 to 64 characters"));
            }
            if !(leg.timeout_s.is_finite() && (0.0..=3600.0).contains(&leg.timeout_s)) {
                return Err(format!(
                    "legs[{i}].timeout_s = {} is not within 0..=3600 s",
                    leg.timeout_s
                ));
            }
            legs.push(Leg {
                waypoints: checked_waypoints(&leg.waypoints, &format!("legs[{i}].waypoints"))?,
                name: leg.name,
                until: leg.until,
                then: leg.then,
                timeout_ticks: (leg.timeout_s / control_period_s).ceil() as u64,
            });
        }
        Ok(Self {
            name: file.name,
            legs,
        })
    }

    /// The name a leg's reference goes out under: `<mission>/<leg>`.
    pub fn reference_name(&self, leg: usize) -> String {
        format!("{}/{}", self.name, self.legs[leg].name)
    }
}

/// Where a mission stands.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum MissionStatus {
    /// Flying leg `leg`, begun at `since_tick` (0 for the first leg).
    Flying { leg: usize, since_tick: u64 },
    /// Every leg ended at `since_tick`; the last waypoint is held.
    Complete { since_tick: u64 },
    /// Leg `leg` timed out at `since_tick`; its last waypoint is held.
    Aborted { leg: usize, since_tick: u64 },
}

/// What a tick's step of the mission asks the planner to do.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct MissionStep {
    /// The leg changed (or the mission ended): publish the new reference.
    pub reference_changed: bool,
    /// Actions to take before this tick's command.
    pub actions: Vec<LegAction>,
}

/// A mission being flown.
#[derive(Debug, Clone)]
pub struct MissionProgress {
    mission: Mission,
    status: MissionStatus,
    follower: ReferenceFollower,
    /// Ticks stepped since the current leg's waypoints ran out.
    ticks_past_end: u64,
    attached_seen: bool,
    detached_seen: bool,
}

impl MissionProgress {
    pub fn new(mission: Mission) -> Self {
        let follower = ReferenceFollower::new(mission.legs[0].waypoints.clone(), false);
        Self {
            mission,
            status: MissionStatus::Flying {
                leg: 0,
                since_tick: 0,
            },
            follower,
            ticks_past_end: 0,
            attached_seen: false,
            detached_seen: false,
        }
    }

    pub fn mission(&self) -> &Mission {
        &self.mission
    }

    pub fn status(&self) -> &MissionStatus {
        &self.status
    }

    /// The reference being followed now.
    pub fn follower(&self) -> &ReferenceFollower {
        &self.follower
    }

    /// A payload attached or came off (a phase event seen before the coming tick).
    pub fn on_phase(&mut self, phase: Phase) {
        match phase {
            Phase::PayloadAttached => self.attached_seen = true,
            Phase::PayloadDetached => self.detached_seen = true,
            _ => {}
        }
    }

    /// Judges the current leg's end on tick `tick`'s state, before the tick plans: ends it
    /// (returning its action) and begins the next, or aborts on a timeout.
    pub fn begin_tick(&mut self, tick: u64, state: &PayloadState) -> MissionStep {
        let mut step = MissionStep::default();
        let MissionStatus::Flying { leg, .. } = self.status else {
            return step;
        };
        let current = &self.mission.legs[leg];
        // A flown leg ends by itself once its last waypoint has been aimed at: it has no
        // timeout. The others wait at their last waypoint.
        let ran_out = current.until != LegEnd::Flown
            && (self.follower.finished() || self.follower.at_last_waypoint());
        let ended = match current.until {
            LegEnd::Flown => self.follower.finished(),
            LegEnd::Reached => {
                ran_out && reached(state, current.waypoints.last().expect("a waypoint"))
            }
            LegEnd::Attached => self.attached_seen,
            LegEnd::Detached => self.detached_seen,
        };
        if ended {
            tracing::info!(tick, leg = %self.mission.reference_name(leg), "leg done");
            step.actions.extend(current.then);
            step.reference_changed = true;
            self.attached_seen = false;
            self.detached_seen = false;
            self.ticks_past_end = 0;
            let next = leg + 1;
            if next == self.mission.legs.len() {
                tracing::info!(tick, mission = %self.mission.name, "mission complete");
                self.hold_last_waypoint();
                self.status = MissionStatus::Complete { since_tick: tick };
            } else {
                self.follower =
                    ReferenceFollower::started_at(self.mission.legs[next].waypoints.clone());
                self.status = MissionStatus::Flying {
                    leg: next,
                    since_tick: tick,
                };
            }
        } else if ran_out {
            self.ticks_past_end += 1;
            if self.ticks_past_end > current.timeout_ticks {
                tracing::error!(
                    tick,
                    leg = %self.mission.reference_name(leg),
                    until = ?current.until,
                    "leg timed out: mission aborted, holding the last waypoint"
                );
                self.hold_last_waypoint();
                self.status = MissionStatus::Aborted {
                    leg,
                    since_tick: tick,
                };
                step.reference_changed = true;
            }
        }
        step
    }

    /// From now on the goal is the current leg's last waypoint.
    fn hold_last_waypoint(&mut self) {
        let last = *self.follower.waypoints().last().expect("a waypoint");
        self.follower = ReferenceFollower::started_at(vec![last]);
    }

    /// Advances the reference after the tick planned on `state`.
    pub fn end_tick(&mut self, state: &PayloadState) {
        self.follower.step(state);
    }

    /// The reference as `reference` carries it: the current leg time-indexed from the tick
    /// it began (the first leg with start tick 0: held until its first waypoint is reached);
    /// once the mission is over, the point held from the tick it ended.
    pub fn reference_message(&self) -> Reference {
        let (path_name, start_tick, status) = match self.status {
            MissionStatus::Flying { leg, since_tick } => (
                self.mission.reference_name(leg),
                since_tick,
                ReferenceStatus::Following,
            ),
            MissionStatus::Complete { since_tick } => (
                self.mission.name.clone(),
                since_tick,
                ReferenceStatus::MissionComplete,
            ),
            MissionStatus::Aborted { since_tick, .. } => (
                self.mission.name.clone(),
                since_tick,
                ReferenceStatus::MissionAborted,
            ),
        };
        Reference {
            header: Header::default(),
            path_name,
            start_tick,
            waypoints: self.follower.waypoints().to_vec(),
            status,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const PERIOD_S: f64 = 0.25;

    fn mission() -> Mission {
        Mission::parse(
            r#"
            name = "pickup"
            [[legs]]
            name = "approach"
            waypoints = [[0.5, 0.4, 0.001], [0.55, 0.5, 0.001]]
            until = "attached"
            timeout_s = 1.0
            [[legs]]
            name = "carry"
            waypoints = [[0.55, 0.5, 0.001], [0.4, 0.45, 0.001], [0.3, 0.45, 0.001]]
            until = "reached"
            then = "release"
            [[legs]]
            name = "return"
            waypoints = [[0.3, 0.45, 0.001], [0.5, 0.4, 0.001]]
            until = "flown"
            "#,
            PERIOD_S,
        )
        .unwrap()
    }

    fn at(u: f64, v: f64) -> PayloadState {
        PayloadState {
            u_frac: u,
            v_frac: v,
            area_frac: 0.001,
        }
    }

    /// One tick of the planner's order: judge the leg, plan toward goal(0), advance.
    fn tick(m: &mut MissionProgress, t: u64, state: PayloadState) -> (MissionStep, PayloadState) {
        let step = m.begin_tick(t, &state);
        let goal = m.follower().goal(0);
        m.end_tick(&state);
        (step, goal)
    }

    #[test]
    fn legs_end_on_their_conditions_and_the_release_goes_out_on_the_tick_the_goal_is_reached() {
        let mut m = MissionProgress::new(mission());
        // Held at the first waypoint until reached, then down the approach and held.
        let (_, g) = tick(&mut m, 0, at(0.2, 0.2));
        assert_eq!(g, at(0.5, 0.4));
        tick(&mut m, 1, at(0.5, 0.4));
        let (_, g) = tick(&mut m, 2, at(0.55, 0.5));
        assert_eq!(g, at(0.55, 0.5), "the last approach waypoint is held");
        // Attached between ticks 2 and 3: tick 3 already flies the carry leg, from its start.
        m.on_phase(Phase::PayloadAttached);
        let (step, g) = tick(&mut m, 3, at(0.55, 0.5));
        assert!(step.reference_changed && step.actions.is_empty());
        assert_eq!(g, at(0.55, 0.5));
        assert_eq!(
            m.reference_message().start_tick,
            3,
            "later legs are time-indexed from the tick they begin"
        );
        assert_eq!(m.reference_message().path_name, "pickup/carry");
        tick(&mut m, 4, at(0.45, 0.47));
        // Waypoints run out at tick 5; the goal is not reached yet (far off), so no release.
        let (step, _) = tick(&mut m, 5, at(0.45, 0.47));
        assert!(step.actions.is_empty());
        let (step, _) = tick(&mut m, 6, at(0.40, 0.47));
        assert!(step.actions.is_empty(), "{step:?}");
        let (step, g) = tick(&mut m, 7, at(0.3, 0.45));
        assert_eq!(step.actions, vec![LegAction::Release]);
        assert_eq!(
            g,
            at(0.3, 0.45),
            "the return leg begins at its first waypoint"
        );
        tick(&mut m, 8, at(0.3, 0.45));
        let (step, _) = tick(&mut m, 9, at(0.5, 0.4));
        assert!(step.reference_changed);
        assert_eq!(m.status(), &MissionStatus::Complete { since_tick: 9 });
        let done = m.reference_message();
        assert_eq!(done.path_name, "pickup");
        assert_eq!(done.status, ReferenceStatus::MissionComplete);
        assert_eq!((done.start_tick, done.waypoints), (9, vec![at(0.5, 0.4)]));
    }

    #[test]
    fn a_leg_whose_end_never_comes_aborts_after_its_timeout_and_holds_the_last_waypoint() {
        let mut m = MissionProgress::new(mission());
        tick(&mut m, 0, at(0.5, 0.4));
        // Waypoints ran out after tick 0; 1 s = 4 ticks of grace, aborted on the fifth.
        for t in 1..=4 {
            let (step, _) = tick(&mut m, t, at(0.55, 0.5));
            assert!(!step.reference_changed, "tick {t}");
        }
        let (step, g) = tick(&mut m, 5, at(0.55, 0.5));
        assert!(step.reference_changed);
        assert_eq!(
            m.status(),
            &MissionStatus::Aborted {
                leg: 0,
                since_tick: 5
            }
        );
        assert_eq!(g, at(0.55, 0.5));
        assert_eq!(
            m.reference_message().status,
            ReferenceStatus::MissionAborted
        );
        // Nothing more happens, whatever comes.
        m.on_phase(Phase::PayloadAttached);
        let (step, _) = tick(&mut m, 6, at(0.55, 0.5));
        assert_eq!(step, MissionStep::default());
    }

    #[test]
    fn bad_mission_files_are_refused_naming_the_field() {
        let err = |text: &str| Mission::parse(text, PERIOD_S).unwrap_err();
        assert!(err("name = \"m\"\nlegs = []").contains("0 legs"));
        let e = err(
            "name = \"m\"\n[[legs]]\nname = \"a\"\nwaypoints = [[0.5, 1.5, 0.001]]\nuntil = \"flown\"",
        );
        assert!(e.contains("legs[0].waypoints[0]"), "{e}");
        let e = err(
            "name = \"m\"\n[[legs]]\nname = \"a\"\nwaypoints = [[0.5, 0.5, 0.001]]\nuntil = \"landed\"",
        );
        assert!(e.contains("landed"), "{e}");
        let e = err(
            "name = \"m\"\n[[legs]]\nname = \"a\"\nwaypoints = [[0.5, 0.5, 0.001]]\nuntil = \"flown\"\ntimeout_s = nan",
        );
        assert!(e.contains("timeout_s"), "{e}");
    }
}
