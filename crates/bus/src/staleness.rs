//! Keeping stale commands, and commands from anyone but the drone's one commander, away from
//! the motors.
//!
//! A [`VelocityCommand`] is good for `ttl_ms` after its stamp. [`CommandGate`] holds the
//! newest command and answers "what should the drone fly now": that command while it lives,
//! zero velocity (hover) once it has expired or before any arrived. The time base is the
//! deployment's clock: simulation time in simulation-time mode, the hosts' system clocks in
//! wall-clock mode (so hosts of a multi-host deployment must keep their clocks in sync, e.g.
//! with NTP; a clock skew larger than the TTL makes every command stale and the drone hovers).
//!
//! **One commander.** The gate follows one sender at a time (`VelocityCommand::sender`): the
//! first it hears, for as long as that sender's newest command lives (its stamp plus its TTL).
//! Commands from anyone else meanwhile are refused and counted. Control changes hands at once
//! by a `FlightCommand` `TakeControl` (the sender becomes the commander) or `ReleaseControl`
//! (the commander gives up; the drone hovers until the next sender is heard). Every refusal is
//! counted per kind and logged at a rate-limited warning ([`crate::warning`]).

use skyhook_msgs::{Stamp, Velocity3, VelocityCommand, MAX_COMMAND_TTL_MS};

use crate::clock::{Clock, ClockMode};
use crate::warning::{Due, RateLimited};

/// Why a command was not accepted.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum Rejected {
    #[error("command from {sender} is {age_ms} ms old, past its {ttl_ms} ms time-to-live")]
    Stale {
        sender: String,
        age_ms: i64,
        ttl_ms: u32,
    },
    #[error("command for tick {tick} is older than the one in force (tick {current})")]
    Superseded { tick: u64, current: u64 },
    #[error("command from {sender} refused: {commander} has control")]
    NotCommander { sender: String, commander: String },
}

/// Time of `stamp` on the clock's base, nanoseconds.
fn on_base(stamp: &Stamp, mode: ClockMode) -> i128 {
    match mode {
        ClockMode::Wall => i128::from(stamp.wall_time_ns),
        ClockMode::Sim => i128::from(stamp.sim_time_ns),
    }
}

/// The sender the gate follows, and until when (on the clock's base, ns) its authority lasts
/// without another command from it.
#[derive(Debug, Clone)]
struct Commander {
    sender: String,
    until_ns: i128,
}

/// Refusal counters, one rate-limited warning each.
#[derive(Debug, Default)]
pub struct Refusals {
    pub stale: RateLimited,
    pub superseded: RateLimited,
    pub not_commander: RateLimited,
}

#[derive(Debug, Default)]
pub struct CommandGate {
    current: Option<(VelocityCommand, i128)>,
    commander: Option<Commander>,
    refusals: Refusals,
    /// Whether the last refusal's warning is due (set by `offer`, read by `offer_or_warn`).
    due: Option<Due>,
}

impl CommandGate {
    pub fn new() -> Self {
        Self::default()
    }

    /// Commands refused so far: stale, superseded, from a sender without control.
    pub fn refusals(&self) -> &Refusals {
        &self.refusals
    }

    /// Who has control now, if anyone.
    pub fn commander(&self, clock: &Clock) -> Option<&str> {
        let now = on_base(&clock.stamp(), clock.mode());
        self.commander
            .as_ref()
            .filter(|c| now <= c.until_ns)
            .map(|c| c.sender.as_str())
    }

    /// Takes a command if it is alive, from the commander (or from a sender who becomes it
    /// because nobody has control) and not older (sent earlier; for the same instant, an
    /// earlier tick) than the one in force.
    pub fn offer(&mut self, command: VelocityCommand, clock: &Clock) -> Result<(), Rejected> {
        self.due = None;
        let now = on_base(&clock.stamp(), clock.mode());
        let stamped = on_base(&command.header.stamp, clock.mode());
        let deadline = stamped + i128::from(command.ttl_ms) * 1_000_000;
        if now > deadline {
            self.due = self.refusals.stale.note();
            return Err(Rejected::Stale {
                sender: command.sender,
                age_ms: ((now - stamped) / 1_000_000) as i64,
                ttl_ms: command.ttl_ms,
            });
        }
        match &self.commander {
            Some(c) if c.sender != command.sender && now <= c.until_ns => {
                self.due = self.refusals.not_commander.note();
                return Err(Rejected::NotCommander {
                    sender: command.sender,
                    commander: c.sender.clone(),
                });
            }
            Some(c) if c.sender != command.sender => {
                tracing::info!(
                    commander = %command.sender,
                    previous = %c.sender,
                    "a new commander has control: the previous one fell silent past its commands' time-to-live"
                );
                self.current = None;
            }
            None => tracing::info!(commander = %command.sender, "a commander has control"),
            Some(_) => {}
        }
        // Older means sent earlier; the tick breaks ties (a resent tick). Not the tick alone:
        // a restarted planner counts ticks from 0 again, and its fresh commands must win.
        if let Some((current, _)) = &self.current {
            let current_stamped = on_base(&current.header.stamp, clock.mode());
            if (stamped, command.tick) < (current_stamped, current.tick) {
                self.due = self.refusals.superseded.note();
                return Err(Rejected::Superseded {
                    tick: command.tick,
                    current: current.tick,
                });
            }
        }
        let until_ns = match &self.commander {
            Some(c) if c.sender == command.sender => c.until_ns.max(deadline),
            _ => deadline,
        };
        self.commander = Some(Commander {
            sender: command.sender.clone(),
            until_ns,
        });
        self.current = Some((command, deadline));
        Ok(())
    }

    /// [`Self::offer`], logging a refusal at a rate-limited warning that names the senders and
    /// carries the count of its kind. Returns whether the command was taken.
    pub fn offer_or_warn(&mut self, command: VelocityCommand, clock: &Clock) -> bool {
        let Err(refused) = self.offer(command, clock) else {
            return true;
        };
        if let Some(due) = self.due.take() {
            tracing::warn!(
                refused_total = due.total,
                refused_since_last_warning = due.since_last,
                "velocity command refused: {refused}"
            );
        }
        false
    }

    /// `sender` takes control at once (`FlightAction::TakeControl`): the command in force is
    /// dropped (the drone hovers until the new commander's first command) and others are
    /// refused for as long as the new commander keeps sending, or for the longest TTL if it
    /// sends nothing.
    pub fn take_control(&mut self, sender: &str, clock: &Clock) {
        let now = on_base(&clock.stamp(), clock.mode());
        tracing::info!(commander = %sender, previous = ?self.commander.as_ref().map(|c| &c.sender), "control taken");
        self.current = None;
        self.commander = Some(Commander {
            sender: sender.to_owned(),
            until_ns: now + i128::from(MAX_COMMAND_TTL_MS) * 1_000_000,
        });
    }

    /// `sender` gives control up (`FlightAction::ReleaseControl`): if it is the commander, the
    /// drone hovers and the next sender heard takes over. From anyone else it changes nothing.
    pub fn release_control(&mut self, sender: &str) -> bool {
        if self.commander.as_ref().is_some_and(|c| c.sender == sender) {
            tracing::info!(commander = %sender, "control released: hovering until the next commander");
            self.commander = None;
            self.current = None;
            true
        } else {
            tracing::warn!(sender = %sender, commander = ?self.commander.as_ref().map(|c| &c.sender), "a release of control from a sender without it: ignored");
            false
        }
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

    /// Forgets the command in force (the commander keeps control).
    pub fn clear(&mut self) {
        self.current = None;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use skyhook_msgs::Header;

    fn command(tick: u64, sim_time_ns: u64, ttl_ms: u32) -> VelocityCommand {
        command_from("planner/1", tick, sim_time_ns, ttl_ms)
    }

    fn command_from(sender: &str, tick: u64, sim_time_ns: u64, ttl_ms: u32) -> VelocityCommand {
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
            sender: sender.to_owned(),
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
                ttl_ms: 500,
                ..
            }
        ));
        assert_eq!(gate.refusals().stale.total(), 1);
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

    #[test]
    fn one_commander_until_it_falls_silent_past_its_ttl() {
        let clock = Clock::simulated();
        let mut gate = CommandGate::new();
        clock.advance_to_ns(1_000_000_000);
        gate.offer(command(1, 1_000_000_000, 500), &clock).unwrap();
        assert_eq!(gate.commander(&clock), Some("planner/1"));
        // A second sender while the planner's command lives: refused, named.
        let err = gate
            .offer(command_from("rogue/2", 0, 1_000_000_000, 500), &clock)
            .unwrap_err();
        assert_eq!(
            err,
            Rejected::NotCommander {
                sender: "rogue/2".into(),
                commander: "planner/1".into()
            }
        );
        assert_eq!(gate.refusals().not_commander.total(), 1);
        // Still refused at the planner's deadline (1.5 s) ...
        clock.advance_to_ns(1_500_000_000);
        assert!(gate
            .offer(command_from("rogue/2", 0, 1_500_000_000, 500), &clock)
            .is_err());
        // ... and taken once the planner has been silent past it.
        clock.advance_to_ns(1_500_000_001);
        gate.offer(command_from("rogue/2", 0, 1_500_000_001, 500), &clock)
            .unwrap();
        assert_eq!(gate.commander(&clock), Some("rogue/2"));
        // Now the planner, back, is the one refused.
        assert!(matches!(
            gate.offer(command(7, 1_500_000_001, 500), &clock),
            Err(Rejected::NotCommander { .. })
        ));
    }

    #[test]
    fn taking_and_releasing_control_switches_at_once() {
        let clock = Clock::simulated();
        let mut gate = CommandGate::new();
        clock.advance_to_ns(1_000_000_000);
        gate.offer(command(1, 1_000_000_000, 500), &clock).unwrap();
        gate.take_control("teleop/3", &clock);
        assert_eq!(gate.commander(&clock), Some("teleop/3"));
        assert_eq!(
            gate.velocity(&clock),
            Velocity3::ZERO,
            "the planner's command is dropped"
        );
        assert!(gate.offer(command(2, 1_000_000_000, 500), &clock).is_err());
        gate.offer(command_from("teleop/3", 0, 1_000_000_000, 500), &clock)
            .unwrap();
        // Only the commander can release; then the planner is heard at once.
        assert!(!gate.release_control("planner/1"));
        assert!(gate.release_control("teleop/3"));
        assert_eq!(gate.velocity(&clock), Velocity3::ZERO);
        gate.offer(command(3, 1_000_000_000, 500), &clock).unwrap();
        assert_eq!(gate.commander(&clock), Some("planner/1"));
        // Control taken and never used lapses after the longest TTL.
        gate.take_control("teleop/3", &clock);
        clock.advance_to_ns(1_000_000_000 + u64::from(MAX_COMMAND_TTL_MS) * 1_000_000 + 1);
        assert_eq!(gate.commander(&clock), None);
    }
}
