//! A gamepad for `skyhook teleop`, read through the Linux joystick interface (`/dev/input/jsN`:
//! 8-byte events, no library or udev needed).
//!
//! Layout (the common one of Xbox-style pads under the `xpad` and `hid-generic` drivers): left
//! stick = right/left and forward/back (away from / toward the camera), right stick vertical =
//! up/down; A (button 0) take off, B (1) land, Y (3) stop, Back/Select (6) EMERGENCY.

use std::io::Read;
use std::path::{Path, PathBuf};

use skyhook_msgs::FlightAction;

/// Where a gamepad is looked for when none is named.
pub const DEFAULT_DEVICE: &str = "/dev/input/js0";

/// Stick deflection, as a fraction of full scale, below which an axis is idle.
pub const DEAD_ZONE: f64 = 0.12;

/// One event of the Linux joystick API (`struct js_event`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct JsEvent {
    pub time_ms: u32,
    pub value: i16,
    pub kind: JsKind,
    pub number: u8,
    /// Sent once per control when the device opens, with its current state.
    pub initial: bool,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum JsKind {
    Button,
    Axis,
}

const JS_EVENT_BUTTON: u8 = 0x01;
const JS_EVENT_AXIS: u8 = 0x02;
const JS_EVENT_INIT: u8 = 0x80;
pub const JS_EVENT_BYTES: usize = 8;

impl JsEvent {
    /// Decodes one event; `None` for an event type this API does not define.
    pub fn decode(bytes: [u8; JS_EVENT_BYTES]) -> Option<Self> {
        let kind = match bytes[6] & !JS_EVENT_INIT {
            JS_EVENT_BUTTON => JsKind::Button,
            JS_EVENT_AXIS => JsKind::Axis,
            _ => return None,
        };
        Some(Self {
            time_ms: u32::from_le_bytes([bytes[0], bytes[1], bytes[2], bytes[3]]),
            value: i16::from_le_bytes([bytes[4], bytes[5]]),
            kind,
            number: bytes[7],
            initial: bytes[6] & JS_EVENT_INIT != 0,
        })
    }

    #[cfg(test)]
    pub fn encode(&self) -> [u8; JS_EVENT_BYTES] {
        let t = self.time_ms.to_le_bytes();
        let v = self.value.to_le_bytes();
        let kind = match self.kind {
            JsKind::Button => JS_EVENT_BUTTON,
            JsKind::Axis => JS_EVENT_AXIS,
        } | if self.initial { JS_EVENT_INIT } else { 0 };
        [t[0], t[1], t[2], t[3], v[0], v[1], kind, self.number]
    }
}

/// What the pad asks for: stick positions (camera-frame axes, −1..=1) and button presses.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct PadState {
    pub sticks: [f64; 3],
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PadAction {
    Flight(FlightAction),
    Stop,
}

impl PadState {
    /// Applies one event; a button press may ask for an action.
    pub fn apply(&mut self, event: JsEvent) -> Option<PadAction> {
        match event.kind {
            JsKind::Axis => {
                let value = f64::from(event.value) / 32767.0;
                // Stick up reads negative on Linux: forward and up are positive here.
                match event.number {
                    0 => self.sticks[0] = value,
                    1 => self.sticks[1] = -value,
                    4 => self.sticks[2] = -value,
                    _ => {}
                }
                None
            }
            // Initial button states are not presses.
            JsKind::Button if event.value == 1 && !event.initial => match event.number {
                0 => Some(PadAction::Flight(FlightAction::Takeoff)),
                1 => Some(PadAction::Flight(FlightAction::Land)),
                3 => Some(PadAction::Stop),
                6 => Some(PadAction::Flight(FlightAction::Emergency)),
                _ => None,
            },
            JsKind::Button => None,
        }
    }

    /// The stick on `axis` outside the dead zone, rescaled so it starts from 0 at its edge.
    pub fn deflection(&self, axis: usize) -> Option<f64> {
        let v = self.sticks[axis].clamp(-1.0, 1.0);
        (v.abs() > DEAD_ZONE).then(|| v.signum() * (v.abs() - DEAD_ZONE) / (1.0 - DEAD_ZONE))
    }
}

/// Reads events from `path` on a thread and sends them to `events` until the device goes away
/// (unplugged: logged, teleop goes on with the keyboard) or the receiver is dropped.
pub fn spawn_reader(
    path: PathBuf,
    events: tokio::sync::mpsc::UnboundedSender<JsEvent>,
) -> std::io::Result<()> {
    let mut device = std::fs::File::open(&path)?;
    std::thread::spawn(move || {
        let mut buf = [0u8; JS_EVENT_BYTES];
        loop {
            match device.read_exact(&mut buf) {
                Ok(()) => {
                    if let Some(event) = JsEvent::decode(buf) {
                        if events.send(event).is_err() {
                            return;
                        }
                    }
                }
                Err(e) => {
                    tracing::warn!("gamepad {}: {e}; keyboard only from now", path.display());
                    return;
                }
            }
        }
    });
    Ok(())
}

/// The gamepad to use: `requested`, or the default device if there is one.
pub fn find(requested: Option<&Path>) -> Option<PathBuf> {
    match requested {
        Some(p) => Some(p.to_owned()),
        None => Path::new(DEFAULT_DEVICE)
            .exists()
            .then(|| PathBuf::from(DEFAULT_DEVICE)),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn axis(number: u8, value: i16) -> JsEvent {
        JsEvent {
            time_ms: 10,
            value,
            kind: JsKind::Axis,
            number,
            initial: false,
        }
    }

    #[test]
    fn events_round_trip_and_unknown_types_are_skipped() {
        let e = JsEvent {
            initial: true,
            ..axis(4, -1234)
        };
        assert_eq!(JsEvent::decode(e.encode()), Some(e));
        assert_eq!(JsEvent::decode([0, 0, 0, 0, 0, 0, 0x04, 0]), None);
    }

    #[test]
    fn sticks_map_to_camera_axes_with_a_dead_zone() {
        let mut pad = PadState::default();
        pad.apply(axis(0, 32767));
        pad.apply(axis(1, -32767)); // left stick pushed up: forward
        pad.apply(axis(4, 2000)); // right stick barely down: inside the dead zone
        assert_eq!(pad.deflection(0), Some(1.0));
        assert!((pad.deflection(1).unwrap() - 1.0).abs() < 1e-4);
        assert_eq!(pad.deflection(2), None);
        pad.apply(axis(4, -16384));
        let half = (0.5 - DEAD_ZONE) / (1.0 - DEAD_ZONE);
        assert!((pad.deflection(2).unwrap() - half).abs() < 1e-3);
    }

    #[test]
    fn button_presses_not_initial_states_ask_for_actions() {
        let mut pad = PadState::default();
        let press = |number, initial| JsEvent {
            time_ms: 0,
            value: 1,
            kind: JsKind::Button,
            number,
            initial,
        };
        assert_eq!(pad.apply(press(0, true)), None);
        assert_eq!(
            pad.apply(press(0, false)),
            Some(PadAction::Flight(FlightAction::Takeoff))
        );
        assert_eq!(
            pad.apply(press(6, false)),
            Some(PadAction::Flight(FlightAction::Emergency))
        );
        let release = JsEvent {
            value: 0,
            ..press(1, false)
        };
        assert_eq!(pad.apply(release), None);
    }

    #[tokio::test]
    async fn a_device_file_is_read_event_by_event_until_it_ends() {
        let dir = std::env::temp_dir().join(format!("skyhook-js-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("js0");
        let events = [axis(0, 100), axis(1, -200), axis(4, 300)];
        let mut bytes: Vec<u8> = events.iter().flat_map(|e| e.encode()).collect();
        bytes.extend([1, 2, 3]); // a truncated last event is not an event
        std::fs::write(&path, bytes).unwrap();
        let (tx, mut rx) = tokio::sync::mpsc::unbounded_channel();
        spawn_reader(path, tx).unwrap();
        let mut read = Vec::new();
        while let Some(e) = rx.recv().await {
            read.push(e);
        }
        assert_eq!(read, events);
    }
}
