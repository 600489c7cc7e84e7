//! The paper's end-to-end task (its magnetic pick-up): fly the magnet to a payload resting on a
//! stand, pick it up, carry it to a goal, release it there and fly back — flown by the planner
//! as a mission (`skyhook-planner --mission`) through the real processes, the test-time data
//! flushed by the adapter at each attach and detach.
//!
//! The task's legs are drawn in [`crate::task`]; here it is flown and scored.

use std::collections::BTreeMap;
use std::time::{Duration, Instant};

use anyhow::Context;
use serde::Serialize;
use skyhook_bus::Delivery;
use skyhook_msgs::keys::REFERENCE;
use skyhook_msgs::{PayloadState, ReferenceStatus};
use skyhook_planner::reference::ReferenceFollower;

use crate::detection::DetectionScore;
use crate::flight::{Feeds, FlightSession, SILENCE_LIMIT};
use crate::flight_record::{FlightRecord, LegFlown};
use crate::report::{pixel_distance, IMAGE_HEIGHT_PX, IMAGE_WIDTH_PX};
use crate::task::{PickupTask, RATE_HZ};
use crate::trial::FlightSpec;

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
    let end = legs.last().map(|l| l.status);
    let aborted_in = legs
        .iter()
        .rev()
        .find(|l| l.followed())
        .map(|l| l.name.as_str());
    if record.left_view_at.is_some() {
        TaskOutcome::LeftView
    } else if end == Some(ReferenceStatus::MissionComplete) {
        TaskOutcome::Delivered
    } else if end == Some(ReferenceStatus::MissionAborted) {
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
    let mut feeds = Feeds::subscribe(bus).await?;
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
                t = feeds.transitions.recv_timeout(Duration::from_millis(500)) => match t {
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
                    let done = r.status.mission_over();
                    if legs.last().is_none_or(|l| (&l.name, l.status) != (&r.path_name, r.status)) {
                        legs.push(LegFlown {
                            name: r.path_name,
                            start_tick: r.start_tick,
                            waypoints: r.waypoints,
                            status: r.status,
                        });
                    }
                    if done {
                        record.finished = true;
                        return Ok(());
                    }
                }
                Some(p) = feeds.phases.recv() => record.take_phase(&p.message, true),
                Some(p) = feeds.true_phases.recv() => record.take_phase(&p.message, false),
                Some(p) = feeds.posteriors.recv() => record.take_posterior(&p.message),
                Some(g) = feeds.truths.recv() => {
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
    // mission's end is not a leg.
    let followed: Vec<LegFlown> = legs.iter().filter(|l| l.followed()).cloned().collect();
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
            .is_some_and(|l| l.status == ReferenceStatus::MissionComplete);
    let mut leg_errors_px = Vec::new();
    let starts: Vec<(&LegFlown, u64)> = record
        .legs
        .iter()
        .map(|l| (l, l.start_tick.max(record.started_at.unwrap_or(0))))
        .collect();
    for (i, (leg, from)) in starts.iter().enumerate() {
        if !leg.followed() {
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
                leg.name.trim_start_matches("pickup/").to_owned(),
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
