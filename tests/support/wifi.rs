//! The Wi-Fi hop between `tello-bridge` and a Tello, in user space: a UDP relay that stands
//! between the bridge and the simulator's Tello SDK peer and impairs the link in both
//! directions — delay with jitter, datagram loss, a blackout — the way the radio link of a
//! real flight does. (`tc netem` would do this in the kernel; this kernel has no netem.)
//!
//! ```text
//! bridge ──commands──▶ relay.command_addr ──(up)──▶ peer's command port
//! bridge ◀──replies─── relay ◀──(down)── peer
//! bridge's state port ◀──(down)── relay's state port ◀── peer's state string
//! ```
//!
//! Each direction keeps the datagrams' order (802.11 retransmits within a flow, it does not
//! reorder it): a datagram is delivered after its own delay, but never before the one ahead of
//! it. Every `rc` the bridge sends is logged with the instant it left the bridge, before the
//! link, so a test can check what the bridge sent against what it was told.

use std::net::SocketAddr;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tokio::net::UdpSocket;
use tokio::sync::mpsc;
use tokio::time::Instant;

/// What one direction of the link does to datagrams.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Impairment {
    /// Mean one-way delay.
    pub delay: Duration,
    /// Half-width of the uniform spread around `delay`.
    pub jitter: Duration,
    /// Probability that a datagram is lost.
    pub loss: f64,
    /// Nothing gets through from `at` after the relay starts, for `length`.
    pub blackout: Option<(Duration, Duration)>,
}

impl Impairment {
    pub const NONE: Impairment = Impairment {
        delay: Duration::ZERO,
        jitter: Duration::ZERO,
        loss: 0.0,
        blackout: None,
    };
}

/// Datagrams one direction passed and dropped.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub struct Counts {
    pub delivered: u64,
    pub lost: u64,
    pub blacked_out: u64,
}

/// One direction of one stream: decides each datagram's fate and delivers in order.
struct Link {
    impairment: Impairment,
    started: Instant,
    rng: ChaCha8Rng,
    last_due: Instant,
    counts: Arc<Mutex<Counts>>,
}

impl Link {
    fn new(impairment: Impairment, started: Instant, seed: u64) -> Self {
        Self {
            impairment,
            started,
            rng: ChaCha8Rng::seed_from_u64(seed),
            last_due: started,
            counts: Arc::default(),
        }
    }

    /// When a datagram sent now arrives, or `None` if it never does.
    fn admit(&mut self, now: Instant) -> Option<Instant> {
        let i = self.impairment;
        let mut counts = self.counts.lock().unwrap();
        if let Some((at, length)) = i.blackout {
            let since = now.duration_since(self.started);
            if since >= at && since < at + length {
                counts.blacked_out += 1;
                return None;
            }
        }
        if i.loss > 0.0 && self.rng.random_bool(i.loss) {
            counts.lost += 1;
            return None;
        }
        let spread = i.jitter.as_secs_f64();
        let delay = (i.delay.as_secs_f64() + self.rng.random_range(-spread..=spread)).max(0.0);
        let due = (now + Duration::from_secs_f64(delay)).max(self.last_due);
        self.last_due = due;
        counts.delivered += 1;
        Some(due)
    }
}

/// Delivers `(due, bytes)` from `queue` to `to()` through `socket`, each at its instant.
fn deliver(
    socket: Arc<UdpSocket>,
    mut queue: mpsc::UnboundedReceiver<(Instant, Vec<u8>)>,
    to: impl Fn() -> Option<SocketAddr> + Send + 'static,
) -> tokio::task::JoinHandle<()> {
    tokio::spawn(async move {
        while let Some((due, bytes)) = queue.recv().await {
            tokio::time::sleep_until(due).await;
            if let Some(to) = to() {
                let _ = socket.send_to(&bytes, to).await;
            }
        }
    })
}

/// An `rc` as the bridge sent it: when (system clock, ns since the UNIX epoch, as message
/// stamps are), and the four stick values.
pub type SentRc = (u64, [i32; 4]);

pub struct WifiRelay {
    /// Where the bridge sends its commands (`--tello`).
    pub command_addr: SocketAddr,
    /// The port the peer sends its state string to (`--tello-state-port`).
    pub peer_state_port: u16,
    /// When the relay started (system clock, ns): blackouts count from here.
    pub started_unix_ns: u64,
    rc_sent: Arc<Mutex<Vec<SentRc>>>,
    up: Arc<Mutex<Counts>>,
    down: Arc<Mutex<Counts>>,
    tasks: Vec<tokio::task::JoinHandle<()>>,
}

impl WifiRelay {
    /// A relay between a bridge whose state port is `bridge_state` and the peer listening on
    /// `peer_command`, impairing commands with `up` and replies and the state string with
    /// `down`; `seed` makes the losses repeatable.
    pub async fn start(
        peer_command: SocketAddr,
        bridge_state: SocketAddr,
        up: Impairment,
        down: Impairment,
        seed: u64,
    ) -> Self {
        let bind = || UdpSocket::bind("127.0.0.1:0");
        let bridge_side = Arc::new(bind().await.unwrap());
        let peer_side = Arc::new(bind().await.unwrap());
        let state_in = UdpSocket::bind("127.0.0.1:0").await.unwrap();
        let state_out = Arc::new(bind().await.unwrap());
        let command_addr = bridge_side.local_addr().unwrap();
        let peer_state_port = state_in.local_addr().unwrap().port();
        let started = Instant::now();
        let started_unix_ns = skyhook_bus::unix_time_ns();
        let mut commands = Link::new(up, started, seed);
        let mut replies = Link::new(down, started, seed ^ 1);
        let mut states = Link::new(down, started, seed ^ 2);
        // Both down streams count together, as one direction of the radio link.
        states.counts = replies.counts.clone();
        let (up_counts, down_counts) = (commands.counts.clone(), replies.counts.clone());
        let bridge_addr: Arc<Mutex<Option<SocketAddr>>> = Arc::default();
        let rc_sent: Arc<Mutex<Vec<SentRc>>> = Arc::default();
        let mut tasks = Vec::new();

        let (to_peer, queue) = mpsc::unbounded_channel();
        tasks.push(deliver(peer_side.clone(), queue, move || {
            Some(peer_command)
        }));
        tasks.push(tokio::spawn({
            let (socket, bridge_addr, rc_sent) =
                (bridge_side.clone(), bridge_addr.clone(), rc_sent.clone());
            async move {
                let mut buf = [0u8; 2048];
                while let Ok((n, from)) = socket.recv_from(&mut buf).await {
                    *bridge_addr.lock().unwrap() = Some(from);
                    if let Some(rc) = parse_rc(&buf[..n]) {
                        rc_sent
                            .lock()
                            .unwrap()
                            .push((skyhook_bus::unix_time_ns(), rc));
                    }
                    if let Some(due) = commands.admit(Instant::now()) {
                        let _ = to_peer.send((due, buf[..n].to_vec()));
                    }
                }
            }
        }));

        let (to_bridge, queue) = mpsc::unbounded_channel();
        let replies_to = bridge_addr.clone();
        tasks.push(deliver(bridge_side.clone(), queue, move || {
            *replies_to.lock().unwrap()
        }));
        tasks.push(tokio::spawn({
            let socket = peer_side.clone();
            async move {
                let mut buf = [0u8; 2048];
                while let Ok((n, _)) = socket.recv_from(&mut buf).await {
                    if let Some(due) = replies.admit(Instant::now()) {
                        let _ = to_bridge.send((due, buf[..n].to_vec()));
                    }
                }
            }
        }));

        let (to_state, queue) = mpsc::unbounded_channel();
        tasks.push(deliver(state_out, queue, move || Some(bridge_state)));
        tasks.push(tokio::spawn(async move {
            let mut buf = [0u8; 2048];
            while let Ok((n, _)) = state_in.recv_from(&mut buf).await {
                if let Some(due) = states.admit(Instant::now()) {
                    let _ = to_state.send((due, buf[..n].to_vec()));
                }
            }
        }));

        Self {
            command_addr,
            peer_state_port,
            started_unix_ns,
            rc_sent,
            up: up_counts,
            down: down_counts,
            tasks,
        }
    }

    /// Every `rc` the bridge has sent, oldest first.
    pub fn rc_sent(&self) -> Vec<SentRc> {
        self.rc_sent.lock().unwrap().clone()
    }

    /// What the link did: bridge → drone, drone → bridge.
    pub fn counts(&self) -> (Counts, Counts) {
        (*self.up.lock().unwrap(), *self.down.lock().unwrap())
    }
}

impl Drop for WifiRelay {
    fn drop(&mut self) {
        for task in &self.tasks {
            task.abort();
        }
    }
}

/// The stick values of an `rc a b c d` datagram.
fn parse_rc(bytes: &[u8]) -> Option<[i32; 4]> {
    let text = std::str::from_utf8(bytes).ok()?;
    let mut words = text.split_whitespace();
    if words.next()? != "rc" {
        return None;
    }
    let mut values = [0; 4];
    for v in &mut values {
        *v = words.next()?.parse().ok()?;
    }
    Some(values)
}
