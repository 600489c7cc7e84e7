//! The pick-up task as drawn: its legs in the world (metres) from the scenario
//! (`deploy/scenarios/pickup.toml`), projected through its camera into the image states the
//! planner follows (the magnet's image, which the tracker follows all along), and the mission
//! file the planner flies (`deploy/missions/pickup.toml`).

use anyhow::Context;
use serde::Serialize;
use skyhook_msgs::PayloadState;
use skyhook_physics::scenario::Scenario;
use skyhook_physics::Vec3;

/// The scenario of the task.
pub const PICKUP_SCENARIO: &str = "deploy/scenarios/pickup.toml";
/// Its text, as this binary was built.
pub const PICKUP_SCENARIO_TEXT: &str = include_str!("../../../deploy/scenarios/pickup.toml");
/// Cable of the pick-up task: one of the training cables, so the task tests adaptation to the
/// payload coming and going rather than generalisation to a new cable. The scenario's own.
pub const PICKUP_CABLE_M: f64 = 0.30;

/// The task drawn for the committed scenario.
pub fn committed_task() -> anyhow::Result<PickupTask> {
    let scenario = Scenario::parse(PICKUP_SCENARIO_TEXT, PICKUP_SCENARIO)?;
    pickup_task(&scenario, PICKUP_CABLE_M)
}

/// Control ticks per second.
pub const RATE_HZ: f64 = 4.0;
/// Height above the payload's top the magnet passes before coming down on it.
const ABOVE_PAYLOAD_M: f64 = 0.12;
/// Height the payload is lifted to before it is carried across.
const LIFT_M: f64 = 0.15;
/// Where the magnet lets go, relative to the camera's optical axis point at the payload's depth
/// (left of the view's centre, at the carrying height).
const GOAL_X_M: f64 = -0.15;
/// Ticks allowed for the pick-up once the approach's waypoints ran out, and for reaching the
/// goal once the carry's did.
const PICKUP_TIMEOUT_S: f64 = 15.0;
const GOAL_TIMEOUT_S: f64 = 10.0;

/// One leg as drawn.
#[derive(Debug, Clone, Serialize)]
pub struct LegSketch {
    pub name: String,
    pub waypoints: Vec<PayloadState>,
    pub until: &'static str,
    pub then: Option<&'static str>,
    pub timeout_s: f64,
}

/// The task: its legs, and where things are.
#[derive(Debug, Clone, Serialize)]
pub struct PickupTask {
    pub legs: Vec<LegSketch>,
    /// Where the magnet should let go (metres, world frame).
    pub release_point_m: [f64; 3],
    /// The payload's image on its stand.
    pub payload_image: PayloadState,
}

impl PickupTask {
    /// The mission file the planner flies.
    pub fn mission_toml(&self) -> String {
        let mut text = String::from(
            "# The pick-up task for deploy/scenarios/pickup.toml, drawn by `skyhook experiment\n\
             # pickup-mission`: the magnet's image, one waypoint per control tick (4 Hz). Fly it\n\
             # with `skyhook-planner --mission` (or `just up sim-pickup`).\n\
             name = \"pickup\"\n",
        );
        for leg in &self.legs {
            let rows: Vec<String> = leg
                .waypoints
                .iter()
                .map(|w| format!("[{:e}, {:e}, {:e}]", w.u_frac, w.v_frac, w.area_frac))
                .collect();
            text += &format!(
                "\n[[legs]]\nname = \"{}\"\nuntil = \"{}\"\ntimeout_s = {}\n",
                leg.name, leg.until, leg.timeout_s
            );
            if let Some(then) = leg.then {
                text += &format!("then = \"{then}\"\n");
            }
            text += &format!("waypoints = [\n  {},\n]\n", rows.join(",\n  "));
        }
        text
    }

    /// Every waypoint, leg after leg.
    pub fn waypoints(&self) -> Vec<PayloadState> {
        self.legs
            .iter()
            .flat_map(|l| l.waypoints.iter().copied())
            .collect()
    }

    /// Ticks the whole task may take: each leg's waypoints and its timeout, and a lead-in.
    pub fn tick_budget(&self, lead_in_ticks: u64) -> u64 {
        lead_in_ticks
            + self
                .legs
                .iter()
                .map(|l| l.waypoints.len() as u64 + (l.timeout_s * RATE_HZ).ceil() as u64)
                .sum::<u64>()
    }
}

/// Eased straight segment from `a` to `b` over `ticks` steps (zero speed at both ends), the
/// first point excluded.
fn segment(a: Vec3, b: Vec3, ticks: usize) -> Vec<Vec3> {
    (1..=ticks)
        .map(|k| {
            let s = k as f64 / ticks as f64;
            let eased = 0.5 * (1.0 - (std::f64::consts::PI * s).cos());
            a + (b - a) * eased
        })
        .collect()
}

fn hold(p: Vec3, ticks: usize) -> Vec<Vec3> {
    vec![p; ticks]
}

/// Draws the task in `scenario` (its first payload resting on its stand) with a cable of
/// `cable_length_m`.
pub fn pickup_task(scenario: &Scenario, cable_length_m: f64) -> anyhow::Result<PickupTask> {
    let payload = scenario
        .payloads
        .first()
        .context("the pick-up scenario needs a payload")?;
    anyhow::ensure!(
        !payload.attached,
        "the pick-up scenario's payload must start on its stand"
    );
    let r_payload = payload.radius_m.value();
    let r_magnet = scenario.cable.magnet_radius_m;
    let payload_m = Vec3::new(
        payload.position_m[0].value(),
        payload.position_m[1].value(),
        payload.position_m[2].value(),
    );
    let d = &scenario.drone.start_position_m;
    let magnet_start = Vec3::new(d[0].value(), d[1].value(), d[2].value() - cable_length_m);
    // The magnet touching the payload's top.
    let contact = payload_m + Vec3::new(0.0, 0.0, r_payload + r_magnet);
    let above = contact + Vec3::new(0.0, 0.0, ABOVE_PAYLOAD_M);
    let lifted = contact + Vec3::new(0.0, 0.0, LIFT_M);
    let release = Vec3::new(GOAL_X_M, payload_m.y, lifted.z);
    let seconds = |s: f64| (s * RATE_HZ).round() as usize;

    let mut approach = vec![magnet_start];
    approach.extend(segment(magnet_start, above, seconds(5.0)));
    approach.extend(segment(above, contact, seconds(4.0)));
    let mut carry = hold(contact, seconds(2.0));
    carry.extend(segment(contact, lifted, seconds(4.0)));
    carry.extend(segment(lifted, release, seconds(10.0)));
    let mut back = hold(release, seconds(2.0));
    back.extend(segment(release, magnet_start, seconds(8.0)));

    let camera = skyhook_physics::world::World::new(scenario).camera;
    let image = |points: &[Vec3]| -> anyhow::Result<Vec<PayloadState>> {
        points
            .iter()
            .map(|&p| {
                let projection = camera.payload_projection(p, r_magnet);
                anyhow::ensure!(
                    projection.in_view,
                    "the task's point {p:?} is outside the camera's view"
                );
                Ok(projection.state)
            })
            .collect()
    };
    let leg = |name: &str, points: &[Vec3], until, then, timeout_s| -> anyhow::Result<LegSketch> {
        Ok(LegSketch {
            name: name.into(),
            waypoints: image(points)?,
            until,
            then,
            timeout_s,
        })
    };
    Ok(PickupTask {
        legs: vec![
            leg("approach", &approach, "attached", None, PICKUP_TIMEOUT_S)?,
            leg("carry", &carry, "reached", Some("release"), GOAL_TIMEOUT_S)?,
            leg("return", &back, "flown", None, 0.0)?,
        ],
        release_point_m: release.into(),
        payload_image: camera.payload_projection(payload_m, r_payload).state,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_committed_mission_file_is_the_task_drawn_for_the_committed_scenario() {
        let committed = include_str!("../../../deploy/missions/pickup.toml");
        assert_eq!(
            committed,
            committed_task().unwrap().mission_toml(),
            "regenerate with `skyhook experiment pickup-mission`"
        );
    }

    #[test]
    fn the_task_passes_over_the_payload_and_the_planner_reads_its_mission() {
        let task = committed_task().unwrap();
        let mission =
            skyhook_planner::mission::Mission::parse(&task.mission_toml(), 1.0 / RATE_HZ).unwrap();
        assert_eq!(mission.legs.len(), 3);
        // The approach ends with the magnet on the payload's top: straight above it in the
        // image, slightly smaller (the magnet is as big as the payload, and a little farther).
        let contact = *task.legs[0].waypoints.last().unwrap();
        let p = task.payload_image;
        assert!(
            (contact.u_frac - p.u_frac).abs() < 0.01,
            "{contact:?} vs {p:?}"
        );
        assert!(contact.v_frac < p.v_frac, "above it");
        // The carry ends at the release point and the return at the start.
        let carry_end = *task.legs[1].waypoints.last().unwrap();
        assert!(
            carry_end.u_frac < 0.45,
            "released left of centre: {carry_end:?}"
        );
        assert_eq!(
            task.legs[2].waypoints.last().unwrap(),
            &task.legs[0].waypoints[0],
            "flown back to where it started"
        );
    }
}
