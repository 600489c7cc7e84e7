//! The flight envelope: limits that hold whatever a commander sends, applied identically
//! wherever a drone is flown (the simulated drone before its inner loop, `tello-bridge` before
//! it sends `rc`).
//!
//! - a speed cap per axis, on the bus's m/s (the Tello flies `100 × speed_per_rc_unit` times
//!   that: 1.36–1.84 horizontally, 0.4–0.6 vertically in the realistic lab's measurements);
//! - a height floor and ceiling;
//! - a horizontal geofence, a box in the world frame.
//!
//! The height and geofence limits look ahead: a command is cut to zero on an axis where it
//! points outward and the drone would be at or past the limit within `stopping_time_s`, at
//! the faster of the velocity it flies now and the one the command asks for (the command
//! times the fastest speed the drone flies per commanded m/s, `speed_gain_*`). Judging by the
//! velocity now alone lets a drone that starts from rest creep past the limit: the cut lifts
//! as it slows, and the command in flight through the drone's dead time accelerates it again.
//! The time must cover the drone's reaction to a cut: the dead time between a command and the
//! drone moving plus its velocity loop's time constant (measured on a Tello: up to 0.5 s and
//! 0.9 s horizontally, 0.4 s and 0.3 s vertically, see `deploy/scenarios/realistic.toml`),
//! so the defaults are 1.5 s and 0.7 s. A model of that loop (first order plus dead time,
//! the vertical axis with its integrator) stopped inside the limit for every corner of the
//! measured ranges with these defaults, 0.29 m to spare horizontally and 0.04 m vertically,
//! where judging by the velocity now overshot by 0.55 m and 0.17 m. Motion already under way
//! beyond that is not braked actively: the envelope only ever removes motion.

use std::fmt;

use skyhook_msgs::Velocity3;

/// A box in the world frame's horizontal plane that the drone must stay within.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Geofence {
    pub x_min_m: f64,
    pub x_max_m: f64,
    pub y_min_m: f64,
    pub y_max_m: f64,
}

impl std::fmt::Display for Geofence {
    /// `x_min,x_max,y_min,y_max`, as [`FromStr`](std::str::FromStr) reads it.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{},{},{},{}",
            self.x_min_m, self.x_max_m, self.y_min_m, self.y_max_m
        )
    }
}

impl serde::Serialize for Geofence {
    fn serialize<S: serde::Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        crate::command_line::as_text(self, serializer)
    }
}

impl std::str::FromStr for Geofence {
    type Err = String;

    /// `x_min,x_max,y_min,y_max` in metres.
    fn from_str(text: &str) -> Result<Self, String> {
        let values: Vec<f64> = text
            .split(',')
            .map(|v| {
                v.trim()
                    .parse::<f64>()
                    .map_err(|e| format!("`{v}` is not a number: {e}"))
            })
            .collect::<Result<_, _>>()?;
        let [x_min_m, x_max_m, y_min_m, y_max_m] = values[..] else {
            return Err(format!(
                "a geofence is four numbers x_min,x_max,y_min,y_max (metres), got {}",
                values.len()
            ));
        };
        let fence = Self {
            x_min_m,
            x_max_m,
            y_min_m,
            y_max_m,
        };
        fence.check().map_err(|e| e.to_string())?;
        Ok(fence)
    }
}

impl Geofence {
    fn check(&self) -> Result<(), EnvelopeError> {
        for (name, v) in [
            ("geofence x_min_m", self.x_min_m),
            ("geofence x_max_m", self.x_max_m),
            ("geofence y_min_m", self.y_min_m),
            ("geofence y_max_m", self.y_max_m),
        ] {
            if !v.is_finite() {
                return Err(EnvelopeError(format!("{name} = {v} is not finite")));
            }
        }
        if self.x_min_m >= self.x_max_m || self.y_min_m >= self.y_max_m {
            return Err(EnvelopeError(format!(
                "the geofence's minimum must be below its maximum on each axis: x {}..{}, y {}..{}",
                self.x_min_m, self.x_max_m, self.y_min_m, self.y_max_m
            )));
        }
        Ok(())
    }

    /// Whether `(x, y)` lies inside (boundary included).
    pub fn contains(&self, x_m: f64, y_m: f64) -> bool {
        (self.x_min_m..=self.x_max_m).contains(&x_m) && (self.y_min_m..=self.y_max_m).contains(&y_m)
    }
}

/// An envelope that cannot hold: what is wrong with it.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("flight envelope: {0}")]
pub struct EnvelopeError(String);

/// The realistic lab's fastest Tello per commanded m/s: horizontally, vertically.
pub const DEFAULT_SPEED_GAIN: [f64; 2] = [1.84, 0.6];

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Envelope {
    /// Largest commanded speed per axis, the bus's m/s.
    pub max_speed_mps: f64,
    /// The drone may not descend toward a height below this.
    pub height_floor_m: f64,
    /// ... nor climb toward one above this.
    pub height_ceiling_m: f64,
    pub geofence: Option<Geofence>,
    /// How far ahead the geofence looks, at the drone's current velocity.
    pub stopping_time_s: f64,
    /// How far ahead the height floor and ceiling look.
    pub vertical_stopping_time_s: f64,
    /// The fastest the drone flies per commanded m/s, horizontally and vertically (a Tello:
    /// 100 × 0.0184 and 100 × 0.006 m/s per rc unit, the realistic lab's upper bounds).
    pub speed_gain: [f64; 2],
}

impl Default for Envelope {
    fn default() -> Self {
        Self {
            max_speed_mps: 0.8,
            height_floor_m: 0.2,
            height_ceiling_m: 1.8,
            geofence: None,
            stopping_time_s: 1.5,
            vertical_stopping_time_s: 0.7,
            speed_gain: DEFAULT_SPEED_GAIN,
        }
    }
}

/// Where the drone is and how fast it flies, as well as the drone's path knows it: the
/// simulator exactly; the bridge from the Tello's time-of-flight height and its velocity
/// odometry. A part not known is not limited on.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct DroneFix {
    pub height_m: Option<f64>,
    /// World-frame x, y.
    pub horizontal_m: Option<[f64; 2]>,
    /// World-frame velocity now (zero where unknown).
    pub velocity_mps: Velocity3,
}

/// One limit of the envelope.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Limit {
    Speed,
    Floor,
    Ceiling,
    Geofence,
}

impl Limit {
    pub const ALL: [Limit; 4] = [Limit::Speed, Limit::Floor, Limit::Ceiling, Limit::Geofence];

    fn bit(self) -> u8 {
        1 << self as u8
    }
}

impl fmt::Display for Limit {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Limit::Speed => "speed cap",
            Limit::Floor => "height floor",
            Limit::Ceiling => "height ceiling",
            Limit::Geofence => "geofence",
        })
    }
}

/// A command after the envelope, and which limits changed it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Limited {
    pub velocity: Velocity3,
    hit: u8,
}

impl Limited {
    pub fn hit(&self, limit: Limit) -> bool {
        self.hit & limit.bit() != 0
    }

    /// The limits that changed the command.
    pub fn limits(&self) -> impl Iterator<Item = Limit> + '_ {
        Limit::ALL.into_iter().filter(|l| self.hit(*l))
    }

    pub fn changed(&self) -> bool {
        self.hit != 0
    }
}

impl Envelope {
    pub fn check(&self) -> Result<(), EnvelopeError> {
        let positive = |name: &str, v: f64| {
            if v.is_finite() && v > 0.0 {
                Ok(())
            } else {
                Err(EnvelopeError(format!(
                    "{name} = {v} must be finite and above 0"
                )))
            }
        };
        positive("max_speed_mps", self.max_speed_mps)?;
        positive("height_ceiling_m", self.height_ceiling_m)?;
        positive("horizontal speed gain", self.speed_gain[0])?;
        positive("vertical speed gain", self.speed_gain[1])?;
        if !(self.height_floor_m.is_finite() && self.height_floor_m < self.height_ceiling_m) {
            return Err(EnvelopeError(format!(
                "height_floor_m = {} must be finite and below height_ceiling_m = {}",
                self.height_floor_m, self.height_ceiling_m
            )));
        }
        for (name, t) in [
            ("stopping_time_s", self.stopping_time_s),
            ("vertical_stopping_time_s", self.vertical_stopping_time_s),
        ] {
            if !(t.is_finite() && t >= 0.0) {
                return Err(EnvelopeError(format!(
                    "{name} = {t} must be finite and at least 0"
                )));
            }
        }
        if let Some(fence) = &self.geofence {
            fence.check()?;
        }
        Ok(())
    }

    /// The command `velocity` as the envelope lets it through for a drone at `fix`.
    pub fn limit(&self, velocity: Velocity3, fix: &DroneFix) -> Limited {
        let mut hit = 0u8;
        let m = self.max_speed_mps;
        let mut capped = |v: f64| {
            // A non-finite command never reaches here (the decoder refuses it), but an
            // envelope must not pass one on: it becomes a stop.
            if !v.is_finite() {
                hit |= Limit::Speed.bit();
                return 0.0;
            }
            if v.abs() > m {
                hit |= Limit::Speed.bit();
            }
            v.clamp(-m, m)
        };
        let mut out = Velocity3 {
            x_mps: capped(velocity.x_mps),
            y_mps: capped(velocity.y_mps),
            z_mps: capped(velocity.z_mps),
        };
        // Cuts `command` when it points outward past [lo, hi] for a drone at `position` now or
        // where it gets within `look_s` at the faster of its `speed` now and the command's
        // (times `gain`).
        let cut = |command: &mut f64,
                   position: f64,
                   speed: f64,
                   gain: f64,
                   look_s: f64,
                   lo: f64,
                   hi: f64|
         -> Option<bool> {
            let asked = *command * gain;
            if *command < 0.0 && (position <= lo || position + speed.min(asked) * look_s <= lo) {
                *command = 0.0;
                Some(false)
            } else if *command > 0.0
                && (position >= hi || position + speed.max(asked) * look_s >= hi)
            {
                *command = 0.0;
                Some(true)
            } else {
                None
            }
        };
        if let Some(h) = fix.height_m {
            match cut(
                &mut out.z_mps,
                h,
                fix.velocity_mps.z_mps,
                self.speed_gain[1],
                self.vertical_stopping_time_s,
                self.height_floor_m,
                self.height_ceiling_m,
            ) {
                Some(false) => hit |= Limit::Floor.bit(),
                Some(true) => hit |= Limit::Ceiling.bit(),
                None => {}
            }
        }
        if let (Some(fence), Some([x, y])) = (&self.geofence, fix.horizontal_m) {
            let vx = fix.velocity_mps.x_mps;
            let vy = fix.velocity_mps.y_mps;
            let look_s = self.stopping_time_s;
            let gain = self.speed_gain[0];
            if cut(
                &mut out.x_mps,
                x,
                vx,
                gain,
                look_s,
                fence.x_min_m,
                fence.x_max_m,
            )
            .is_some()
                | cut(
                    &mut out.y_mps,
                    y,
                    vy,
                    gain,
                    look_s,
                    fence.y_min_m,
                    fence.y_max_m,
                )
                .is_some()
            {
                hit |= Limit::Geofence.bit();
            }
        }
        Limited { velocity: out, hit }
    }
}

/// An [`Envelope`] in force on one drone path, counting and logging what it changes: one
/// count and one rate-limited warning per limit, naming the limit and the sender.
#[derive(Debug)]
pub struct EnvelopeGuard {
    pub envelope: Envelope,
    hits: [crate::warning::RateLimited; 4],
}

impl EnvelopeGuard {
    pub fn new(envelope: Envelope) -> Self {
        Self {
            envelope,
            hits: Default::default(),
        }
    }

    /// The command to fly: `velocity` through the envelope for a drone at `fix`, sent by
    /// `sender` (named in the warning).
    pub fn apply(
        &mut self,
        velocity: Velocity3,
        fix: &DroneFix,
        sender: Option<&str>,
    ) -> Velocity3 {
        let limited = self.envelope.limit(velocity, fix);
        for limit in limited.limits() {
            if let Some(due) = self.hits[limit as usize].note() {
                tracing::warn!(
                    limit = %limit,
                    sender = sender.unwrap_or("(none)"),
                    limited_total = due.total,
                    limited_since_last_warning = due.since_last,
                    commanded = ?velocity.to_array(),
                    flown = ?limited.velocity.to_array(),
                    "the flight envelope's {limit} changed a command"
                );
            }
        }
        limited.velocity
    }

    /// Commands changed by `limit` so far (a command may count under several limits).
    pub fn count(&self, limit: Limit) -> u64 {
        self.hits[limit as usize].total()
    }
}

/// The envelope as a deployment sets it: the same flags on the simulated drone and the bridge.
#[derive(clap::Args, serde::Serialize, Debug, Clone, PartialEq)]
pub struct EnvelopeArgs {
    /// Largest commanded speed per axis, m/s (the bus's convention, rc = 100 × m/s).
    #[arg(long, default_value_t = 0.8)]
    pub max_speed_mps: f64,
    /// No descending toward a height below this, m.
    #[arg(long, default_value_t = 0.2)]
    pub height_floor_m: f64,
    /// No climbing toward a height above this, m.
    #[arg(long, default_value_t = 1.8)]
    pub height_ceiling_m: f64,
    /// Horizontal box the drone must stay in, world frame: x_min,x_max,y_min,y_max (m).
    /// Commands that would leave it are cut to zero on the offending axes.
    #[arg(long, allow_hyphen_values = true)]
    pub geofence_m: Option<Geofence>,
    /// How far ahead, at the drone's current velocity, the geofence looks (s): at least the
    /// drone's horizontal dead time plus its velocity loop's time constant.
    #[arg(long, default_value_t = 1.5)]
    pub stopping_time_s: f64,
    /// The same for the height floor and ceiling, with the vertical dead time and lag (s).
    #[arg(long, default_value_t = 0.7)]
    pub vertical_stopping_time_s: f64,
    /// The fastest the drone flies per commanded m/s horizontally (a Tello: 1.84, measured).
    #[arg(long, default_value_t = DEFAULT_SPEED_GAIN[0])]
    pub horizontal_speed_gain: f64,
    /// ... and vertically (a Tello: 0.6).
    #[arg(long, default_value_t = DEFAULT_SPEED_GAIN[1])]
    pub vertical_speed_gain: f64,
}

impl EnvelopeArgs {
    pub fn envelope(&self) -> Result<Envelope, EnvelopeError> {
        let envelope = Envelope {
            max_speed_mps: self.max_speed_mps,
            height_floor_m: self.height_floor_m,
            height_ceiling_m: self.height_ceiling_m,
            geofence: self.geofence_m,
            stopping_time_s: self.stopping_time_s,
            vertical_stopping_time_s: self.vertical_stopping_time_s,
            speed_gain: [self.horizontal_speed_gain, self.vertical_speed_gain],
        };
        envelope.check()?;
        Ok(envelope)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn v(x: f64, y: f64, z: f64) -> Velocity3 {
        Velocity3::from_array([x, y, z])
    }

    fn at(x: f64, y: f64, h: f64, velocity: Velocity3) -> DroneFix {
        DroneFix {
            height_m: Some(h),
            horizontal_m: Some([x, y]),
            velocity_mps: velocity,
        }
    }

    fn fenced() -> Envelope {
        Envelope {
            geofence: Some("-1,1,0.5,2.5".parse().unwrap()),
            ..Envelope::default()
        }
    }

    #[test]
    fn speed_is_capped_per_axis() {
        let e = Envelope::default();
        let l = e.limit(v(50.0, -50.0, 0.1), &DroneFix::default());
        assert_eq!(l.velocity, v(0.8, -0.8, 0.1));
        assert_eq!(l.limits().collect::<Vec<_>>(), vec![Limit::Speed]);
        let free = e.limit(v(0.3, -0.25, 0.1), &at(0.0, 1.4, 1.0, Velocity3::ZERO));
        assert_eq!(free.velocity, v(0.3, -0.25, 0.1));
        assert!(!free.changed());
    }

    #[test]
    fn no_descent_at_the_floor_no_climb_at_the_ceiling() {
        let e = Envelope::default();
        let still = Velocity3::ZERO;
        let floor = e.limit(v(0.0, 0.0, -0.5), &at(0.0, 1.0, 0.15, still));
        assert_eq!(floor.velocity.z_mps, 0.0);
        assert!(floor.hit(Limit::Floor));
        assert_eq!(
            e.limit(v(0.0, 0.0, 0.5), &at(0.0, 1.0, 0.15, still))
                .velocity
                .z_mps,
            0.5,
            "climbing away from the floor is fine"
        );
        let ceiling = e.limit(v(0.0, 0.0, 0.5), &at(0.0, 1.0, 1.9, still));
        assert_eq!(ceiling.velocity.z_mps, 0.0);
        assert!(ceiling.hit(Limit::Ceiling));
    }

    #[test]
    fn the_limits_look_ahead_at_the_current_velocity() {
        let e = Envelope::default();
        // 1.6 m, climbing at 0.4 m/s: at the ceiling in 0.5 s, within the 0.7 s look-ahead.
        let climbing = e.limit(v(0.0, 0.0, 0.1), &at(0.0, 1.0, 1.6, v(0.0, 0.0, 0.4)));
        assert_eq!(climbing.velocity.z_mps, 0.0);
        // The same height hovering, asked for 0.1 m/s (0.06 flown): 0.2 m to go, free.
        let hovering = e.limit(v(0.0, 0.0, 0.1), &at(0.0, 1.0, 1.6, Velocity3::ZERO));
        assert_eq!(hovering.velocity.z_mps, 0.1);
        // Hovering there but asked for 0.8 m/s (0.48 flown): at the ceiling within 0.7 s.
        let asked = e.limit(v(0.0, 0.0, 0.8), &at(0.0, 1.0, 1.6, Velocity3::ZERO));
        assert_eq!(asked.velocity.z_mps, 0.0);
    }

    #[test]
    fn the_geofence_cuts_only_the_axes_that_would_leave_it() {
        let e = fenced();
        // 0.9 m right, flying right at 0.3 m/s: past x_max = 1 within 1.5 s. y is free.
        let l = e.limit(v(0.5, 0.2, 0.0), &at(0.9, 1.0, 1.0, v(0.3, 0.0, 0.0)));
        assert_eq!(l.velocity, v(0.0, 0.2, 0.0));
        assert!(l.hit(Limit::Geofence));
        // Back toward the inside is always allowed, even from outside.
        let back = e.limit(v(-0.5, 0.0, 0.0), &at(1.3, 1.0, 1.0, v(0.3, 0.0, 0.0)));
        assert_eq!(back.velocity.x_mps, -0.5);
        assert!(!back.changed());
        // Toward the camera (y_min) from 0.6 m at rest, asked for 0.1 m/s (0.18 flown): past
        // y_min = 0.5 within 1.5 s.
        let near = e.limit(v(0.0, -0.1, 0.0), &at(0.0, 0.6, 1.0, Velocity3::ZERO));
        assert_eq!(near.velocity.y_mps, 0.0);
        // Where the position is unknown, the fence cannot act (the bridge before take-off).
        let unknown = e.limit(
            v(0.5, 0.0, 0.0),
            &DroneFix {
                height_m: Some(1.0),
                ..DroneFix::default()
            },
        );
        assert_eq!(unknown.velocity.x_mps, 0.5);
    }

    #[test]
    fn a_bad_envelope_is_refused_with_its_field() {
        let bad = Envelope {
            height_floor_m: 2.0,
            ..Envelope::default()
        };
        assert!(bad
            .check()
            .unwrap_err()
            .to_string()
            .contains("height_floor_m"));
        let err = "1,-1,0,2".parse::<Geofence>().unwrap_err();
        assert!(err.contains("minimum must be below"), "{err}");
        assert!("1,2,3"
            .parse::<Geofence>()
            .unwrap_err()
            .contains("four numbers"));
        assert!("a,1,0,2".parse::<Geofence>().unwrap_err().contains("`a`"));
    }

    #[test]
    fn a_non_finite_command_becomes_a_stop() {
        let l = Envelope::default().limit(v(f64::NAN, f64::INFINITY, 0.0), &DroneFix::default());
        assert_eq!(l.velocity, v(0.0, 0.0, 0.0));
        assert!(l.hit(Limit::Speed));
    }

    /// The farthest past `limit_m` a drone gets from 1.5 m inside it, flying toward it at the
    /// envelope's cap with the command cut at 30 Hz: the inner loop of the realistic lab
    /// (`skyhook-physics`'s `inner_loop.rs`: first order plus dead time, acceleration-limited;
    /// the vertical axis's height hold flies a command as that same lag, its reference model),
    /// in the envelope's own arithmetic.
    fn overshoot_m(e: &Envelope, vertical: bool, response: Response) -> f64 {
        let Response {
            tau_s,
            delay_s,
            gain,
            max_accel_mps2: max_accel,
        } = response;
        let (dt, frame_s, limit_m) = (0.001, 1.0 / 30.0, 1.5);
        let (mut x, mut speed, mut setpoint) = (0.0f64, 0.0f64, 0.0f64);
        let mut in_flight = std::collections::VecDeque::new();
        let (mut t, mut next_frame, mut farthest) = (0.0, 0.0, f64::MIN);
        while t < 8.0 {
            if t >= next_frame {
                next_frame += frame_s;
                let fix = if vertical {
                    at(
                        0.0,
                        1.0,
                        e.height_ceiling_m - limit_m + x,
                        v(0.0, 0.0, speed),
                    )
                } else {
                    at(
                        e.geofence.unwrap().x_max_m - limit_m + x,
                        1.0,
                        1.0,
                        v(speed, 0.0, 0.0),
                    )
                };
                let asked = if vertical {
                    v(0.0, 0.0, 50.0)
                } else {
                    v(50.0, 0.0, 0.0)
                };
                let flown = e.limit(asked, &fix).velocity;
                let command = if vertical { flown.z_mps } else { flown.x_mps };
                in_flight.push_back((t + delay_s, command * gain));
            }
            while in_flight.front().is_some_and(|(due, _)| *due <= t) {
                setpoint = in_flight.pop_front().unwrap().1;
            }
            let a = ((setpoint - speed) / tau_s).clamp(-max_accel, max_accel);
            speed += a * dt;
            x += speed * dt;
            t += dt;
            farthest = farthest.max(x);
        }
        farthest - limit_m
    }

    /// One axis's answer to a command, as the lab draws it.
    #[derive(Debug, Clone, Copy)]
    struct Response {
        tau_s: f64,
        delay_s: f64,
        /// m/s flown per commanded m/s.
        gain: f64,
        max_accel_mps2: f64,
    }

    #[test]
    fn a_drone_at_the_cap_stops_inside_the_limits_over_the_measured_ranges() {
        let e = fenced();
        // The corners of the realistic lab's ranges (`deploy/scenarios/realistic.toml`; the
        // bus cannot read the scenario): τ, dead time, m/s flown per commanded m/s, the
        // acceleration limit. Horizontally τ is 0.91-0.99 s less the dead time.
        for (vertical, taus, delays, gains, accels) in [
            (false, [0.57, 0.77], [0.22, 0.35], [1.34, 1.68], [1.5, 4.0]),
            (true, [0.055, 0.22], [0.14, 0.32], [0.42, 0.58], [1.2, 3.0]),
        ] {
            for tau_s in taus {
                for delay_s in delays {
                    for gain in gains {
                        for max_accel_mps2 in accels {
                            let r = Response {
                                tau_s,
                                delay_s,
                                gain,
                                max_accel_mps2,
                            };
                            let over = overshoot_m(&e, vertical, r);
                            assert!(
                                over <= 0.0,
                                "{} {r:?}: {over:.3} m past the limit",
                                if vertical { "vertical" } else { "horizontal" }
                            );
                        }
                    }
                }
            }
        }
        // Judged by the velocity now alone (no command speed), the same drone creeps past.
        let velocity_only = Envelope {
            speed_gain: [1e-9, 1e-9],
            ..e
        };
        let slow = Response {
            tau_s: 0.77,
            delay_s: 0.35,
            gain: 1.68,
            max_accel_mps2: 1.5,
        };
        assert!(overshoot_m(&velocity_only, false, slow) > 0.1);
    }
}
