//! The data-collection pilot: the authors' step noise on all three axes (scaled to the lab's
//! drone, see [`PilotBounds::default`]), the way their human
//! pilot's joystick data looks with the sticks idle, kept away from the image edges and the
//! floor the way the pilot (and the authors' capture script) kept the payload in view.
//!
//! The pilot sees only the payload's image state. Like a person holding the payload near the
//! middle of the picture, it adds a gentle pull toward the middle (`centring_mps_per_frac` per
//! unit of image offset) to the noise; an axis whose state has crossed its margin is steered
//! back at `recovery_mps` until it is inside again: u (lateral, x), v (height: the payload low in the image means the drone is
//! low, so the floor is near; z), and the blob area relative to the first one seen (depth, y:
//! a bigger blob is nearer the camera).

use rand::Rng;
use serde::{Deserialize, Serialize};
use skyhook_msgs::{PayloadState, Velocity3};

use crate::step_noise::StepNoise;

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PilotBounds {
    /// u/width kept within [margin, 1 - margin].
    pub edge_margin_frac: f64,
    /// v/height above which the pilot climbs (the floor is below the image's bottom).
    pub low_limit_frac: f64,
    /// v/height below which the pilot descends.
    pub high_limit_frac: f64,
    /// Area relative to the first seen kept within [1/ratio, ratio].
    pub area_ratio: f64,
    /// Speed of a recovery manoeuvre.
    pub recovery_mps: f64,
    /// Pull toward the middle, m/s per unit of u or v offset (and per unit of ln area ratio).
    pub centring_mps_per_frac: f64,
    /// Every command is clamped to ±this per axis.
    pub max_speed_mps: f64,
    /// The step noise's size relative to the authors' (1 = theirs).
    pub noise_scale: f64,
}

/// The pilot for the realistic lab (`deploy/scenarios/realistic.toml`), whose drone answers a
/// command about 1 s later (dead time plus τ) than the simple lab's 0.3 s. It flies more gently
/// than the authors' pilot: with their full noise and pull a drone this slow loses the payload
/// within seconds, and the slow, strong drones of the lab's range are the hardest (a pull of
/// 0.5 makes them oscillate until the payload is lost). A pull of 0.3, recovery at 0.2 m/s and
/// 0.4 of the authors' noise, with the pilot looking for a lost payload
/// ([`RandomPilot::search`]), keep the payload in view at least 99 % of the time:
/// `the_pilot_keeps_the_payload_in_view_in_its_lab` checks it offline, and `skyhook experiment
/// collection` measures what `skyhook collect` brings back through the processes
/// (docs/RESULTS.md).
impl Default for PilotBounds {
    fn default() -> Self {
        Self {
            recovery_mps: 0.2,
            centring_mps_per_frac: 0.3,
            noise_scale: 0.4,
            ..Self::simple_lab()
        }
    }
}

impl PilotBounds {
    /// The pilot for the simple lab (`deploy/scenarios/simple.toml`): the authors' step noise
    /// at full size, which the first wave's training flights used.
    pub fn simple_lab() -> Self {
        Self {
            edge_margin_frac: 0.2,
            low_limit_frac: 0.75,
            high_limit_frac: 0.25,
            area_ratio: 1.6,
            recovery_mps: 0.5,
            centring_mps_per_frac: 1.0,
            max_speed_mps: 0.8,
            noise_scale: 1.0,
        }
    }

    /// Every bound finite and in its range; errors name the field.
    pub fn check(&self) -> Result<(), String> {
        let within = |name: &str, v: f64, lo: f64, hi: f64| {
            if v.is_finite() && (lo..=hi).contains(&v) {
                Ok(())
            } else {
                Err(format!("{name} = {v} must be within {lo}..={hi}"))
            }
        };
        within("edge_margin_frac", self.edge_margin_frac, 0.0, 0.49)?;
        within("low_limit_frac", self.low_limit_frac, 0.5, 1.0)?;
        within("high_limit_frac", self.high_limit_frac, 0.0, 0.5)?;
        within("area_ratio", self.area_ratio, 1.0, 100.0)?;
        within("recovery_mps", self.recovery_mps, 0.0, 5.0)?;
        within(
            "centring_mps_per_frac",
            self.centring_mps_per_frac,
            0.0,
            10.0,
        )?;
        within("max_speed_mps", self.max_speed_mps, 0.0, 5.0)?;
        within("noise_scale", self.noise_scale, 0.0, 10.0)
    }
}

#[derive(Debug, Clone)]
pub struct RandomPilot {
    noise: StepNoise,
    bounds: PilotBounds,
    reference_area: Option<f64>,
    /// The last state seen, and how many ticks ago.
    last_seen: Option<(PayloadState, u32)>,
}

/// Ticks the pilot flies back toward where the payload left the view before it gives up and
/// hovers (4 s at 4 Hz).
const SEARCH_TICKS: u32 = 16;

impl RandomPilot {
    pub fn new(bounds: PilotBounds) -> Self {
        Self {
            noise: StepNoise::authors(),
            bounds,
            reference_area: None,
            last_seen: None,
        }
    }

    /// The command while the payload is out of view: a person collecting data sees the drone,
    /// not only the picture, and flies it back the way the payload left (toward the middle
    /// of the image from where it was last seen) at the recovery speed, for up to
    /// [`SEARCH_TICKS`]. `None` after that, or with nothing seen yet: the search has nothing
    /// more to say (the planner then flies the drone back to where the payload was last well
    /// in view, by its telemetry).
    pub fn search(&mut self) -> Option<Velocity3> {
        let (state, ticks) = self.last_seen.as_mut()?;
        *ticks += 1;
        if *ticks > SEARCH_TICKS {
            return None;
        }
        let b = self.bounds;
        let reference_area = self.reference_area.unwrap_or(state.area_frac);
        let toward = |offset: f64| {
            if offset.abs() < 0.05 {
                0.0
            } else {
                b.recovery_mps * offset.signum()
            }
        };
        Some(Velocity3 {
            x_mps: toward(0.5 - state.u_frac),
            y_mps: toward((state.area_frac / reference_area.max(1e-12)).ln()),
            z_mps: toward(state.v_frac - 0.5),
        })
    }

    /// The next command for the payload seen at `state`.
    pub fn command(&mut self, state: &PayloadState, rng: &mut impl Rng) -> Velocity3 {
        self.last_seen = Some((*state, 0));
        let b = self.bounds;
        let reference_area = *self.reference_area.get_or_insert(state.area_frac.max(1e-9));
        let ratio = state.area_frac / reference_area;
        let pull = Velocity3 {
            x_mps: b.centring_mps_per_frac * (0.5 - state.u_frac),
            y_mps: b.centring_mps_per_frac * ratio.ln() * 0.5,
            z_mps: b.centring_mps_per_frac * (state.v_frac - 0.5),
        };
        let noise = self.noise.apply(Velocity3::ZERO, [true; 3], rng);
        let noise = Velocity3 {
            x_mps: noise.x_mps * b.noise_scale,
            y_mps: noise.y_mps * b.noise_scale,
            z_mps: noise.z_mps * b.noise_scale,
        };
        let mut v = Velocity3 {
            x_mps: noise.x_mps + pull.x_mps,
            y_mps: noise.y_mps + pull.y_mps,
            z_mps: noise.z_mps + pull.z_mps,
        };
        let toward = |too_low: bool, too_high: bool| -> Option<f64> {
            match (too_low, too_high) {
                (true, _) => Some(b.recovery_mps),
                (_, true) => Some(-b.recovery_mps),
                _ => None,
            }
        };
        // u grows to the right (x); v grows downward, so a high v means climb (z up); a big
        // area means the payload is near the camera, so move away (y up).
        if let Some(x) = toward(
            state.u_frac < b.edge_margin_frac,
            state.u_frac > 1.0 - b.edge_margin_frac,
        ) {
            v.x_mps = x;
        }
        if let Some(z) = toward(
            state.v_frac > b.low_limit_frac,
            state.v_frac < b.high_limit_frac,
        ) {
            v.z_mps = z;
        }
        if let Some(y) = toward(ratio > b.area_ratio, ratio < 1.0 / b.area_ratio) {
            v.y_mps = y;
        }
        let clamp = |x: f64| x.clamp(-b.max_speed_mps, b.max_speed_mps);
        Velocity3 {
            x_mps: clamp(v.x_mps),
            y_mps: clamp(v.y_mps),
            z_mps: clamp(v.z_mps),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    fn state(u: f64, v: f64, area: f64) -> PayloadState {
        PayloadState {
            u_frac: u,
            v_frac: v,
            area_frac: area,
        }
    }

    #[test]
    fn the_pilot_steers_back_from_every_edge() {
        let mut rng = rand::rngs::StdRng::seed_from_u64(3);
        let mut pilot = RandomPilot::new(PilotBounds::default());
        pilot.command(&state(0.5, 0.5, 1e-3), &mut rng);
        for _ in 0..50 {
            assert!(pilot.command(&state(0.05, 0.5, 1e-3), &mut rng).x_mps > 0.0);
            assert!(pilot.command(&state(0.95, 0.5, 1e-3), &mut rng).x_mps < 0.0);
            assert!(pilot.command(&state(0.5, 0.9, 1e-3), &mut rng).z_mps > 0.0);
            assert!(pilot.command(&state(0.5, 0.1, 1e-3), &mut rng).z_mps < 0.0);
            assert!(pilot.command(&state(0.5, 0.5, 3e-3), &mut rng).y_mps > 0.0);
            assert!(pilot.command(&state(0.5, 0.5, 0.3e-3), &mut rng).y_mps < 0.0);
        }
    }

    #[test]
    fn at_the_middle_the_commands_are_the_authors_step_noise_scaled() {
        for (bounds, scale) in [
            (PilotBounds::simple_lab(), 1.0),
            (PilotBounds::default(), 0.4),
        ] {
            let mut rng = rand::rngs::StdRng::seed_from_u64(4);
            let mut pilot = RandomPilot::new(bounds);
            let mut max = [0.0f64; 3];
            for _ in 0..500 {
                let v = pilot.command(&state(0.5, 0.5, 1e-3), &mut rng).to_array();
                for i in 0..3 {
                    max[i] = max[i].max(v[i].abs());
                }
            }
            // At the middle there is no pull: ±0.48 + 0.08 jitter horizontally, ±0.32 + 0.24
            // vertically, times the noise scale.
            let (h, z) = (0.56 * scale, 0.56 * scale);
            assert!(max[0] > 0.7 * h && max[0] <= h + 1e-12, "{scale}: {max:?}");
            assert!(max[2] > 0.5 * z && max[2] <= z + 1e-12, "{scale}: {max:?}");
        }
    }

    #[test]
    fn a_lost_payload_is_looked_for_the_way_it_left_then_the_pilot_hovers() {
        let mut rng = rand::rngs::StdRng::seed_from_u64(5);
        let mut pilot = RandomPilot::new(PilotBounds::default());
        assert_eq!(pilot.search(), None, "nothing seen yet: nothing to search");
        pilot.command(&state(0.5, 0.5, 1e-3), &mut rng);
        // Last seen near the left edge, low in the image: fly right and up.
        pilot.command(&state(0.04, 0.9, 1e-3), &mut rng);
        let r = PilotBounds::default().recovery_mps;
        for _ in 0..SEARCH_TICKS {
            let v = pilot.search().expect("searching");
            assert_eq!((v.x_mps, v.y_mps, v.z_mps), (r, 0.0, r));
        }
        assert_eq!(pilot.search(), None, "the search is over");
    }

    #[test]
    fn the_pilot_keeps_the_payload_in_view_in_its_lab() {
        use skyhook_physics::scenario::{Param, Scenario};
        // Ten minutes on each of eight seeds, both cables: at least 99 % in view (the bounds'
        // comment has the measurements).
        for (lab, name, bounds) in [
            (Scenario::realistic(), "realistic", PilotBounds::default()),
            (Scenario::simple(), "simple", PilotBounds::simple_lab()),
        ] {
            for seed in 1..=8u64 {
                let mut scenario = lab.clone();
                scenario.seed = seed;
                scenario.cable.length_m = Param::Fixed(if seed % 2 == 0 { 0.30 } else { 0.18 });
                let mut pilot = RandomPilot::new(bounds);
                let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
                let ticks = 2400;
                let flight = skyhook_physics::offline::fly(&scenario, ticks, |_, s| match s {
                    Some(s) => pilot.command(s, &mut rng),
                    None => pilot.search().unwrap_or(Velocity3::ZERO),
                });
                let seen = flight.iter().filter(|t| t.state.is_some()).count();
                assert!(
                    seen * 100 >= 99 * ticks as usize,
                    "{name} lab, seed {seed}: the payload in view {seen} of {ticks} ticks"
                );
            }
        }
    }
}
