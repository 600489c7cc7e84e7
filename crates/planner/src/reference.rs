//! Reference paths as the authors define them, in normalised image units (u/W, v/H, area/(W·H)),
//! one waypoint per control step (`tello_pendulum_controller.py`, `mpc_utils.py`).

use skyhook_msgs::PayloadState;

/// The authors' normalisation statistics of the state (u, v, area fraction).
pub const STATE_STD: [f64; 3] = [0.14432168, 0.13761707, 0.00088461];
/// Tolerance for reaching the first waypoint, per axis (6.4 px, 4.8 px, 27.6 px²).
pub const FIRST_WAYPOINT_TOLERANCE: [f64; 3] = [0.01, 0.01, 0.00009];
/// Mean area fraction of the authors' data: the circle's and square's fixed size.
pub const MEAN_AREA_FRAC: f64 = 0.0007459;

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, serde::Deserialize)]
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

    pub fn started(&self) -> bool {
        self.started
    }

    pub fn finished(&self) -> bool {
        !self.repeat && self.index >= self.waypoints.len()
    }

    /// The waypoint `ahead` steps from now (0 = the current goal).
    pub fn goal(&self, ahead: usize) -> PayloadState {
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
            // The authors' rule: cost below the tolerance's own weighted L1 (0.244).
            let tolerance: f64 = (0..3)
                .map(|i| FIRST_WAYPOINT_TOLERANCE[i] / STATE_STD[i])
                .sum();
            if weighted_l1(state, &self.waypoints[0]) < tolerance {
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
