//! Scenario files: everything that defines a simulated flight, in TOML.
//!
//! Every section has Tello-like defaults (see `deploy/scenarios/simple.toml` for the full list
//! with comments; `deploy/scenarios/realistic.toml`, flown by default, overrides them with
//! measured figures), unknown keys are refused, and [`Scenario::validate`] checks every value once,
//! before anything starts, naming the offending field. Any scalar can be given as a range
//! `{ min = .., max = .. }` to be drawn uniformly per episode from the scenario's seed, or
//! once per drone or camera (`per = "drone"`, [`crate::unit_draws`]).

use std::ops::RangeInclusive;
use std::path::Path;

use rand::Rng;
use serde::Deserialize;

use crate::unit_draws::{self, Units};

/// The text of `deploy/scenarios/realistic.toml`, built in.
pub const REALISTIC_TOML: &str = include_str!("../../../deploy/scenarios/realistic.toml");
/// The text of `deploy/scenarios/simple.toml`, built in.
pub const SIMPLE_TOML: &str = include_str!("../../../deploy/scenarios/simple.toml");

/// A number fixed in the file, or drawn per episode from a range.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(untagged)]
pub enum Param {
    Fixed(f64),
    Range { min: f64, max: f64 },
}

impl Param {
    pub fn draw(&self, rng: &mut impl Rng) -> f64 {
        match *self {
            Param::Fixed(v) => v,
            Param::Range { min, max } if min == max => min,
            Param::Range { min, max } => rng.random_range(min..=max),
        }
    }

    /// The nominal value: the number itself, or a range's midpoint. On a scenario returned by
    /// [`Scenario::drawn`] every parameter is fixed, so this is the episode's value.
    pub fn value(&self) -> f64 {
        match *self {
            Param::Fixed(v) => v,
            Param::Range { min, max } => 0.5 * (min + max),
        }
    }

    fn bounds(&self) -> (f64, f64) {
        match *self {
            Param::Fixed(v) => (v, v),
            Param::Range { min, max } => (min, max),
        }
    }
}

impl From<f64> for Param {
    fn from(v: f64) -> Self {
        Param::Fixed(v)
    }
}

/// A scenario that cannot be flown, and why.
#[derive(Debug, thiserror::Error)]
pub enum ScenarioError {
    #[error("cannot read scenario {path}: {source}")]
    Read {
        path: String,
        #[source]
        source: std::io::Error,
    },
    #[error("scenario {path}: {message}")]
    Parse { path: String, message: String },
    #[error("scenario field `{field}`: {reason}")]
    Invalid { field: String, reason: String },
}

impl From<unit_draws::UnitDrawError> for ScenarioError {
    fn from(e: unit_draws::UnitDrawError) -> Self {
        ScenarioError::Invalid {
            field: e.field,
            reason: e.reason,
        }
    }
}

fn invalid(field: &str, reason: impl Into<String>) -> ScenarioError {
    ScenarioError::Invalid {
        field: field.to_owned(),
        reason: reason.into(),
    }
}

/// A scenario value whose every possible value must be finite and within an allowed range: a
/// parameter or a number fixed in the file, each coordinate of an array of parameters, an
/// optional one where it is given.
trait RangeChecked {
    /// Checks the value against `allowed`, naming `field` in the error.
    fn check_within(&self, field: &str, allowed: &RangeInclusive<f64>)
        -> Result<(), ScenarioError>;
}

impl RangeChecked for Param {
    fn check_within(
        &self,
        field: &str,
        allowed: &RangeInclusive<f64>,
    ) -> Result<(), ScenarioError> {
        let (lo, hi) = (*allowed.start(), *allowed.end());
        let (min, max) = self.bounds();
        if !min.is_finite() || !max.is_finite() {
            return Err(invalid(field, "must be a finite number"));
        }
        if min > max {
            return Err(invalid(field, format!("range min {min} > max {max}")));
        }
        if min < lo || max > hi {
            return Err(invalid(
                field,
                format!("{} outside the allowed {lo}..={hi}", describe(self)),
            ));
        }
        Ok(())
    }
}

impl RangeChecked for f64 {
    fn check_within(
        &self,
        field: &str,
        allowed: &RangeInclusive<f64>,
    ) -> Result<(), ScenarioError> {
        Param::Fixed(*self).check_within(field, allowed)
    }
}

impl RangeChecked for u32 {
    fn check_within(
        &self,
        field: &str,
        allowed: &RangeInclusive<f64>,
    ) -> Result<(), ScenarioError> {
        f64::from(*self).check_within(field, allowed)
    }
}

/// Each coordinate in turn, named `field[i]`.
impl<const N: usize> RangeChecked for [Param; N] {
    fn check_within(
        &self,
        field: &str,
        allowed: &RangeInclusive<f64>,
    ) -> Result<(), ScenarioError> {
        for (i, p) in self.iter().enumerate() {
            p.check_within(&format!("{field}[{i}]"), allowed)?;
        }
        Ok(())
    }
}

/// A value left out is not checked.
impl<T: RangeChecked> RangeChecked for Option<T> {
    fn check_within(
        &self,
        field: &str,
        allowed: &RangeInclusive<f64>,
    ) -> Result<(), ScenarioError> {
        match self {
            Some(value) => value.check_within(field, allowed),
            None => Ok(()),
        }
    }
}

/// Checks each `field: allowed_range` of one section of `config` in turn and returns the
/// first failure from the enclosing function, naming the field `section.field`: a field's
/// name is written once, as the code that reads it.
macro_rules! check_fields {
    ($section:expr, $config:expr, { $($field:ident: $allowed:expr),+ $(,)? }) => {{
        let section = $section;
        $(
            RangeChecked::check_within(
                &$config.$field,
                &format!("{section}.{}", stringify!($field)),
                &$allowed,
            )?;
        )+
    }};
}

/// Three fixed coordinates.
pub fn fixed3(v: [f64; 3]) -> [Param; 3] {
    v.map(Param::Fixed)
}

/// Draws three coordinates.
pub fn draw3(params: &[Param; 3], rng: &mut impl Rng) -> [f64; 3] {
    [
        params[0].draw(rng),
        params[1].draw(rng),
        params[2].draw(rng),
    ]
}

fn describe(param: &Param) -> String {
    match param {
        Param::Fixed(v) => format!("{v}"),
        Param::Range { min, max } => format!("range {min}..={max}"),
    }
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Scenario {
    /// Seed of everything random in the episode (parameter draws, noise, wind).
    pub seed: u64,
    /// The drone the episode flies: ranges marked `per = "drone"` were drawn once from it
    /// (when the file was parsed), so every flight with this seed flies the same drone.
    #[serde(default)]
    pub drone_seed: u64,
    /// The camera that watches it: ranges marked `per = "camera"` were drawn from it.
    #[serde(default)]
    pub camera_seed: u64,
    #[serde(default)]
    pub physics: PhysicsConfig,
    #[serde(default)]
    pub drone: DroneConfig,
    #[serde(default)]
    pub cable: CableConfig,
    #[serde(default = "default_payloads")]
    pub payloads: Vec<PayloadConfig>,
    #[serde(default)]
    pub wind: WindConfig,
    #[serde(default)]
    pub camera: CameraConfig,
    #[serde(default)]
    pub distractors: Vec<DistractorConfig>,
    /// What the tracker follows and `sim/truth` reports: the first payload, or the magnet at the
    /// tether's end (the pick-up task, where the payload starts apart from the drone).
    #[serde(default)]
    pub tracked: Tracked,
}

/// The body whose image is the state.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Tracked {
    #[default]
    Payload,
    Magnet,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PhysicsConfig {
    /// Integration rate of the physics.
    pub rate_hz: f64,
    /// Control rate the planner runs at (one tick per period).
    pub control_rate_hz: f64,
    pub gravity_mps2: f64,
    /// Simulation time: from the observation a control tick plans on to its command reaching
    /// the drone's link (the deployment's compute and bus time; the link's own dead time is
    /// the drone's `transport_delay_s`): the episode's median, drawn per episode. The previous
    /// command flies until then. Shorter than a control period. On the wall clock the latency
    /// is real and this is not added.
    pub command_latency_s: Param,
    /// How a tick's latency spreads about the episode's median: the standard deviation of its
    /// logarithm (log-normal per tick, drawn per episode; 0 keeps every tick at the median).
    pub command_latency_tick_log_std: Param,
}

impl Default for PhysicsConfig {
    fn default() -> Self {
        Self {
            rate_hz: 1000.0,
            control_rate_hz: 4.0,
            gravity_mps2: 9.81,
            command_latency_s: 0.0.into(),
            command_latency_tick_log_std: 0.0.into(),
        }
    }
}

/// The drone and its onboard velocity loop.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DroneConfig {
    pub mass_kg: Param,
    /// Time constant of the horizontal velocity loop (and of the vertical one unless
    /// `vertical_time_constant_s` is given).
    pub velocity_time_constant_s: Param,
    /// Dead time between a command arriving and the loop acting on it (horizontal; vertical
    /// too unless `vertical_transport_delay_s` is given).
    pub transport_delay_s: Param,
    /// Dead time plus time constant of the horizontal loop, drawn per episode; given, it
    /// replaces `velocity_time_constant_s`: the time constant is this minus the episode's
    /// dead time (fits of a first order plus dead time trade one for the other, and it is
    /// their sum that the data pin down).
    pub velocity_response_time_s: Option<Param>,
    /// The vertical loop's own time constant, when it differs from the horizontal one.
    pub vertical_time_constant_s: Option<Param>,
    /// The vertical loop's own dead time.
    pub vertical_transport_delay_s: Option<Param>,
    /// The vertical speed per rc unit, when it differs from the horizontal one.
    pub vertical_speed_per_rc_unit_mps: Option<Param>,
    pub max_horizontal_accel_mps2: Param,
    pub max_vertical_accel_mps2: Param,
    /// Integral gain of the first wave's vertical loop (climb-rate P plus an integrator on the
    /// climb-rate error), used when `height_hold` is not given.
    pub vertical_integral_gain_per_s2: Param,
    /// The thrust the motors have beyond hover, as a fraction of g. With a height hold the
    /// sum of what the vertical axis asks at once (the hover trim, the commanded climb, the
    /// feedback and the integrator) is clamped to it, the same margin below hover for a
    /// descent; without one, the climb-rate integrator (trim included). It bounds how heavy a
    /// load that attaches in flight the drone can hold up, and how fast it climbs with one.
    pub thrust_beyond_hover_fraction_of_g: Param,
    /// A flight controller's height hold (`[drone.height_hold]`): the vertical axis holds
    /// its height set-point, and a load that attaches makes the drone dip and come back.
    pub height_hold: Option<HeightHoldConfig>,
    /// Speed reached per rc unit (the Tello SDK's -100..100 stick value).
    pub speed_per_rc_unit_mps: Param,
    /// Standard deviation of the slow horizontal velocity drift (optical-flow hold).
    pub drift_std_mps: Param,
    /// Correlation time of that drift.
    pub drift_correlation_s: Param,
    /// Standard deviation of white noise on the velocity the loop tracks.
    pub velocity_noise_std_mps: Param,
    /// Linear aerodynamic drag of the body relative to the air.
    pub drag_n_per_mps: Param,
    /// Where the drone starts, metres in the world frame.
    pub start_position_m: [Param; 3],
    /// Whether the drone starts flying (true) or sitting on the floor.
    pub start_flying: bool,
}

impl Default for DroneConfig {
    fn default() -> Self {
        Self {
            mass_kg: 0.080.into(),
            velocity_time_constant_s: 0.2.into(),
            transport_delay_s: 0.1.into(),
            velocity_response_time_s: None,
            vertical_time_constant_s: None,
            vertical_transport_delay_s: None,
            vertical_speed_per_rc_unit_mps: None,
            max_horizontal_accel_mps2: 3.5.into(),
            max_vertical_accel_mps2: 2.5.into(),
            vertical_integral_gain_per_s2: 6.0.into(),
            thrust_beyond_hover_fraction_of_g: 0.5.into(),
            height_hold: None,
            speed_per_rc_unit_mps: 0.01.into(),
            drift_std_mps: 0.02.into(),
            drift_correlation_s: 2.0.into(),
            velocity_noise_std_mps: 0.01.into(),
            drag_n_per_mps: 0.0.into(),
            start_position_m: fixed3([0.0, 0.9, 1.35]),
            start_flying: true,
        }
    }
}

/// The gains of a height hold ([`crate::inner_loop::HeightHoldGains`]): a height P loop
/// feeding a climb-rate PI loop, the two climb-rate gains scaled together by one draw.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HeightHoldConfig {
    /// Climb rate asked per metre below the set-point, 1/s.
    pub position_gain_per_s: Param,
    /// Acceleration asked per m/s of climb-rate error, 1/s, before the scale.
    pub velocity_gain_per_s: Param,
    /// Integral gain on the climb-rate error, 1/s², before the scale.
    pub velocity_integral_gain_per_s2: Param,
    /// Multiplies both climb-rate gains: how stiff the episode's drone holds its height.
    pub velocity_gains_scale: Param,
    /// How late the hold sees its tracking errors (sensing, estimation, motor lag), seconds.
    pub reaction_delay_s: Param,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CableConfig {
    pub length_m: Param,
    /// Mass of the magnet at the tether's end, carried even without a payload.
    pub magnet_mass_kg: Param,
    /// Linear damping of the swing relative to the drone (air, string friction).
    pub swing_damping_n_per_mps: Param,
    /// Distance from the magnet within which a resting payload is picked up.
    pub capture_radius_m: Param,
    /// Radius of the magnet, drawn as a sphere at the tether's end (a fixed number).
    pub magnet_radius_m: f64,
    /// Colour of the magnet as blue, green, red.
    pub magnet_colour_bgr: [u8; 3],
}

impl Default for CableConfig {
    fn default() -> Self {
        Self {
            length_m: 0.24.into(),
            magnet_mass_kg: 0.002.into(),
            swing_damping_n_per_mps: 0.002.into(),
            capture_radius_m: 0.03.into(),
            magnet_radius_m: 0.005,
            magnet_colour_bgr: [70, 70, 75],
        }
    }
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PayloadConfig {
    pub mass_kg: Param,
    /// Radius of the payload, drawn as a sphere.
    pub radius_m: Param,
    /// Hanging from the magnet at the start (true), or resting at `position_m`.
    pub attached: bool,
    /// Resting position (its centre), used when not attached.
    pub position_m: [Param; 3],
    /// Colour as blue, green, red.
    pub colour_bgr: [u8; 3],
    /// How it hangs once attached: `false`, the string is tied to it and its centre is the
    /// tether's end (the paper's trajectory experiments); `true`, the magnet holds it and it
    /// hangs just beneath the magnet, which stays in view (the pick-up task).
    pub hangs_below_magnet: bool,
}

fn default_payloads() -> Vec<PayloadConfig> {
    vec![PayloadConfig::default()]
}

impl Default for PayloadConfig {
    fn default() -> Self {
        Self {
            mass_kg: 0.015.into(),
            radius_m: 0.0125.into(),
            attached: true,
            position_m: fixed3([0.0, 0.0, 0.0125]),
            colour_bgr: [30, 70, 220],
            hangs_below_magnet: false,
        }
    }
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct WindConfig {
    /// Steady wind, m/s in the world frame.
    pub mean_mps: [Param; 3],
    /// Standard deviation of the gust velocity per axis.
    pub gust_std_mps: Param,
    pub gust_correlation_s: Param,
    /// Drag of the payload relative to the air (per m/s).
    pub payload_drag_n_per_mps: Param,
}

impl Default for WindConfig {
    fn default() -> Self {
        Self {
            mean_mps: fixed3([0.0; 3]),
            gust_std_mps: 0.0.into(),
            gust_correlation_s: 1.0.into(),
            payload_drag_n_per_mps: 0.0.into(),
        }
    }
}

#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CameraConfig {
    pub width_px: u32,
    pub height_px: u32,
    pub frame_rate_hz: f64,
    pub fx_px: Param,
    pub fy_px: Param,
    pub cx_px: Param,
    pub cy_px: Param,
    /// OpenCV distortion coefficients k1, k2, p1, p2, k3.
    pub distortion: [Param; 5],
    /// Camera centre in the world frame.
    pub position_m: [Param; 3],
    /// A world point the optical axis passes through.
    pub look_at_m: [Param; 3],
    /// Standard deviation of per-pixel sensor noise, grey levels.
    pub noise_std: Param,
    /// Exposure gain drawn per frame from this range (1 = nominal).
    pub exposure_gain: Param,
    /// Exposure time over which moving objects blur; 0 disables motion blur.
    pub exposure_time_s: Param,
    /// Capture latency, drawn per episode: a published frame shows the scene as it was this
    /// long before (exposure start to the frame reaching the application).
    pub latency_s: Param,
    /// Spread of each frame's latency beyond `latency_s`, drawn uniformly per frame from
    /// `0..latency_jitter_s` (the phase of the camera's own frame clock against the
    /// planner's tick); its width is drawn per episode.
    pub latency_jitter_s: Param,
    /// JPEG quality of the camera's compressed stream (a webcam's MJPEG), 1–100, drawn per
    /// episode and rounded to a whole number; frames are encoded and decoded at it before
    /// they go out. Absent: uncompressed frames.
    pub jpeg_quality: Option<Param>,
}

impl Default for CameraConfig {
    fn default() -> Self {
        Self {
            width_px: 640,
            height_px: 480,
            frame_rate_hz: 30.0,
            fx_px: 580.5.into(),
            fy_px: 576.6.into(),
            cx_px: 315.3.into(),
            cy_px: 247.5.into(),
            distortion: [
                0.134.into(),
                (-0.312).into(),
                0.0.into(),
                0.0.into(),
                0.0.into(),
            ],
            position_m: fixed3([0.0, 0.0, 1.0]),
            look_at_m: fixed3([0.0, 1.0, 1.0]),
            noise_std: 2.0.into(),
            exposure_gain: 1.0.into(),
            exposure_time_s: 0.0.into(),
            latency_s: 0.0.into(),
            latency_jitter_s: 0.0.into(),
            jpeg_quality: None,
        }
    }
}

/// A coloured object in the scene that is not the payload (for vision tests).
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DistractorConfig {
    pub position_m: [Param; 3],
    pub radius_m: Param,
    pub colour_bgr: [u8; 3],
}

impl CameraConfig {
    /// This camera with every range drawn.
    pub fn drawn(&self, rng: &mut impl Rng) -> Self {
        let mut d = |p: &Param| Param::Fixed(p.draw(rng));
        Self {
            width_px: self.width_px,
            height_px: self.height_px,
            frame_rate_hz: self.frame_rate_hz,
            fx_px: d(&self.fx_px),
            fy_px: d(&self.fy_px),
            cx_px: d(&self.cx_px),
            cy_px: d(&self.cy_px),
            distortion: self.distortion.map(|k| d(&k)),
            position_m: self.position_m.map(|p| d(&p)),
            look_at_m: self.look_at_m.map(|p| d(&p)),
            noise_std: d(&self.noise_std),
            exposure_gain: self.exposure_gain,
            exposure_time_s: d(&self.exposure_time_s),
            // Drawn by the world from streams of their own (see `World::new`), so that
            // scenarios written before they existed keep their episodes.
            latency_s: self.latency_s,
            latency_jitter_s: self.latency_jitter_s,
            jpeg_quality: self.jpeg_quality,
        }
    }
}

/// Tables merge key by key; anything else the overlay gives replaces the base's.
fn merge_tables(base: &mut toml::Table, overlay: toml::Table) {
    for (key, value) in overlay {
        match (base.get_mut(&key), value) {
            // A parameter's range is one value: the overlay's replaces the base's whole, so
            // that a plain `{ min, max }` does not inherit the base's `per`.
            (Some(toml::Value::Table(b)), toml::Value::Table(o))
                if !unit_draws::is_parameter(&o) =>
            {
                merge_tables(b, o)
            }
            (_, value) => {
                base.insert(key, value);
            }
        }
    }
}

/// A scenario table with its `base` (and the base's base) laid under it.
fn resolve_bases(
    mut table: toml::Table,
    origin: &str,
    dir: Option<&Path>,
    depth: usize,
) -> Result<toml::Table, ScenarioError> {
    let Some(base) = table.remove("base") else {
        return Ok(table);
    };
    let bad = |reason: String| invalid("base", format!("{origin}: {reason}"));
    if depth >= 4 {
        return Err(bad("more than 4 bases deep (a cycle?)".into()));
    }
    let name = base
        .as_str()
        .ok_or_else(|| bad("must be a scenario name or a file".into()))?;
    let (text, base_origin, base_dir) = match name {
        "realistic" => (REALISTIC_TOML.to_owned(), name.to_owned(), None),
        "simple" => (SIMPLE_TOML.to_owned(), name.to_owned(), None),
        file => {
            let dir = dir.ok_or_else(|| {
                bad(format!(
                    "`{file}`: only \"realistic\" or \"simple\" here, not a file"
                ))
            })?;
            let path = dir.join(file);
            let text = std::fs::read_to_string(&path).map_err(|source| ScenarioError::Read {
                path: path.display().to_string(),
                source,
            })?;
            (
                text,
                path.display().to_string(),
                path.parent().map(Path::to_path_buf),
            )
        }
    };
    let parsed: toml::Table = text
        .parse()
        .map_err(|e: toml::de::Error| ScenarioError::Parse {
            path: base_origin.clone(),
            message: e.to_string(),
        })?;
    let mut merged = resolve_bases(parsed, &base_origin, base_dir.as_deref(), depth + 1)?;
    merge_tables(&mut merged, table);
    Ok(merged)
}

impl Scenario {
    /// Reads, parses and validates a scenario file. A file whose `base` names another
    /// scenario (`"realistic"`, `"simple"`, or a file relative to this one) is laid over it.
    pub fn load(path: &Path) -> Result<Self, ScenarioError> {
        let text = std::fs::read_to_string(path).map_err(|source| ScenarioError::Read {
            path: path.display().to_string(),
            source,
        })?;
        Self::parse_in(&text, &path.display().to_string(), path.parent())
    }

    /// Parses and validates scenario TOML; `origin` names it in errors. A `base` may name a
    /// built-in scenario only (there is no directory to find a file in).
    pub fn parse(text: &str, origin: &str) -> Result<Self, ScenarioError> {
        Self::parse_in(text, origin, None)
    }

    fn parse_in(text: &str, origin: &str, dir: Option<&Path>) -> Result<Self, ScenarioError> {
        Self::parse_units(text, origin, dir, Units::Drawn)
    }

    /// The scenario with every drone and camera it can draw: ranges marked `per = "drone"` or
    /// `per = "camera"` stay ranges (widened by their flight jitter). For checks that must
    /// hold across the lab, not on one drone; a flight is always of one drone.
    pub fn parse_every_unit(text: &str, origin: &str) -> Result<Self, ScenarioError> {
        Self::parse_units(text, origin, None, Units::Every)
    }

    fn parse_units(
        text: &str,
        origin: &str,
        dir: Option<&Path>,
        units: Units,
    ) -> Result<Self, ScenarioError> {
        let parse_error = |message: String| ScenarioError::Parse {
            path: origin.to_owned(),
            message,
        };
        let table: toml::Table = text
            .parse()
            .map_err(|e: toml::de::Error| parse_error(e.to_string()))?;
        let based = table.contains_key("base");
        let mut table = resolve_bases(table, origin, dir, 0)?;
        let per_unit = unit_draws::resolve(&mut table, units)?;
        let scenario: Scenario = if based || per_unit > 0 {
            toml::Value::Table(table)
                .try_into()
                .map_err(|e: toml::de::Error| parse_error(e.to_string()))?
        } else {
            // Without a base, straight from the text: errors keep their line numbers.
            toml::from_str(text).map_err(|e| parse_error(e.to_string()))?
        };
        scenario.validate()?;
        Ok(scenario)
    }

    /// `overlay`'s tables laid over `base`'s (scenario TOML both), as a `base` key does: a key
    /// the overlay gives replaces the base's, tables merge key by key, arrays (the payloads)
    /// are replaced whole. The overlay's own `base`, if any, is dropped. Returns the merged
    /// TOML, checked to be a valid scenario.
    pub fn layered_toml(base: &str, overlay: &str) -> Result<String, ScenarioError> {
        let parse = |text: &str, which: &str| {
            text.parse::<toml::Table>()
                .map_err(|e| ScenarioError::Parse {
                    path: which.to_owned(),
                    message: e.to_string(),
                })
        };
        let mut merged = resolve_bases(
            parse(base, "the base scenario")?,
            "the base scenario",
            None,
            0,
        )?;
        let mut overlay = parse(overlay, "the overlay scenario")?;
        overlay.remove("base");
        merge_tables(&mut merged, overlay);
        let text = toml::to_string(&merged).map_err(|e| ScenarioError::Parse {
            path: "the layered scenario".into(),
            message: e.to_string(),
        })?;
        Self::parse(&text, "the layered scenario")?;
        Ok(text)
    }

    /// The episode a sim node flies: the scenario file (or the built-in one), with the seed
    /// and a fixed cable length put in where given. Shared by the sim and by anything that
    /// must reproduce its episode (the oracle).
    pub fn for_episode(
        path: Option<&Path>,
        seed: Option<u64>,
        cable_length_m: Option<f64>,
    ) -> Result<Self, ScenarioError> {
        let mut scenario = match path {
            Some(path) => Self::load(path)?,
            None => Self::default_scenario(),
        };
        if let Some(seed) = seed {
            scenario.seed = seed;
        }
        if let Some(length) = cable_length_m {
            if !(length.is_finite() && (0.02..=2.0).contains(&length)) {
                return Err(invalid(
                    "cable.length_m",
                    format!("a cable of {length} m is outside 0.02..=2 m"),
                ));
            }
            scenario.cable.length_m = Param::Fixed(length);
        }
        Ok(scenario)
    }

    /// The scenario flown when none is named: [`Scenario::realistic`].
    pub fn default_scenario() -> Self {
        Self::realistic()
    }

    /// The realistic lab, `deploy/scenarios/realistic.toml`: the delays, lags and noise
    /// measured on a real Tello and webcam, each cited in the file.
    pub fn realistic() -> Self {
        Self::parse(REALISTIC_TOML, "deploy/scenarios/realistic.toml")
            .expect("the built-in realistic scenario is valid")
    }

    /// The first, gentler lab, `deploy/scenarios/simple.toml`: 0.1 s dead time, τ 0.2 s, one
    /// response for every axis, a camera without latency or compression. Every field a
    /// scenario file leaves out takes its value from here.
    pub fn simple() -> Self {
        Self::parse(SIMPLE_TOML, "deploy/scenarios/simple.toml")
            .expect("the built-in simple scenario is valid")
    }

    /// Checks every value once, before anything starts: each must be finite and within the
    /// range its field allows, and the fields must agree with each other (a command acts
    /// within its tick, the camera looks somewhere). The error names the first field that
    /// fails, in the order of the sections and fields below.
    pub fn validate(&self) -> Result<(), ScenarioError> {
        validate_physics(&self.physics)?;
        validate_drone(&self.drone)?;
        validate_cable(&self.cable)?;
        validate_payloads(&self.payloads)?;
        validate_wind(&self.wind)?;
        validate_camera(&self.camera)?;
        validate_distractors(&self.distractors)
    }
}

/// `[physics]`: the rates, gravity and the command latency.
fn validate_physics(p: &PhysicsConfig) -> Result<(), ScenarioError> {
    // The command of a tick acts within that tick: at least a physics step before the next.
    let period_s = 1.0 / p.control_rate_hz;
    check_fields!("physics", p, {
        rate_hz: 200.0..=100_000.0,
        control_rate_hz: 0.5..=100.0,
        gravity_mps2: 0.0..=100.0,
        command_latency_s: 0.0..=period_s - 1.0 / p.rate_hz,
        command_latency_tick_log_std: 0.0..=1.0,
    });
    Ok(())
}

/// `[drone]` and its `[drone.height_hold]`.
fn validate_drone(d: &DroneConfig) -> Result<(), ScenarioError> {
    check_fields!("drone", d, {
        mass_kg: 0.01..=10.0,
        velocity_time_constant_s: 0.01..=5.0,
        transport_delay_s: 0.0..=1.0,
        velocity_response_time_s: 0.01..=6.0,
    });
    check_response_leaves_time_constant(d)?;
    check_fields!("drone", d, {
        vertical_time_constant_s: 0.01..=5.0,
        vertical_transport_delay_s: 0.0..=1.0,
        vertical_speed_per_rc_unit_mps: 0.0001..=1.0,
        max_horizontal_accel_mps2: 0.1..=100.0,
        max_vertical_accel_mps2: 0.1..=100.0,
        vertical_integral_gain_per_s2: 0.0..=1000.0,
        thrust_beyond_hover_fraction_of_g: 0.05..=3.0,
    });
    if let Some(hold) = &d.height_hold {
        check_fields!("drone.height_hold", hold, {
            position_gain_per_s: 0.0..=100.0,
            velocity_gain_per_s: 0.0..=1000.0,
            velocity_integral_gain_per_s2: 0.0..=1000.0,
            velocity_gains_scale: 0.0..=100.0,
            reaction_delay_s: 0.0..=1.0,
        });
    }
    check_fields!("drone", d, {
        speed_per_rc_unit_mps: 0.0001..=1.0,
        drift_std_mps: 0.0..=1.0,
        drift_correlation_s: 0.01..=1000.0,
        velocity_noise_std_mps: 0.0..=1.0,
        drag_n_per_mps: 0.0..=10.0,
        start_position_m: -100.0..=100.0,
    });
    // The floor is z = 0.
    d.start_position_m[2].check_within("drone.start_position_m[2]", &(0.0..=100.0))
}

/// A horizontal response time, where given, less the longest dead time must leave a time
/// constant: the shortest response is checked against the longest delay.
fn check_response_leaves_time_constant(d: &DroneConfig) -> Result<(), ScenarioError> {
    let Some(response) = &d.velocity_response_time_s else {
        return Ok(());
    };
    let (shortest, _) = response.bounds();
    let (_, longest_delay) = d.transport_delay_s.bounds();
    if shortest - longest_delay < 0.01 {
        return Err(invalid(
            "drone.velocity_response_time_s",
            format!(
                "its shortest {shortest} s less the longest transport_delay_s {longest_delay} s leaves no time constant (at least 0.01 s)"
            ),
        ));
    }
    Ok(())
}

/// `[cable]`.
fn validate_cable(c: &CableConfig) -> Result<(), ScenarioError> {
    check_fields!("cable", c, {
        length_m: 0.01..=5.0,
        magnet_mass_kg: 0.0001..=1.0,
        swing_damping_n_per_mps: 0.0..=10.0,
        capture_radius_m: 0.0..=1.0,
        magnet_radius_m: 0.001..=0.1,
    });
    Ok(())
}

/// `[[payloads]]`: at most 8, at most one of them attached at the start.
fn validate_payloads(payloads: &[PayloadConfig]) -> Result<(), ScenarioError> {
    if payloads.len() > 8 {
        return Err(invalid(
            "payloads",
            format!("{} payloads, at most 8", payloads.len()),
        ));
    }
    if payloads.iter().filter(|p| p.attached).count() > 1 {
        return Err(invalid(
            "payloads",
            "at most one payload can start attached",
        ));
    }
    for (i, pl) in payloads.iter().enumerate() {
        check_fields!(format!("payloads[{i}]"), pl, {
            mass_kg: 0.0001..=5.0,
            radius_m: 0.001..=0.5,
            position_m: -100.0..=100.0,
        });
    }
    Ok(())
}

/// `[wind]`.
fn validate_wind(w: &WindConfig) -> Result<(), ScenarioError> {
    check_fields!("wind", w, {
        mean_mps: -20.0..=20.0,
        gust_std_mps: 0.0..=20.0,
        gust_correlation_s: 0.01..=1000.0,
        payload_drag_n_per_mps: 0.0..=10.0,
    });
    Ok(())
}

/// `[camera]`: the image, the intrinsics, a pose that looks somewhere, the sensor.
fn validate_camera(cam: &CameraConfig) -> Result<(), ScenarioError> {
    check_fields!("camera", cam, {
        width_px: 16.0..=4096.0,
        height_px: 16.0..=4096.0,
        frame_rate_hz: 1.0..=1000.0,
        fx_px: 1.0..=100_000.0,
        fy_px: 1.0..=100_000.0,
        cx_px: 0.0..=f64::from(cam.width_px),
        cy_px: 0.0..=f64::from(cam.height_px),
        distortion: -10.0..=10.0,
        position_m: -100.0..=100.0,
        look_at_m: -100.0..=100.0,
    });
    check_optical_axis(cam)?;
    check_fields!("camera", cam, {
        noise_std: 0.0..=100.0,
        exposure_gain: 0.05..=20.0,
        exposure_time_s: 0.0..=0.5,
        latency_s: 0.0..=1.0,
        latency_jitter_s: 0.0..=1.0,
        jpeg_quality: 1.0..=100.0,
    });
    Ok(())
}

/// The camera must look from its position towards a distinct point, not straight up or down.
/// Checked on the nominal pose; ranges are expected to stay near it.
fn check_optical_axis(cam: &CameraConfig) -> Result<(), ScenarioError> {
    let axis: Vec<f64> = (0..3)
        .map(|i| cam.look_at_m[i].value() - cam.position_m[i].value())
        .collect();
    if axis.iter().map(|a| a * a).sum::<f64>().sqrt() < 1e-6 {
        return Err(invalid(
            "camera.look_at_m",
            "must differ from camera.position_m",
        ));
    }
    if axis[0].hypot(axis[1]) < 1e-6 {
        return Err(invalid(
            "camera.look_at_m",
            "a camera looking straight up or down is not supported",
        ));
    }
    Ok(())
}

/// `[[distractors]]`.
fn validate_distractors(distractors: &[DistractorConfig]) -> Result<(), ScenarioError> {
    for (i, dist) in distractors.iter().enumerate() {
        check_fields!(format!("distractors[{i}]"), dist, {
            radius_m: 0.001..=1.0,
            position_m: -100.0..=100.0,
        });
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn built_in_scenarios_are_valid() {
        for s in [Scenario::simple(), Scenario::realistic()] {
            assert_eq!(s.payloads.len(), 1);
        }
    }

    #[test]
    fn the_simple_file_is_the_code_defaults() {
        // simple.toml documents every field: it must say what a left-out field takes.
        let file = Scenario::simple();
        let empty = Scenario::parse("seed = 1\n", "empty").unwrap();
        assert_eq!(format!("{file:?}"), format!("{empty:?}"));
    }

    #[test]
    fn a_base_is_laid_under_the_file() {
        let s = Scenario::parse(
            "base = \"realistic\"\nseed = 9\n[cable]\nlength_m = 0.3\n",
            "t.toml",
        )
        .unwrap();
        let realistic = Scenario::realistic();
        assert_eq!(s.seed, 9);
        assert_eq!(s.cable.length_m, Param::Fixed(0.3));
        // The rest of [cable] and every other section come from the base.
        assert_eq!(
            s.cable.swing_damping_n_per_mps,
            realistic.cable.swing_damping_n_per_mps
        );
        assert_eq!(s.camera, realistic.camera);
        // A file base, relative to the file; a bad one is named.
        let dir = std::env::temp_dir().join(format!("skyhook-base-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(
            dir.join("lab.toml"),
            "seed = 1\n[camera]\nnoise_std = 7.0\n",
        )
        .unwrap();
        std::fs::write(dir.join("task.toml"), "base = \"lab.toml\"\nseed = 2\n").unwrap();
        let s = Scenario::load(&dir.join("task.toml")).unwrap();
        assert_eq!((s.seed, s.camera.noise_std), (2, Param::Fixed(7.0)));
        std::fs::write(dir.join("bad.toml"), "base = \"nowhere.toml\"\nseed = 2\n").unwrap();
        let err = Scenario::load(&dir.join("bad.toml")).unwrap_err();
        assert!(err.to_string().contains("nowhere.toml"), "{err}");
        let err = Scenario::parse("base = 3\nseed = 1\n", "t.toml").unwrap_err();
        assert!(err.to_string().contains("base"), "{err}");
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn an_overlay_range_replaces_a_per_drone_range_whole() {
        // realistic.toml draws the dead time per drone; a file that gives its own range means
        // that range, drawn per flight, not the base's `per` with the file's bounds.
        let s = Scenario::parse(
            "base = \"realistic\"\nseed = 2\n[drone]\ntransport_delay_s = { min = 0.1, max = 0.2 }\n",
            "t.toml",
        )
        .unwrap();
        assert_eq!(
            s.drone.transport_delay_s,
            Param::Range { min: 0.1, max: 0.2 }
        );
        // The base's own per-drone draw: one value with its flight jitter around it.
        let lab = Scenario::realistic();
        let Param::Range { min, max } = lab.drone.transport_delay_s else {
            panic!("the realistic dead time has a flight jitter");
        };
        assert!((max - min - 0.04).abs() < 1e-12 && min >= 0.2 && max <= 0.37);
    }

    #[test]
    fn the_pickup_task_flies_in_the_realistic_lab() {
        let text = include_str!("../../../deploy/scenarios/pickup.toml");
        let s = Scenario::parse(text, "pickup.toml").unwrap();
        assert_eq!(s.tracked, Tracked::Magnet);
        assert_eq!(s.camera.latency_s, Scenario::realistic().camera.latency_s);
    }

    #[test]
    fn missing_seed_is_refused_by_name() {
        let err = Scenario::parse("[cable]\nlength_m = 0.3\n", "t.toml").unwrap_err();
        assert!(err.to_string().contains("seed"), "{err}");
    }

    #[test]
    fn negative_cable_length_is_refused_by_name() {
        let err = Scenario::parse("seed = 1\n[cable]\nlength_m = -0.3\n", "t.toml").unwrap_err();
        assert!(err.to_string().contains("cable.length_m"), "{err}");
    }

    #[test]
    fn unknown_key_is_refused_by_name() {
        let err = Scenario::parse("seed = 1\ncable_lenght = 0.3\n", "t.toml").unwrap_err();
        assert!(err.to_string().contains("cable_lenght"), "{err}");
    }

    #[test]
    fn inverted_range_is_refused() {
        let text = "seed = 1\n[cable]\nlength_m = { min = 0.3, max = 0.18 }\n";
        let err = Scenario::parse(text, "t.toml").unwrap_err();
        assert!(err.to_string().contains("cable.length_m"), "{err}");
    }

    #[test]
    fn ranges_are_drawn_within_bounds() {
        let mut rng = rand::rngs::StdRng::seed_from_u64(3);
        let p = Param::Range {
            min: 0.18,
            max: 0.3,
        };
        for _ in 0..100 {
            let v = p.draw(&mut rng);
            assert!((0.18..=0.3).contains(&v));
        }
    }

    use rand::SeedableRng;
}

#[cfg(test)]
mod fuzz {
    use super::*;
    use proptest::prelude::*;

    proptest! {
        #[test]
        fn arbitrary_text_never_panics(text in "\\PC{0,300}") {
            let _ = Scenario::parse(&text, "fuzz");
        }

        #[test]
        fn any_cable_length_is_accepted_or_refused_by_name(length in -10.0f64..10.0) {
            match Scenario::parse(&format!("seed = 1\n[cable]\nlength_m = {length}\n"), "fuzz") {
                Ok(s) => prop_assert!((0.01..=5.0).contains(&s.cable.length_m.value())),
                Err(e) => prop_assert!(e.to_string().contains("cable.length_m")),
            }
        }
    }
}
