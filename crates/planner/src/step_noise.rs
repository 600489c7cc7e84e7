//! The authors' step noise (`crazyflie/scripts/noise.py`), added to the axes a pilot leaves
//! idle while collecting training data: a mean drawn uniformly from ±`range` and held for
//! 1–3 control steps, plus a fresh uniform jitter of ±`jitter` every step.

use rand::Rng;
use skyhook_msgs::Velocity3;

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepNoiseAxis {
    pub range_mps: f64,
    pub jitter_mps: f64,
}

#[derive(Debug, Clone)]
struct AxisState {
    config: StepNoiseAxis,
    mean_mps: f64,
    steps_left: u32,
}

impl AxisState {
    fn sample(&mut self, rng: &mut impl Rng) -> f64 {
        if self.steps_left == 0 {
            self.mean_mps = rng.random_range(-self.config.range_mps..=self.config.range_mps);
            self.steps_left = rng.random_range(1..=3);
        }
        self.steps_left -= 1;
        self.mean_mps + rng.random_range(-self.config.jitter_mps..=self.config.jitter_mps)
    }
}

/// Step noise on the three velocity axes.
#[derive(Debug, Clone)]
pub struct StepNoise {
    axes: [AxisState; 3],
}

impl StepNoise {
    /// The authors' settings, in Skyhook's axes: lateral and forward ±0.48 m/s (jitter
    /// ±0.08), vertical ±0.32 m/s (jitter ±0.24).
    pub fn authors() -> Self {
        let horizontal = StepNoiseAxis {
            range_mps: 0.48,
            jitter_mps: 0.08,
        };
        let vertical = StepNoiseAxis {
            range_mps: 0.32,
            jitter_mps: 0.24,
        };
        Self::new([horizontal, horizontal, vertical])
    }

    pub fn new(axes: [StepNoiseAxis; 3]) -> Self {
        Self {
            axes: axes.map(|config| AxisState {
                config,
                mean_mps: 0.0,
                steps_left: 0,
            }),
        }
    }

    /// One control step: `pilot` with noise on the axes where `idle[i]` is set.
    pub fn apply(&mut self, pilot: Velocity3, idle: [bool; 3], rng: &mut impl Rng) -> Velocity3 {
        let mut v = pilot.to_array();
        for (i, axis) in self.axes.iter_mut().enumerate() {
            // Every axis draws every step, so turning one axis idle does not shift the others.
            let noise = axis.sample(rng);
            if idle[i] {
                v[i] = noise;
            }
        }
        Velocity3::from_array(v)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn noise_stays_within_range_plus_jitter_and_means_are_held_one_to_three_steps() {
        let mut rng = rand::rngs::StdRng::seed_from_u64(1);
        let mut noise = StepNoise::new(
            [StepNoiseAxis {
                range_mps: 0.48,
                jitter_mps: 0.0,
            }; 3],
        );
        let mut run = 0;
        let mut previous = f64::NAN;
        let mut longest = 0;
        for _ in 0..2000 {
            let v = noise.apply(Velocity3::ZERO, [true, false, false], &mut rng);
            assert!(v.x_mps.abs() <= 0.48 && v.y_mps == 0.0 && v.z_mps == 0.0);
            if v.x_mps == previous {
                run += 1;
            } else {
                run = 1;
            }
            longest = longest.max(run);
            previous = v.x_mps;
        }
        assert!((2..=3).contains(&longest), "a mean held {longest} steps");
        let mut jittery = StepNoise::authors();
        for _ in 0..2000 {
            let v = jittery.apply(Velocity3::ZERO, [true; 3], &mut rng);
            assert!(v.x_mps.abs() <= 0.56 + 1e-12 && v.z_mps.abs() <= 0.56 + 1e-12);
        }
    }

    #[test]
    fn pilot_axes_are_left_alone() {
        let mut rng = rand::rngs::StdRng::seed_from_u64(2);
        let pilot = Velocity3 {
            x_mps: 0.3,
            y_mps: -0.2,
            z_mps: 0.1,
        };
        let v = StepNoise::authors().apply(pilot, [false; 3], &mut rng);
        assert_eq!(v, pilot);
    }
}
