//! The `sim` node: the simulated drone and camera on the bus, on the same keys as
//! `tello-bridge` and a real camera.
//!
//! Wall-clock mode: physics follows real time, frames go out at the camera's rate, commands
//! apply when they arrive.
//!
//! Simulation-time mode (lockstep): the sim owns time. At control tick k it renders the frame
//! of instant t_k, publishes it and the clock, and waits for the velocity command stamped k;
//! then it flies [t_k, t_k+1), the previous command until the episode's command latency has
//! passed (the deployment's compute and bus, which lockstep would otherwise give for free) and
//! that command after, publishing the frames in between. The camera is
//! triggered on a grid aligned with the ticks, `round(rate × period)` frames per tick (8 at
//! 30 Hz and 4 Hz, so 32 frames/s of simulated time), so the frame at t_k exists exactly. If no
//! command comes within a few typical answer times (0.1–1 s of wall time,
//! [`skyhook_bus::lockstep`]), the tick's frame and clock are published again: a message lost
//! on the way, or a node that joined late or restarted, is caught up, and vision and the
//! planner answer a repeat with what they already worked out. After `command_timeout` the
//! episode fails loudly.

use std::time::Duration;

use anyhow::{bail, Context};
use skyhook_bus::{
    unix_time_ns, Bus, CommandGate, Delivery, DroneFix, Envelope, EnvelopeGuard, Publisher,
    ResendTimer,
};
use skyhook_msgs::keys::{
    CAMERA_FRAME, CLOCK, CMD_FLIGHT, CMD_VEL, SIM_CAMERA, SIM_PHASE, SIM_TRUTH, TELEMETRY,
};
use skyhook_msgs::*;

use crate::tello_peer::{SdkCommand, TelloPeer, TelloPeerConfig, TelloState};
use skyhook_physics::camera::Renderer;
use skyhook_physics::scenario::Scenario;
use skyhook_physics::world::FlightState;
use skyhook_physics::world::{World, WorldEvent};
use skyhook_physics::Vec3;

/// Options of the sim node beyond the scenario.
#[derive(Debug, Clone)]
pub struct SimNodeOptions {
    /// Stop after this many control ticks (simulation-time mode); run forever if `None`.
    pub ticks: Option<u64>,
    /// Simulation-time mode: how long to wait for a tick's command before failing.
    pub command_timeout: Duration,
    /// Present the drone as a Tello on UDP (wall-clock mode only). The SDK is then the only
    /// way to command it, as with the real drone: bus commands are ignored.
    pub tello_peer: Option<TelloPeerConfig>,
    /// The flight envelope bus commands pass before the inner loop, as on `tello-bridge`
    /// (with the Tello SDK peer it is the bridge's to apply: a Tello has none).
    pub envelope: Envelope,
}

impl Default for SimNodeOptions {
    fn default() -> Self {
        Self {
            ticks: None,
            command_timeout: Duration::from_secs(30),
            tello_peer: None,
            envelope: Envelope::default(),
        }
    }
}

/// Tello's advertised flight time, used to drain the simulated battery.
const FLIGHT_TIME_S: f64 = 13.0 * 60.0;
/// Telemetry rate, like the Tello's state stream.
const TELEMETRY_PERIOD_S: f64 = 0.1;
/// How often the camera's pose is published for viewers that join late (`sim/camera`).
const CAMERA_PERIOD_S: f64 = 1.0;
/// Simulation time: a tick's frame and clock are published again when its command has not come
/// within a few typical answer times ([`ResendTimer`]), never sooner than this...
const RESEND_FLOOR: Duration = Duration::from_millis(100);
/// ...nor later than this (the wait before the first answers, while nodes load their models).
const RESEND_CEILING: Duration = Duration::from_secs(1);

struct Outputs {
    frame: Publisher<CameraFrame>,
    truth: Publisher<SimGroundTruth>,
    telemetry: Publisher<Telemetry>,
    clock: Publisher<Clock>,
    phase: Publisher<PhaseEvent>,
    camera: Publisher<SimCamera>,
}

pub struct SimNode {
    bus: Bus,
    world: World,
    renderer: Renderer,
    outputs: Outputs,
    commands: skyhook_bus::TypedSubscriber<VelocityCommand>,
    flight: skyhook_bus::TypedSubscriber<FlightCommand>,
    gate: CommandGate,
    envelope: EnvelopeGuard,
    /// The velocity command of the tick in flight (simulation time), passed through the
    /// envelope again at every frame.
    tick_velocity: Velocity3,
    /// When to resend a tick's frame and clock (simulation time).
    resend: ResendTimer,
    /// Whether a live velocity command was in force at the last frame (wall clock).
    commanded: bool,
    options: SimNodeOptions,
    control_period_s: f64,
    frame_period_s: f64,
    noise_seed: u64,
    frames_rendered: u64,
    next_telemetry_s: f64,
    /// When `sim/camera` is next due, simulation time.
    next_camera_s: f64,
    flight_time_s: f64,
    sdk: Option<SdkSide>,
    /// Flight commands taken but not yet acted on (simulation time: until the tick's latency
    /// has passed).
    flight_actions: Vec<FlightAction>,
}

/// The Tello SDK peer and what it is waiting to answer.
struct SdkSide {
    peer: TelloPeer,
    last_command_s: f64,
    next_state_s: f64,
    /// `takeoff` and `land` are answered when the manoeuvre is over, as on the drone.
    pending: Option<(FlightState, std::net::SocketAddr)>,
}

/// The episode's drawn parameters, in the log.
fn log_episode(world: &World, scenario: &Scenario) {
    let p = &world.params;
    tracing::info!(
        cable_length_m = p.bodies.cable_length_m,
        drone_mass_kg = p.bodies.drone_mass_kg,
        payload_masses_kg = ?p.payload_masses_kg,
        horizontal_time_constant_s = p.inner_loop.horizontal.time_constant_s,
        horizontal_delay_s = p.inner_loop.horizontal.transport_delay_s,
        horizontal_speed_per_rc_unit_mps = p.inner_loop.horizontal.speed_per_rc_unit_mps,
        vertical_time_constant_s = p.inner_loop.vertical.time_constant_s,
        vertical_delay_s = p.inner_loop.vertical.transport_delay_s,
        camera_latency_s = p.camera.latency_s.value(),
        command_latency_s = p.command_latency_s,
        command_latency_tick_log_std = p.command_latency_tick_log_std,
        vertical_hold = ?p.inner_loop.vertical_hold,
        seed = scenario.seed,
        drone_seed = scenario.drone_seed,
        camera_seed = scenario.camera_seed,
        "episode parameters"
    );
}

impl SdkSide {
    /// The Tello SDK peer bound where `config` says, taking the drone's commands instead of
    /// the bus's velocity commands.
    async fn bind(config: &TelloPeerConfig) -> anyhow::Result<Self> {
        let peer = TelloPeer::bind(config.clone())
            .await
            .with_context(|| format!("binding the Tello SDK peer on {}", config.command_addr))?;
        tracing::info!(addr = %peer.local_addr()?, "Tello SDK peer listening; bus velocity commands are ignored");
        Ok(Self {
            peer,
            last_command_s: 0.0,
            next_state_s: 0.0,
            pending: None,
        })
    }
}

impl SimNode {
    pub async fn new(
        bus: Bus,
        scenario: &Scenario,
        options: SimNodeOptions,
    ) -> anyhow::Result<Self> {
        let mut world = World::new(scenario);
        let renderer = world.renderer().context("setting up the camera renderer")?;
        let lockstep = bus.clock().mode() == skyhook_bus::ClockMode::Sim;
        let frame = if lockstep {
            bus.publisher(CAMERA_FRAME).await?
        } else {
            bus.lossy_publisher(CAMERA_FRAME).await?
        };
        let outputs = Outputs {
            frame,
            truth: bus.publisher(SIM_TRUTH).await?,
            telemetry: bus.lossy_publisher(TELEMETRY).await?,
            clock: bus.publisher(CLOCK).await?,
            phase: bus.publisher(SIM_PHASE).await?,
            camera: bus.publisher(SIM_CAMERA).await?,
        };
        let commands = bus.subscriber(CMD_VEL, Delivery::FIFO).await?;
        let flight = bus.subscriber(CMD_FLIGHT, Delivery::FIFO).await?;
        let control_period_s = 1.0 / scenario.physics.control_rate_hz;
        let frame_period_s = if lockstep {
            let per_tick = (scenario.camera.frame_rate_hz * control_period_s)
                .round()
                .max(1.0);
            control_period_s / per_tick
        } else {
            1.0 / scenario.camera.frame_rate_hz
        };
        log_episode(&world, scenario);
        let sdk = match &options.tello_peer {
            Some(config) => {
                anyhow::ensure!(!lockstep, "the Tello SDK peer runs on the wall clock only");
                Some(SdkSide::bind(config).await?)
            }
            None => None,
        };
        Ok(Self {
            sdk,
            bus,
            world,
            renderer,
            outputs,
            commands,
            flight,
            gate: CommandGate::new(),
            envelope: EnvelopeGuard::new(options.envelope),
            tick_velocity: Velocity3::ZERO,
            resend: ResendTimer::new(RESEND_FLOOR, RESEND_CEILING),
            commanded: false,
            options,
            control_period_s,
            frame_period_s,
            noise_seed: scenario.seed,
            frames_rendered: 0,
            next_telemetry_s: 0.0,
            next_camera_s: 0.0,
            flight_time_s: 0.0,
            flight_actions: Vec::new(),
        })
    }

    fn tick_of(&self, t_s: f64) -> u64 {
        (t_s / self.control_period_s + 1e-9).floor() as u64
    }

    /// Runs until `shutdown` resolves (or the tick budget is spent), then leaves the bus.
    pub async fn run(
        mut self,
        shutdown: impl std::future::Future<Output = ()>,
    ) -> anyhow::Result<()> {
        let result = match self.bus.clock().mode() {
            skyhook_bus::ClockMode::Wall => {
                tokio::select! {
                    r = self.run_wall_clock() => r,
                    _ = shutdown => Ok(()),
                }
            }
            skyhook_bus::ClockMode::Sim => {
                tokio::select! {
                    r = self.run_lockstep() => r,
                    _ = shutdown => Ok(()),
                }
            }
        };
        self.bus.close().await;
        result
    }

    async fn run_wall_clock(&mut self) -> anyhow::Result<()> {
        let clock = self.bus.clock().clone();
        let mut next_frame_s = 0.0;
        loop {
            clock.sleep_until_ns((next_frame_s * 1e9) as u64).await;
            let now_s = clock.now_s();
            if self.sdk.is_some() {
                self.serve_sdk(now_s).await?;
                // As on the real drone, only the SDK commands it.
                while self.commands.try_recv().is_some() {}
                while self.flight.try_recv().is_some() {}
            } else {
                self.take_flight_commands().await?;
                while let Some(r) = self.commands.try_recv() {
                    self.gate.offer_or_warn(r.message, &clock);
                }
                // Physics runs to now in steps; the gate is re-read at every frame, so a
                // command stops acting within one frame period of its expiry.
                let live = self.gate.live(&clock).is_some();
                if self.commanded && !live {
                    tracing::warn!(
                        "the velocity command expired (its time-to-live ran out): hovering"
                    );
                } else if !self.commanded && live {
                    tracing::info!("velocity commands are live again");
                }
                self.commanded = live;
                let velocity = self.gate.velocity(&clock);
                self.fly(velocity);
            }
            let events = self.world.advance_to(now_s);
            self.publish_events(&events, self.tick_of(now_s)).await?;
            self.publish_frame(self.tick_of(now_s)).await?;
            self.publish_telemetry_if_due().await?;
            next_frame_s += self.frame_period_s;
            if next_frame_s < now_s - 1.0 {
                tracing::warn!(
                    "fell {:.2} s behind real time; skipping ahead",
                    now_s - next_frame_s
                );
                next_frame_s = now_s;
            }
        }
    }

    async fn run_lockstep(&mut self) -> anyhow::Result<()> {
        let clock = self.bus.clock().clone();
        let frames_per_tick = (self.control_period_s / self.frame_period_s).round() as u64;
        let mut tick = 0u64;
        loop {
            if self.options.ticks.is_some_and(|n| tick >= n) {
                tracing::info!(tick, "tick budget spent");
                return Ok(());
            }
            let t_k = tick as f64 * self.control_period_s;
            clock.advance_to_ns((t_k * 1e9).round() as u64);
            let frame_stamp = clock.stamp();
            let frame_message = self.render_frame(tick)?;
            let truth = self.truth(tick);
            self.send_frame(frame_message.clone(), truth.clone(), frame_stamp)
                .await?;
            self.send_clock(tick).await?;
            self.publish_telemetry_if_due().await?;

            let command = self
                .await_command(tick, frame_message, truth, frame_stamp)
                .await?;
            // A flight command sent before this tick's velocity (a mission's release) is in
            // by now: it acts in this tick with the velocity, whichever of the two was read
            // first.
            self.take_flight_commands_at(tick).await?;
            // The tick's commands reach the drone the deployment's latency after the
            // observation they were planned on (this tick's draw about the episode's
            // `command_latency_s`); the previous tick's velocity flies until then.
            let mut pending = Some((t_k + self.world.next_command_latency_s(), command));
            for j in 1..=frames_per_tick {
                let t = t_k + j as f64 * self.frame_period_s;
                if let Some((at_s, command)) = pending.filter(|(at_s, _)| *at_s < t - 1e-9) {
                    let events = self.world.advance_to(at_s);
                    self.publish_events(&events, tick).await?;
                    self.act_on_flight_commands(tick).await?;
                    self.tick_velocity = command;
                    self.fly(command);
                    pending = None;
                }
                let events = self.world.advance_to(t);
                if j == frames_per_tick {
                    // The next tick's instant: its frame goes out with the next tick.
                    self.publish_events(&events, tick).await?;
                    break;
                }
                clock.advance_to_ns((t * 1e9).round() as u64);
                // The envelope looks at the drone at every frame, as the bridge does at every rc.
                self.fly(self.tick_velocity);
                self.publish_events(&events, tick).await?;
                self.publish_frame(tick).await?;
                self.publish_telemetry_if_due().await?;
            }
            tick += 1;
        }
    }

    /// Waits for the command of `tick`, resending the tick's frame and clock while none comes.
    async fn await_command(
        &mut self,
        tick: u64,
        frame: CameraFrame,
        truth: SimGroundTruth,
        stamp: Stamp,
    ) -> anyhow::Result<Velocity3> {
        let clock = self.bus.clock().clone();
        let started = std::time::Instant::now();
        loop {
            tokio::select! {
                received = self.commands.recv_timeout(self.resend.interval()) => {
                    match received {
                        Some(r) if r.message.tick == tick => {
                            let from_commander = self.gate.commander(&clock).is_none_or(|c| c == r.message.sender);
                            if self.gate.offer_or_warn(r.message, &clock) {
                                self.resend.answered(started.elapsed());
                                return Ok(self.gate.velocity(&clock));
                            }
                            // Another sender's command for this tick: refused; the tick
                            // still waits for its commander's. The commander's own refused
                            // (stale) command: hover.
                            if from_commander {
                                self.resend.answered(started.elapsed());
                                return Ok(Velocity3::ZERO);
                            }
                        }
                        Some(r) => tracing::debug!(tick, got = r.message.tick, "command for another tick ignored"),
                        None => {
                            if started.elapsed() > self.options.command_timeout {
                                bail!(
                                    "no velocity command for tick {tick} within {:?}: is the planner running on drone `{}`?",
                                    self.options.command_timeout,
                                    self.bus.drone()
                                );
                            }
                            tracing::debug!(tick, "no command yet; publishing the tick's frame and clock again");
                            self.send_frame(frame.clone(), truth.clone(), stamp).await?;
                            self.send_clock(tick).await?;
                        }
                    }
                }
                flight = self.flight.recv() => {
                    if let Some(f) = flight {
                        self.handle_flight(f.message, tick).await?;
                    }
                }
            }
        }
    }

    /// Handles the SDK side: commands, deferred replies, the watchdog, the state string.
    async fn serve_sdk(&mut self, now_s: f64) -> anyhow::Result<()> {
        let Some(mut sdk) = self.sdk.take() else {
            return Ok(());
        };
        while let Some(request) = sdk.peer.try_next() {
            sdk.last_command_s = now_s;
            let from = request.from;
            if request.command == SdkCommand::Command {
                sdk.peer.enter_sdk_mode(from);
                sdk.peer.reply(from, "ok");
                continue;
            }
            if !sdk.peer.in_sdk_mode() {
                // The drone ignores everything before `command`.
                continue;
            }
            match request.command {
                SdkCommand::Command => {}
                SdkCommand::Takeoff | SdkCommand::Land => {
                    let (action, done) = if request.command == SdkCommand::Takeoff {
                        (FlightAction::Takeoff, FlightState::Flying)
                    } else {
                        (FlightAction::Land, FlightState::Landed)
                    };
                    let before = self.world.flight_state();
                    self.world.flight_action(action);
                    if self.world.flight_state() == before && before != done {
                        sdk.peer.reply(from, "error");
                    } else {
                        sdk.pending = Some((done, from));
                    }
                }
                SdkCommand::Emergency => {
                    self.world.flight_action(FlightAction::Emergency);
                    sdk.peer.reply(from, "ok");
                }
                SdkCommand::Rc([a, b, c, _yaw]) => self.world.command_rc([a, b, c]),
                SdkCommand::Speed(_) | SdkCommand::StreamOn | SdkCommand::StreamOff => {
                    sdk.peer.reply(from, "ok")
                }
                SdkCommand::Read(query) => {
                    let answer = self.sdk_read(&query);
                    sdk.peer.reply(from, &answer);
                }
            }
        }
        if let Some((done, to)) = sdk.pending {
            if self.world.flight_state() == done {
                sdk.peer.reply(to, "ok");
                sdk.pending = None;
            }
        }
        if self.world.is_flying()
            && self.world.flight_state() != FlightState::Landing
            && now_s - sdk.last_command_s > sdk.peer.config().watchdog.as_secs_f64()
        {
            tracing::warn!(
                "no SDK command for {:?}: landing by itself, as the Tello does",
                sdk.peer.config().watchdog
            );
            self.world.flight_action(FlightAction::Land);
        }
        if now_s >= sdk.next_state_s {
            sdk.next_state_s = now_s + sdk.peer.config().state_period.as_secs_f64();
            sdk.peer.send_state(&self.tello_state()).await;
        }
        self.sdk = Some(sdk);
        Ok(())
    }

    fn tello_state(&self) -> TelloState {
        let s = self.world.system();
        let v = s.drone_velocity_mps();
        let a = s.inner_loop.desired_acceleration(v);
        let g = s.params.gravity_mps2;
        let height_cm = (s.drone_position_m().z * 100.0).round() as i32;
        TelloState {
            pitch_deg: (a.y / g).atan().to_degrees().round() as i32,
            roll_deg: (a.x / g).atan().to_degrees().round() as i32,
            yaw_deg: 0,
            vgx_cmps: (v.y * 100.0).round() as i32,
            vgy_cmps: (v.x * 100.0).round() as i32,
            vgz_cmps: (-v.z * 100.0).round() as i32,
            temp_low_c: 58,
            temp_high_c: 61,
            tof_cm: height_cm.max(10),
            height_cm,
            battery_pct: self.battery_pct() as i32,
            baro_m: s.drone_position_m().z,
            flight_time_s: self.flight_time_s as i32,
            agx: a.x * 100.0,
            agy: a.y * 100.0,
            agz: -a.z * 100.0,
        }
    }

    fn battery_pct(&self) -> u8 {
        (100.0 * (1.0 - self.flight_time_s / FLIGHT_TIME_S))
            .clamp(0.0, 100.0)
            .round() as u8
    }

    /// Answers to the SDK's read commands, in the drone's formats.
    fn sdk_read(&self, query: &str) -> String {
        let state = self.tello_state();
        match query {
            "battery?" => state.battery_pct.to_string(),
            "speed?" => "100.0".to_owned(),
            "time?" => format!("{}s", state.flight_time_s),
            "height?" => format!("{}dm", state.height_cm / 10),
            "temp?" => format!("{}~{}C", state.temp_low_c, state.temp_high_c),
            "attitude?" => format!(
                "pitch:{};roll:{};yaw:{};",
                state.pitch_deg, state.roll_deg, state.yaw_deg
            ),
            "tof?" => format!("{}mm", state.tof_cm * 10),
            "sdk?" => "20".to_owned(),
            "sn?" => "0TQSKYHOOKSIM".to_owned(),
            _ => "error".to_owned(),
        }
    }

    fn apply_velocity(&mut self, velocity: Velocity3) {
        self.world
            .command_velocity(Vec3::new(velocity.x_mps, velocity.y_mps, velocity.z_mps));
    }

    async fn take_flight_commands(&mut self) -> anyhow::Result<()> {
        let tick = self.tick_of(self.world.time_s());
        self.take_flight_commands_at(tick).await
    }

    async fn take_flight_commands_at(&mut self, tick: u64) -> anyhow::Result<()> {
        while let Some(r) = self.flight.try_recv() {
            self.handle_flight(r.message, tick).await?;
        }
        Ok(())
    }

    /// The velocity command `velocity` through the envelope, to the inner loop.
    fn fly(&mut self, velocity: Velocity3) {
        let system = self.world.system();
        let p = system.drone_position_m();
        let v = system.drone_velocity_mps();
        let fix = DroneFix {
            height_m: Some(p.z),
            horizontal_m: Some([p.x, p.y]),
            velocity_mps: Velocity3::from_array([v.x, v.y, v.z]),
        };
        let clock = self.bus.clock().clone();
        let sender = self.gate.commander(&clock).map(str::to_owned);
        let flown = self.envelope.apply(velocity, &fix, sender.as_deref());
        self.apply_velocity(flown);
    }

    /// A flight command: the command gate takes control changes at once; what the drone does
    /// (take off, land, release) happens now on the wall clock, and in simulation time with the
    /// tick's velocity, the deployment's latency after the tick
    /// ([`SimNode::act_on_flight_commands`]).
    async fn handle_flight(&mut self, command: FlightCommand, tick: u64) -> anyhow::Result<()> {
        let action = command.action;
        tracing::info!(?action, sender = %command.sender, "flight command");
        let clock = self.bus.clock().clone();
        match action {
            FlightAction::Land | FlightAction::Emergency => self.gate.clear(),
            FlightAction::TakeControl => self.gate.take_control(&command.sender, &clock),
            FlightAction::ReleaseControl => {
                self.gate.release_control(&command.sender);
            }
            FlightAction::Takeoff | FlightAction::ReleasePayload => {}
        }
        self.flight_actions.push(action);
        if clock.mode() == skyhook_bus::ClockMode::Wall {
            self.act_on_flight_commands(tick).await?;
        }
        Ok(())
    }

    /// The drone acts on the flight commands taken so far, in order.
    async fn act_on_flight_commands(&mut self, tick: u64) -> anyhow::Result<()> {
        for action in std::mem::take(&mut self.flight_actions) {
            if let Some(event) = self.world.flight_action(action) {
                self.publish_events(&[(self.world.time_s(), event)], tick)
                    .await?;
            }
        }
        Ok(())
    }

    /// The world's events on `sim/phase`, stamped with the simulation time of the physics step
    /// they happened in: the truth that the deployment's own phase detection is scored
    /// against. No node acts on them.
    async fn publish_events(
        &mut self,
        events: &[(f64, WorldEvent)],
        tick: u64,
    ) -> anyhow::Result<()> {
        for &(time_s, event) in events {
            let (phase, evidence) = match event {
                WorldEvent::PayloadAttached(i) => {
                    tracing::info!(payload = i, time_s, "payload attached");
                    (
                        Phase::PayloadAttached,
                        format!("payload {i} caught by the magnet"),
                    )
                }
                WorldEvent::PayloadDetached(i) => {
                    tracing::info!(payload = i, time_s, "payload detached");
                    (Phase::PayloadDetached, format!("payload {i} released"))
                }
            };
            let stamp = Stamp {
                wall_time_ns: unix_time_ns(),
                sim_time_ns: (time_s * 1e9).round() as u64,
            };
            self.outputs
                .phase
                .publish_stamped(
                    PhaseEvent {
                        header: Header::default(),
                        tick,
                        phase,
                        confidence: 1.0,
                        evidence,
                    },
                    stamp,
                )
                .await?;
        }
        Ok(())
    }

    fn render_frame(&mut self, tick: u64) -> anyhow::Result<CameraFrame> {
        let (lo, hi) = self.world.params.exposure_gain_range;
        let gain = if hi > lo {
            use rand::Rng;
            self.world.rng().random_range(lo..=hi)
        } else {
            lo
        };
        // A camera with latency shows the scene as it was when this frame's exposure began.
        let jitter_unit = if self.world.params.camera.latency_jitter_s.value() > 0.0 {
            use rand::Rng;
            frame_noise_rng(self.noise_seed ^ LATENCY_JITTER_SALT, self.frames_rendered)
                .random::<f64>()
        } else {
            0.0
        };
        let latency_s = self.world.frame_latency_s(jitter_unit);
        let scene = self.world.scene_at(self.world.time_s() - latency_s);
        let mut rng = frame_noise_rng(self.noise_seed, self.frames_rendered);
        let mat = self
            .renderer
            .render(&scene, gain, &mut rng)
            .context("rendering a frame")?;
        let frame =
            skyhook_frames::mat_to_frame(mat, tick).context("reading the rendered frame")?;
        self.frames_rendered += 1;
        Ok(frame)
    }

    /// Ground truth of this instant; `frame_seq` is filled in when its frame is sent.
    fn truth(&self, tick: u64) -> SimGroundTruth {
        self.world.ground_truth(tick)
    }

    async fn publish_frame(&mut self, tick: u64) -> anyhow::Result<()> {
        let stamp = self.bus.clock().stamp();
        let frame = self.render_frame(tick)?;
        let truth = self.truth(tick);
        self.send_frame(frame, truth, stamp).await
    }

    /// Publishes a frame and its ground truth with the same stamp, the truth naming the
    /// frame's sequence number.
    async fn send_frame(
        &mut self,
        frame: CameraFrame,
        mut truth: SimGroundTruth,
        stamp: Stamp,
    ) -> anyhow::Result<()> {
        truth.frame_seq = self.outputs.frame.next_seq();
        self.outputs.frame.publish_stamped(frame, stamp).await?;
        self.outputs.truth.publish_stamped(truth, stamp).await?;
        let now = self.world.time_s();
        if now + 1e-9 >= self.next_camera_s {
            self.next_camera_s = now + CAMERA_PERIOD_S;
            let camera = self.renderer.camera().message();
            self.outputs.camera.publish_stamped(camera, stamp).await?;
        }
        Ok(())
    }

    async fn send_clock(&mut self, tick: u64) -> anyhow::Result<()> {
        self.outputs
            .clock
            .publish(Clock {
                header: Header::default(),
                tick,
                control_period_ns: (self.control_period_s * 1e9).round() as u64,
            })
            .await?;
        Ok(())
    }

    async fn publish_telemetry_if_due(&mut self) -> anyhow::Result<()> {
        let now = self.world.time_s();
        if now + 1e-9 < self.next_telemetry_s {
            return Ok(());
        }
        if self.world.is_flying() {
            self.flight_time_s += TELEMETRY_PERIOD_S;
        }
        self.next_telemetry_s = now + TELEMETRY_PERIOD_S;
        let s = self.world.system();
        let g = s.params.gravity_mps2;
        let a = s.inner_loop.desired_acceleration(s.drone_velocity_mps());
        let v = s.drone_velocity_mps();
        let z = s.drone_position_m().z;
        let battery_pct = self.battery_pct();
        let telemetry = Telemetry {
            header: Header::default(),
            link: LinkState::Simulated,
            flying: self.world.is_flying(),
            // Tilt that would produce the loop's horizontal acceleration.
            pitch_deg: (a.y / g).atan().to_degrees(),
            roll_deg: (a.x / g).atan().to_degrees(),
            yaw_deg: 0.0,
            velocity: Velocity3 {
                x_mps: v.x,
                y_mps: v.y,
                z_mps: v.z,
            },
            height_m: z,
            tof_m: z,
            flight_time_s: self.flight_time_s,
            battery_pct,
            temperature_c: 60.0,
        };
        self.outputs.telemetry.publish(telemetry).await?;
        Ok(())
    }
}

/// Mixed into the seed of each frame's latency draw, so that it does not share the noise's
/// stream.
const LATENCY_JITTER_SALT: u64 = 0x1a7e_5c0d_e11a_9e00;

/// The noise of frame n comes from stream n of the episode's seed, so a frame's noise does
/// not depend on anything but the seed and its index.
fn frame_noise_rng(seed: u64, frame: u64) -> rand_chacha::ChaCha8Rng {
    use rand::SeedableRng;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ 0x5ca1_ab1e_f00d_cafe);
    rng.set_stream(frame);
    rng
}
