//! The `tello-bridge` node: the bus on one side, a DJI Tello's SDK 2.0 (UDP text protocol) on
//! the other, on the same keys as the `sim` node.
//!
//! Not yet implemented: the SDK link itself (handshake, rc streaming, telemetry parsing,
//! video). Until then the node joins the bus and reports the link as lost, so a deployment
//! that names it starts, and nothing reaches a drone.

use std::time::Duration;

use skyhook_bus::Bus;
use skyhook_msgs::keys::TELEMETRY;
use skyhook_msgs::{Header, LinkState, Telemetry, Velocity3};

/// Telemetry saying there is no link.
pub fn link_lost() -> Telemetry {
    Telemetry {
        header: Header::default(),
        link: LinkState::Lost,
        flying: false,
        pitch_deg: 0.0,
        roll_deg: 0.0,
        yaw_deg: 0.0,
        velocity: Velocity3::ZERO,
        height_m: 0.0,
        tof_m: 0.0,
        flight_time_s: 0.0,
        battery_pct: 0,
        temperature_c: 0.0,
    }
}

pub async fn run(bus: Bus, shutdown: impl std::future::Future<Output = ()>) -> anyhow::Result<()> {
    let telemetry = bus.lossy_publisher(TELEMETRY).await?;
    tracing::warn!("the Tello SDK link is not implemented yet: reporting the link as lost");
    tokio::pin!(shutdown);
    loop {
        tokio::select! {
            _ = tokio::time::sleep(Duration::from_secs(1)) => telemetry.publish(link_lost()).await?,
            _ = &mut shutdown => break,
        }
    }
    bus.close().await;
    Ok(())
}
