//! Commands that are valid bytes but wrong in meaning, from a second process while the planner
//! flies the simulated drone on the wall clock (issue 22):
//!
//! 1. a flood of stale commands (1,000 a second for 10 s) is refused, counted, and logged in a
//!    bounded number of lines;
//! 2. fresh commands of 50 m/s from a second sender are refused while the planner has control,
//!    and the planner keeps tracking;
//! 3. the second sender takes control with a `FlightCommand` (its commands fly at once) and
//!    asks for 50 m/s sideways and up: the drone keeps to the envelope's speed cap, ceiling and
//!    geofence;
//! 4. the push has taken the payload out of view: the planner's failsafe lands the drone;
//!    with `--failsafe return` it flies back until the payload is in view again.

use std::time::{Duration, Instant};

use skyhook_bus::{ClockMode, Delivery};
use skyhook_integration_tests::*;
use skyhook_msgs::keys::{CMD_FLIGHT, CMD_VEL, SIM_TRUTH, STATE};
use skyhook_msgs::*;
use skyhook_planner::command_line::{ControllerKind, PlannerArgs};
use skyhook_planner::node::FailsafeAction;
use skyhook_planner::reference::PathShape;
use skyhook_sim::command_line::SimArgs;
use skyhook_vision::command_line::VisionArgs;

const ROGUE: &str = "rogue/7e57";
/// The deployment's geofence for this flight: x within ±3 m, y within -1..4 m. At the
/// envelope's cap a Tello needs about 2 m to stop (1.47 m/s flown, up to 1.4 s of dead time
/// and lag): the fence leaves the push room to take the payload out of view (x ≈ 0.5 m).
const GEOFENCE: &str = "-3,3,-1,4";
const X_MAX_M: f64 = 3.0;
const CEILING_M: f64 = 1.8;
/// The envelope's cap (0.8 m/s on the bus) times the fastest Tello the realistic lab draws:
/// 0.0184 m/s per rc unit horizontally (1.47 m/s), 0.006 vertically (0.48 m/s); plus the
/// lab's velocity noise (0.01 m/s std, 5 σ) and drift (0.022 m/s std, 5 σ).
const MAX_HORIZONTAL_MPS: f64 = 0.8 * 1.84 + 0.05 + 0.11;
const MAX_VERTICAL_MPS: f64 = 0.8 * 0.6 + 0.05;

fn command(velocity: Velocity3) -> VelocityCommand {
    VelocityCommand {
        header: Header::default(),
        tick: 0,
        velocity,
        yaw_rate_radps: 0.0,
        ttl_ms: 500,
        sender: ROGUE.to_owned(),
    }
}

const RUNAWAY: Velocity3 = Velocity3 {
    x_mps: 50.0,
    y_mps: 0.0,
    z_mps: 50.0,
};

/// What the ground truth showed over one stretch of the flight.
#[derive(Debug, Default)]
struct Seen {
    max_x_m: f64,
    max_z_m: f64,
    max_horizontal_mps: f64,
    max_vertical_mps: f64,
    frames: u64,
    out_of_view: u64,
    last_z_m: f64,
}

impl Seen {
    fn take(&mut self, truth: &SimGroundTruth) {
        let [x, _, z] = truth.drone_position_m;
        let [vx, vy, vz] = truth.drone_velocity_mps;
        self.max_x_m = self.max_x_m.max(x);
        self.max_z_m = self.max_z_m.max(z);
        self.max_horizontal_mps = self.max_horizontal_mps.max(vx.abs()).max(vy.abs());
        self.max_vertical_mps = self.max_vertical_mps.max(vz.abs());
        self.frames += 1;
        self.out_of_view += u64::from(!truth.projection.in_view);
        self.last_z_m = z;
    }

    /// Adds a later stretch's findings to this one's.
    fn absorb(&mut self, later: &Seen) {
        self.max_x_m = self.max_x_m.max(later.max_x_m);
        self.max_z_m = self.max_z_m.max(later.max_z_m);
        self.max_horizontal_mps = self.max_horizontal_mps.max(later.max_horizontal_mps);
        self.max_vertical_mps = self.max_vertical_mps.max(later.max_vertical_mps);
        self.frames += later.frames;
        self.out_of_view += later.out_of_view;
        if later.frames > 0 {
            self.last_z_m = later.last_z_m;
        }
    }
}

async fn watch(
    truths: &mut skyhook_bus::TypedSubscriber<SimGroundTruth>,
    seen: &mut Seen,
    until: Instant,
) {
    while let Some(t) = truths
        .recv_timeout(until.saturating_duration_since(Instant::now()))
        .await
    {
        seen.take(&t.message);
        if Instant::now() >= until {
            break;
        }
    }
}

/// The flights run one at a time: two at once would share the machine's two cores.
static SERIAL: tokio::sync::Mutex<()> = tokio::sync::Mutex::const_new(());

async fn take_control(flight: &skyhook_bus::Publisher<FlightCommand>, action: FlightAction) {
    flight
        .publish(FlightCommand {
            header: Header::default(),
            action,
            sender: ROGUE.to_owned(),
        })
        .await
        .unwrap();
}

/// Waits until the planner flies: a valid observation, then a moving command from it.
async fn until_tracking(
    states: &skyhook_bus::TypedSubscriber<PayloadObservation>,
    planner_commands: &mut skyhook_bus::TypedSubscriber<VelocityCommand>,
) {
    let deadline = Instant::now() + Duration::from_secs(30);
    loop {
        assert!(
            Instant::now() < deadline,
            "the planner never started tracking"
        );
        let valid = states.latest().is_some_and(|s| s.message.valid);
        if let Some(c) = planner_commands
            .recv_timeout(Duration::from_millis(200))
            .await
        {
            if valid && c.message.velocity != Velocity3::ZERO {
                return;
            }
        }
    }
}

/// Sim, vision and the PID planner on the circle (`planner`'s other options) on the
/// wall clock, with this test's ends on the bus, once the planner is tracking the payload
/// (its observations and commands watched until then).
struct TrackedFlight {
    hub: Hub,
    sim: NodeProcess,
    _vision: NodeProcess,
    planner: NodeProcess,
    bus: skyhook_bus::Bus,
    truths: skyhook_bus::TypedSubscriber<SimGroundTruth>,
    velocity: skyhook_bus::Publisher<VelocityCommand>,
    flight: skyhook_bus::Publisher<FlightCommand>,
}

async fn tracked_flight(drone_prefix: &str, planner: PlannerArgs) -> TrackedFlight {
    let hub = Hub::start().await;
    let drone = unique_drone(drone_prefix);
    let mut fenced = SimArgs::default();
    fenced.envelope.geofence_m = Some(GEOFENCE.parse().unwrap());
    let sim = NodeProcess::of_logged(&fenced, &hub, &drone, ClockMode::Wall);
    let vision = NodeProcess::of(&VisionArgs::default(), &hub, &drone, ClockMode::Wall);
    let planner = PlannerArgs {
        controller: ControllerKind::Pid,
        path: PathShape::Circle,
        ..planner
    };
    let planner = NodeProcess::of_logged(&planner, &hub, &drone, ClockMode::Wall);
    let bus = hub.join(&drone, ClockMode::Wall).await;
    let truths = bus.subscriber(SIM_TRUTH, Delivery::FIFO).await.unwrap();
    let states = bus.subscriber(STATE, Delivery::Latest).await.unwrap();
    let mut planner_commands = bus.subscriber(CMD_VEL, Delivery::FIFO).await.unwrap();
    let velocity = bus.publisher(CMD_VEL).await.unwrap();
    let flight = bus.publisher(CMD_FLIGHT).await.unwrap();
    until_tracking(&states, &mut planner_commands).await;
    TrackedFlight {
        hub,
        sim,
        _vision: vision,
        planner,
        bus,
        truths,
        velocity,
        flight,
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
#[allow(
    clippy::too_many_lines,
    reason = "one scenario (a rogue process, then a lost payload) read top to bottom"
)]
async fn wrong_commands_from_a_second_process_never_leave_the_envelope_and_a_lost_payload_lands() {
    let _serial = SERIAL.lock().await;
    let TrackedFlight {
        hub,
        sim,
        _vision,
        planner,
        bus,
        mut truths,
        velocity,
        flight,
    } = tracked_flight("safety", PlannerArgs::default()).await;

    // 1. Stale: 1,000 commands a second for 10 s, each stamped 10 s ago.
    let mut before = Seen::default();
    let flood_end = Instant::now() + Duration::from_secs(10);
    let mut sent = 0u32;
    let mut period = tokio::time::interval(Duration::from_millis(1));
    while Instant::now() < flood_end {
        period.tick().await;
        let now = skyhook_bus::unix_time_ns();
        let stamp = Stamp {
            wall_time_ns: now - 10_000_000_000,
            sim_time_ns: 0,
        };
        velocity
            .publish_stamped(command(RUNAWAY), stamp)
            .await
            .unwrap();
        sent += 1;
        while let Some(t) = truths.try_recv() {
            before.take(&t.message);
        }
    }
    // 2. Fresh, from a sender without control, for 2 s at 10 Hz.
    for _ in 0..20 {
        velocity.publish(command(RUNAWAY)).await.unwrap();
        watch(
            &mut truths,
            &mut before,
            Instant::now() + Duration::from_millis(100),
        )
        .await;
    }
    println!("before the hand-over ({sent} stale commands sent): {before:?}");
    // The circle keeps the drone within ±0.42 m of x = 0 (every Table I flight's truth); the
    // refused 50 m/s to the right would have taken it past that.
    assert!(
        before.max_x_m < 0.6,
        "the drone flew a refused command: {before:?}"
    );
    assert_eq!(
        before.out_of_view, 0,
        "the planner did not keep tracking through the refused commands: {before:?}"
    );

    // 3. The second sender takes control and asks for 50 m/s right and up for 4 s.
    take_control(&flight, FlightAction::TakeControl).await;
    let taken = Instant::now();
    let mut pushed = Seen::default();
    let mut obeyed_after = None;
    while taken.elapsed() < Duration::from_secs(4) {
        velocity.publish(command(RUNAWAY)).await.unwrap();
        let mut stretch = Seen::default();
        watch(
            &mut truths,
            &mut stretch,
            Instant::now() + Duration::from_millis(100),
        )
        .await;
        if obeyed_after.is_none() && stretch.max_horizontal_mps > 0.3 {
            obeyed_after = Some(taken.elapsed());
        }
        pushed.absorb(&stretch);
    }
    take_control(&flight, FlightAction::ReleaseControl).await;
    println!("pushed for 4 s (obeyed after {obeyed_after:?}): {pushed:?}");
    // The realistic lab's dead time (≤ 0.5 s) and lag (τ ≤ 0.9 s) to reach 0.3 m/s of ≥ 1.1.
    let mut broken = Vec::new();
    let mut check = |ok: bool, what: String| {
        if !ok {
            broken.push(what);
        }
    };
    check(
        obeyed_after.is_some_and(|d| d < Duration::from_millis(1500)),
        format!("the command of the sender who took control did not fly at once: {obeyed_after:?}"),
    );
    check(
        pushed.max_horizontal_mps <= MAX_HORIZONTAL_MPS,
        format!("faster than the speed cap allows: {pushed:?}"),
    );
    check(
        pushed.max_vertical_mps <= MAX_VERTICAL_MPS,
        format!("climbed faster than the cap allows: {pushed:?}"),
    );
    check(
        pushed.max_x_m <= X_MAX_M,
        format!("left the geofence: {pushed:?}"),
    );
    check(
        pushed.max_z_m <= CEILING_M,
        format!("above the ceiling: {pushed:?}"),
    );
    check(
        pushed.out_of_view > 0,
        format!("the push never took the payload out of view, so the failsafe is not exercised: {pushed:?}"),
    );
    if !broken.is_empty() {
        sim.interrupt();
        let (_, sim_log) = sim.finish(Duration::from_secs(10)).await;
        let envelope: Vec<&str> = sim_log.lines().filter(|l| l.contains("envelope")).collect();
        panic!(
            "{}\nthe sim's envelope lines:\n{}",
            broken.join("\n"),
            envelope.join("\n")
        );
    }

    // 4. The payload is out of view: within 3 s of losing it the planner lands the drone.
    let mut after = Seen::default();
    let landed_by = Instant::now() + Duration::from_secs(15);
    let mut landed = false;
    while Instant::now() < landed_by {
        watch(
            &mut truths,
            &mut after,
            Instant::now() + Duration::from_millis(200),
        )
        .await;
        if after.frames > 0 && after.last_z_m < 0.05 {
            landed = true;
            break;
        }
    }
    assert!(landed, "the failsafe did not land the drone: {after:?}");

    planner.interrupt();
    sim.interrupt();
    let (_, planner_log) = planner.finish(Duration::from_secs(10)).await;
    let (_, sim_log) = sim.finish(Duration::from_secs(10)).await;
    assert!(
        planner_log.contains("failsafe"),
        "the planner did not say why it landed:\n{planner_log}"
    );
    let refusals: Vec<&str> = sim_log
        .lines()
        .filter(|l| l.contains("velocity command refused"))
        .collect();
    println!("{} refusal lines:\n{}", refusals.len(), refusals.join("\n"));
    assert!(
        refusals.len() <= 30,
        "{} lines for the flood: not rate-limited",
        refusals.len()
    );
    let stale_total = refusals
        .iter()
        .filter(|l| l.contains("time-to-live"))
        .filter_map(|l| {
            let at = l.find("refused_total=")? + "refused_total=".len();
            l[at..]
                .split(|c: char| !c.is_ascii_digit())
                .next()?
                .parse::<u64>()
                .ok()
        })
        .max()
        .unwrap_or(0);
    // The newest line of a 10 s flood at one line per 5 s counts at least the first 5 s.
    assert!(
        stale_total >= u64::from(sent) / 3,
        "the stale refusals are not counted in the log (largest count {stale_total} of {sent})"
    );
    assert!(
        refusals
            .iter()
            .any(|l| l.contains(ROGUE) && l.contains("has control")),
        "no refusal named the sender and the commander"
    );
    for limit in ["speed cap", "geofence", "height ceiling"] {
        assert!(
            sim_log
                .lines()
                .any(|l| l.contains(&format!("envelope's {limit}")) && l.contains(ROGUE)),
            "no warning named the {limit} and the sender:\n{sim_log}"
        );
    }
    bus.close().await;
    hub.close().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_return_failsafe_brings_a_pushed_payload_back_into_view() {
    let _serial = SERIAL.lock().await;
    let TrackedFlight {
        hub,
        sim,
        _vision,
        planner,
        bus,
        mut truths,
        velocity,
        flight,
    } = tracked_flight(
        "safety-return",
        PlannerArgs {
            failsafe: FailsafeAction::Return,
            ..PlannerArgs::default()
        },
    )
    .await;

    // Pushed right at the cap for 3 s, then control handed back.
    take_control(&flight, FlightAction::TakeControl).await;
    let push = Velocity3 {
        x_mps: 0.8,
        y_mps: 0.0,
        z_mps: 0.0,
    };
    let mut pushed = Seen::default();
    let started = Instant::now();
    while started.elapsed() < Duration::from_secs(3) {
        velocity.publish(command(push)).await.unwrap();
        watch(
            &mut truths,
            &mut pushed,
            Instant::now() + Duration::from_millis(100),
        )
        .await;
    }
    take_control(&flight, FlightAction::ReleaseControl).await;
    println!("pushed for 3 s: {pushed:?}");
    assert!(
        pushed.out_of_view > 0,
        "the push never took the payload out of view: {pushed:?}"
    );

    // Out of view for the failsafe's 3 s, then flown back: in view again within its 10 s.
    let released = Instant::now();
    let mut back_after = None;
    let mut away = Seen::default();
    while released.elapsed() < Duration::from_secs(3 + 10 + 2) {
        let Some(t) = truths.recv_timeout(Duration::from_secs(1)).await else {
            continue;
        };
        away.take(&t.message);
        if t.message.projection.in_view && away.out_of_view > 0 {
            back_after = Some(released.elapsed());
            break;
        }
    }
    planner.interrupt();
    let (_, planner_log) = planner.finish(Duration::from_secs(10)).await;
    sim.stop().await;
    bus.close().await;
    hub.close().await;
    println!("back in view {back_after:?} after control was handed back: {away:?}");
    for line in planner_log
        .lines()
        .filter(|l| l.contains("failsafe") || l.contains("resuming") || l.contains("hovering"))
    {
        println!("planner: {line}");
    }
    assert!(
        planner_log.contains("flying back to where it was last well in view"),
        "the return failsafe did not run:\n{planner_log}"
    );
    // Out of view for 3 s before the failsafe acts, then at most its 10 s.
    assert!(
        back_after.is_some_and(|d| d <= Duration::from_secs(13)),
        "the payload was not back in view within the failsafe's 10 s: {back_after:?}, {away:?}"
    );
    assert!(
        away.last_z_m > 0.05,
        "it landed instead of flying back: {away:?}"
    );
}
