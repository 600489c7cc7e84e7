//! The simulated drone node's options (`skyhook-sim --help`): the struct its binary parses and
//! whoever starts one fills in ([`NodeArgs::to_args`](skyhook_bus::command_line::NodeArgs::to_args) writes its
//! command line).

use std::path::PathBuf;

use skyhook_bus::EnvelopeArgs;

/// The simulated drone's own options (the bus's, [`skyhook_bus::node::BusArgs`], come beside them).
#[derive(clap::Args, serde::Serialize, Debug, Clone, PartialEq)]
pub struct SimArgs {
    /// The flight envelope bus commands pass (not applied with --tello-peer: there the bridge
    /// applies it, as for a real Tello).
    #[command(flatten)]
    #[serde(flatten)]
    pub envelope: EnvelopeArgs,
    /// Scenario file (TOML); default: the built-in deploy/scenarios/realistic.toml.
    #[arg(long, env = "SKYHOOK_SCENARIO")]
    pub scenario: Option<PathBuf>,
    /// Replace the scenario's seed.
    #[arg(long)]
    pub seed: Option<u64>,
    /// Simulation time only: stop after this many control ticks.
    #[arg(long)]
    pub ticks: Option<u64>,
    /// Cable length, metres, replacing the scenario's (the task of a data-collection flight).
    #[arg(long)]
    pub cable_length_m: Option<f64>,
    /// Simulation time only: fail if a tick's velocity command does not come within this many
    /// seconds of wall time.
    #[arg(long, default_value_t = 30.0)]
    pub command_timeout_s: f64,
    /// Also present the drone as a Tello on UDP (SDK 2.0 text protocol), for testing
    /// tello-bridge without hardware. The SDK is then the only way to command the drone.
    #[arg(long)]
    pub tello_peer: bool,
    /// Address the SDK peer listens on for commands.
    #[arg(long, default_value = "127.0.0.1:8889")]
    pub tello_command_addr: std::net::SocketAddr,
    /// Port on the client's host that receives the state string.
    #[arg(long, default_value_t = 8890)]
    pub tello_state_port: u16,
    /// Land by itself after this long without an SDK command.
    #[arg(long, default_value_t = 15.0)]
    pub tello_watchdog_s: f64,
    /// Probability (0..1) that the peer drops a reply.
    #[arg(long, default_value_t = 0.0)]
    pub tello_reply_loss: f64,
    /// Delay before each reply, milliseconds.
    #[arg(long, default_value_t = 0)]
    pub tello_reply_delay_ms: u64,
}

skyhook_bus::node_args!(SimArgs, "skyhook-sim");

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
        let args = SimArgs {
            envelope: envelope_away_from_defaults(),
            scenario: Some("deploy/scenarios/realistic.toml".into()),
            seed: Some(101),
            ticks: Some(240),
            cable_length_m: Some(0.36),
            command_timeout_s: 60.0,
            tello_peer: true,
            tello_command_addr: "127.0.0.2:9889".parse().unwrap(),
            tello_state_port: 9890,
            tello_watchdog_s: 2.0,
            tello_reply_loss: 0.25,
            tello_reply_delay_ms: 40,
        };
        skyhook_bus::command_line::check_round_trip(&[args]).unwrap();
    }
}
