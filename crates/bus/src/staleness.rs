//! Keeping stale velocity commands away from the motors.
//!
//! A [`VelocityCommand`] is good for `ttl_ms` after its stamp. [`CommandGate`] holds the
//! newest command and answers "what should the drone fly now": that command while it lives,
//! zero velocity (hover) once it has expired or before any arrived. The time base is the
//! deployment's clock: simulation time in simulation-time mode, the hosts' system clocks in
//! wall-clock mode (so hosts of a multi-host deployment must keep their clocks in sync, e.g.
//! with NTP; a clock skew larger than the TTL makes every command stale and the drone hovers).

use skyhook_msgs::{Stamp, Velocity3, VelocityCommand};

use crate::clock::{Clock, ClockMode};

/// Why a command was not accepted.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum Rejected {
    #[error("command is {age_ms} ms old, past its {ttl_ms} ms time-to-live")]
    Stale { age_ms: i64, ttl_ms: u32 },
    #[error("command for tick {tick} is older than the one in force (tick {current})")]
    Superseded { tick: u64, current: u64 },
}

/// Time of `stamp` on the clock's base, nanoseconds.
fn on_base(stamp: &Stamp, mode: ClockMode) -> i128 {
    match mode {
        ClockMode::Wall => i128::from(stamp.wall_time_ns),
        ClockMode::Sim => i128::from(stamp.sim_time_ns),
    }
}

#[derive(Debug, Default)]
pub struct CommandGate {
    current: Option<(VelocityCommand, i128)>,
    /// Commands refused as stale so far.
    pub stale_count: u64,
}

impl CommandGate {
    pub fn new() -> Self {
        Self::default()
    }

    /// Takes a command if it is still alive and not older (sent earlier; for the same instant,
    /// an earlier tick) than the one in force.
    pub fn offer(&mut self, command: VelocityCommand, clock: &Clock) -> Result<(), Rejected> {
        let now = on_base(&clock.stamp(), clock.mode());
        let stamped = on_base(&command.header.stamp, clock.mode());
        let deadline = stamped + i128::from(command.ttl_ms) * 1_000_000;
        if now > deadline {
            self.stale_count += 1;
            return Err(Rejected::Stale {
                age_ms: ((now - stamped) / 1_000_000) as i64,
                ttl_ms: command.ttl_ms,
            });
        }
        // Older means sent earlier; the tick breaks ties (a resent tick). Not the tick alone:
        // a restarted planner counts ticks from 0 again, and its fresh commands must win.
        if let Some((current, _)) = &self.current {
            let current_stamped = on_base(&current.header.stamp, clock.mode());
            if (stamped, command.tick) < (current_stamped, current.tick) {
                return Err(Rejected::Superseded {
                    tick: command.tick,
                    current: current.tick,
                });
            }
        }
        self.current = Some((command, deadline));
        Ok(())
    }

    /// The velocity to fly now: the live command's, or zero (hover).
    pub fn velocity(&mut self, clock: &Clock) -> Velocity3 {
        self.live(clock)
            .map(|c| c.velocity)
            .unwrap_or(Velocity3::ZERO)
    }

    /// The command in force, if it has not expired; an expired one is forgotten.
    pub fn live(&mut self, clock: &Clock) -> Option<&VelocityCommand> {
        let now = on_base(&clock.stamp(), clock.mode());
        if matches!(&self.current, Some((_, deadline)) if now > *deadline) {
            self.current = None;
        }
        self.current.as_ref().map(|(c, _)| c)
    }

    /// Forgets the command in force.
    pub fn clear(&mut self) {
        self.current = None;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use skyhook_msgs::Header;

    fn command(tick: u64, sim_time_ns: u64, ttl_ms: u32) -> VelocityCommand {
        VelocityCommand {
            header: Header {
                stamp: Stamp {
                    wall_time_ns: 0,
                    sim_time_ns,
                },
                ..Header::default()
            },
            tick,
            velocity: Velocity3 {
                x_mps: 0.3,
                y_mps: 0.0,
                z_mps: 0.0,
            },
            yaw_rate_radps: 0.0,
            ttl_ms,
        }
    }

    #[test]
    fn command_lives_for_its_ttl_then_the_drone_hovers() {
        let clock = Clock::simulated();
        let mut gate = CommandGate::new();
        clock.advance_to_ns(1_000_000_000);
        gate.offer(command(4, 1_000_000_000, 500), &clock).unwrap();
        clock.advance_to_ns(1_500_000_000);
        assert_eq!(gate.velocity(&clock).x_mps, 0.3);
        clock.advance_to_ns(1_500_000_001);
        assert_eq!(gate.velocity(&clock), Velocity3::ZERO);
    }

    #[test]
    fn stale_and_older_commands_are_refused() {
        let clock = Clock::simulated();
        let mut gate = CommandGate::new();
        clock.advance_to_ns(2_000_000_000);
        let err = gate
            .offer(command(1, 1_000_000_000, 500), &clock)
            .unwrap_err();
        assert!(matches!(
            err,
            Rejected::Stale {
                age_ms: 1000,
                ttl_ms: 500
            }
        ));
        assert_eq!(gate.stale_count, 1);
        gate.offer(command(5, 2_000_000_000, 500), &clock).unwrap();
        let err = gate
            .offer(command(4, 2_000_000_000, 500), &clock)
            .unwrap_err();
        assert!(matches!(
            err,
            Rejected::Superseded {
                tick: 4,
                current: 5
            }
        ));
        assert_eq!(gate.velocity(&clock).x_mps, 0.3);
        // A restarted planner: ticks from 0 again, but sent later: it takes over at once.
        clock.advance_to_ns(2_100_000_000);
        gate.offer(command(0, 2_100_000_000, 500), &clock).unwrap();
        assert_eq!(gate.live(&clock).map(|c| c.tick), Some(0));
        // An earlier-sent command arriving late is refused, whatever its tick.
        assert!(gate.offer(command(9, 2_050_000_000, 500), &clock).is_err());
    }
}
