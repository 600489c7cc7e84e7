//! The Tello bridge node's options (`skyhook-tello-bridge --help`): the struct its binary parses and
//! whoever starts one fills in ([`NodeArgs::to_args`](skyhook_bus::command_line::NodeArgs::to_args) writes its
//! command line).

use std::net::SocketAddr;

use skyhook_bus::EnvelopeArgs;

/// The Tello bridge's own options (the bus's, [`skyhook_bus::node::BusArgs`], come beside them).
#[derive(clap::Args, serde::Serialize, Debug, Clone, PartialEq)]
pub struct BridgeArgs {
    /// The Tello's command address.
    #[arg(long, default_value = "192.168.10.1:8889")]
    pub tello: SocketAddr,
    /// Local address of the command socket.
    #[arg(long, default_value = "0.0.0.0:0")]
    pub command_bind: SocketAddr,
    /// Local address the state string arrives on.
    #[arg(long, default_value = "0.0.0.0:8890")]
    pub state_bind: SocketAddr,
    /// Seconds to wait for each reply while entering SDK mode.
    #[arg(long, default_value_t = 1.0)]
    pub handshake_timeout_s: f64,
    /// Attempts at entering SDK mode before giving up.
    #[arg(long, default_value_t = 5)]
    pub handshake_attempts: u32,
    /// rc stream rate.
    #[arg(long, default_value_t = 10.0)]
    pub rc_rate_hz: f64,
    /// rc units per m/s.
    #[arg(long, default_value_t = 100.0)]
    pub rc_per_mps: f64,
    /// The flight envelope every rc passes (the same flags as the simulated drone's).
    #[command(flatten)]
    #[serde(flatten)]
    pub envelope: EnvelopeArgs,
    /// World-frame x,y of the take-off point (m): where the velocity odometry that the
    /// geofence is judged on starts.
    #[arg(long, value_delimiter = ',', allow_hyphen_values = true, default_values_t = [0.0, 0.0])]
    pub takeoff_position_m: Vec<f64>,
    /// Land when the battery falls below this, %.
    #[arg(long, default_value_t = 15)]
    pub low_battery_pct: u8,
    /// Leave a flying drone in the air on exit (it will land by itself after 15 s).
    #[arg(long)]
    pub no_land_on_exit: bool,
    /// Turn the Tello's camera on and publish its frames on skyhook/<drone>/camera/frame, and
    /// each frame's latency on skyhook/<drone>/camera/latency.
    #[arg(long)]
    pub video: bool,
    /// Where the Tello's H.264 stream arrives (the bridge relays it to the decoder).
    #[arg(long, default_value = "0.0.0.0:11111")]
    pub video_bind: SocketAddr,
}

skyhook_bus::node_args!(BridgeArgs, "skyhook-tello-bridge");

#[cfg(test)]
mod tests {
    use super::*;

    fn envelope_away_from_defaults() -> EnvelopeArgs {
        EnvelopeArgs {
            max_speed_mps: 0.6,
            height_floor_m: 0.3,
            height_ceiling_m: 1.5,
            geofence_m: Some("-3,3,-1.5,4".parse().unwrap()),
            stopping_time_s: 1.2,
            vertical_stopping_time_s: 0.5,
            horizontal_speed_gain: 1.5,
            vertical_speed_gain: 0.7,
        }
    }

    #[test]
    fn every_option_reads_back_as_written() {
        let args = BridgeArgs {
            tello: "127.0.0.2:8889".parse().unwrap(),
            command_bind: "127.0.0.1:9000".parse().unwrap(),
            state_bind: "127.0.0.1:9890".parse().unwrap(),
            handshake_timeout_s: 0.3,
            handshake_attempts: 3,
            rc_rate_hz: 20.0,
            rc_per_mps: 80.0,
            envelope: envelope_away_from_defaults(),
            takeoff_position_m: vec![-1.5, 2.0],
            low_battery_pct: 20,
            no_land_on_exit: true,
            video: true,
            video_bind: "127.0.0.1:11112".parse().unwrap(),
        };
        skyhook_bus::command_line::check_round_trip(&[args]).unwrap();
    }
}
