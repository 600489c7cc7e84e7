//! Flights without the bus or the renderer: the world stepped at the control rate, the
//! camera's exact projection of the payload standing in for the vision node (taken as late as
//! the scenario's camera latency makes the frames: the mean of each frame's jitter added), each
//! command acting the scenario's command latency later. This is for
//! producing training data quickly (tests, benchmarks, experiments); `skyhook collect` flies
//! the same world through the real processes, with rendering and tracking.

use skyhook_msgs::{PayloadState, Velocity3};

use crate::scenario::Scenario;
use crate::world::World;
use crate::Vec3;

/// What happened at one control tick.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ControlTick {
    pub tick: u64,
    /// The payload's state at the tick, `None` when it was out of view.
    pub state: Option<PayloadState>,
    /// The velocity commanded at the tick (zero while out of view).
    pub action: Velocity3,
}

/// Flies `ticks` control ticks. At each tick the policy sees the payload's state (or `None`,
/// out of view) and returns a velocity, which the drone is sent either way (the planner node
/// hovers out of view, except the data-collection pilot, which looks for the payload).
pub fn fly(
    scenario: &Scenario,
    ticks: u64,
    mut policy: impl FnMut(u64, Option<&PayloadState>) -> Velocity3,
) -> Vec<ControlTick> {
    let mut world = World::new(scenario);
    let period_s = 1.0 / scenario.physics.control_rate_hz;
    let t0 = world.time_s();
    let mut out = Vec::with_capacity(ticks as usize);
    for tick in 0..ticks {
        let now_s = t0 + tick as f64 * period_s;
        world.advance_to(now_s);
        let projection = world.payload_projection_at(now_s - world.frame_latency_s(0.5));
        let state = projection.in_view.then_some(projection.state);
        let action = policy(tick, state.as_ref());
        // As the sim node does in simulation time: the command acts the deployment's latency
        // after the observation.
        let latency_s = world.next_command_latency_s();
        world.advance_to(now_s + latency_s);
        world.command_velocity(Vec3::new(action.x_mps, action.y_mps, action.z_mps));
        out.push(ControlTick {
            tick,
            state,
            action,
        });
    }
    out
}

/// The (s_t, a_t, s_{t+1}) of consecutive in-view ticks.
pub fn transitions(ticks: &[ControlTick]) -> Vec<(u64, PayloadState, Velocity3, PayloadState)> {
    ticks
        .windows(2)
        .filter_map(|w| match (w[0].state, w[1].state) {
            (Some(s), Some(next)) => Some((w[0].tick, s, w[0].action, next)),
            _ => None,
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_hovering_flight_keeps_the_payload_in_view_and_nearly_still() {
        let scenario = Scenario::simple();
        let ticks = fly(&scenario, 40, |_, _| Velocity3::ZERO);
        assert_eq!(ticks.len(), 40);
        let t = transitions(&ticks);
        assert_eq!(t.len(), 39);
        // Hover drift is 0.02 m/s (OU); over 10 s the payload moves a few cm at most, a few
        // per cent of the image at 0.9 m.
        let (first, last) = (t[0].1, t[38].3);
        assert!(
            (first.u_frac - last.u_frac).abs() < 0.1,
            "{first:?} -> {last:?}"
        );
    }
}
