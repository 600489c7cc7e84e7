//! One simulated episode: the drone and its tether, the payloads in the room, the flight state
//! machine (take-off, landing, emergency stop), the magnet and the release mechanism.

use std::collections::VecDeque;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use skyhook_msgs::{FlightAction, Header, PayloadProjection, SimGroundTruth};

use crate::camera::{PinholeCamera, Scene, SphereSprite};
use crate::dynamics::{BodyParams, CableSystem, DroneDrive, Wind};
use crate::inner_loop::{AxisResponse, HeightHoldGains, InnerLoop, InnerLoopParams, VerticalHold};
use crate::scenario::{
    draw3, CameraConfig, DistractorConfig, DroneConfig, Param, Scenario, Tracked, WindConfig,
};
use crate::Vec3;

/// Height the drone climbs to on `takeoff`, metres above the floor (the Tello's is about 0.8–1 m).
pub const TAKEOFF_HEIGHT_M: f64 = 0.9;
const TAKEOFF_SPEED_MPS: f64 = 0.6;
const LANDING_SPEED_MPS: f64 = 0.4;

/// Where a payload is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PayloadPlace {
    /// Hanging from the magnet.
    Attached,
    /// Lying on the floor.
    Resting,
    /// Dropped, not yet on the floor.
    Falling,
}

#[derive(Debug, Clone)]
pub struct PayloadBody {
    pub mass_kg: f64,
    pub radius_m: f64,
    pub colour_bgr: [u8; 3],
    pub position_m: Vec3,
    pub velocity_mps: Vec3,
    pub place: PayloadPlace,
    /// Held by the magnet, beneath it (see `PayloadConfig::hangs_below_magnet`).
    pub hangs_below_magnet: bool,
}

impl PayloadBody {
    /// From the magnet's centre down to this payload's centre while attached.
    fn offset_below_magnet_m(&self, magnet_radius_m: f64) -> Vec3 {
        if self.hangs_below_magnet {
            Vec3::new(0.0, 0.0, magnet_radius_m + self.radius_m)
        } else {
            Vec3::zeros()
        }
    }

    /// Radius of the sphere about the tether's end that touches the floor first while attached.
    fn contact_radius_m(&self, magnet_radius_m: f64) -> f64 {
        if self.hangs_below_magnet {
            magnet_radius_m + 2.0 * self.radius_m
        } else {
            self.radius_m
        }
    }
}

/// The drone's flight state.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FlightState {
    Landed,
    TakingOff,
    Flying,
    Landing,
    /// After an emergency stop: motors off wherever the drone was.
    MotorsOff,
}

/// Something the world did on its own that others must hear about.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum WorldEvent {
    PayloadAttached(usize),
    PayloadDetached(usize),
}

/// The episode's parameters after drawing every range in the scenario.
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeParams {
    pub bodies: BodyParams,
    pub inner_loop: InnerLoopParams,
    pub payload_masses_kg: Vec<f64>,
    pub exposure_gain_range: (f64, f64),
    /// The episode's camera, every range drawn.
    pub camera: CameraConfig,
    /// From the observation a control tick plans on to its command reaching the drone's
    /// link, seconds: what the deployment's own compute and bus take (simulation time; on the
    /// wall clock it is real). The episode's median: each tick draws its own latency around it
    /// ([`World::next_command_latency_s`]).
    pub command_latency_s: f64,
    /// The spread of a tick's latency about the median: the standard deviation of its
    /// logarithm (0: every tick takes the median).
    pub command_latency_tick_log_std: f64,
}

pub struct World {
    pub params: EpisodeParams,
    pub camera: PinholeCamera,
    system: CableSystem,
    payloads: Vec<PayloadBody>,
    distractors: Vec<SphereSprite>,
    flight: FlightState,
    time_s: f64,
    dt_s: f64,
    capture_radius_m: f64,
    magnet_radius_m: f64,
    magnet_colour_bgr: [u8; 3],
    tracked: Tracked,
    rng: ChaCha8Rng,
    /// The ticks' command latencies, a stream of their own so that the other draws and noise
    /// of a seed do not depend on how many ticks were flown.
    latency_draws: ChaCha8Rng,
    /// The longest latency a tick's command may take: it acts within its tick.
    max_command_latency_s: f64,
    /// What the camera would see at each recent physics instant, oldest first: kept for as
    /// long as a frame can lag behind (its latency and jitter), empty when it cannot.
    recent: VecDeque<Glimpse>,
    recent_s: f64,
}

/// The scene of one physics instant, kept for a camera with latency.
#[derive(Debug, Clone)]
struct Glimpse {
    time_s: f64,
    scene: Scene,
    /// The tracked body's centre and radius.
    tracked: Option<(Vec3, f64)>,
}

/// The seed's streams of parameter draws. Each stream draws its parameters in a fixed order,
/// and a parameter that scenarios may leave out is drawn from a stream of its own or at the
/// end of one: a scenario that does not set it keeps the episodes its seed gives without it.
struct ParameterDraws {
    /// Stream 0: the velocity loop's response, gains and drift, the bodies, the wind, the
    /// camera's pose and intrinsics, the payloads and the distractors.
    first: ChaCha8Rng,
    /// Stream 2: the vertical loop's own response, the camera's latency.
    later: ChaCha8Rng,
    /// Stream 3: the acceleration limits, the height hold, the response time, the velocity
    /// noise, the command latency, the JPEG quality, the thrust beyond hover, last the
    /// command latency's spread per tick.
    newest: ChaCha8Rng,
}

impl ParameterDraws {
    fn new(seed: u64) -> Self {
        let first = ChaCha8Rng::seed_from_u64(seed);
        let mut later = ChaCha8Rng::seed_from_u64(seed);
        later.set_stream(2);
        let mut newest = ChaCha8Rng::seed_from_u64(seed);
        newest.set_stream(3);
        Self {
            first,
            later,
            newest,
        }
    }

    /// The drone's velocity loop. Its thrust margin is drawn after the camera (see
    /// [`World::new`]) and is 0 here.
    fn inner_loop(&mut self, d: &DroneConfig) -> InnerLoopParams {
        let time_constant_s = d.velocity_time_constant_s.draw(&mut self.first);
        let transport_delay_s = d.transport_delay_s.draw(&mut self.first);
        let max_horizontal_accel_mps2 = d.max_horizontal_accel_mps2.draw(&mut self.newest);
        let max_vertical_accel_mps2 = d.max_vertical_accel_mps2.draw(&mut self.newest);
        let vertical_hold = self.vertical_hold(d);
        let mut horizontal = AxisResponse {
            time_constant_s,
            transport_delay_s,
            speed_per_rc_unit_mps: d.speed_per_rc_unit_mps.draw(&mut self.first),
        };
        if let Some(response) = &d.velocity_response_time_s {
            horizontal.time_constant_s =
                response.draw(&mut self.newest) - horizontal.transport_delay_s;
        }
        InnerLoopParams {
            horizontal,
            vertical: self.vertical_response(d, horizontal),
            max_horizontal_accel_mps2,
            max_vertical_accel_mps2,
            vertical_hold,
            drift_std_mps: d.drift_std_mps.draw(&mut self.first),
            drift_correlation_s: d.drift_correlation_s.draw(&mut self.first),
            velocity_noise_std_mps: d.velocity_noise_std_mps.draw(&mut self.newest),
            thrust_margin_fraction_of_g: 0.0,
        }
    }

    /// How the vertical axis holds: a height hold, its two climb-rate gains scaled by one
    /// draw, or the climb-rate integrator.
    fn vertical_hold(&mut self, d: &DroneConfig) -> VerticalHold {
        match &d.height_hold {
            Some(hold) => {
                let scale = hold.velocity_gains_scale.draw(&mut self.newest);
                VerticalHold::Height(HeightHoldGains {
                    position_gain_per_s: hold.position_gain_per_s.draw(&mut self.newest),
                    velocity_gain_per_s: scale * hold.velocity_gain_per_s.draw(&mut self.newest),
                    velocity_integral_gain_per_s2: scale
                        * hold.velocity_integral_gain_per_s2.draw(&mut self.newest),
                    reaction_delay_s: hold.reaction_delay_s.draw(&mut self.newest),
                })
            }
            None => VerticalHold::VelocityIntegral {
                integral_gain_per_s2: d.vertical_integral_gain_per_s2.draw(&mut self.first),
            },
        }
    }

    /// The vertical loop's response: its own where the scenario gives it, the horizontal
    /// loop's otherwise.
    fn vertical_response(&mut self, d: &DroneConfig, horizontal: AxisResponse) -> AxisResponse {
        let mut later =
            |p: &Option<Param>, otherwise: f64| p.map_or(otherwise, |p| p.draw(&mut self.later));
        AxisResponse {
            time_constant_s: later(&d.vertical_time_constant_s, horizontal.time_constant_s),
            transport_delay_s: later(&d.vertical_transport_delay_s, horizontal.transport_delay_s),
            speed_per_rc_unit_mps: later(
                &d.vertical_speed_per_rc_unit_mps,
                horizontal.speed_per_rc_unit_mps,
            ),
        }
    }

    fn bodies(&mut self, scenario: &Scenario) -> BodyParams {
        BodyParams {
            gravity_mps2: scenario.physics.gravity_mps2,
            drone_mass_kg: scenario.drone.mass_kg.draw(&mut self.first),
            drone_drag_n_per_mps: scenario.drone.drag_n_per_mps.draw(&mut self.first),
            cable_length_m: scenario.cable.length_m.draw(&mut self.first),
            magnet_mass_kg: scenario.cable.magnet_mass_kg.draw(&mut self.first),
            swing_damping_n_per_mps: scenario.cable.swing_damping_n_per_mps.draw(&mut self.first),
            bob_drag_n_per_mps: scenario.wind.payload_drag_n_per_mps.draw(&mut self.first),
            bob_radius_m: scenario.cable.magnet_radius_m,
        }
    }

    fn wind(&mut self, wind: &WindConfig) -> Wind {
        Wind::new(
            Vec3::from(draw3(&wind.mean_mps, &mut self.first)),
            wind.gust_std_mps.draw(&mut self.first),
            wind.gust_correlation_s.draw(&mut self.first),
        )
    }

    /// The episode's camera with every range drawn: the latency from the later stream, the
    /// JPEG quality (a whole number) from the newest.
    fn camera(&mut self, config: &CameraConfig) -> CameraConfig {
        let mut camera = config.drawn(&mut self.first);
        camera.latency_s = Param::Fixed(config.latency_s.draw(&mut self.later));
        camera.latency_jitter_s = Param::Fixed(config.latency_jitter_s.draw(&mut self.later));
        camera.jpeg_quality = config
            .jpeg_quality
            .map(|q| Param::Fixed(q.draw(&mut self.newest).round()));
        camera
    }

    /// The payloads where they start: hanging from the magnet or resting where the scenario
    /// puts them (an attached one is moved to the tether's end by [`starting_system`]).
    fn payloads(&mut self, scenario: &Scenario, masses_kg: &[f64]) -> Vec<PayloadBody> {
        let mut payloads = Vec::new();
        for (cfg, mass_kg) in scenario.payloads.iter().zip(masses_kg) {
            let place = if cfg.attached {
                PayloadPlace::Attached
            } else {
                PayloadPlace::Resting
            };
            payloads.push(PayloadBody {
                mass_kg: *mass_kg,
                radius_m: cfg.radius_m.draw(&mut self.first),
                colour_bgr: cfg.colour_bgr,
                position_m: Vec3::from(draw3(&cfg.position_m, &mut self.first)),
                velocity_mps: Vec3::zeros(),
                place,
                hangs_below_magnet: cfg.hangs_below_magnet,
            });
        }
        payloads
    }

    fn distractors(&mut self, distractors: &[DistractorConfig]) -> Vec<SphereSprite> {
        distractors
            .iter()
            .map(|d| SphereSprite {
                centre_m: Vec3::from(draw3(&d.position_m, &mut self.first)),
                radius_m: d.radius_m.draw(&mut self.first),
                colour_bgr: d.colour_bgr,
                velocity_mps: Vec3::zeros(),
            })
            .collect()
    }
}

/// The drone and its tether at the start: hanging from the drone at `start` when it flies,
/// lying slack beside it when it is landed, carrying the attached payload (placed at the
/// tether's end) with the velocity loop trimmed for that load.
fn starting_system(
    bodies: &BodyParams,
    inner_loop: &InnerLoopParams,
    wind: Wind,
    start: Vec3,
    flight: FlightState,
    payloads: &mut [PayloadBody],
    magnet_radius_m: f64,
) -> CableSystem {
    let mut system = CableSystem::hanging(
        bodies.clone(),
        DroneDrive::Off,
        InnerLoop::new(inner_loop.clone()),
        start,
    );
    system.wind = wind;
    if let Some(p) = payloads.iter().find(|p| p.place == PayloadPlace::Attached) {
        system.attach_mass(p.mass_kg);
        system.set_bob_radius(p.contact_radius_m(magnet_radius_m));
    }
    if flight == FlightState::Landed {
        // Sitting on the floor with the tether lying slack beside it.
        let bob = Vec3::new(
            start.x + bodies.cable_length_m * 0.5,
            start.y,
            system.params.bob_radius_m,
        );
        system.set_state(
            Vec3::new(start.x, start.y, 0.0),
            Vec3::zeros(),
            bob,
            Vec3::zeros(),
        );
    }
    for p in payloads
        .iter_mut()
        .filter(|p| p.place == PayloadPlace::Attached)
    {
        p.position_m = system.bob_position_m() - p.offset_below_magnet_m(magnet_radius_m);
    }
    let carried = system.bob_mass_kg();
    system
        .inner_loop
        .trim_for_load(bodies.drone_mass_kg, carried, bodies.gravity_mps2);
    system
}

impl World {
    /// The episode of `scenario`, every range drawn from its seed, at its start.
    pub fn new(scenario: &Scenario) -> Self {
        // Parameter draws and noise come from separate streams of the one seed, so adding a
        // noise source does not change the drawn parameters.
        let mut draws = ParameterDraws::new(scenario.seed);
        let mut rng = ChaCha8Rng::seed_from_u64(scenario.seed);
        rng.set_stream(1);

        let d = &scenario.drone;
        let mut inner_loop = draws.inner_loop(d);
        let command_latency_s = scenario.physics.command_latency_s.draw(&mut draws.newest);
        let bodies = draws.bodies(scenario);
        let payload_masses_kg: Vec<f64> = scenario
            .payloads
            .iter()
            .map(|p| p.mass_kg.draw(&mut draws.first))
            .collect();
        let wind = draws.wind(&scenario.wind);
        let camera = draws.camera(&scenario.camera);
        // Drawn after the others of the newest stream, so that the draws before it keep their
        // values.
        inner_loop.thrust_margin_fraction_of_g =
            d.thrust_beyond_hover_fraction_of_g.draw(&mut draws.newest);
        // The newest stream's last draw, so that every draw before it keeps its value.
        let command_latency_tick_log_std = scenario
            .physics
            .command_latency_tick_log_std
            .draw(&mut draws.newest);
        let mut latency_draws = ChaCha8Rng::seed_from_u64(scenario.seed);
        latency_draws.set_stream(4);
        let dt_s = 1.0 / scenario.physics.rate_hz;
        let max_command_latency_s = 1.0 / scenario.physics.control_rate_hz - dt_s;
        let capture_radius_m = scenario.cable.capture_radius_m.draw(&mut draws.first);
        let exposure_gain_range = match scenario.camera.exposure_gain {
            Param::Fixed(g) => (g, g),
            Param::Range { min, max } => (min, max),
        };

        let start = Vec3::from(draw3(&d.start_position_m, &mut draws.first));
        let flight = if d.start_flying && start.z > 0.0 {
            FlightState::Flying
        } else {
            FlightState::Landed
        };
        let mut payloads = draws.payloads(scenario, &payload_masses_kg);
        let magnet_radius_m = scenario.cable.magnet_radius_m;
        let system = starting_system(
            &bodies,
            &inner_loop,
            wind,
            start,
            flight,
            &mut payloads,
            magnet_radius_m,
        );
        let distractors = draws.distractors(&scenario.distractors);

        let mut world = Self {
            params: EpisodeParams {
                bodies,
                inner_loop,
                payload_masses_kg,
                exposure_gain_range,
                camera: camera.clone(),
                command_latency_s,
                command_latency_tick_log_std,
            },
            camera: PinholeCamera::from_config(&camera),
            system,
            payloads,
            distractors,
            flight,
            time_s: 0.0,
            dt_s,
            capture_radius_m,
            magnet_radius_m,
            magnet_colour_bgr: scenario.cable.magnet_colour_bgr,
            tracked: scenario.tracked,
            rng,
            latency_draws,
            max_command_latency_s,
            recent: VecDeque::new(),
            recent_s: camera.latency_s.value() + camera.latency_jitter_s.value(),
        };
        world.sync_drive();
        world.remember_scene();
        world
    }

    /// Keeps the scene of this instant for a camera with latency, forgetting what no frame
    /// can show any more.
    fn remember_scene(&mut self) {
        if self.recent_s <= 0.0 {
            return;
        }
        let now = self.time_s;
        // Two steps of margin, so the oldest instant a frame may ask for is always there.
        while self
            .recent
            .front()
            .is_some_and(|g| g.time_s < now - self.recent_s - 2.0 * self.dt_s)
        {
            self.recent.pop_front();
        }
        let tracked = self.tracked_body().map(|(c, r, _)| (c, r));
        self.recent.push_back(Glimpse {
            time_s: now,
            scene: self.scene(),
            tracked,
        });
    }

    /// The kept instant a frame taken at `t_s` shows: the latest not after it; `None` for a
    /// camera without latency or a time not in the past.
    fn glimpse_at(&self, t_s: f64) -> Option<&Glimpse> {
        if self.recent.is_empty() || t_s >= self.time_s {
            return None;
        }
        let after = self.recent.partition_point(|g| g.time_s <= t_s + 1e-9);
        self.recent.get(after.saturating_sub(1))
    }

    /// What the camera saw at `t_s` (at most the camera's latency and jitter ago): the scene
    /// of the latest physics instant not after it. Now, for a camera without latency.
    pub fn scene_at(&self, t_s: f64) -> Scene {
        match self.glimpse_at(t_s) {
            Some(g) => g.scene.clone(),
            None => self.scene(),
        }
    }

    /// The tracked body's exact projection at `t_s`, as [`World::scene_at`] shows it.
    pub fn payload_projection_at(&self, t_s: f64) -> PayloadProjection {
        match self.glimpse_at(t_s) {
            Some(g) => match g.tracked {
                Some((centre_m, radius_m)) => self.camera.payload_projection(centre_m, radius_m),
                None => PayloadProjection::default(),
            },
            None => self.payload_projection(),
        }
    }

    /// The capture latency of a frame whose jitter draw is `unit` (uniform in 0..1).
    pub fn frame_latency_s(&self, unit: f64) -> f64 {
        let c = &self.params.camera;
        c.latency_s.value() + unit * c.latency_jitter_s.value()
    }

    pub fn time_s(&self) -> f64 {
        self.time_s
    }
    pub fn dt_s(&self) -> f64 {
        self.dt_s
    }
    pub fn flight_state(&self) -> FlightState {
        self.flight
    }
    pub fn system(&self) -> &CableSystem {
        &self.system
    }
    pub fn payloads(&self) -> &[PayloadBody] {
        &self.payloads
    }
    pub fn rng(&mut self) -> &mut ChaCha8Rng {
        &mut self.rng
    }

    /// The next tick's command latency, seconds: log-normal about the episode's median
    /// (`median · exp(σ·n)`, n standard normal, σ the episode's
    /// `command_latency_tick_log_std`), at most a physics step short of a control period so
    /// that the command still acts within its tick. Consecutive calls give consecutive ticks'
    /// latencies, the same for every flight of the seed.
    pub fn next_command_latency_s(&mut self) -> f64 {
        let median_s = self.params.command_latency_s;
        let log_std = self.params.command_latency_tick_log_std;
        if log_std == 0.0 {
            return median_s;
        }
        let n: f64 = self.latency_draws.sample(StandardNormal);
        (median_s * (log_std * n).exp()).min(self.max_command_latency_s)
    }
    pub fn attached_payload(&self) -> Option<usize> {
        self.payloads
            .iter()
            .position(|p| p.place == PayloadPlace::Attached)
    }
    pub fn is_flying(&self) -> bool {
        matches!(
            self.flight,
            FlightState::Flying | FlightState::TakingOff | FlightState::Landing
        )
    }

    /// A renderer for this episode's camera, noise and exposure.
    pub fn renderer(&mut self) -> opencv::Result<crate::camera::Renderer> {
        let c = &self.params.camera;
        let (noise, exposure) = (c.noise_std.value(), c.exposure_time_s.value());
        let camera = self.camera.clone();
        let jpeg_quality = c
            .jpeg_quality
            .map(|q| q.value().round().clamp(1.0, 100.0) as u8);
        Ok(
            crate::camera::Renderer::new(camera, noise, exposure, &mut self.rng)?
                .with_jpeg_quality(jpeg_quality),
        )
    }

    /// A velocity command from the bus (m/s, rc = 100 v). Ignored unless flying.
    pub fn command_velocity(&mut self, velocity_mps: Vec3) {
        if self.flight == FlightState::Flying {
            self.system.inner_loop.command(self.time_s, velocity_mps);
        }
    }

    /// An SDK `rc a b c` stick command. Ignored unless flying.
    pub fn command_rc(&mut self, rc: [i32; 3]) {
        if self.flight == FlightState::Flying {
            self.system.inner_loop.command_rc(self.time_s, rc);
        }
    }

    /// Stop at once: the set-point becomes zero without waiting for the transport delay.
    pub fn hover(&mut self) {
        self.system.inner_loop.clear();
    }

    /// A flight action. Returns an event when the payload is released.
    pub fn flight_action(&mut self, action: FlightAction) -> Option<WorldEvent> {
        match action {
            FlightAction::Takeoff if self.flight == FlightState::Landed => {
                self.flight = FlightState::TakingOff;
                self.system.inner_loop.clear();
            }
            FlightAction::Land if self.is_flying() => {
                self.flight = FlightState::Landing;
                self.system.inner_loop.clear();
            }
            FlightAction::Emergency => {
                self.flight = FlightState::MotorsOff;
            }
            FlightAction::ReleasePayload => return self.release_payload(),
            _ => {}
        }
        self.sync_drive();
        None
    }

    fn release_payload(&mut self) -> Option<WorldEvent> {
        let index = self.attached_payload()?;
        let p = &mut self.payloads[index];
        p.place = PayloadPlace::Falling;
        p.position_m = self.system.bob_position_m() - p.offset_below_magnet_m(self.magnet_radius_m);
        p.velocity_mps = self.system.bob_velocity_mps();
        self.system.detach_all();
        self.system.set_bob_radius(self.magnet_radius_m);
        Some(WorldEvent::PayloadDetached(index))
    }

    /// Puts the drive in line with the flight state.
    fn sync_drive(&mut self) {
        let drive = match self.flight {
            FlightState::Landed | FlightState::MotorsOff => DroneDrive::Off,
            _ => DroneDrive::VelocityLoop,
        };
        if matches!(drive, DroneDrive::VelocityLoop) && matches!(self.system.drive, DroneDrive::Off)
        {
            // The motors start: the height hold starts from where the drone is, trimmed for
            // what it carries (a flight controller takes the weight in at take-off).
            let (z, climb) = (
                self.system.drone_position_m().z,
                self.system.drone_velocity_mps().z,
            );
            if self.system.inner_loop.holds_height() {
                let (drone_kg, g) = (
                    self.params.bodies.drone_mass_kg,
                    self.params.bodies.gravity_mps2,
                );
                let carried = self.system.bob_mass_kg();
                self.system.inner_loop.trim_for_load(drone_kg, carried, g);
            }
            self.system.inner_loop.engage_height_hold(z, climb);
        }
        self.system.drive = drive;
    }

    /// One physics step. Returns what happened to payloads.
    pub fn step(&mut self) -> Option<WorldEvent> {
        let dt = self.dt_s;
        self.time_s += dt;
        // The flight state machine sets the vertical set-point during take-off and landing.
        match self.flight {
            FlightState::TakingOff => {
                if self.system.drone_position_m().z >= TAKEOFF_HEIGHT_M {
                    self.flight = FlightState::Flying;
                    self.system.inner_loop.clear();
                } else {
                    self.system
                        .inner_loop
                        .hold(Vec3::new(0.0, 0.0, TAKEOFF_SPEED_MPS));
                }
            }
            FlightState::Landing => {
                if self.system.drone_position_m().z <= 0.005 {
                    self.flight = FlightState::Landed;
                } else {
                    self.system
                        .inner_loop
                        .hold(Vec3::new(0.0, 0.0, -LANDING_SPEED_MPS));
                }
            }
            _ => {}
        }
        self.sync_drive();
        self.system.step(self.time_s, dt, &mut self.rng);

        let mut event = None;
        let bob = self.system.bob_position_m();
        let magnet_free = self.attached_payload().is_none();
        for (i, p) in self.payloads.iter_mut().enumerate() {
            match p.place {
                PayloadPlace::Falling => {
                    p.velocity_mps.z -= self.params.bodies.gravity_mps2 * dt;
                    p.position_m += p.velocity_mps * dt;
                    if p.position_m.z <= p.radius_m {
                        p.position_m.z = p.radius_m;
                        p.velocity_mps = Vec3::zeros();
                        p.place = PayloadPlace::Resting;
                    }
                }
                PayloadPlace::Resting if magnet_free && event.is_none() => {
                    if (bob - p.position_m).norm() <= p.radius_m + self.capture_radius_m {
                        p.place = PayloadPlace::Attached;
                        event = Some(WorldEvent::PayloadAttached(i));
                    }
                }
                PayloadPlace::Attached => {
                    p.position_m = bob - p.offset_below_magnet_m(self.magnet_radius_m);
                    p.velocity_mps = self.system.bob_velocity_mps();
                }
                PayloadPlace::Resting => {}
            }
        }
        if let Some(WorldEvent::PayloadAttached(i)) = event {
            let p = &self.payloads[i];
            self.system.attach_mass(p.mass_kg);
            self.system
                .set_bob_radius(p.contact_radius_m(self.magnet_radius_m));
        }
        self.remember_scene();
        event
    }

    /// Steps until the clock reaches `t_s`; returns the events on the way, each with the
    /// simulation time (seconds) of the step it happened in.
    pub fn advance_to(&mut self, t_s: f64) -> Vec<(f64, WorldEvent)> {
        let mut events = Vec::new();
        while self.time_s + self.dt_s * 0.5 <= t_s {
            if let Some(event) = self.step() {
                events.push((self.time_s, event));
            }
        }
        events
    }

    /// The tracked body (the first payload, or the magnet) as the camera sees it.
    pub fn payload_projection(&self) -> PayloadProjection {
        match self.tracked_body() {
            Some((centre_m, radius_m, _)) => self.camera.payload_projection(centre_m, radius_m),
            None => PayloadProjection::default(),
        }
    }

    /// Centre, radius and velocity of the tracked body, if there is one.
    fn tracked_body(&self) -> Option<(Vec3, f64, Vec3)> {
        match self.tracked {
            Tracked::Payload => self
                .payloads
                .first()
                .map(|p| (p.position_m, p.radius_m, p.velocity_mps)),
            Tracked::Magnet => Some((
                self.system.bob_position_m(),
                self.magnet_radius_m,
                self.system.bob_velocity_mps(),
            )),
        }
    }

    /// Where the magnet (the tether's end) is now.
    pub fn magnet_position_m(&self) -> Vec3 {
        self.system.bob_position_m()
    }

    /// Everything about this instant, as `sim/truth` carries it (`frame_seq` 0: the node
    /// fills it in when the frame goes out). The "payload" fields are the tracked body's
    /// (the first payload, or the magnet).
    pub fn ground_truth(&self, tick: u64) -> SimGroundTruth {
        let s = &self.system;
        let tracked = self.tracked_body();
        SimGroundTruth {
            header: Header::default(),
            tick,
            frame_seq: 0,
            drone_position_m: s.drone_position_m().into(),
            drone_velocity_mps: s.drone_velocity_mps().into(),
            payload_position_m: tracked.map(|b| b.0.into()).unwrap_or([0.0; 3]),
            payload_velocity_mps: tracked.map(|b| b.2.into()).unwrap_or([0.0; 3]),
            cable_length_m: s.params.cable_length_m,
            cable_taut: s.is_taut(),
            payload_attached: self.attached_payload() == Some(0),
            projection: self.payload_projection(),
        }
    }

    /// What the camera should draw now.
    pub fn scene(&self) -> Scene {
        let mut spheres: Vec<SphereSprite> = self
            .payloads
            .iter()
            .map(|p| SphereSprite {
                centre_m: p.position_m,
                radius_m: p.radius_m,
                colour_bgr: p.colour_bgr,
                velocity_mps: p.velocity_mps,
            })
            .collect();
        // The magnet is hidden inside a payload tied to the string, in view otherwise.
        let magnet_in_view = self
            .attached_payload()
            .is_none_or(|i| self.payloads[i].hangs_below_magnet);
        if magnet_in_view {
            spheres.push(SphereSprite {
                centre_m: self.system.bob_position_m(),
                radius_m: self.magnet_radius_m,
                colour_bgr: self.magnet_colour_bgr,
                velocity_mps: self.system.bob_velocity_mps(),
            });
        }
        spheres.extend(self.distractors.iter().cloned());
        Scene {
            drone_position_m: self.system.drone_position_m(),
            tether_end_m: Some(self.system.bob_position_m()),
            spheres,
        }
    }
}
