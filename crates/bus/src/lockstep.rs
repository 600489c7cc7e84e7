//! Asking again in a lockstep exchange over a bus that may lose messages.
//!
//! In simulation time the nodes take turns: the sim publishes tick k's frame and clock and
//! waits for tick k's command; the planner publishes a transition and waits for the posterior
//! that includes it. A lost message would stall the turn, so the waiting side asks again (the
//! sim resends the frame and clock, the planner the transition; the other side answers a
//! repeat with what it already worked out). How long to wait before asking again is a
//! trade-off: too short and a slow answer is asked for twice (harmless, but work and
//! traffic), too long and every loss costs that long. [`ResendTimer`] waits a few times the
//! quickest answer of late, between a floor and a ceiling: the quickest, because an answer
//! that needed a resend took the resend's wait too, and under heavy loss most do (at 30% loss
//! on each of the four hops from the sim's frame to the planner's command, three turns in
//! four lose something).

use std::collections::VecDeque;
use std::time::Duration;

/// How long to wait for an answer before asking again, learned from recent answers.
#[derive(Debug, Clone)]
pub struct ResendTimer {
    recent: VecDeque<Duration>,
    floor: Duration,
    ceiling: Duration,
}

/// Answers remembered; the quickest of these sets the interval.
const REMEMBERED: usize = 15;
/// The interval is this many times the quickest answer: a slower answer (a CEM tick on a
/// loaded machine) is seldom asked for twice, and a loss costs a few quick turns.
const QUICKEST_MULTIPLE: u32 = 3;

impl ResendTimer {
    /// A timer that never waits less than `floor` nor more than `ceiling`; until answers have
    /// been seen it waits `ceiling` (start-up: nodes may still be loading their models).
    pub fn new(floor: Duration, ceiling: Duration) -> Self {
        Self {
            recent: VecDeque::with_capacity(REMEMBERED),
            floor,
            ceiling: ceiling.max(floor),
        }
    }

    /// How long to wait for the answer before asking again.
    pub fn interval(&self) -> Duration {
        match self.recent.iter().min() {
            None => self.ceiling,
            Some(quickest) => (*quickest * QUICKEST_MULTIPLE).clamp(self.floor, self.ceiling),
        }
    }

    /// An answer came `after` the first ask (resends included: losses do not lengthen the
    /// interval while one answer in the last few came without one).
    pub fn answered(&mut self, after: Duration) {
        if self.recent.len() == REMEMBERED {
            self.recent.pop_front();
        }
        self.recent.push_back(after);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const FLOOR: Duration = Duration::from_millis(100);
    const CEILING: Duration = Duration::from_secs(1);

    fn ms(v: u64) -> Duration {
        Duration::from_millis(v)
    }

    #[test]
    fn waits_the_ceiling_until_an_answer_is_seen() {
        assert_eq!(ResendTimer::new(FLOOR, CEILING).interval(), CEILING);
    }

    #[test]
    fn waits_three_quickest_answers_within_the_bounds() {
        let mut t = ResendTimer::new(FLOOR, CEILING);
        for v in [70, 60, 80] {
            t.answered(ms(v));
        }
        assert_eq!(t.interval(), ms(180));
        let mut fast = ResendTimer::new(FLOOR, CEILING);
        fast.answered(ms(5));
        assert_eq!(fast.interval(), FLOOR);
        let mut slow = ResendTimer::new(FLOOR, CEILING);
        slow.answered(ms(900));
        assert_eq!(slow.interval(), CEILING);
    }

    #[test]
    fn losses_do_not_lengthen_the_interval_while_one_answer_came_without() {
        let mut t = ResendTimer::new(FLOOR, CEILING);
        t.answered(ms(60));
        // Fourteen answers that each waited out a resend (180 ms + 60 ms).
        for _ in 0..14 {
            t.answered(ms(240));
        }
        assert_eq!(t.interval(), ms(180));
        // Once the quick one is forgotten, the interval follows the slower answers.
        t.answered(ms(240));
        assert_eq!(t.interval(), ms(720));
    }

    #[test]
    fn forgets_old_answers() {
        let mut t = ResendTimer::new(FLOOR, CEILING);
        for _ in 0..REMEMBERED {
            t.answered(ms(400));
        }
        assert_eq!(t.interval(), CEILING);
        t.answered(ms(40));
        assert_eq!(t.interval(), ms(120));
    }

    #[test]
    fn a_floor_above_the_ceiling_wins() {
        let t = ResendTimer::new(ms(500), ms(200));
        assert_eq!(t.interval(), ms(500));
    }
}
