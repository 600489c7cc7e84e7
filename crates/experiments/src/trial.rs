//! What one trial is: the method flown, the course the payload is asked to follow, the cable,
//! the seed, and the files its nodes are started with. Plain data: flying it is
//! [`crate::flight`] (paths, waypoints, a moving target) or [`crate::mission`] (the pick-up).

use std::path::PathBuf;

use serde::{Deserialize, Serialize};
use skyhook_msgs::PayloadState;
use skyhook_planner::reference::PathShape;

use crate::task::PickupTask;

/// The methods of the paper's Table I, and the oracle as the limit.
#[derive(
    Debug,
    Clone,
    Copy,
    PartialEq,
    Eq,
    Hash,
    PartialOrd,
    Ord,
    Serialize,
    Deserialize,
    clap::ValueEnum,
)]
#[serde(rename_all = "kebab-case")]
pub enum Method {
    Latent,
    /// The latent model with z held at the prior N(0, I): the same controller without
    /// adaptation, which the quick check requires latent to beat.
    LatentPrior,
    Known,
    Mbrl,
    History,
    Pid,
    Oracle,
}

impl Method {
    pub fn name(self) -> &'static str {
        match self {
            Method::Latent => "latent",
            Method::LatentPrior => "latent-prior",
            Method::Known => "known",
            Method::Mbrl => "mbrl",
            Method::History => "history",
            Method::Pid => "pid",
            Method::Oracle => "oracle",
        }
    }

    /// The row label the paper uses.
    pub fn label(self) -> &'static str {
        match self {
            Method::Latent => "Ours (unknown variable)",
            Method::LatentPrior => "Ours, z held at the prior (no adaptation)",
            Method::Known => "Ours (known variable)",
            Method::Mbrl => "MBRL",
            Method::History => "MBRL with history",
            Method::Pid => "PID controller",
            Method::Oracle => "Oracle (CEM on the simulator)",
        }
    }

    /// The model variant it plans with, if it learns one.
    pub fn variant(self) -> Option<skyhook_model::Variant> {
        use skyhook_model::Variant;
        match self {
            Method::Latent | Method::LatentPrior => Some(Variant::Latent),
            Method::Known => Some(Variant::Known),
            Method::Mbrl => Some(Variant::Mbrl),
            Method::History => Some(Variant::History),
            Method::Pid | Method::Oracle => None,
        }
    }

    /// Whether the adapter infers its dynamics variable during the flight.
    pub fn adapts(self) -> bool {
        matches!(self, Method::Latent | Method::Known)
    }

    /// The method whose checkpoint this one flies (itself, or latent for latent-prior).
    pub fn model_owner(self) -> Method {
        match self {
            Method::LatentPrior => Method::Latent,
            m => m,
        }
    }

    /// The planner's `--controller` for this method.
    pub fn controller(self) -> skyhook_planner::command_line::ControllerKind {
        use skyhook_planner::command_line::ControllerKind;
        match self {
            Method::Latent | Method::LatentPrior => ControllerKind::Latent,
            Method::Known => ControllerKind::Known,
            Method::Mbrl => ControllerKind::Mbrl,
            Method::History => ControllerKind::History,
            Method::Pid => ControllerKind::Pid,
            Method::Oracle => ControllerKind::Oracle,
        }
    }
}

/// A deliberate break of the adapting methods, to show that a check notices when adaptation
/// does not work (the quick check's negative controls).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum Sabotage {
    /// The adapter infers the posterior as usual, but the planner plans with z held at the
    /// prior (`skyhook-planner --posterior prior`): inference works, control ignores it.
    PosteriorAtPrior,
    /// No adapter at all: the planner waits for a posterior that never comes, then flies on
    /// the prior, as after an adapter crash at the start.
    AdapterDead,
}

/// What the payload is asked to follow.
#[derive(Debug, Clone)]
pub enum Course {
    /// One of the paper's paths, flown once from the moment its first waypoint is reached.
    Path(PathShape),
    /// Waypoints one per control step, given to the planner as a waypoint file.
    Waypoints {
        name: String,
        waypoints: Vec<PayloadState>,
    },
    /// A target that moves whatever the payload does: `positions[k]` at tick `k`, the last held
    /// after. This process publishes where it is on `reference/set` every tick, so the planner
    /// knows only where it is now, not where it will go.
    MovingTarget {
        name: String,
        positions: Vec<PayloadState>,
    },
    /// The pick-up task, flown by the planner as a mission ([`crate::mission`]).
    Mission(Box<PickupTask>),
}

impl Course {
    pub fn name(&self) -> &str {
        match self {
            Course::Path(p) => p.name(),
            Course::Waypoints { name, .. } | Course::MovingTarget { name, .. } => name,
            Course::Mission(_) => "pickup",
        }
    }

    pub fn waypoints(&self) -> Vec<PayloadState> {
        match self {
            Course::Path(p) => p.waypoints(),
            Course::Waypoints { waypoints, .. } => waypoints.clone(),
            Course::MovingTarget { positions, .. } => positions.clone(),
            Course::Mission(task) => task.waypoints(),
        }
    }

    /// The paper's path this is, if it is one.
    pub fn shape(&self) -> Option<PathShape> {
        match self {
            Course::Path(p) => Some(*p),
            _ => None,
        }
    }
}

/// What to fly.
#[derive(Debug, Clone)]
pub struct FlightSpec {
    pub method: Method,
    pub course: Course,
    pub cable_length_m: f64,
    /// Seed of the episode (initial state, drift, noise) and of the nodes' sampling.
    pub seed: u64,
    /// Checkpoint, for the learned methods.
    pub model: Option<PathBuf>,
    /// CEM settings file for the planners that plan (the paper's when `None`).
    pub cem: Option<PathBuf>,
    /// Control ticks allowed for reaching the path's first waypoint.
    pub lead_in_ticks: u64,
    /// Scenario file for the sim (the built-in default when `None`).
    pub scenario: Option<PathBuf>,
    /// PID gains file for the PID baseline (its built-in gains when `None`).
    pub pid: Option<PathBuf>,
    /// Break the adapting methods on purpose (`None`: fly as shipped).
    pub sabotage: Option<Sabotage>,
    /// Appended to the adapter's command line (an ablation; empty: as shipped).
    pub adapter_args: Vec<String>,
    /// Audit the planner's plans on the simulator's physics ([`FlightSpec::audit_file`]).
    pub audit: bool,
    /// Node logs go here.
    pub log: PathBuf,
}

impl FlightSpec {
    /// Where the planner writes its plan audit (`audit`): beside the flight's record.
    pub fn audit_file(&self) -> PathBuf {
        self.log.with_extension("audit.jsonl")
    }

    /// Whether this flight's planner is audited: asked for, and a planner that plans.
    pub fn audited(&self) -> bool {
        self.audit && self.method != Method::Pid
    }
}
