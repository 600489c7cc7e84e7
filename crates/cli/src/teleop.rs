//! `skyhook teleop`: fly a drone from the keyboard through the bus, with the authors' step
//! noise on the axes left idle (how their training flights were flown).
//!
//! Keys: a/d left/right, w/s forward/back (away from / toward the camera), ↑/↓ up/down,
//! space stop, t take off, l land, e EMERGENCY (motors off), n noise on/off, q or Esc quit.
//! A key moves its axis for `HOLD` after each press (terminals repeat held keys), so releasing
//! a key stops that axis within a fraction of a second.

use std::io::Write;
use std::path::Path;
use std::time::{Duration, Instant};

use anyhow::Context;
use crossterm::event::{Event, KeyCode, KeyEvent, KeyEventKind, KeyModifiers};
use rand::SeedableRng;
use skyhook_bus::Bus;
use skyhook_msgs::keys::{CMD_FLIGHT, CMD_VEL};
use skyhook_msgs::{FlightAction, FlightCommand, Header, Velocity3, VelocityCommand};
use skyhook_planner::step_noise::StepNoise;

use crate::gamepad::{self, PadAction, PadState};

/// How long one key press moves its axis.
const HOLD: Duration = Duration::from_millis(350);
const CONTROL_PERIOD: Duration = Duration::from_millis(250);
const COMMAND_TTL_MS: u32 = 500;

/// Puts the terminal back however teleop ends.
struct RawMode;

impl RawMode {
    fn enter() -> anyhow::Result<Self> {
        crossterm::terminal::enable_raw_mode().context("teleop needs a terminal (raw mode)")?;
        Ok(Self)
    }
}

impl Drop for RawMode {
    fn drop(&mut self) {
        let _ = crossterm::terminal::disable_raw_mode();
        println!();
    }
}

/// What a key asks for.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Intent {
    Move { axis: usize, sign: f64 },
    Stop,
    Flight(FlightAction),
    ToggleNoise,
    Quit,
}

pub fn intent(key: &KeyEvent) -> Option<Intent> {
    if key.kind == KeyEventKind::Release {
        return None;
    }
    Some(match key.code {
        KeyCode::Char('c') if key.modifiers.contains(KeyModifiers::CONTROL) => Intent::Quit,
        KeyCode::Char('a') => Intent::Move {
            axis: 0,
            sign: -1.0,
        },
        KeyCode::Char('d') => Intent::Move { axis: 0, sign: 1.0 },
        KeyCode::Char('w') => Intent::Move { axis: 1, sign: 1.0 },
        KeyCode::Char('s') => Intent::Move {
            axis: 1,
            sign: -1.0,
        },
        KeyCode::Up => Intent::Move { axis: 2, sign: 1.0 },
        KeyCode::Down => Intent::Move {
            axis: 2,
            sign: -1.0,
        },
        KeyCode::Char(' ') => Intent::Stop,
        KeyCode::Char('t') => Intent::Flight(FlightAction::Takeoff),
        KeyCode::Char('l') => Intent::Flight(FlightAction::Land),
        KeyCode::Char('e') => Intent::Flight(FlightAction::Emergency),
        KeyCode::Char('n') => Intent::ToggleNoise,
        KeyCode::Char('q') | KeyCode::Esc => Intent::Quit,
        _ => return None,
    })
}

/// Flies until the pilot quits; with `record`, every key of the drone goes to that MCAP file
/// meanwhile (crash-safe, as `skyhook record`), ready for `skyhook dataset build`.
pub async fn run(
    bus: Bus,
    speed_mps: f64,
    noise_on: bool,
    seed: u64,
    record: Option<&Path>,
    gamepad: Option<&Path>,
) -> anyhow::Result<()> {
    let recorder = record
        .map(skyhook_record::Recorder::create)
        .transpose()
        .context("opening the recording")?;
    let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
    let recording = async {
        match recorder {
            Some(recorder) => {
                let stop = async {
                    let _ = stop_rx.await;
                };
                skyhook_record::replay::record_bus(bus.session(), bus.drone(), recorder, stop)
                    .await
                    .map(Some)
            }
            None => Ok(None),
        }
    };
    let flying = async {
        let flown = fly(&bus, speed_mps, noise_on, seed, gamepad).await;
        let _ = stop_tx.send(());
        flown
    };
    let (flown, recorded) = tokio::join!(flying, recording);
    flown?;
    if let (Some(path), Some(n)) = (record, recorded.context("recording the flight")?) {
        println!("wrote {n} messages to {}", path.display());
    }
    bus.close().await;
    Ok(())
}

/// Per axis, the velocity (m/s) the last key press holds and the instant the hold ends.
type HeldAxes = [Option<(f64, Instant)>; 3];

async fn fly(
    bus: &Bus,
    speed_mps: f64,
    mut noise_on: bool,
    seed: u64,
    gamepad: Option<&Path>,
) -> anyhow::Result<()> {
    let velocity = bus.publisher(CMD_VEL).await?;
    let (pad_tx, mut pad_events) = tokio::sync::mpsc::unbounded_channel();
    let pad_name = open_gamepad(gamepad, pad_tx)?;
    let mut pad = PadState::default();
    let flight = bus.publisher(CMD_FLIGHT).await?;
    let sender = bus.sender();
    let flight_command = |action| FlightCommand {
        header: Header::default(),
        action,
        sender: sender.clone(),
    };
    // A person at the sticks flies the drone: teleop takes control from whoever has it (the
    // planner's commands are refused until teleop quits and hands control back).
    flight
        .publish(flight_command(FlightAction::TakeControl))
        .await?;
    let (keys_tx, mut keys) = tokio::sync::mpsc::unbounded_channel();
    let raw = RawMode::enter()?;
    spawn_key_reader(keys_tx);
    print!("skyhook teleop on {}: a/d w/s ↑/↓ move, space stop, t takeoff, l land, e EMERGENCY, n noise, q quit (control goes back to the planner)\r\n", bus.drone());
    if let Some(name) = &pad_name {
        print!("gamepad {name}: left stick move, right stick up/down, A takeoff, B land, Y stop, Back EMERGENCY\r\n");
    }
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    let mut noise = StepNoise::authors();
    let mut held: HeldAxes = [None; 3];
    let mut ticker = tokio::time::interval(CONTROL_PERIOD);
    let mut tick = 0u64;
    loop {
        tokio::select! {
            key = keys.recv() => {
                let Some(key) = key else { break };
                match intent(&key) {
                    Some(Intent::Move { axis, sign }) => held[axis] = Some((sign * speed_mps, Instant::now() + HOLD)),
                    Some(Intent::Stop) => held = [None; 3],
                    Some(Intent::Flight(action)) => {
                        flight.publish(flight_command(action)).await?;
                        print!("\r\n{action:?} sent\r\n");
                    }
                    Some(Intent::ToggleNoise) => noise_on = !noise_on,
                    Some(Intent::Quit) => break,
                    None => {}
                }
            }
            Some(event) = pad_events.recv() => {
                match pad.apply(event) {
                    Some(PadAction::Flight(action)) => {
                        flight.publish(flight_command(action)).await?;
                        print!("\r\n{action:?} sent\r\n");
                    }
                    Some(PadAction::Stop) => held = [None; 3],
                    None => {}
                }
            }
            _ = ticker.tick() => {
                let (pilot, idle) = pilot_velocity(&mut held, &pad, speed_mps, Instant::now());
                let command = if noise_on { noise.apply(pilot, idle, &mut rng) } else { pilot };
                velocity
                    .publish(velocity_command(tick, command, &sender))
                    .await?;
                tick += 1;
                print_status_line(command, noise_on);
            }
        }
    }
    // Leave the drone hovering: the bridge keeps it there until its own silence rule.
    velocity
        .publish(velocity_command(tick, Velocity3::ZERO, &sender))
        .await?;
    flight
        .publish(flight_command(FlightAction::ReleaseControl))
        .await?;
    drop(raw);
    Ok(())
}

/// Starts reading the gamepad at `requested` (or the default one) into `events`, and gives
/// its name. A named pad that cannot be opened is an error; the default one is optional.
fn open_gamepad(
    requested: Option<&Path>,
    events: tokio::sync::mpsc::UnboundedSender<gamepad::JsEvent>,
) -> anyhow::Result<Option<String>> {
    Ok(match gamepad::find(requested) {
        Some(path) => match gamepad::spawn_reader(path.clone(), events) {
            Ok(()) => Some(path.display().to_string()),
            Err(e) if requested.is_some() => {
                return Err(e).with_context(|| format!("opening the gamepad {}", path.display()))
            }
            Err(e) => {
                tracing::info!("no gamepad at {}: {e}", path.display());
                None
            }
        },
        None => None,
    })
}

/// Sends the terminal's key events to `keys` from a thread, until the receiver is dropped.
fn spawn_key_reader(keys: tokio::sync::mpsc::UnboundedSender<KeyEvent>) {
    std::thread::spawn(move || {
        while let Ok(event) = crossterm::event::read() {
            if let Event::Key(key) = event {
                if keys.send(key).is_err() {
                    break;
                }
            }
        }
    });
}

/// The pilot's velocity at `now` and which axes are idle: each axis moves at its held key's
/// velocity until the hold ends (ended holds are cleared), and a deflected stick overrides the
/// key on its axis.
fn pilot_velocity(
    held: &mut HeldAxes,
    pad: &PadState,
    speed_mps: f64,
    now: Instant,
) -> (Velocity3, [bool; 3]) {
    let mut pilot = [0.0; 3];
    let mut idle = [true; 3];
    for (i, h) in held.iter_mut().enumerate() {
        match *h {
            Some((v, until)) if until > now => {
                pilot[i] = v;
                idle[i] = false;
            }
            _ => *h = None,
        }
        if let Some(d) = pad.deflection(i) {
            pilot[i] = d * speed_mps;
            idle[i] = false;
        }
    }
    (Velocity3::from_array(pilot), idle)
}

/// The command to fly at `velocity` with no yaw, sent by `sender` at `tick`, which the bridge
/// obeys for [`COMMAND_TTL_MS`].
fn velocity_command(tick: u64, velocity: Velocity3, sender: &str) -> VelocityCommand {
    VelocityCommand {
        header: Header::default(),
        tick,
        velocity,
        yaw_rate_radps: 0.0,
        ttl_ms: COMMAND_TTL_MS,
        sender: sender.to_owned(),
    }
}

/// Rewrites the status line with the velocity sent and whether the noise is on.
fn print_status_line(command: Velocity3, noise_on: bool) {
    print!(
        "\r  v = ({:+.2}, {:+.2}, {:+.2}) m/s   noise {}   ",
        command.x_mps,
        command.y_mps,
        command.z_mps,
        if noise_on { "on " } else { "off" }
    );
    let _ = std::io::stdout().flush();
}

#[cfg(test)]
mod tests {
    use super::*;

    fn press(code: KeyCode) -> KeyEvent {
        KeyEvent::new(code, KeyModifiers::NONE)
    }

    #[test]
    fn keys_map_to_the_camera_frame_axes() {
        assert_eq!(
            intent(&press(KeyCode::Char('d'))),
            Some(Intent::Move { axis: 0, sign: 1.0 })
        );
        assert_eq!(
            intent(&press(KeyCode::Char('w'))),
            Some(Intent::Move { axis: 1, sign: 1.0 })
        );
        assert_eq!(
            intent(&press(KeyCode::Down)),
            Some(Intent::Move {
                axis: 2,
                sign: -1.0
            })
        );
        assert_eq!(
            intent(&press(KeyCode::Char('e'))),
            Some(Intent::Flight(FlightAction::Emergency))
        );
        assert_eq!(
            intent(&KeyEvent::new(KeyCode::Char('c'), KeyModifiers::CONTROL)),
            Some(Intent::Quit)
        );
        assert_eq!(intent(&press(KeyCode::Char('x'))), None);
    }
}
