//! What a person watches while the drone flies: the bus republished as Foxglove channels.
//!
//! Foxglove (<https://foxglove.dev>) is the viewer robotics people already use. This crate
//! turns Skyhook's messages into channels it draws without any plugin:
//!
//! | Foxglove topic | schema (encoding) | from |
//! |---|---|---|
//! | `/camera/image` | `foxglove.CompressedImage` (protobuf, JPEG) | `camera/frame` |
//! | `/camera/annotations` | `foxglove.ImageAnnotations` (protobuf) | `state` + `reference` |
//! | `/camera/plan` | `foxglove.ImageAnnotations` (protobuf) | `plan`: the horizon's goals and the predicted payload path |
//! | `/plan` | [`views::PlanView`] (JSON) | `plan`: goal, tracking error in pixels |
//! | `/payload` | [`views::PayloadView`] (JSON) | `state` |
//! | `/posterior` | [`views::PosteriorView`] (JSON) | `posterior` |
//! | `/cmd/vel` | [`views::CommandView`] (JSON) | `cmd/vel` |
//! | `/telemetry` | [`views::TelemetryView`] (JSON) | `telemetry` |
//! | `/camera/latency` | [`views::LatencyView`] (JSON) | `camera/latency` |
//! | `/truth` | [`views::TruthView`] (JSON) | `sim/truth` |
//! | `/scene` | `foxglove.SceneUpdate` (protobuf) | `sim/truth` + `sim/camera` (the frustum) |
//! | `/bus` | [`views::BusView`] (JSON, once a second) | liveliness and each key's rate (live: the keys the view subscribes to; `camera/frame` only while the image is watched) |
//! | `/events` | `foxglove.Log` (protobuf) | `phase`, `sim/phase`, `cmd/flight`, nodes coming and going |
//!
//! [`Republisher`] does the conversion, whatever carries the result: [`live::serve`] puts it
//! on a Foxglove WebSocket server while the drone flies, [`export`] writes a recording's
//! channels into an MCAP file Foxglove opens. Image timestamps are the frame's stamp and the
//! annotations carry the stamp of the frame they were seen on, so Foxglove's image panel
//! draws each detection on its own frame.

pub mod client;
pub mod export;
pub mod live;
pub mod republisher;
pub mod scene;
pub mod views;

pub use republisher::{Republisher, ViewError};

/// The Foxglove topics this crate publishes.
pub mod topics {
    pub const IMAGE: &str = "/camera/image";
    pub const ANNOTATIONS: &str = "/camera/annotations";
    pub const PLAN_ANNOTATIONS: &str = "/camera/plan";
    pub const PLAN: &str = "/plan";
    pub const PAYLOAD: &str = "/payload";
    pub const POSTERIOR: &str = "/posterior";
    pub const COMMAND: &str = "/cmd/vel";
    pub const TELEMETRY: &str = "/telemetry";
    pub const LATENCY: &str = "/camera/latency";
    pub const TRUTH: &str = "/truth";
    pub const SCENE: &str = "/scene";
    pub const BUS: &str = "/bus";
    pub const EVENTS: &str = "/events";
    /// Every topic, in the order above.
    pub const ALL: [&str; 13] = [
        IMAGE,
        ANNOTATIONS,
        PLAN_ANNOTATIONS,
        PLAN,
        PAYLOAD,
        POSTERIOR,
        COMMAND,
        TELEMETRY,
        LATENCY,
        TRUTH,
        SCENE,
        BUS,
        EVENTS,
    ];
}
