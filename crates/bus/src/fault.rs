//! Fault injection, for tests of the whole system: a node started with `SKYHOOK_FAULT_DROP` set
//! to a fraction drops that fraction of the messages it receives (each subscriber draws from
//! its own seeded stream), and with `SKYHOOK_FAULT_DELAY_MS` delivers messages that much later:
//! every one (order kept), or with `SKYHOOK_FAULT_DELAY_FRACTION` only that fraction of them
//! (which then arrive after newer ones, as on a congested network). Off unless set; a node
//! that has it on says so at warn when it declares its first subscriber. `SKYHOOK_FAULT_SEED`
//! changes the streams.

use std::sync::mpsc;
use std::sync::{Mutex, OnceLock};
use std::time::{Duration, Instant};

/// What to do to received messages.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FaultInjection {
    /// Fraction of received messages dropped, 0..=1.
    pub drop_fraction: f64,
    /// Added to a delayed delivery.
    pub delay: Duration,
    /// Fraction of received messages delayed, 0..=1.
    pub delay_fraction: f64,
    pub seed: u64,
}

impl FaultInjection {
    /// From the environment; `Ok(None)` when neither variable is set.
    pub fn from_env() -> Result<Option<Self>, String> {
        let read = |name: &str| std::env::var(name).ok().filter(|v| !v.is_empty());
        let drop = read("SKYHOOK_FAULT_DROP");
        let delay = read("SKYHOOK_FAULT_DELAY_MS");
        if drop.is_none() && delay.is_none() {
            return Ok(None);
        }
        let fraction = |name: &str, value: Option<String>, default: f64| match value {
            Some(v) => v
                .parse::<f64>()
                .ok()
                .filter(|f| (0.0..=1.0).contains(f))
                .ok_or_else(|| format!("{name}={v} is not a fraction within 0..=1")),
            None => Ok(default),
        };
        let drop_fraction = fraction("SKYHOOK_FAULT_DROP", drop, 0.0)?;
        let delay_fraction = fraction(
            "SKYHOOK_FAULT_DELAY_FRACTION",
            read("SKYHOOK_FAULT_DELAY_FRACTION"),
            1.0,
        )?;
        let delay_ms = match delay {
            Some(v) => v
                .parse::<u64>()
                .ok()
                .filter(|ms| *ms <= 10_000)
                .ok_or_else(|| format!("SKYHOOK_FAULT_DELAY_MS={v} is not within 0..=10000"))?,
            None => 0,
        };
        let seed = match read("SKYHOOK_FAULT_SEED") {
            Some(v) => v
                .parse::<u64>()
                .map_err(|_| format!("SKYHOOK_FAULT_SEED={v} is not a whole number"))?,
            None => 0,
        };
        Ok(Some(Self {
            drop_fraction,
            delay: Duration::from_millis(delay_ms),
            delay_fraction,
            seed,
        }))
    }

    /// The process's setting, read once. An invalid one is reported and ignored.
    pub fn current() -> Option<Self> {
        static CURRENT: OnceLock<Option<FaultInjection>> = OnceLock::new();
        *CURRENT.get_or_init(|| match Self::from_env() {
            Ok(Some(f)) => {
                tracing::warn!(
                    drop_fraction = f.drop_fraction,
                    delay_ms = f.delay.as_millis() as u64,
                    delay_fraction = f.delay_fraction,
                    "fault injection is on: received messages are dropped and delayed"
                );
                Some(f)
            }
            Ok(None) => None,
            Err(e) => {
                tracing::error!("fault injection ignored: {e}");
                None
            }
        })
    }
}

/// One subscriber's faults: a drop stream and a delay line.
pub(crate) struct Injector<T: Send + 'static> {
    drop_fraction: f64,
    delay_fraction: f64,
    rng: Mutex<u64>,
    delay_line: Option<Mutex<mpsc::Sender<(Instant, T)>>>,
}

impl<T: Send + 'static> Injector<T> {
    /// Faults for the subscriber of `key_expr`, delivering through `deliver`.
    pub(crate) fn new(
        faults: FaultInjection,
        key_expr: &str,
        deliver: impl Fn(T) + Send + 'static,
    ) -> Self {
        let mut seed = faults.seed ^ 0x9e37_79b9_7f4a_7c15;
        for b in key_expr.bytes() {
            seed = (seed ^ u64::from(b)).wrapping_mul(0x100_0000_01b3);
        }
        let delay_line = (faults.delay > Duration::ZERO).then(|| {
            let (tx, rx) = mpsc::channel::<(Instant, T)>();
            let delay = faults.delay;
            std::thread::Builder::new()
                .name("fault-delay".into())
                .spawn(move || {
                    while let Ok((arrived, message)) = rx.recv() {
                        let due = arrived + delay;
                        if let Some(wait) = due.checked_duration_since(Instant::now()) {
                            std::thread::sleep(wait);
                        }
                        deliver(message);
                    }
                })
                .expect("starting the delay line");
            Mutex::new(tx)
        });
        Self {
            drop_fraction: faults.drop_fraction,
            delay_fraction: faults.delay_fraction,
            rng: Mutex::new(seed),
            delay_line,
        }
    }

    /// Whether this message is to be dropped (a draw from the subscriber's stream).
    pub(crate) fn drops(&self) -> bool {
        self.draw_below(self.drop_fraction)
    }

    /// A draw from the stream below `fraction` (never for 0, always for 1).
    fn draw_below(&self, fraction: f64) -> bool {
        if fraction <= 0.0 {
            return false;
        }
        if fraction >= 1.0 {
            return true;
        }
        let mut state = self.rng.lock().expect("not poisoned");
        *state = splitmix64(*state);
        ((*state >> 11) as f64 / (1u64 << 53) as f64) < fraction
    }

    /// Hands the message to the delay line (when it is one of those delayed), or back.
    pub(crate) fn delay(&self, message: T) -> Option<T> {
        match &self.delay_line {
            Some(line) if self.draw_below(self.delay_fraction) => {
                let _ = line
                    .lock()
                    .expect("not poisoned")
                    .send((Instant::now(), message));
                None
            }
            _ => Some(message),
        }
    }
}

fn splitmix64(x: u64) -> u64 {
    let mut z = x.wrapping_add(0x9e37_79b9_7f4a_7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::Arc;

    #[test]
    fn drops_the_asked_fraction_and_delays_in_order() {
        let faults = FaultInjection {
            drop_fraction: 0.3,
            delay: Duration::ZERO,
            delay_fraction: 1.0,
            seed: 1,
        };
        let injector = Injector::<u32>::new(faults, "skyhook/x/state", |_| {});
        let dropped = (0..10_000).filter(|_| injector.drops()).count();
        // Binomial(10000, 0.3): standard deviation 46; five of them either way.
        assert!((2770..=3230).contains(&dropped), "{dropped} of 10000");

        let got = Arc::new(Mutex::new(Vec::new()));
        let sink = got.clone();
        let delayed = Injector::new(
            FaultInjection {
                drop_fraction: 0.0,
                delay: Duration::from_millis(30),
                delay_fraction: 1.0,
                seed: 0,
            },
            "k",
            move |m: (u32, Instant)| sink.lock().unwrap().push((m.0, m.1.elapsed())),
        );
        for i in 0..5 {
            assert!(delayed.delay((i, Instant::now())).is_none());
        }
        std::thread::sleep(Duration::from_millis(200));
        let got = got.lock().unwrap();
        assert_eq!(
            got.iter().map(|g| g.0).collect::<Vec<_>>(),
            vec![0, 1, 2, 3, 4]
        );
        assert!(got.iter().all(|g| g.1 >= Duration::from_millis(30)));
    }
}
