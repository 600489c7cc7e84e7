//! The oracle controller, for experiments only: the same CEM as the learned controllers, but
//! candidates are scored by the simulator's own physics with the episode's true parameters
//! (cable length, masses, inner loop), started from the simulator's exact state
//! (`sim/truth`). It is the best this planner could do with a perfect model, and it needs
//! what no real flight has: the scenario and seed of the simulator it flies.
//!
//! The copy is deterministic: the inner loop's drift and noise and the wind's gusts are
//! switched off (a perfect model of the mean dynamics). The inner loop's delay line is
//! rebuilt from the oracle's own last commands, which the drone is tracking when a tick
//! starts, each acting the episode's command latency after its tick as the sim makes it
//! (the oracle knows that latency: it is part of the episode); the height hold starts settled
//! at the drone's height, trimmed for the carried load.

use rand::{Rng, SeedableRng};
use skyhook_msgs::{PayloadState, SimGroundTruth, Velocity3};
use skyhook_physics::camera::PinholeCamera;
use skyhook_physics::dynamics::{CableSystem, Wind};
use skyhook_physics::scenario::Scenario;
use skyhook_physics::world::World;
use skyhook_physics::Vec3;

use crate::mpc::{optimise, CemConfig, Plan, WarmStart};

pub struct OraclePlanner {
    /// The episode's bodies and inner loop, noise off; its state is set from the truth.
    template: CableSystem,
    camera: PinholeCamera,
    payload_radius_m: f64,
    physics_dt_s: f64,
    control_period_s: f64,
    config: CemConfig,
    warm_start: Option<WarmStart>,
    /// The oracle's own recent commands, newest last, as many as can still be in the inner
    /// loop's delay line when a tick starts.
    recent_commands_mps: std::collections::VecDeque<Vec3>,
    /// How many ticks of commands the delay line can hold.
    commands_in_flight: usize,
    /// The episode's median command latency: the oracle plans as if each tick's command acted
    /// this long after the tick. The lab draws every tick's own latency about it; the oracle
    /// knows the median and not the draws, as it knows the wind's mean and not its gusts.
    command_latency_s: f64,
    /// How far an observation lags its tick: the camera's capture latency with the mean of
    /// its per-frame jitter (the state a planner's tick sees shows the payload this long
    /// before the tick).
    observation_lag_s: f64,
}

impl OraclePlanner {
    /// An oracle for the episode `scenario` draws (the sim's scenario, seed and cable).
    pub fn new(scenario: &Scenario, config: CemConfig) -> Result<Self, String> {
        config.check(1)?;
        let world = World::new(scenario);
        let mut template = world.system().clone();
        template.inner_loop.params.drift_std_mps = 0.0;
        template.inner_loop.params.velocity_noise_std_mps = 0.0;
        template.wind = Wind::new(template.wind.mean_mps, 0.0, 1.0);
        let payload_radius_m = world
            .payloads()
            .first()
            .map(|p| p.radius_m)
            .ok_or("the scenario has no payload for the oracle to track")?;
        let control_period_s = 1.0 / scenario.physics.control_rate_hz;
        let loop_params = &template.inner_loop.params;
        let longest_delay_s = loop_params
            .horizontal
            .transport_delay_s
            .max(loop_params.vertical.transport_delay_s);
        let command_latency_s = world.params.command_latency_s;
        // A command sent j ticks ago still acts (or is about to) while j·T ≤ latency + delay + T.
        let commands_in_flight =
            ((command_latency_s + longest_delay_s) / control_period_s).floor() as usize + 1;
        Ok(Self {
            template,
            camera: world.camera.clone(),
            payload_radius_m,
            physics_dt_s: world.dt_s(),
            control_period_s,
            config,
            warm_start: None,
            recent_commands_mps: std::collections::VecDeque::new(),
            commands_in_flight,
            command_latency_s,
            observation_lag_s: world.frame_latency_s(0.5),
        })
    }

    pub fn config(&self) -> &CemConfig {
        &self.config
    }

    /// Starts the next plan from `sequence` shifted by a step, as if this oracle had chosen
    /// it (the plan audit starts its oracles where the audited controller's CEM starts).
    pub fn warm_start_from(&mut self, sequence: &[[f64; 3]]) {
        self.warm_start = Some(WarmStart::from_sequence(sequence));
    }

    /// Forgets the warm start, keeping the delay line (a tick the audited controller did not
    /// plan).
    pub fn forget_warm_start(&mut self) {
        self.warm_start = None;
    }

    pub fn reset(&mut self) {
        self.warm_start = None;
        self.recent_commands_mps.clear();
    }

    /// How far an observation lags its tick, s: the camera's capture latency with the mean of
    /// its per-frame jitter.
    pub fn observation_lag_s(&self) -> f64 {
        self.observation_lag_s
    }

    /// The payload states a sequence of commands leads to from `truth`, one per control step
    /// (`None` where the payload leaves the view).
    pub fn rollout(
        &self,
        truth: &SimGroundTruth,
        actions: &[[f64; 3]],
    ) -> Vec<Option<PayloadState>> {
        self.rollout_sampled(truth, actions, 0.0)
    }

    /// The payload states a sequence of commands leads to from `truth` as the camera would
    /// show them: the state of step `k` is the projection [`Self::observation_lag_s`] before
    /// the end of control step `k` (what the learned models predict: the observation of the
    /// frame at tick `t + k + 1`). A lag beyond a control period is taken as one period (the
    /// rollout starts at the tick and cannot look back).
    pub fn rollout_observed(
        &self,
        truth: &SimGroundTruth,
        actions: &[[f64; 3]],
    ) -> Vec<Option<PayloadState>> {
        self.rollout_sampled(
            truth,
            actions,
            self.observation_lag_s.min(self.control_period_s),
        )
    }

    /// The rollout, each step's projection taken `lag_s` (≤ one period) before its end.
    fn rollout_sampled(
        &self,
        truth: &SimGroundTruth,
        actions: &[[f64; 3]],
        lag_s: f64,
    ) -> Vec<Option<PayloadState>> {
        let mut system = self.template.clone();
        system.set_state(
            Vec3::from(truth.drone_position_m),
            Vec3::from(truth.drone_velocity_mps),
            Vec3::from(truth.payload_position_m),
            Vec3::from(truth.payload_velocity_mps),
        );
        system
            .inner_loop
            .engage_height_hold(truth.drone_position_m[2], truth.drone_velocity_mps[2]);
        // The delay line as the drone has it at the tick: the oracle's last commands, one
        // control period apart, the newest from the tick before, each reaching the drone the
        // command latency after its tick.
        let latency_s = self.command_latency_s;
        let history: Vec<(f64, Vec3)> = self
            .recent_commands_mps
            .iter()
            .rev()
            .enumerate()
            .map(|(j, &v)| (latency_s - ((j + 1) as f64) * self.control_period_s, v))
            .rev()
            .collect();
        system.inner_loop.clear();
        system.inner_loop.replay(0.0, &history);
        // Unused with the noise off; `step` wants one.
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
        let substeps = (self.control_period_s / self.physics_dt_s).round().max(1.0) as usize;
        let mut now_s = 0.0;
        let mut tick_s = 0.0;
        actions
            .iter()
            .map(|a| {
                system
                    .inner_loop
                    .command(tick_s + latency_s, Vec3::from(*a));
                tick_s += self.control_period_s;
                // The substep nearest `lag_s` before the step's end (the last one for no lag).
                let sample_at_s = tick_s - lag_s - 0.5 * self.physics_dt_s;
                let mut sampled = None;
                for _ in 0..substeps {
                    now_s += self.physics_dt_s;
                    system.step(now_s, self.physics_dt_s, &mut rng);
                    if sampled.is_none() && now_s >= sample_at_s {
                        sampled = Some(
                            self.camera
                                .payload_projection(system.bob_position_m(), self.payload_radius_m),
                        );
                    }
                }
                let p = sampled.unwrap_or_else(|| {
                    self.camera
                        .payload_projection(system.bob_position_m(), self.payload_radius_m)
                });
                p.in_view.then_some(p.state)
            })
            .collect()
    }

    /// Plans from the simulator's exact state toward `goals` (one per horizon step), and
    /// takes the plan's first command as sent (it joins the delay line the next tick's
    /// rollouts replay).
    pub fn plan(
        &mut self,
        truth: &SimGroundTruth,
        goals: &[PayloadState],
        rng: &mut impl Rng,
    ) -> Result<Plan, String> {
        let plan = self.propose(truth, goals, rng)?;
        self.commanded(plan.action);
        Ok(plan)
    }

    /// The command the drone was sent this tick, whoever chose it: the next tick's rollouts
    /// replay it in the delay line. [`Self::plan`] records its own; a planner that only
    /// [`Self::propose`]s (the plan audit) records what was really sent.
    pub fn commanded(&mut self, velocity: Velocity3) {
        self.recent_commands_mps.push_back(Vec3::new(
            velocity.x_mps,
            velocity.y_mps,
            velocity.z_mps,
        ));
        while self.recent_commands_mps.len() > self.commands_in_flight {
            self.recent_commands_mps.pop_front();
        }
    }

    /// The plan [`Self::plan`] would make, without taking its command as sent.
    pub fn propose(
        &mut self,
        truth: &SimGroundTruth,
        goals: &[PayloadState],
        rng: &mut impl Rng,
    ) -> Result<Plan, String> {
        let h = self.config.horizon;
        if goals.len() != h {
            return Err(format!("{} goals for a horizon of {h}", goals.len()));
        }
        let config = self.config.clone();
        let mut warm_start = self.warm_start.take();
        let this = &*self;
        let plan = optimise(&config, &mut warm_start, rng, |candidates, cost| {
            for (cand, c) in cost.iter_mut().enumerate() {
                let states = this.rollout(truth, &candidates[cand * h..(cand + 1) * h]);
                *c = states
                    .iter()
                    .zip(goals)
                    .map(|(s, g)| match s {
                        Some(s) => config.cost.of(s, g),
                        None => config.cost.out_of_view(),
                    })
                    .sum();
            }
            Ok::<(), String>(())
        })?;
        self.warm_start = warm_start;
        let mut plan = plan;
        // What the physics does with the chosen sequence, up to where the payload leaves the
        // view (before this tick's command joins the delay line the rollout replays).
        plan.predicted = self
            .rollout(truth, &plan.sequence)
            .into_iter()
            .map_while(|s| s)
            .collect();
        Ok(plan)
    }
}
