//! The Tello's state string (`pitch:..;roll:..;...;\r\n`, about 10 per second on UDP 8890).

use skyhook_msgs::{Header, LinkState, Telemetry, Velocity3};

/// One parsed state string, in the SDK's units.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct TelloState {
    pub pitch_deg: f64,
    pub roll_deg: f64,
    pub yaw_deg: f64,
    /// Forward, right, down, cm/s (Skyhook's reading of the SDK's body axes; not checked on hardware).
    pub vgx_cmps: f64,
    pub vgy_cmps: f64,
    pub vgz_cmps: f64,
    pub temp_low_c: f64,
    pub temp_high_c: f64,
    pub tof_cm: f64,
    pub height_cm: f64,
    pub battery_pct: f64,
    pub flight_time_s: f64,
}

#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum StateParseError {
    #[error("not UTF-8 text")]
    NotText,
    #[error("field `{0}` missing")]
    Missing(&'static str),
    #[error("field `{field}` is `{value}`, not a finite number")]
    NotANumber { field: String, value: String },
    #[error("`{0}` is not a key:value pair")]
    NotAPair(String),
    #[error("longer than 1 KiB")]
    TooLong,
}

/// Parses a state string. Unknown fields (the EDU's mission-pad fields, accelerations,
/// barometer) are accepted and ignored; the fields Skyhook uses must be there and finite.
pub fn parse_state(bytes: &[u8]) -> Result<TelloState, StateParseError> {
    if bytes.len() > 1024 {
        return Err(StateParseError::TooLong);
    }
    let text = std::str::from_utf8(bytes).map_err(|_| StateParseError::NotText)?;
    let mut fields = std::collections::HashMap::new();
    for pair in text.trim().split(';').filter(|p| !p.is_empty()) {
        let (key, value) = pair
            .split_once(':')
            .ok_or_else(|| StateParseError::NotAPair(pair.to_owned()))?;
        fields.insert(key.trim(), value.trim());
    }
    let number = |field: &'static str| -> Result<f64, StateParseError> {
        let value = fields.get(field).ok_or(StateParseError::Missing(field))?;
        match value.parse::<f64>() {
            Ok(v) if v.is_finite() => Ok(v),
            _ => Err(StateParseError::NotANumber {
                field: field.to_owned(),
                value: (*value).to_owned(),
            }),
        }
    };
    Ok(TelloState {
        pitch_deg: number("pitch")?,
        roll_deg: number("roll")?,
        yaw_deg: number("yaw")?,
        vgx_cmps: number("vgx")?,
        vgy_cmps: number("vgy")?,
        vgz_cmps: number("vgz")?,
        temp_low_c: number("templ")?,
        temp_high_c: number("temph")?,
        tof_cm: number("tof")?,
        height_cm: number("h")?,
        battery_pct: number("bat")?,
        flight_time_s: number("time")?,
    })
}

impl TelloState {
    /// The drone's velocity in world axes (x right, y forward, z up), m/s.
    pub fn velocity(&self) -> Velocity3 {
        Velocity3 {
            x_mps: self.vgy_cmps / 100.0,
            y_mps: self.vgx_cmps / 100.0,
            z_mps: -self.vgz_cmps / 100.0,
        }
    }

    /// The bus's telemetry: world axes (x right, y forward, z up), metres.
    pub fn telemetry(&self, link: LinkState, flying: bool) -> Telemetry {
        Telemetry {
            header: Header::default(),
            link,
            flying,
            pitch_deg: self.pitch_deg,
            roll_deg: self.roll_deg,
            yaw_deg: self.yaw_deg,
            velocity: self.velocity(),
            height_m: self.height_cm / 100.0,
            tof_m: self.tof_cm / 100.0,
            flight_time_s: self.flight_time_s,
            battery_pct: self.battery_pct.clamp(0.0, 100.0).round() as u8,
            temperature_c: (self.temp_low_c + self.temp_high_c) / 2.0,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const SDK2: &str = "mid:-1;x:-100;y:-100;z:-100;mpry:0,0,0;pitch:1;roll:-2;yaw:90;vgx:10;vgy:-20;vgz:5;templ:60;temph:62;tof:120;h:110;bat:87;baro:31.45;time:12;agx:3.00;agy:-1.00;agz:-998.00;\r\n";

    #[test]
    fn parses_the_sdk_string_into_world_axes() {
        let s = parse_state(SDK2.as_bytes()).unwrap();
        assert_eq!(
            (s.height_cm, s.battery_pct, s.vgy_cmps),
            (110.0, 87.0, -20.0)
        );
        let t = s.telemetry(LinkState::Connected, true);
        assert_eq!(
            t.velocity,
            Velocity3 {
                x_mps: -0.2,
                y_mps: 0.1,
                z_mps: -0.05
            }
        );
        assert_eq!(
            (t.height_m, t.tof_m, t.battery_pct, t.temperature_c),
            (1.1, 1.2, 87, 61.0)
        );
    }

    #[test]
    fn malformed_strings_name_what_is_wrong() {
        assert_eq!(
            parse_state(b"pitch:1;roll:2"),
            Err(StateParseError::Missing("yaw"))
        );
        assert!(matches!(
            parse_state(SDK2.replace("h:110", "h:NaN").as_bytes()),
            Err(StateParseError::NotANumber { .. })
        ));
        assert!(matches!(
            parse_state(SDK2.replace("bat:87", "bat:lots").as_bytes()),
            Err(StateParseError::NotANumber { .. })
        ));
        assert!(matches!(
            parse_state(b"garbage"),
            Err(StateParseError::NotAPair(_))
        ));
        assert_eq!(parse_state(&[0xff, 0x00]), Err(StateParseError::NotText));
        assert_eq!(parse_state(&[b'a'; 2000]), Err(StateParseError::TooLong));
    }
}

#[cfg(test)]
mod fuzz {
    use super::*;
    use proptest::prelude::*;

    proptest! {
        #[test]
        fn arbitrary_bytes_never_panic(bytes in prop::collection::vec(any::<u8>(), 0..2048)) {
            let _ = parse_state(&bytes);
        }

        #[test]
        fn arbitrary_text_never_panics(text in "[a-z0-9:;.,\\-\\r\\n ]{0,400}") {
            let _ = parse_state(text.as_bytes());
        }

        #[test]
        fn a_parsed_state_is_always_finite(h in -1000i32..1000, bat in 0i32..=100, vgx in -500i32..500) {
            let text = format!("pitch:0;roll:0;yaw:0;vgx:{vgx};vgy:0;vgz:0;templ:60;temph:62;tof:{h};h:{h};bat:{bat};baro:1.0;time:3;");
            let s = parse_state(text.as_bytes()).unwrap();
            let t = s.telemetry(LinkState::Connected, true);
            prop_assert!(t.height_m.is_finite() && t.velocity.y_mps == f64::from(vgx) / 100.0);
        }
    }
}
