//! The trait every controller implements, what a tick gives it and what it answers.

use skyhook_model::Posterior;
use skyhook_msgs::{HistoryStep, PayloadState, SimGroundTruth, Velocity3};

use crate::reference::ReferenceFollower;

/// The goals a tick aimed at and the path its controller expects, as [`skyhook_msgs::PlanPreview`] carries
/// them.
#[derive(Debug, Clone, PartialEq)]
pub struct Horizon {
    /// The state planned from.
    pub state: PayloadState,
    /// `goals[0]` is this tick's goal; the model and oracle controllers give their horizon's.
    pub goals: Vec<PayloadState>,
    /// `predicted[k]`: the state `k + 1` steps ahead; empty for PID and random.
    pub predicted: Vec<PayloadState>,
    /// The command sequence the plan chose, `[x, y, z]` m/s per horizon step (its first is
    /// the tick's velocity); empty for PID and random. Not on the bus: the plan audit
    /// (`crate::audit`) replays it on the simulator.
    pub sequence: Vec<[f64; 3]>,
}

/// What a tick gives its controller: a fresh valid state and what is known around it.
pub struct TickInput<'a> {
    pub tick: u64,
    pub state: PayloadState,
    /// The control period, s.
    pub dt_s: f64,
    /// The reference (or the mission's leg) being followed; `goal(0)` is this tick's goal.
    pub follower: &'a ReferenceFollower,
    /// The steps before this one, newest first, as the transitions carry them.
    pub history: &'a [HistoryStep],
    /// The adapter's newest posterior, if one came.
    pub posterior: Option<&'a Posterior>,
    /// The simulator's exact state at this tick, if the controller needs it and it came.
    pub truth: Option<&'a SimGroundTruth>,
}

/// A controller's answer for one tick.
#[derive(Debug, Clone)]
pub struct ControlOutput {
    pub velocity: Velocity3,
    /// The goals it aimed at and the path it expects (for people watching).
    pub horizon: Horizon,
    /// The posterior it planned with (a model with a dynamics variable), for the status line.
    pub posterior: Option<Posterior>,
}

impl ControlOutput {
    /// `velocity` toward this tick's goal alone, with no prediction (PID, random, a failed
    /// plan).
    pub fn toward_goal(input: &TickInput, velocity: Velocity3) -> Self {
        Self {
            velocity,
            horizon: Horizon {
                state: input.state,
                goals: vec![input.follower.goal(0)],
                predicted: Vec::new(),
                sequence: Vec::new(),
            },
            posterior: None,
        }
    }

    /// A plan's first action, aimed at `goals`, with the path the plan expects.
    pub fn planned(input: &TickInput, goals: Vec<PayloadState>, plan: crate::mpc::Plan) -> Self {
        let mut output = Self::toward_goal(input, plan.action);
        let horizon = &mut output.horizon;
        (horizon.goals, horizon.predicted, horizon.sequence) =
            (goals, plan.predicted, plan.sequence);
        output
    }
}

/// One way of turning a tick's state into a velocity.
pub trait Control: Send {
    /// The velocity for `input`'s fresh state.
    fn command(&mut self, input: &TickInput) -> ControlOutput;

    /// No fresh valid observation this tick: forget what depends on the last one and say
    /// what it flies meanwhile, if anything (the data-collection pilot's search); `None`: it
    /// has nothing to fly, and the drone hovers unless the failsafe flies it.
    fn lost_sight(&mut self) -> Option<Velocity3> {
        self.forget_plan();
        None
    }

    /// The reference changed: forget the plan carried over from the last tick (warm start).
    fn forget_plan(&mut self) {}

    /// The dimension of z a posterior must have to be used (model controllers only).
    fn dynamics_variable_dim(&self) -> Option<usize> {
        None
    }

    /// Whether ticks should wait for the adapter's posterior (simulation time).
    fn follows_adapter(&self) -> bool {
        false
    }

    /// Whether ticks need the simulator's exact state.
    fn needs_truth(&self) -> bool {
        false
    }

    /// Whether it looks for a lost payload itself (then the failsafe stays off).
    fn searches(&self) -> bool {
        false
    }

    /// The earlier steps it conditions on (transitions carry at least as many).
    fn history_steps(&self) -> usize {
        0
    }
}

/// The next `horizon` goals of the reference.
pub(super) fn goals_ahead(follower: &ReferenceFollower, horizon: usize) -> Vec<PayloadState> {
    (0..horizon).map(|k| follower.goal(k)).collect()
}

/// One random stream per tick: the same episode plans the same way.
pub(super) fn tick_rng(seed: u64, tick: u64) -> rand_chacha::ChaCha8Rng {
    use rand::SeedableRng;
    rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ tick.wrapping_mul(0x9e37_79b9_7f4a_7c15))
}
