//! Ranges drawn once per drone or per camera rather than per flight.
//!
//! A range in a scenario file is drawn per flight unless it says otherwise:
//! `{ min = .., max = .., per = "drone", flight_jitter = .. }` is drawn once from the
//! scenario's `drone_seed` (`per = "camera"`: from `camera_seed`), so every flight with that
//! seed flies the same drone; `flight_jitter` (the parameter's units, half-width) then varies
//! it per flight within `value ± flight_jitter`. The per-unit value is resolved on the TOML
//! table before it becomes a `Scenario`, which therefore holds only ranges
//! drawn per flight and fixed numbers.
//!
//! Each parameter draws from its own stream of the unit's seed, keyed by the parameter's path
//! in the file, so adding or reordering parameters leaves the others' draws unchanged.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// A per-unit range that cannot be drawn: the field's path in the file and why.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("scenario field `{field}`: {reason}")]
pub struct UnitDrawError {
    pub field: String,
    pub reason: String,
}

/// Which ranges become single values.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Units {
    /// The drone of `drone_seed` and the camera of `camera_seed`, as the file gives them.
    Drawn,
    /// Every drone and camera the lab can draw: a per-unit range stays a range, widened by its
    /// flight jitter (for checks that must cover the whole lab, not one drone).
    Every,
}

/// The keys a per-unit range may have.
const RANGE_KEYS: [&str; 4] = ["min", "max", "per", "flight_jitter"];

/// True for a table that is one parameter (`{ min, max }` with or without `per`), which an
/// overlay replaces whole rather than merging key by key.
pub(crate) fn is_parameter(table: &toml::Table) -> bool {
    table.contains_key("min") || table.contains_key("max") || table.contains_key("per")
}

/// Resolves every `per = "drone"` or `per = "camera"` range in `table` (a whole scenario) and
/// returns how many there were.
pub(crate) fn resolve(table: &mut toml::Table, units: Units) -> Result<usize, UnitDrawError> {
    let seed = |key: &str| -> Result<u64, UnitDrawError> {
        match table.get(key) {
            None => Ok(0),
            Some(toml::Value::Integer(v)) if *v >= 0 => Ok(*v as u64),
            Some(_) => Err(invalid(key, "must be a non-negative integer")),
        }
    };
    let seeds = UnitSeeds {
        drone: seed("drone_seed")?,
        camera: seed("camera_seed")?,
    };
    let mut resolved = 0;
    for (key, value) in table.iter_mut() {
        resolve_value(key, value, seeds, units, &mut resolved)?;
    }
    Ok(resolved)
}

#[derive(Debug, Clone, Copy)]
struct UnitSeeds {
    drone: u64,
    camera: u64,
}

fn resolve_value(
    path: &str,
    value: &mut toml::Value,
    seeds: UnitSeeds,
    units: Units,
    resolved: &mut usize,
) -> Result<(), UnitDrawError> {
    match value {
        toml::Value::Table(t) if t.contains_key("per") => {
            *value = resolve_parameter(path, t, seeds, units)?;
            *resolved += 1;
        }
        toml::Value::Table(t) => {
            for (key, v) in t.iter_mut() {
                resolve_value(&format!("{path}.{key}"), v, seeds, units, resolved)?;
            }
        }
        toml::Value::Array(items) => {
            for (i, v) in items.iter_mut().enumerate() {
                resolve_value(&format!("{path}[{i}]"), v, seeds, units, resolved)?;
            }
        }
        _ => {}
    }
    Ok(())
}

fn resolve_parameter(
    path: &str,
    table: &toml::Table,
    seeds: UnitSeeds,
    units: Units,
) -> Result<toml::Value, UnitDrawError> {
    if let Some(key) = table.keys().find(|k| !RANGE_KEYS.contains(&k.as_str())) {
        return Err(invalid(
            path,
            format!("unknown key `{key}` in a range (it takes min, max, per, flight_jitter)"),
        ));
    }
    let number = |key: &str| -> Result<Option<f64>, UnitDrawError> {
        match table.get(key) {
            None => Ok(None),
            Some(toml::Value::Float(v)) => Ok(Some(*v)),
            Some(toml::Value::Integer(v)) => Ok(Some(*v as f64)),
            Some(_) => Err(invalid(path, format!("`{key}` must be a number"))),
        }
    };
    let (Some(min), Some(max)) = (number("min")?, number("max")?) else {
        return Err(invalid(
            path,
            "a range drawn per drone or camera needs min and max",
        ));
    };
    if !(min.is_finite() && max.is_finite()) || min > max {
        return Err(invalid(
            path,
            format!("range min {min} > max {max}, or not finite"),
        ));
    }
    let jitter = number("flight_jitter")?.unwrap_or(0.0);
    if !(jitter.is_finite() && jitter >= 0.0) {
        return Err(invalid(
            path,
            format!("flight_jitter {jitter} must be a non-negative number"),
        ));
    }
    let seed = match table.get("per").and_then(toml::Value::as_str) {
        Some("flight") if jitter == 0.0 => return Ok(range(min, max)),
        Some("flight") => {
            return Err(invalid(
                path,
                "flight_jitter belongs to a range drawn per drone or camera, not per flight",
            ))
        }
        Some("drone") => seeds.drone,
        Some("camera") => seeds.camera,
        _ => {
            return Err(invalid(
                path,
                "`per` must be \"flight\", \"drone\" or \"camera\"",
            ))
        }
    };
    Ok(match units {
        Units::Every => range(min - jitter, max + jitter),
        Units::Drawn => {
            let value = unit_value(seed, path, min, max);
            if jitter > 0.0 {
                range(value - jitter, value + jitter)
            } else {
                toml::Value::Float(value)
            }
        }
    })
}

/// The value of `path`'s range for the unit of `seed`: uniform over `min..=max`, from the
/// seed's stream for that path.
fn unit_value(seed: u64, path: &str, min: f64, max: f64) -> f64 {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    rng.set_stream(fnv1a(path.as_bytes()));
    if min == max {
        min
    } else {
        rng.random_range(min..=max)
    }
}

fn range(min: f64, max: f64) -> toml::Value {
    let mut t = toml::Table::new();
    t.insert("min".into(), toml::Value::Float(min));
    t.insert("max".into(), toml::Value::Float(max));
    toml::Value::Table(t)
}

fn invalid(field: &str, reason: impl Into<String>) -> UnitDrawError {
    UnitDrawError {
        field: field.to_owned(),
        reason: reason.into(),
    }
}

/// FNV-1a, 64 bit: a stable key for a parameter's path (the standard library's hasher may
/// change between releases).
fn fnv1a(bytes: &[u8]) -> u64 {
    bytes.iter().fold(0xcbf2_9ce4_8422_2325, |h, &b| {
        (h ^ u64::from(b)).wrapping_mul(0x0000_0100_0000_01b3)
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn table(text: &str) -> toml::Table {
        text.parse().unwrap()
    }

    fn bounds(v: &toml::Value) -> (f64, f64) {
        match v {
            toml::Value::Float(x) => (*x, *x),
            toml::Value::Table(t) => (t["min"].as_float().unwrap(), t["max"].as_float().unwrap()),
            other => panic!("not a parameter: {other:?}"),
        }
    }

    const LAB: &str = "drone_seed = 3\ncamera_seed = 5\n[drone]\n\
        delay_s = { min = 0.2, max = 0.4, per = \"drone\", flight_jitter = 0.01 }\n\
        gain = { min = 1.0, max = 2.0, per = \"drone\" }\n\
        drift = { min = 0.1, max = 0.2 }\n\
        [camera]\nlatency_s = { min = 0.03, max = 0.13, per = \"camera\" }\n";

    #[test]
    fn a_drone_is_one_draw_of_its_ranges_with_the_flight_jitter_around_it() {
        let mut t = table(LAB);
        assert_eq!(resolve(&mut t, Units::Drawn).unwrap(), 3);
        let (lo, hi) = bounds(&t["drone"]["delay_s"]);
        assert!(
            (hi - lo - 0.02).abs() < 1e-12,
            "jitter ±0.01 around one value"
        );
        assert!((0.2..=0.4).contains(&(0.5 * (lo + hi))));
        let (g, g_hi) = bounds(&t["drone"]["gain"]);
        assert_eq!(g, g_hi, "no jitter: one number");
        assert!((1.0..=2.0).contains(&g));
        // Per flight stays a range as written.
        assert_eq!(bounds(&t["drone"]["drift"]), (0.1, 0.2));
        // The same seeds give the same drone; another drone seed another drone, same camera.
        let mut again = table(LAB);
        resolve(&mut again, Units::Drawn).unwrap();
        assert_eq!(t, again);
        let mut other = table(&LAB.replace("drone_seed = 3", "drone_seed = 4"));
        resolve(&mut other, Units::Drawn).unwrap();
        assert_ne!(other["drone"]["gain"], t["drone"]["gain"]);
        assert_eq!(other["camera"]["latency_s"], t["camera"]["latency_s"]);
    }

    #[test]
    fn drones_cover_the_range_uniformly() {
        // 400 drones: the mean of a uniform over 1..2 is 1.5 with a standard error of
        // (1/√12)/√400 = 0.0144; 4 of those is 0.058. The extremes come within 2 % of the ends.
        let values: Vec<f64> = (0..400)
            .map(|seed| unit_value(seed, "drone.gain", 1.0, 2.0))
            .collect();
        let mean = values.iter().sum::<f64>() / values.len() as f64;
        assert!((mean - 1.5).abs() < 0.058, "mean {mean}");
        let (lo, hi) = values
            .iter()
            .fold((f64::MAX, f64::MIN), |(a, b), &v| (a.min(v), b.max(v)));
        assert!(lo < 1.02 && hi > 1.98, "{lo}..{hi}");
        // Two parameters of one drone do not move together.
        let other: Vec<f64> = (0..400)
            .map(|seed| unit_value(seed, "drone.delay_s", 1.0, 2.0))
            .collect();
        assert_ne!(values, other);
    }

    #[test]
    fn every_unit_keeps_the_whole_range_with_its_jitter() {
        let mut t = table(LAB);
        resolve(&mut t, Units::Every).unwrap();
        let (lo, hi) = bounds(&t["drone"]["delay_s"]);
        assert!((lo - 0.19).abs() < 1e-12 && (hi - 0.41).abs() < 1e-12);
        assert_eq!(bounds(&t["drone"]["gain"]), (1.0, 2.0));
    }

    #[test]
    fn bad_per_unit_ranges_are_refused_by_name() {
        for (text, names) in [
            ("[d]\nx = { min = 1.0, max = 2.0, per = \"pilot\" }", "d.x"),
            ("[d]\nx = { min = 2.0, max = 1.0, per = \"drone\" }", "d.x"),
            ("[d]\nx = { min = 1.0, per = \"drone\" }", "d.x"),
            (
                "[d]\nx = { min = 1.0, max = 2.0, per = \"drone\", jitter = 1 }",
                "jitter",
            ),
            (
                "[d]\nx = { min = 1.0, max = 2.0, per = \"flight\", flight_jitter = 0.1 }",
                "d.x",
            ),
            (
                "[d]\nx = { min = 1.0, max = 2.0, per = \"drone\", flight_jitter = -0.1 }",
                "d.x",
            ),
            ("drone_seed = -1\n", "drone_seed"),
            ("[[p]]\nm = { min = 1.0, max = 2.0, per = 3 }", "p[0].m"),
        ] {
            let err = resolve(&mut table(text), Units::Drawn).unwrap_err();
            assert!(err.to_string().contains(names), "{text}: {err}");
        }
    }
}
