//! The paper's end-to-end task (its magnetic pick-up): fly the magnet to a payload resting on a
//! stand, pick it up, carry it to a goal, release it there and fly back — flown by the planner
//! as a mission (`skyhook-planner --mission`) through the real processes, the test-time data
//! flushed by the adapter at each attach and detach.
//!
//! The legs are drawn in the world (metres) from the scenario (`deploy/scenarios/pickup.toml`)
//! and projected through its camera into the image states the planner follows: the magnet's
//! image, which the tracker follows all along.

use std::collections::BTreeMap;
use std::time::{Duration, Instant};

use anyhow::Context;
use serde::Serialize;
use skyhook_bus::Delivery;
use skyhook_msgs::keys::{POSTERIOR, REFERENCE, SIM_TRUTH, TRANSITION};
use skyhook_msgs::PayloadState;
use skyhook_physics::scenario::Scenario;
use skyhook_physics::Vec3;
use skyhook_planner::reference::ReferenceFollower;

use super::detection::DetectionScore;
use super::flight::{phase_subscribers, FlightRecord, FlightSession, FlightSpec, SILENCE_LIMIT};
use super::report::{pixel_distance, IMAGE_HEIGHT_PX, IMAGE_WIDTH_PX};

/// The scenario of the task.
pub const PICKUP_SCENARIO: &str = "deploy/scenarios/pickup.toml";
/// Its text, as this binary was built.
pub const PICKUP_SCENARIO_TEXT: &str = include_str!("../../../../deploy/scenarios/pickup.toml");
/// Cable of the pick-up task: one of the training cables, so the task tests adaptation to the
/// payload coming and going rather than generalisation to a new cable. The scenario's own.
pub const PICKUP_CABLE_M: f64 = 0.30;

/// The task drawn for the committed scenario.
pub fn committed_task() -> anyhow::Result<PickupTask> {
    let scenario = Scenario::parse(PICKUP_SCENARIO_TEXT, PICKUP_SCENARIO)?;
    pickup_task(&scenario, PICKUP_CABLE_M)
}

/// Control ticks per second.
const RATE_HZ: f64 = 4.0;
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

/// A leg as the planner announced it on `reference`.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct LegFlown {
    pub name: String,
    pub start_tick: u64,
    pub waypoints: Vec<PayloadState>,
}

/// How a task went.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum TaskOutcome {
    /// Picked up, released at the goal, flown back.
    Delivered,
    /// The approach's first waypoint was never reached.
    NeverStarted,
    /// The magnet never caught the payload.
    MissedPickup,
    /// The magnet caught the payload, but the deployment never saw it: the approach timed out.
    PickupUndetected,
    /// Carried, but the goal was never reached: not released.
    MissedGoal,
    /// The magnet left the camera's view.
    LeftView,
    /// The tick budget ran out first.
    Unfinished,
}

impl TaskOutcome {
    pub fn describe(self) -> &'static str {
        match self {
            TaskOutcome::Delivered => "delivered",
            TaskOutcome::NeverStarted => "never reached the start",
            TaskOutcome::MissedPickup => "missed the pick-up",
            TaskOutcome::PickupUndetected => "picked up unseen",
            TaskOutcome::MissedGoal => "never reached the goal",
            TaskOutcome::LeftView => "left the view",
            TaskOutcome::Unfinished => "ran out of time",
        }
    }
}

/// The tick of the simulator's first `what` event (`attached`, `detached`): what really
/// happened, whatever the deployment saw.
fn true_tick(record: &FlightRecord, what: &str) -> Option<u64> {
    record
        .true_phases
        .iter()
        .find(|p| p.phase == what)
        .map(|p| p.tick)
}

pub fn outcome(record: &FlightRecord, legs: &[LegFlown]) -> TaskOutcome {
    let last = legs.last().map(|l| l.name.as_str()).unwrap_or("");
    let aborted_in = legs
        .iter()
        .rev()
        .map(|l| l.name.as_str())
        .find(|n| !n.ends_with("/aborted") && !n.ends_with("/complete"));
    if record.left_view_at.is_some() {
        TaskOutcome::LeftView
    } else if last == "pickup/complete" {
        TaskOutcome::Delivered
    } else if last == "pickup/aborted" {
        match (aborted_in, true_tick(record, "attached")) {
            (Some("pickup/approach"), Some(_)) => TaskOutcome::PickupUndetected,
            (_, None) => TaskOutcome::MissedPickup,
            _ => TaskOutcome::MissedGoal,
        }
    } else if record.started_at.is_none() {
        TaskOutcome::NeverStarted
    } else {
        TaskOutcome::Unfinished
    }
}

/// The goal the planner aimed at on each tick it planned, replayed from its legs: the first
/// held until reached, later ones from the tick they began, each advanced once per planned
/// tick as the planner does.
pub fn goals_by_tick(
    legs: &[LegFlown],
    states: &BTreeMap<u64, PayloadState>,
) -> BTreeMap<u64, PayloadState> {
    let mut goals = BTreeMap::new();
    let mut current: Option<(usize, ReferenceFollower)> = None;
    for (&tick, state) in states {
        // The leg in force at this tick: the newest that began at or before it.
        let active = legs
            .iter()
            .rposition(|l| l.start_tick <= tick)
            .filter(|&i| !legs[i].waypoints.is_empty());
        let Some(i) = active else { continue };
        if current.as_ref().map(|c| c.0) != Some(i) {
            let follower = if i == 0 {
                ReferenceFollower::new(legs[0].waypoints.clone(), false)
            } else {
                ReferenceFollower::started_at(legs[i].waypoints.clone())
            };
            current = Some((i, follower));
        }
        let (_, follower) = current.as_mut().expect("set above");
        goals.insert(tick, follower.goal(0));
        follower.step(state);
    }
    goals
}

/// Flies the task; `spec.course` is the task's course.
pub async fn fly(
    spec: &FlightSpec,
    task: &PickupTask,
    drone: &str,
) -> anyhow::Result<FlightRecord> {
    let started = Instant::now();
    let mission_file = spec.log.with_extension("mission.toml");
    std::fs::write(&mission_file, task.mission_toml())
        .with_context(|| format!("writing {}", mission_file.display()))?;
    let mut session = FlightSession::join(drone).await?;
    let bus = &session.bus;
    let mut transitions = bus
        .subscriber(TRANSITION, Delivery::Fifo { capacity: 4096 })
        .await?;
    let mut posteriors = bus
        .subscriber(POSTERIOR, Delivery::Fifo { capacity: 4096 })
        .await?;
    let mut truths = bus
        .subscriber(SIM_TRUTH, Delivery::Fifo { capacity: 16384 })
        .await?;
    let (mut phases, mut true_phases) = phase_subscribers(bus).await?;
    let mut references = bus
        .subscriber(REFERENCE, Delivery::Fifo { capacity: 64 })
        .await?;
    let budget = task.tick_budget(spec.lead_in_ticks);
    session.launch(spec, drone, &mission_file, budget + 2)?;

    let mut record = FlightRecord::new(spec);
    let mut legs: Vec<LegFlown> = Vec::new();
    let first_waypoint = task.legs[0].waypoints[0];
    let mut last_transition = Instant::now();
    let outcome: anyhow::Result<()> = async {
        loop {
            tokio::select! {
                t = transitions.recv_timeout(Duration::from_millis(500)) => match t {
                    Some(t) if record.is_repeat(&t.message) => last_transition = Instant::now(),
                    Some(t) => {
                        let t = t.message;
                        last_transition = Instant::now();
                        record.take_transition(&t);
                        if record.started_at.is_none()
                            && skyhook_planner::reference::reached(&t.state, &first_waypoint)
                        {
                            record.started_at = Some(t.tick);
                        }
                        if record.started_at.is_none() && t.tick >= spec.lead_in_ticks {
                            return Ok(()); // never reached the start
                        }
                        if t.tick + 1 >= budget {
                            return Ok(());
                        }
                    }
                    None if last_transition.elapsed() > SILENCE_LIMIT => anyhow::bail!(
                        "no transition for {SILENCE_LIMIT:?}; see {}", spec.log.display()
                    ),
                    None => {}
                },
                Some(r) = references.recv() => {
                    let r = r.message;
                    let done = r.path_name == "pickup/complete" || r.path_name == "pickup/aborted";
                    if legs.last().is_none_or(|l| l.name != r.path_name) {
                        legs.push(LegFlown {
                            name: r.path_name,
                            start_tick: r.start_tick,
                            waypoints: r.waypoints,
                        });
                    }
                    if done {
                        record.finished = true;
                        return Ok(());
                    }
                }
                Some(p) = phases.recv() => record.take_phase(&p.message, true),
                Some(p) = true_phases.recv() => record.take_phase(&p.message, false),
                Some(p) = posteriors.recv() => record.take_posterior(&p.message),
                Some(g) = truths.recv() => {
                    if !record.take_truth(&g.message, budget) {
                        return Ok(());
                    }
                }
            }
        }
    }
    .await;
    session.close().await;
    outcome?;
    // The legs' references are what was followed: the goals come from them, and the
    // completion marker is not a leg.
    let followed: Vec<LegFlown> = legs
        .iter()
        .filter(|l| !l.name.ends_with("/complete") && !l.name.ends_with("/aborted"))
        .cloned()
        .collect();
    record.goals = goals_by_tick(&followed, &record.states);
    record.legs = legs;
    record.wall_s = started.elapsed().as_secs_f64();
    Ok(record)
}

/// One task's figures of merit. What happened to the payload is the simulator's truth
/// (`sim/phase`); what the deployment saw of it is scored in `detection`.
#[derive(Debug, Clone, Serialize)]
pub struct TaskScore {
    pub outcome: TaskOutcome,
    /// Seconds from the approach's start to the pick-up.
    pub pickup_s: Option<f64>,
    /// Distance from the magnet to the release point when it let go, metres.
    pub release_error_m: Option<f64>,
    /// Released with the magnet's image at the goal by the authors' rule for reaching a
    /// waypoint (the carry leg's end condition).
    pub released_at_goal: bool,
    /// The return leg flown to its end, the magnet in view all along.
    pub returned: bool,
    /// Mean pixel tracking error of each leg (approach from its start).
    pub leg_errors_px: Vec<(String, f64)>,
    pub detection: DetectionScore,
}

pub fn score(record: &FlightRecord, task: &PickupTask) -> TaskScore {
    let outcome = outcome(record, &record.legs);
    let attached = true_tick(record, "attached");
    let detached = true_tick(record, "detached");
    let pickup_s = match (record.started_at, attached) {
        (Some(s), Some(a)) => Some(a.saturating_sub(s) as f64 / RATE_HZ),
        _ => None,
    };
    let released = detached.and_then(|t| record.truth.get(&t));
    let release_error_m = released.map(|at| {
        let goal = task.release_point_m;
        (0..3)
            .map(|i| (at.body_position_m[i] - goal[i]).powi(2))
            .sum::<f64>()
            .sqrt()
    });
    let goal = task
        .legs
        .iter()
        .find(|l| l.then == Some("release"))
        .and_then(|l| l.waypoints.last());
    let released_at_goal = match (released, goal) {
        (Some(at), Some(goal)) => {
            let image = PayloadState {
                u_frac: at.u_px / IMAGE_WIDTH_PX,
                v_frac: at.v_px / IMAGE_HEIGHT_PX,
                area_frac: at.area_px2 / (IMAGE_WIDTH_PX * IMAGE_HEIGHT_PX),
            };
            skyhook_planner::reference::reached(&image, goal)
        }
        _ => false,
    };
    let returned = record.left_view_at.is_none()
        && record
            .legs
            .last()
            .is_some_and(|l| l.name == "pickup/complete");
    let mut leg_errors_px = Vec::new();
    let starts: Vec<(String, u64)> = record
        .legs
        .iter()
        .map(|l| {
            (
                l.name.clone(),
                l.start_tick.max(record.started_at.unwrap_or(0)),
            )
        })
        .collect();
    for (i, (name, from)) in starts.iter().enumerate() {
        if name.ends_with("/complete") || name.ends_with("/aborted") {
            continue;
        }
        let to = starts.get(i + 1).map_or(u64::MAX, |s| s.1);
        let errors: Vec<f64> = record
            .states
            .range(from + 1..to.max(from + 1))
            .filter_map(|(&t, s)| Some(pixel_distance(s, record.goals.get(&(t - 1))?)))
            .collect();
        if !errors.is_empty() {
            leg_errors_px.push((
                name.trim_start_matches("pickup/").to_owned(),
                errors.iter().sum::<f64>() / errors.len() as f64,
            ));
        }
    }
    TaskScore {
        outcome,
        pickup_s,
        release_error_m,
        released_at_goal,
        returned,
        leg_errors_px,
        detection: DetectionScore::of(record),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_committed_mission_file_is_the_task_drawn_for_the_committed_scenario() {
        let committed = include_str!("../../../../deploy/missions/pickup.toml");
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
