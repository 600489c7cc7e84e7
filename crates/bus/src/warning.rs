//! Warnings that input can flood: counted always, logged at most once per interval.
//!
//! A node refusing a thousand bad messages a second must not write a thousand lines a second:
//! each refusal path keeps a [`RateLimited`] counter and logs a line (with the running total
//! and the count since the last line) only when one is due.

use std::time::{Duration, Instant};

/// The interval the bus's own refusal warnings use.
pub const WARN_INTERVAL: Duration = Duration::from_secs(5);

/// One refusal path's count and the time of its last log line.
#[derive(Debug, Clone)]
pub struct RateLimited {
    interval: Duration,
    total: u64,
    /// When the last line was logged, and the total then.
    last: Option<(Instant, u64)>,
}

/// What [`RateLimited::note`] answers when a line is due.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Due {
    /// Every occurrence so far, this one included.
    pub total: u64,
    /// Occurrences since the last line, this one included (those not logged on their own).
    pub since_last: u64,
}

impl Default for RateLimited {
    fn default() -> Self {
        Self::new(WARN_INTERVAL)
    }
}

impl RateLimited {
    pub fn new(interval: Duration) -> Self {
        Self {
            interval,
            total: 0,
            last: None,
        }
    }

    /// Counts one occurrence; answers `Some` when a line is due (the first occurrence, then at
    /// most one per interval).
    pub fn note(&mut self) -> Option<Due> {
        self.note_at(Instant::now())
    }

    fn note_at(&mut self, now: Instant) -> Option<Due> {
        self.total += 1;
        let due = match self.last {
            None => true,
            Some((at, _)) => now.duration_since(at) >= self.interval,
        };
        if !due {
            return None;
        }
        let since_last = self.total - self.last.map_or(0, |(_, total)| total);
        self.last = Some((now, self.total));
        Some(Due {
            total: self.total,
            since_last,
        })
    }

    /// Every occurrence counted so far.
    pub fn total(&self) -> u64 {
        self.total
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_flood_logs_one_line_per_interval_with_the_count() {
        let mut w = RateLimited::new(Duration::from_secs(5));
        let t0 = Instant::now();
        // 1,000 a second for 10 s.
        let lines: Vec<Due> = (0..10_000u64)
            .filter_map(|i| w.note_at(t0 + Duration::from_millis(i)))
            .collect();
        assert_eq!(w.total(), 10_000);
        // At 0 s, 5 s (and nothing at 10 s, which is not reached): ⌈10 / 5⌉ lines.
        assert_eq!(lines.len(), 2, "{lines:?}");
        assert_eq!(
            lines[0],
            Due {
                total: 1,
                since_last: 1
            }
        );
        assert_eq!(
            lines[1],
            Due {
                total: 5_001,
                since_last: 5_000
            }
        );
    }
}
