//! The simulator presenting itself as a DJI Tello on UDP, speaking SDK 2.0's text protocol,
//! so `tello-bridge` can be tested end to end without hardware.
//!
//! Like the drone: commands arrive on the command port and are answered (`ok`, `error`, or the
//! value asked for) to the sender's address; nothing is answered before `command` puts the
//! drone in SDK mode; `rc` is never answered; the state string goes to the client's address on
//! the state port about 10 times a second; without any command for the watchdog period (15 s)
//! a flying drone lands by itself. Replies can be dropped or delayed on purpose.
//!
//! The state string's velocity axes are the Tello's body axes as Skyhook assumes them (not
//! checked against hardware): `vgx` forward (world +y), `vgy` right (world +x), `vgz` down
//! (world −z), in cm/s; `h` and `tof` in cm.

use std::net::SocketAddr;
use std::time::Duration;

use rand::Rng;
use tokio::net::UdpSocket;
use tokio::sync::mpsc;

/// A parsed SDK command.
#[derive(Debug, Clone, PartialEq)]
pub enum SdkCommand {
    /// Enter SDK mode.
    Command,
    Takeoff,
    Land,
    Emergency,
    /// Stick positions: left/right, forward/back, up/down, yaw; each −100..=100.
    Rc([i32; 4]),
    /// Speed for the move commands, cm/s (10..=100).
    Speed(i32),
    StreamOn,
    StreamOff,
    /// A read command (`battery?`, `speed?`, `time?`, `height?`, `temp?`, `attitude?`, `tof?`, `sdk?`, `sn?`).
    Read(String),
}

#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum SdkParseError {
    #[error("not UTF-8 text")]
    NotText,
    #[error("unknown command `{0}`")]
    Unknown(String),
    #[error("`{command}`: {reason}")]
    BadArguments { command: String, reason: String },
}

const READS: [&str; 9] = [
    "battery?",
    "speed?",
    "time?",
    "height?",
    "temp?",
    "attitude?",
    "tof?",
    "sdk?",
    "sn?",
];

impl SdkCommand {
    pub fn parse(bytes: &[u8]) -> Result<Self, SdkParseError> {
        let text = std::str::from_utf8(bytes)
            .map_err(|_| SdkParseError::NotText)?
            .trim();
        let mut words = text.split_whitespace();
        let verb = words.next().unwrap_or("");
        let args: Vec<&str> = words.collect();
        let bad = |reason: &str| SdkParseError::BadArguments {
            command: text.to_owned(),
            reason: reason.to_owned(),
        };
        let no_args = |c: SdkCommand| {
            if args.is_empty() {
                Ok(c)
            } else {
                Err(bad("takes no arguments"))
            }
        };
        match verb {
            "command" => no_args(SdkCommand::Command),
            "takeoff" => no_args(SdkCommand::Takeoff),
            "land" => no_args(SdkCommand::Land),
            "emergency" => no_args(SdkCommand::Emergency),
            "streamon" => no_args(SdkCommand::StreamOn),
            "streamoff" => no_args(SdkCommand::StreamOff),
            "rc" => {
                if args.len() != 4 {
                    return Err(bad("needs four values"));
                }
                let mut values = [0; 4];
                for (v, a) in values.iter_mut().zip(&args) {
                    *v = a.parse().map_err(|_| bad("values must be integers"))?;
                    if !(-100..=100).contains(v) {
                        return Err(bad("values must be within -100..=100"));
                    }
                }
                Ok(SdkCommand::Rc(values))
            }
            "speed" => {
                let [a] = args.as_slice() else {
                    return Err(bad("needs one value"));
                };
                let v: i32 = a.parse().map_err(|_| bad("speed must be an integer"))?;
                if !(10..=100).contains(&v) {
                    return Err(bad("speed must be within 10..=100 cm/s"));
                }
                Ok(SdkCommand::Speed(v))
            }
            read if READS.contains(&read) && args.is_empty() => {
                Ok(SdkCommand::Read(read.to_owned()))
            }
            other => Err(SdkParseError::Unknown(other.to_owned())),
        }
    }
}

/// What the Tello reports about itself, in the state string's units.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct TelloState {
    pub pitch_deg: i32,
    pub roll_deg: i32,
    pub yaw_deg: i32,
    pub vgx_cmps: i32,
    pub vgy_cmps: i32,
    pub vgz_cmps: i32,
    pub temp_low_c: i32,
    pub temp_high_c: i32,
    pub tof_cm: i32,
    pub height_cm: i32,
    pub battery_pct: i32,
    pub baro_m: f64,
    pub flight_time_s: i32,
    pub agx: f64,
    pub agy: f64,
    pub agz: f64,
}

impl TelloState {
    /// The SDK 2.0 state string.
    pub fn to_sdk_string(&self) -> String {
        format!(
            "pitch:{};roll:{};yaw:{};vgx:{};vgy:{};vgz:{};templ:{};temph:{};tof:{};h:{};bat:{};baro:{:.2};time:{};agx:{:.2};agy:{:.2};agz:{:.2};\r\n",
            self.pitch_deg,
            self.roll_deg,
            self.yaw_deg,
            self.vgx_cmps,
            self.vgy_cmps,
            self.vgz_cmps,
            self.temp_low_c,
            self.temp_high_c,
            self.tof_cm,
            self.height_cm,
            self.battery_pct,
            self.baro_m,
            self.flight_time_s,
            self.agx,
            self.agy,
            self.agz
        )
    }
}

#[derive(Debug, Clone)]
pub struct TelloPeerConfig {
    /// Where the peer listens for commands (the Tello's is 192.168.10.1:8889).
    pub command_addr: SocketAddr,
    /// Port on the client's host the state string goes to (the SDK's 8890).
    pub state_port: u16,
    pub state_period: Duration,
    /// Auto-land after this long without a command.
    pub watchdog: Duration,
    /// Probability that a reply is dropped.
    pub reply_loss: f64,
    /// Delay before each reply.
    pub reply_delay: Duration,
}

impl Default for TelloPeerConfig {
    fn default() -> Self {
        Self {
            command_addr: "127.0.0.1:8889".parse().expect("valid address"),
            state_port: 8890,
            state_period: Duration::from_millis(100),
            watchdog: Duration::from_secs(15),
            reply_loss: 0.0,
            reply_delay: Duration::ZERO,
        }
    }
}

/// A command from the UDP side for the simulation loop, with a way to answer it.
#[derive(Debug)]
pub struct PeerRequest {
    pub command: SdkCommand,
    pub from: SocketAddr,
}

/// The UDP side of the peer: receives commands and hands them to the simulation; sends replies
/// and the state string on request.
pub struct TelloPeer {
    socket: std::sync::Arc<UdpSocket>,
    state_socket: UdpSocket,
    config: TelloPeerConfig,
    requests: mpsc::Receiver<PeerRequest>,
    /// Client that entered SDK mode; the state string goes to its host.
    client: Option<SocketAddr>,
}

impl TelloPeer {
    pub async fn bind(config: TelloPeerConfig) -> std::io::Result<Self> {
        let socket = std::sync::Arc::new(UdpSocket::bind(config.command_addr).await?);
        let state_socket = UdpSocket::bind(SocketAddr::new(config.command_addr.ip(), 0)).await?;
        let (tx, rx) = mpsc::channel(256);
        let reader = socket.clone();
        let reply_socket = socket.clone();
        let delay = config.reply_delay;
        let loss = config.reply_loss;
        tokio::spawn(async move {
            let mut buf = [0u8; 1024];
            loop {
                let Ok((n, from)) = reader.recv_from(&mut buf).await else {
                    break;
                };
                match SdkCommand::parse(&buf[..n]) {
                    Ok(command) => {
                        if tx.send(PeerRequest { command, from }).await.is_err() {
                            break;
                        }
                    }
                    Err(e) => {
                        tracing::warn!(%from, "SDK peer refused a command: {e}");
                        send_reply(&reply_socket, from, "error".into(), loss, delay);
                    }
                }
            }
        });
        Ok(Self {
            socket,
            state_socket,
            config,
            requests: rx,
            client: None,
        })
    }

    pub fn local_addr(&self) -> std::io::Result<SocketAddr> {
        self.socket.local_addr()
    }

    pub fn config(&self) -> &TelloPeerConfig {
        &self.config
    }

    /// The next command, if one is waiting.
    pub fn try_next(&mut self) -> Option<PeerRequest> {
        self.requests.try_recv().ok()
    }

    pub fn in_sdk_mode(&self) -> bool {
        self.client.is_some()
    }

    pub fn enter_sdk_mode(&mut self, client: SocketAddr) {
        self.client = Some(client);
    }

    /// Answers `to`, subject to the configured loss and delay.
    pub fn reply(&self, to: SocketAddr, text: &str) {
        send_reply(
            &self.socket,
            to,
            text.to_owned(),
            self.config.reply_loss,
            self.config.reply_delay,
        );
    }

    /// Sends the state string to the client's state port.
    pub async fn send_state(&self, state: &TelloState) {
        if let Some(client) = self.client {
            let to = SocketAddr::new(client.ip(), self.config.state_port);
            if let Err(e) = self
                .state_socket
                .send_to(state.to_sdk_string().as_bytes(), to)
                .await
            {
                tracing::debug!("state string to {to}: {e}");
            }
        }
    }
}

fn send_reply(
    socket: &std::sync::Arc<UdpSocket>,
    to: SocketAddr,
    text: String,
    loss: f64,
    delay: Duration,
) {
    if loss > 0.0 && rand::rng().random_bool(loss.clamp(0.0, 1.0)) {
        return;
    }
    let socket = socket.clone();
    tokio::spawn(async move {
        if !delay.is_zero() {
            tokio::time::sleep(delay).await;
        }
        let _ = socket.send_to(text.as_bytes(), to).await;
    });
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn commands_parse_and_bad_ones_are_named() {
        assert_eq!(SdkCommand::parse(b"command"), Ok(SdkCommand::Command));
        assert_eq!(
            SdkCommand::parse(b"rc 10 -20 30 0\r\n"),
            Ok(SdkCommand::Rc([10, -20, 30, 0]))
        );
        assert_eq!(SdkCommand::parse(b"speed 50"), Ok(SdkCommand::Speed(50)));
        assert_eq!(
            SdkCommand::parse(b"battery?"),
            Ok(SdkCommand::Read("battery?".into()))
        );
        assert!(matches!(
            SdkCommand::parse(b"rc 101 0 0 0"),
            Err(SdkParseError::BadArguments { .. })
        ));
        assert!(matches!(
            SdkCommand::parse(b"rc 1 2 3"),
            Err(SdkParseError::BadArguments { .. })
        ));
        assert!(matches!(
            SdkCommand::parse(b"speed 5"),
            Err(SdkParseError::BadArguments { .. })
        ));
        assert!(matches!(
            SdkCommand::parse(b"flip l"),
            Err(SdkParseError::Unknown(_))
        ));
        assert_eq!(
            SdkCommand::parse(&[0xff, 0xfe]),
            Err(SdkParseError::NotText)
        );
    }

    #[test]
    fn state_string_has_the_sdk_fields_in_order() {
        let s = TelloState {
            height_cm: 120,
            battery_pct: 87,
            vgy_cmps: -5,
            ..TelloState::default()
        }
        .to_sdk_string();
        assert!(s.starts_with("pitch:0;roll:0;yaw:0;vgx:0;vgy:-5;vgz:0;templ:0;temph:0;tof:0;h:120;bat:87;baro:0.00;time:0;"));
        assert!(s.ends_with(";\r\n"));
    }
}

#[cfg(test)]
mod fuzz {
    use super::*;
    use proptest::prelude::*;

    proptest! {
        #[test]
        fn arbitrary_bytes_never_panic(bytes in prop::collection::vec(any::<u8>(), 0..300)) {
            let _ = SdkCommand::parse(&bytes);
        }

        #[test]
        fn rc_within_range_parses_and_outside_is_refused(a in -200i32..200, b in -200i32..200) {
            let parsed = SdkCommand::parse(format!("rc {a} {b} 0 0").as_bytes());
            if (-100..=100).contains(&a) && (-100..=100).contains(&b) {
                prop_assert_eq!(parsed, Ok(SdkCommand::Rc([a, b, 0, 0])));
            } else {
                prop_assert!(parsed.is_err());
            }
        }
    }
}
