//! Reference paths as the authors define them, in normalised image units (u/W, v/H, area/(W·H)),
//! one waypoint per control step (`tello_pendulum_controller.py`, `mpc_utils.py`).

use std::path::{Path, PathBuf};

use serde::Deserialize;
use skyhook_msgs::{PayloadState, Reference, Validate, MAX_REFERENCE_WAYPOINTS};

/// The authors' normalisation statistics of the state (u, v, area fraction).
pub const STATE_STD: [f64; 3] = [0.14432168, 0.13761707, 0.00088461];
/// Tolerance for reaching the first waypoint, per axis (6.4 px, 4.8 px, 27.6 px²).
pub const FIRST_WAYPOINT_TOLERANCE: [f64; 3] = [0.01, 0.01, 0.00009];
/// Mean area fraction of the authors' data: the circle's and square's fixed size.
pub const MEAN_AREA_FRAC: f64 = 0.0007459;

#[derive(
    Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, serde::Deserialize, serde::Serialize,
)]
#[serde(rename_all = "lowercase")]
pub enum PathShape {
    Circle,
    Square,
    Figure8,
}

impl PathShape {
    pub fn name(self) -> &'static str {
        match self {
            PathShape::Circle => "circle",
            PathShape::Square => "square",
            PathShape::Figure8 => "figure8",
        }
    }

    /// The waypoints of one lap.
    pub fn waypoints(self) -> Vec<PayloadState> {
        match self {
            PathShape::Circle => circle(),
            PathShape::Square => square(),
            PathShape::Figure8 => figure8(),
        }
    }
}

fn state(u_frac: f64, v_frac: f64, area_frac: f64) -> PayloadState {
    PayloadState {
        u_frac,
        v_frac,
        area_frac,
    }
}

/// Centre (0.5, 0.35), radius 0.25, 50 points per lap (12.5 s at 4 Hz).
fn circle() -> Vec<PayloadState> {
    (0..50)
        .map(|k| {
            let a = std::f64::consts::TAU * k as f64 / 50.0;
            state(0.5 + 0.25 * a.cos(), 0.35 + 0.25 * a.sin(), MEAN_AREA_FRAC)
        })
        .collect()
}

/// Centre (0.5, 0.5), side 0.5, 14 points per side, from (0.75, 0.75) along −u, −v, +u, +v.
fn square() -> Vec<PayloadState> {
    let mut points = Vec::new();
    let (mut u, mut v) = (0.75, 0.75);
    let step = 0.5 / 14.0;
    points.push(state(u, v, MEAN_AREA_FRAC));
    for (du, dv) in [(-1.0, 0.0), (0.0, -1.0), (1.0, 0.0), (0.0, 1.0)] {
        for _ in 0..14 {
            u += du * step;
            v += dv * step;
            points.push(state(u, v, MEAN_AREA_FRAC));
        }
    }
    points
}

/// Parallel to the ground: u = 0.5 + 0.3 sin 2θ, v = 0.5, and the blob's side
/// s0 + a sin θ (different gains in and out), area = side²; 80 points (20 s).
fn figure8() -> Vec<PayloadState> {
    let s0: f64 = 0.0009f64.sqrt();
    let z_factor = 0.35;
    let a_in = s0 / (1.0 - z_factor) - s0;
    let a_out = s0 - s0 / (1.0 + z_factor);
    (0..80)
        .map(|k| {
            let theta = std::f64::consts::TAU * k as f64 / 80.0;
            let s = theta.sin();
            let side = if s >= 0.0 {
                s0 + a_in * s
            } else {
                s0 + a_out * s
            };
            state(0.5 + 0.3 * (2.0 * theta).sin(), 0.5, side * side)
        })
        .collect()
}

/// A waypoint file that cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum WaypointFileError {
    #[error("reading waypoints {path}: {source}")]
    Read {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("waypoints {path}: {reason}")]
    Invalid { path: PathBuf, reason: String },
}

/// Waypoints `[u_frac, v_frac, area_frac]` as states, each checked to lie in the image;
/// errors name the offending entry as `field[i]`.
pub fn checked_waypoints(rows: &[[f64; 3]], field: &str) -> Result<Vec<PayloadState>, String> {
    if rows.is_empty() || rows.len() > MAX_REFERENCE_WAYPOINTS {
        return Err(format!(
            "{field}: {} waypoints; between 1 and {MAX_REFERENCE_WAYPOINTS} are allowed",
            rows.len()
        ));
    }
    let mut waypoints = Vec::with_capacity(rows.len());
    for (i, w) in rows.iter().enumerate() {
        let state = PayloadState::from_array(*w);
        state.validate().map_err(|e| format!("{field}[{i}]: {e}"))?;
        let in_image = (0.0..=1.0).contains(&state.u_frac)
            && (0.0..=1.0).contains(&state.v_frac)
            && state.area_frac > 0.0
            && state.area_frac < 1.0;
        if !in_image {
            return Err(format!(
                "{field}[{i}] = {w:?} is outside the image (u and v within 0..1, area within 0..1 exclusive)"
            ));
        }
        waypoints.push(state);
    }
    Ok(waypoints)
}

/// A reference read from a file.
#[derive(Debug, Clone, PartialEq)]
pub struct WaypointFile {
    pub name: String,
    pub repeat: bool,
    pub waypoints: Vec<PayloadState>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct WaypointToml {
    #[serde(default = "default_waypoint_name")]
    name: String,
    #[serde(default)]
    repeat: bool,
    waypoints: Vec<[f64; 3]>,
}

fn default_waypoint_name() -> String {
    "waypoints".into()
}

impl WaypointFile {
    /// Reads a TOML file: `name` (optional), `repeat` (optional, default false) and
    /// `waypoints = [[u_frac, v_frac, area_frac], ...]`, one per control step, in the authors'
    /// normalised image units (u, v within 0..1, area a positive fraction of the image).
    pub fn load(path: &Path) -> Result<Self, WaypointFileError> {
        let text = std::fs::read_to_string(path).map_err(|source| WaypointFileError::Read {
            path: path.to_owned(),
            source,
        })?;
        Self::parse(&text).map_err(|reason| WaypointFileError::Invalid {
            path: path.to_owned(),
            reason,
        })
    }

    pub fn parse(text: &str) -> Result<Self, String> {
        let file: WaypointToml = toml::from_str(text).map_err(|e| e.to_string())?;
        let waypoints = checked_waypoints(&file.waypoints, "waypoints")?;
        if file.name.is_empty() || file.name.len() > 64 {
            return Err("name must have 1 to 64 characters".into());
        }
        Ok(Self {
            name: file.name,
            repeat: file.repeat,
            waypoints,
        })
    }
}

/// The authors' rule for having reached a waypoint: weighted L1 below the tolerance's own
/// (0.244).
pub fn reached(state: &PayloadState, waypoint: &PayloadState) -> bool {
    let tolerance: f64 = (0..3)
        .map(|i| FIRST_WAYPOINT_TOLERANCE[i] / STATE_STD[i])
        .sum();
    weighted_l1(state, waypoint) < tolerance
}

/// The authors' cost: L1 distance weighted by 1/std per axis.
pub fn weighted_l1(a: &PayloadState, b: &PayloadState) -> f64 {
    let (a, b) = (a.to_array(), b.to_array());
    (0..3).map(|i| (a[i] - b[i]).abs() / STATE_STD[i]).sum()
}

/// A time-indexed reference: the first waypoint is held until reached, then one waypoint per
/// control step, lap after lap when `repeat` is set.
#[derive(Debug, Clone)]
pub struct ReferenceFollower {
    waypoints: Vec<PayloadState>,
    repeat: bool,
    started: bool,
    index: usize,
}

impl ReferenceFollower {
    pub fn new(waypoints: Vec<PayloadState>, repeat: bool) -> Self {
        assert!(
            !waypoints.is_empty(),
            "a reference needs at least one waypoint"
        );
        Self {
            waypoints,
            repeat,
            started: false,
            index: 0,
        }
    }

    /// Follows a reference message: with `start_tick` 0 the first waypoint is held until
    /// reached; otherwise waypoint `i` applies at tick `start_tick + i` and the follower joins
    /// at `now_tick` (a moving target sends one waypoint stamped with the current tick). The
    /// last waypoint is held once the list runs out.
    pub fn from_message(reference: &Reference, now_tick: u64) -> Self {
        let mut follower = Self::new(reference.waypoints.clone(), false);
        if reference.start_tick > 0 {
            follower.started = true;
            follower.index = now_tick.saturating_sub(reference.start_tick) as usize;
        }
        follower
    }

    /// A follower already on its path: waypoint `i` is the goal `i` steps from now.
    pub fn started_at(waypoints: Vec<PayloadState>) -> Self {
        let mut follower = Self::new(waypoints, false);
        follower.started = true;
        follower
    }

    pub fn waypoints(&self) -> &[PayloadState] {
        &self.waypoints
    }

    /// On the path with no waypoint left after the current goal (or none left at all).
    pub fn at_last_waypoint(&self) -> bool {
        self.started && !self.repeat && self.index + 1 >= self.waypoints.len()
    }

    pub fn started(&self) -> bool {
        self.started
    }

    pub fn finished(&self) -> bool {
        !self.repeat && self.index >= self.waypoints.len()
    }

    /// The waypoint `ahead` steps from now (0 = the current goal). Until the first waypoint
    /// is reached every goal is the first waypoint: the path's clock has not started.
    pub fn goal(&self, ahead: usize) -> PayloadState {
        if !self.started {
            return self.waypoints[0];
        }
        let n = self.waypoints.len();
        let i = self.index + ahead;
        if self.repeat {
            self.waypoints[i % n]
        } else {
            self.waypoints[i.min(n - 1)]
        }
    }

    /// Called once per control step with the current state; advances the goal.
    pub fn step(&mut self, state: &PayloadState) {
        if !self.started {
            if reached(state, &self.waypoints[0]) {
                self.started = true;
            } else {
                return;
            }
        }
        self.index += 1;
        if self.repeat && self.index >= self.waypoints.len() {
            self.index = 0;
        }
    }
}

/// How a flight tracked a reference, as the planner saw it: the follower replayed over the
/// state observed at each tick, each state compared with the goal the previous tick aimed at.
/// Ticks before the path started, and ticks after a missing observation, are not scored.
/// Returns `(tick, distance)` pairs in the units of `distance`.
pub fn tracking_errors(
    waypoints: Vec<PayloadState>,
    repeat: bool,
    states: &std::collections::BTreeMap<u64, PayloadState>,
    distance: impl Fn(&PayloadState, &PayloadState) -> f64,
) -> Vec<(u64, f64)> {
    let mut follower = ReferenceFollower::new(waypoints, repeat);
    let mut aimed: Option<(u64, PayloadState)> = None;
    let mut out = Vec::new();
    for (&tick, state) in states {
        if let Some((t, goal)) = aimed.take() {
            if t + 1 == tick {
                out.push((tick, distance(state, &goal)));
            }
        }
        if follower.started() && !follower.finished() {
            aimed = Some((tick, follower.goal(0)));
        }
        follower.step(state);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paths_have_the_authors_lengths_and_extents() {
        assert_eq!(PathShape::Circle.waypoints().len(), 50);
        assert_eq!(PathShape::Square.waypoints().len(), 57);
        assert_eq!(PathShape::Figure8.waypoints().len(), 80);
        let f8 = PathShape::Figure8.waypoints();
        let (lo, hi) = f8.iter().fold((f64::MAX, f64::MIN), |(lo, hi), s| {
            (lo.min(s.area_frac), hi.max(s.area_frac))
        });
        // side in [0.0222, 0.0462] -> area 152..654 px² of 640x480.
        assert!(
            (lo * 307200.0 - 152.0).abs() < 2.0 && (hi * 307200.0 - 654.0).abs() < 2.0,
            "{lo} {hi}"
        );
    }

    #[test]
    fn goals_ahead_wait_for_the_path_to_start() {
        let mut f = ReferenceFollower::new(PathShape::Circle.waypoints(), true);
        let w = PathShape::Circle.waypoints();
        assert_eq!(
            f.goal(3),
            w[0],
            "not started: every goal is the first waypoint"
        );
        f.step(&w[0]);
        assert_eq!(f.goal(3), w[4]);
    }

    #[test]
    fn waypoint_files_are_read_and_bad_ones_named() {
        let f = WaypointFile::parse(
            "name = \"line\"\nwaypoints = [[0.4, 0.5, 0.0007], [0.5, 0.5, 0.0007]]",
        )
        .unwrap();
        assert_eq!(f.waypoints.len(), 2);
        assert!(!f.repeat);
        let err = WaypointFile::parse("waypoints = [[0.4, 0.5, 0.0007], [1.5, 0.5, 0.0007]]")
            .unwrap_err();
        assert!(err.contains("waypoints[1]"), "{err}");
        let err = WaypointFile::parse("waypoints = []").unwrap_err();
        assert!(err.contains("0 waypoints"), "{err}");
        let err = WaypointFile::parse("waypoints = [[0.4, nan, 0.0007]]").unwrap_err();
        assert!(err.contains("v_frac"), "{err}");
        assert!(WaypointFile::parse("waypoint = [[0.4, 0.5, 0.0007]]").is_err());
    }

    #[test]
    fn live_references_are_time_indexed_from_their_start_tick() {
        let reference = Reference {
            header: Default::default(),
            path_name: "live".into(),
            start_tick: 10,
            waypoints: PathShape::Circle.waypoints()[..5].to_vec(),
            status: skyhook_msgs::ReferenceStatus::Following,
        };
        let f = ReferenceFollower::from_message(&reference, 12);
        assert!(f.started());
        assert_eq!(f.goal(0), reference.waypoints[2]);
        assert_eq!(
            f.goal(10),
            reference.waypoints[4],
            "the last waypoint is held"
        );
        let held = ReferenceFollower::from_message(
            &Reference {
                start_tick: 0,
                ..reference.clone()
            },
            12,
        );
        assert!(!held.started());
    }

    #[test]
    fn tracking_errors_compare_each_state_with_the_goal_aimed_at() {
        let w = PathShape::Circle.waypoints();
        // Reaches waypoint 0 at tick 2; from then on each state is the goal the previous
        // tick aimed at (waypoint k at tick k + 3), except at tick 5, 0.1 off in u. Tick 8 is
        // missing: the planner hovers and the path's clock pauses, one tick later after it.
        let mut states = std::collections::BTreeMap::new();
        states.insert(0, state(0.1, 0.1, MEAN_AREA_FRAC));
        states.insert(1, state(0.5, 0.1, MEAN_AREA_FRAC));
        states.insert(2, w[0]);
        states.insert(3, w[0]);
        for tick in 4..12u64 {
            let k = match tick {
                8 => continue,
                t if t < 8 => t - 3,
                t => t - 4,
            };
            let mut s = w[k as usize];
            if tick == 5 {
                s.u_frac += 0.1;
            }
            states.insert(tick, s);
        }
        let errors = tracking_errors(w, true, &states, |a, b| (a.u_frac - b.u_frac).abs());
        let ticks: Vec<u64> = errors.iter().map(|e| e.0).collect();
        assert_eq!(
            ticks,
            vec![4, 5, 6, 7, 10, 11],
            "scored once the path has started, never across the gap"
        );
        for (tick, e) in errors {
            let want = if tick == 5 { 0.1 } else { 0.0 };
            assert!((e - want).abs() < 1e-12, "tick {tick}: {e}");
        }
    }

    #[test]
    fn first_waypoint_is_held_until_reached() {
        let mut f = ReferenceFollower::new(PathShape::Circle.waypoints(), false);
        let far = state(0.1, 0.1, MEAN_AREA_FRAC);
        f.step(&far);
        assert!(!f.started());
        assert_eq!(f.goal(0), PathShape::Circle.waypoints()[0]);
        f.step(&PathShape::Circle.waypoints()[0]);
        assert!(f.started());
        assert_eq!(f.goal(0), PathShape::Circle.waypoints()[1]);
    }
}
