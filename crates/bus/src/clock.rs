//! The one clock every node reads time from.
//!
//! In wall-clock mode it is the host's monotonic clock, counted from when the clock was made.
//! In simulation-time mode it is "the latest simulated time": the simulator advances its own
//! clock as it steps, and every other node's clock follows the simulator's `clock` messages.
//! Control decisions read [`Clock::now_ns`] and wait with [`Clock::sleep_until_ns`], never
//! `Instant::now()`, so the same node runs unchanged in both modes.

use std::sync::Arc;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use skyhook_msgs::Stamp;
use tokio::sync::watch;

/// Which time a deployment runs on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ClockMode {
    /// Real time: the host's clock.
    Wall,
    /// Simulated time, owned by the simulator; episodes run as fast as the CPU allows.
    Sim,
}

#[derive(Clone)]
pub struct Clock {
    inner: Arc<Inner>,
}

enum Inner {
    Wall { start: Instant },
    Sim { now_ns: watch::Sender<u64> },
}

impl std::fmt::Debug for Clock {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Clock({:?} at {} ns)", self.mode(), self.now_ns())
    }
}

/// Nanoseconds since the UNIX epoch on this host's system clock.
pub fn unix_time_ns() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_nanos() as u64)
        .unwrap_or(0)
}

impl Clock {
    pub fn wall() -> Self {
        Self {
            inner: Arc::new(Inner::Wall {
                start: Instant::now(),
            }),
        }
    }

    /// A simulation clock at time 0.
    pub fn simulated() -> Self {
        Self {
            inner: Arc::new(Inner::Sim {
                now_ns: watch::Sender::new(0),
            }),
        }
    }

    pub fn new(mode: ClockMode) -> Self {
        match mode {
            ClockMode::Wall => Self::wall(),
            ClockMode::Sim => Self::simulated(),
        }
    }

    pub fn mode(&self) -> ClockMode {
        match *self.inner {
            Inner::Wall { .. } => ClockMode::Wall,
            Inner::Sim { .. } => ClockMode::Sim,
        }
    }

    /// The deployment's time in nanoseconds.
    pub fn now_ns(&self) -> u64 {
        match &*self.inner {
            Inner::Wall { start } => start.elapsed().as_nanos() as u64,
            Inner::Sim { now_ns } => *now_ns.borrow(),
        }
    }

    pub fn now_s(&self) -> f64 {
        self.now_ns() as f64 * 1e-9
    }

    /// A stamp for a message made now.
    pub fn stamp(&self) -> Stamp {
        Stamp {
            wall_time_ns: unix_time_ns(),
            sim_time_ns: self.now_ns(),
        }
    }

    /// Moves simulated time forward to `t_ns`. Time never goes backwards: an older value
    /// (a reordered clock message) is ignored. Does nothing on a wall clock.
    pub fn advance_to_ns(&self, t_ns: u64) {
        if let Inner::Sim { now_ns } = &*self.inner {
            now_ns.send_if_modified(|now| {
                if t_ns > *now {
                    *now = t_ns;
                    true
                } else {
                    false
                }
            });
        }
    }

    /// Waits until the clock reads at least `t_ns`.
    pub async fn sleep_until_ns(&self, t_ns: u64) {
        match &*self.inner {
            Inner::Wall { start } => {
                tokio::time::sleep_until((*start + Duration::from_nanos(t_ns)).into()).await
            }
            Inner::Sim { now_ns } => {
                let mut rx = now_ns.subscribe();
                // The sender lives as long as `self`, so this cannot fail.
                let _ = rx.wait_for(|now| *now >= t_ns).await;
            }
        }
    }

    /// Waits for `duration` of this clock's time.
    pub async fn sleep(&self, duration: Duration) {
        let until = self.now_ns().saturating_add(duration.as_nanos() as u64);
        self.sleep_until_ns(until).await
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test]
    async fn simulated_clock_only_moves_when_advanced_and_never_back() {
        let clock = Clock::simulated();
        assert_eq!(clock.now_ns(), 0);
        clock.advance_to_ns(250_000_000);
        clock.advance_to_ns(100);
        assert_eq!(clock.now_ns(), 250_000_000);
    }

    #[tokio::test]
    async fn simulated_sleep_wakes_when_time_reaches_the_deadline() {
        let clock = Clock::simulated();
        let sleeper = {
            let clock = clock.clone();
            tokio::spawn(async move { clock.sleep_until_ns(1_000).await })
        };
        tokio::task::yield_now().await;
        clock.advance_to_ns(999);
        tokio::task::yield_now().await;
        assert!(!sleeper.is_finished());
        clock.advance_to_ns(1_000);
        tokio::time::timeout(Duration::from_secs(5), sleeper)
            .await
            .expect("sleeper woke")
            .unwrap();
    }
}
