//! The vision node's options (`skyhook-vision --help`): the struct its binary parses and
//! whoever starts one fills in ([`NodeArgs::to_args`](skyhook_bus::command_line::NodeArgs::to_args) writes its
//! command line).

use skyhook_frames::capture::SourceSpec;

/// The vision's own options (the bus's, [`skyhook_bus::node::BusArgs`], come beside them).
#[derive(clap::Args, serde::Serialize, Debug, Clone, PartialEq)]
pub struct VisionArgs {
    /// Tracker settings (TOML: colour_ranges, blur_px, open_px, min_area_px2, max_area_px2).
    #[arg(long)]
    pub tracker: Option<std::path::PathBuf>,
    /// Also track a cargo of another colour and publish pick-ups and releases on
    /// skyhook/<drone>/phase (TOML: a [tracker] table as --tracker's, and an optional
    /// [detector] table; e.g. deploy/vision/cargo-green.toml).
    #[arg(long)]
    pub cargo: Option<std::path::PathBuf>,
    /// Frame source: bus (skyhook/<drone>/camera/frame), bus:CAMERA (skyhook/<CAMERA>/camera/frame:
    /// a camera on the bus under an id of its own), device:N, file:PATH or url:URL (e.g.
    /// url:udp://0.0.0.0:11111 for the Tello's own camera).
    #[arg(long, default_value = "bus")]
    #[serde(serialize_with = "skyhook_bus::command_line::as_text")]
    pub source: SourceSpec,
    /// Consistent frames (strictly more than this) before a track is trusted.
    #[arg(long, default_value_t = 6)]
    pub stable_after_frames: u32,
    /// Largest jump between frames that is still the same payload, pixels.
    #[arg(long, default_value_t = 50.0)]
    pub jump_gate_px: f64,
    /// Bad frames a stable track bridges by holding its last value.
    #[arg(long, default_value_t = 6)]
    pub hold_frames: u32,
    /// Publish annotated frames on skyhook/<drone>/camera/debug.
    #[arg(long)]
    pub debug_frames: bool,
    /// With a device, file or URL source, also publish its frames on skyhook/<drone>/camera/frame.
    #[arg(long)]
    pub publish_frames: bool,
}

skyhook_bus::node_args!(VisionArgs, "skyhook-vision");

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_option_reads_back_as_written() {
        let args = VisionArgs {
            tracker: Some("tracker.toml".into()),
            cargo: Some("deploy/vision/cargo-green.toml".into()),
            source: SourceSpec::Url("udp://0.0.0.0:11111".into()),
            stable_after_frames: 4,
            jump_gate_px: 35.5,
            hold_frames: 3,
            debug_frames: true,
            publish_frames: true,
        };
        let on_the_bus_of = VisionArgs {
            source: "bus:camera0".parse().unwrap(),
            ..VisionArgs::default()
        };
        skyhook_bus::command_line::check_round_trip(&[args, on_the_bus_of]).unwrap();
    }
}
