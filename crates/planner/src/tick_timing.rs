//! How long a wall-clock tick takes and how old its command's observation is when the command
//! leaves: the planner's share of the delay between the camera and the motors.
//!
//! Per tick with a fresh observation: the time `decide` took (the plan), and the time from the
//! observation's frame capture (its `frame_stamp`, the camera's clock where the source stamps
//! it) to the command's publication — camera latency, vision, the bus, the wait for the tick
//! (a 4 Hz tick takes the newest of 30 Hz frames) and the plan together. Kept over a window of
//! recent ticks and logged with the planner's status line.

use std::collections::VecDeque;

/// Ticks kept: 10 s at 4 Hz.
pub const WINDOW_TICKS: usize = 40;

/// One tick's timing, ms.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TickTiming {
    pub decide_ms: f64,
    pub frame_to_command_ms: f64,
}

/// The median and the largest of a window, ms.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Spread {
    pub p50_ms: f64,
    pub max_ms: f64,
}

/// Timings of the last [`WINDOW_TICKS`] ticks.
#[derive(Debug, Default)]
pub struct TickTimings {
    recent: VecDeque<TickTiming>,
}

impl TickTimings {
    pub fn record(&mut self, timing: TickTiming) {
        if self.recent.len() == WINDOW_TICKS {
            self.recent.pop_front();
        }
        self.recent.push_back(timing);
    }

    pub fn len(&self) -> usize {
        self.recent.len()
    }

    /// The status line of the window's plan times and frame-to-command latencies.
    pub fn log(&self, tick: u64) {
        if let (Some(d), Some(f)) = (self.decide(), self.frame_to_command()) {
            tracing::info!(
                tick,
                "tick timing over the last {} ticks with an observation: plan p50 {:.1} ms, max {:.1} ms; frame capture → command p50 {:.1} ms, max {:.1} ms",
                self.len(),
                d.p50_ms,
                d.max_ms,
                f.p50_ms,
                f.max_ms
            );
        }
    }

    pub fn is_empty(&self) -> bool {
        self.recent.is_empty()
    }

    fn spread(&self, of: impl Fn(&TickTiming) -> f64) -> Option<Spread> {
        let mut values: Vec<f64> = self.recent.iter().map(of).collect();
        values.sort_by(f64::total_cmp);
        let max_ms = *values.last()?;
        Some(Spread {
            // The lower median of an even count: a value that was measured.
            p50_ms: values[(values.len() - 1) / 2],
            max_ms,
        })
    }

    pub fn decide(&self) -> Option<Spread> {
        self.spread(|t| t.decide_ms)
    }

    pub fn frame_to_command(&self) -> Option<Spread> {
        self.spread(|t| t.frame_to_command_ms)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_window_keeps_the_newest_ticks_and_reports_their_median_and_largest() {
        let mut timings = TickTimings::default();
        assert_eq!(timings.decide(), None);
        for i in 0..WINDOW_TICKS + 10 {
            timings.record(TickTiming {
                decide_ms: i as f64,
                frame_to_command_ms: 100.0 + i as f64,
            });
        }
        assert_eq!(timings.len(), WINDOW_TICKS);
        // Ticks 10..50 remain: median 29 (lower of 29, 30), largest 49.
        assert_eq!(
            timings.decide(),
            Some(Spread {
                p50_ms: 29.0,
                max_ms: 49.0
            })
        );
        assert_eq!(timings.frame_to_command().unwrap().max_ms, 149.0);
    }
}
