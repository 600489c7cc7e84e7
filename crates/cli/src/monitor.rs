//! `skyhook monitor`: every key of a drone (or of all drones), decoded, with its rate.

use std::collections::{BTreeMap, BTreeSet, VecDeque};
use std::io::IsTerminal;
use std::time::{Duration, Instant};

use skyhook_bus::{unix_time_ns, Bus};
use skyhook_msgs::{decode_any, keys, AnyMessage, LatentPosterior, PlanPreview, SimGroundTruth};

/// Window over which rates are measured.
const RATE_WINDOW: Duration = Duration::from_secs(2);

#[derive(Default)]
struct KeyStats {
    arrivals: VecDeque<Instant>,
    total: u64,
    rejected: u64,
    last: String,
    last_error: Option<String>,
}

impl KeyStats {
    fn rate_hz(&mut self, now: Instant) -> f64 {
        while self
            .arrivals
            .front()
            .is_some_and(|t| now.duration_since(*t) > RATE_WINDOW)
        {
            self.arrivals.pop_front();
        }
        self.arrivals.len() as f64 / RATE_WINDOW.as_secs_f64()
    }
}

/// A one-line reading of a message.
pub fn summarise(message: &AnyMessage) -> String {
    let age_ms = |wall_ns: u64| (unix_time_ns() as i128 - wall_ns as i128) as f64 / 1e6;
    match message {
        AnyMessage::CameraFrame(f) => {
            format!("{}x{} {:?} tick {}", f.width, f.height, f.encoding, f.tick)
        }
        AnyMessage::PayloadObservation(o) if o.valid => format!(
            "u {:.3} v {:.3} area {:.2e} ({:.0}, {:.0}) px, {:.0} px², frame age {:.1} ms",
            o.state.u_frac,
            o.state.v_frac,
            o.state.area_frac,
            o.u_px,
            o.v_px,
            o.area_px2,
            age_ms(o.frame_stamp.wall_time_ns)
        ),
        AnyMessage::PayloadObservation(o) => format!("invalid (tick {})", o.tick),
        AnyMessage::Transition(t) => format!(
            "tick {} a ({:+.2}, {:+.2}, {:+.2}) m/s, {} history",
            t.tick,
            t.action.x_mps,
            t.action.y_mps,
            t.action.z_mps,
            t.history.len()
        ),
        AnyMessage::LatentPosterior(p) => posterior_summary(p),
        AnyMessage::VelocityCommand(c) => format!(
            "tick {} v ({:+.2}, {:+.2}, {:+.2}) m/s, ttl {} ms",
            c.tick, c.velocity.x_mps, c.velocity.y_mps, c.velocity.z_mps, c.ttl_ms
        ),
        AnyMessage::FlightCommand(c) => format!("{:?}", c.action),
        AnyMessage::Reference(r) => format!(
            "{} ({} waypoints){}",
            r.path_name,
            r.waypoints.len(),
            mission_end_text(r.status)
        ),
        AnyMessage::PhaseEvent(p) => format!(
            "{:?} at tick {} (confidence {:.2}: {})",
            p.phase, p.tick, p.confidence, p.evidence
        ),
        AnyMessage::FrameLatency(l) => format!(
            "frame {} {:.1} ms ({} resynchronised)",
            l.frame, l.latency_ms, l.resynchronised
        ),
        AnyMessage::Telemetry(t) => format!(
            "{:?} {} height {:.2} m, battery {}%, v ({:+.2}, {:+.2}, {:+.2})",
            t.link,
            if t.flying { "flying" } else { "landed" },
            t.height_m,
            t.battery_pct,
            t.velocity.x_mps,
            t.velocity.y_mps,
            t.velocity.z_mps
        ),
        AnyMessage::SimGroundTruth(g) => ground_truth_summary(g),
        AnyMessage::Clock(c) => format!(
            "t {:.2} s, tick {}",
            c.header.stamp.sim_time_ns as f64 * 1e-9,
            c.tick
        ),
        AnyMessage::PlanPreview(p) => plan_preview_summary(p),
        AnyMessage::SimCamera(c) => format!(
            "{}x{} px, f ({:.0}, {:.0}) px, at ({:+.2}, {:.2}, {:.2}) m",
            c.width_px,
            c.height_px,
            c.fx_px,
            c.fy_px,
            c.position_m[0],
            c.position_m[1],
            c.position_m[2]
        ),
    }
}

/// A posterior's mean and variance, each rounded to three decimals, and what it rests on.
fn posterior_summary(p: &LatentPosterior) -> String {
    format!(
        "mean {:?} var {:?} from {} transitions, {} steps",
        p.mean
            .iter()
            .map(|m| (m * 1000.0).round() / 1000.0)
            .collect::<Vec<_>>(),
        p.variance
            .iter()
            .map(|v| (v * 1000.0).round() / 1000.0)
            .collect::<Vec<_>>(),
        p.transitions_used,
        p.steps
    )
}

/// Where the simulator has the drone, where the payload projects in the image, and the
/// cable's state.
fn ground_truth_summary(g: &SimGroundTruth) -> String {
    format!(
        "drone ({:+.2}, {:.2}, {:.2}) m, payload {}, cable {} {:.2} m",
        g.drone_position_m[0],
        g.drone_position_m[1],
        g.drone_position_m[2],
        if g.projection.in_view {
            format!("at ({:.1}, {:.1}) px", g.projection.u_px, g.projection.v_px)
        } else {
            "out of view".to_owned()
        },
        if g.cable_taut { "taut" } else { "slack" },
        g.cable_length_m
    )
}

/// A plan's start, its first goal and, where it has a prediction, where the plan is
/// predicted to end and in how many steps.
fn plan_preview_summary(p: &PlanPreview) -> String {
    let goal = p.goals[0];
    let last = p
        .predicted
        .last()
        .map(|s| {
            format!(
                ", predicted to ({:.3}, {:.3}) in {} steps",
                s.u_frac,
                s.v_frac,
                p.predicted.len()
            )
        })
        .unwrap_or_default();
    format!(
        "tick {} from ({:.3}, {:.3}) toward ({:.3}, {:.3}){last}",
        p.tick, p.state.u_frac, p.state.v_frac, goal.u_frac, goal.v_frac
    )
}

/// Subscribes to `key_expr` and prints a table of keys, rates and last messages every second
/// until `duration` has passed (or forever).
pub async fn run(bus: Bus, key_expr: String, duration: Option<Duration>) -> anyhow::Result<()> {
    let (tx, mut rx) = tokio::sync::mpsc::channel::<(String, Vec<u8>)>(4096);
    let subscriber = bus
        .session()
        .declare_subscriber(key_expr.clone())
        .callback(move |sample| {
            let _ = tx.try_send((
                sample.key_expr().as_str().to_owned(),
                sample.payload().to_bytes().into_owned(),
            ));
        })
        .await
        .map_err(|e| anyhow::anyhow!("subscribing to {key_expr}: {e}"))?;
    let (alive_tx, mut alive_rx) = tokio::sync::mpsc::channel::<(String, bool)>(256);
    let alive_subscriber = bus
        .session()
        .liveliness()
        .declare_subscriber(format!("{}/*/{}/*", keys::ROOT, keys::ALIVE_PLANE))
        .history(true)
        .callback(move |sample| {
            let present = sample.kind() == zenoh::sample::SampleKind::Put;
            let _ = alive_tx.try_send((sample.key_expr().as_str().to_owned(), present));
        })
        .await
        .map_err(|e| anyhow::anyhow!("watching liveliness: {e}"))?;

    let tty = std::io::stdout().is_terminal();
    let started = Instant::now();
    let mut stats: BTreeMap<String, KeyStats> = BTreeMap::new();
    let mut alive: BTreeSet<String> = BTreeSet::new();
    let mut ticker = tokio::time::interval(Duration::from_secs(1));
    ticker.tick().await;
    loop {
        tokio::select! {
            Some((key, bytes)) = rx.recv() => {
                let entry = stats.entry(key.clone()).or_default();
                entry.total += 1;
                entry.arrivals.push_back(Instant::now());
                let suffix = keys::parse_key(&key).map(|(_, s)| s).unwrap_or("");
                match decode_any(suffix, &bytes) {
                    Ok(message) => entry.last = summarise(&message),
                    Err(e) => {
                        entry.rejected += 1;
                        entry.last_error = Some(e.to_string());
                    }
                }
            }
            Some((key, present)) = alive_rx.recv() => {
                let node = key.rsplit('/').next().unwrap_or(&key).to_owned();
                let drone = keys::parse_key(&key).map(|(d, _)| d).unwrap_or("?");
                let name = format!("{drone}/{node}");
                if present { alive.insert(name); } else { alive.remove(&name); }
            }
            _ = ticker.tick() => {
                print_table(&mut stats, &alive, tty, &key_expr);
                if duration.is_some_and(|d| started.elapsed() >= d) {
                    break;
                }
            }
            _ = skyhook_bus::shutdown_signal() => break,
        }
    }
    // Undeclare before closing, so no sample arrives for a half-closed session.
    drop(subscriber);
    drop(alive_subscriber);
    bus.close().await;
    Ok(())
}

/// `line` cut to `columns` characters, its last one an ellipsis, when it is longer; as it is
/// otherwise. Characters, not bytes: the summaries hold μ, σ and ².
fn fit_to_width(line: &str, columns: usize) -> String {
    if line.chars().count() <= columns {
        return line.to_owned();
    }
    let mut fitted: String = line.chars().take(columns.saturating_sub(1)).collect();
    fitted.push('…');
    fitted
}

fn print_table(
    stats: &mut BTreeMap<String, KeyStats>,
    alive: &BTreeSet<String>,
    tty: bool,
    key_expr: &str,
) {
    let now = Instant::now();
    let mut out = String::new();
    out.push_str(&format!("skyhook monitor: {key_expr}\n"));
    out.push_str(&format!(
        "nodes alive: {}\n",
        if alive.is_empty() {
            "none".to_owned()
        } else {
            alive.iter().cloned().collect::<Vec<_>>().join(", ")
        }
    ));
    out.push_str(&format!(
        "{:<32} {:>8} {:>9} {:>8}  last\n",
        "key", "rate Hz", "messages", "rejected"
    ));
    for (key, s) in stats.iter_mut() {
        let rate = s.rate_hz(now);
        out.push_str(&format!(
            "{key:<32} {rate:>8.1} {:>9} {:>8}  {}\n",
            s.total, s.rejected, s.last
        ));
        if let Some(e) = &s.last_error {
            out.push_str(&format!("{:<32} last rejection: {e}\n", ""));
        }
    }
    if tty {
        // A terminal gets lines that fit it (a wrapped line would scroll the table); a pipe
        // gets them whole.
        let columns = crossterm::terminal::size().map_or(80, |(columns, _)| usize::from(columns));
        // Cleared and drawn from the top left each time.
        let fitted: Vec<String> = out
            .lines()
            .map(|line| fit_to_width(line, columns))
            .collect();
        out = format!("\x1b[2J\x1b[H{}\n", fitted.join("\n"));
    } else {
        out.push('\n');
    }
    // A closed stdout (`skyhook monitor | head`) ends nothing but the output.
    use std::io::Write;
    let _ = std::io::stdout().lock().write_all(out.as_bytes());
}

/// What a reference's status adds to its line: nothing while it is followed.
fn mission_end_text(status: skyhook_msgs::ReferenceStatus) -> &'static str {
    match status {
        skyhook_msgs::ReferenceStatus::Following => "",
        skyhook_msgs::ReferenceStatus::MissionComplete => ": mission complete, holding",
        skyhook_msgs::ReferenceStatus::MissionAborted => ": mission aborted, holding",
    }
}

#[cfg(test)]
mod tests {
    use super::fit_to_width;

    #[test]
    fn a_line_longer_than_the_terminal_is_cut_to_its_width_with_an_ellipsis() {
        let line = "skyhook/drone0/adapter/posterior     4.0       812        0  μ +2.41 σ 0.13";
        assert_eq!(fit_to_width(line, 200), line);
        let fitted = fit_to_width(line, 40);
        assert_eq!(fitted.chars().count(), 40);
        assert!(fitted.ends_with('…'));
        assert!(line.starts_with(fitted.trim_end_matches('…')));
        // Counted in characters: μ and σ are two bytes each.
        let greek = "μσμσμσ";
        assert_eq!(fit_to_width(greek, 6), greek);
        assert_eq!(fit_to_width(greek, 4), "μσμ…");
    }
}
