//! Bad input at the planner's files: missions, waypoint files, CEM settings and PID gains from
//! arbitrary text and from valid files with a value replaced by something hostile (NaN, inf,
//! huge numbers, negative ones). Nothing panics; what is accepted is within bounds. Bounded:
//! proptest's default number of cases.

use proptest::prelude::*;
use skyhook_planner::mission::Mission;
use skyhook_planner::mpc::CemConfig;
use skyhook_planner::pid::PidConfig;
use skyhook_planner::reference::WaypointFile;

const MISSION: &str = r#"
name = "m"
[[legs]]
name = "a"
waypoints = [[0.5, 0.4, 0.001], [0.55, 0.5, 0.001]]
until = "attached"
timeout_s = 3
[[legs]]
name = "b"
waypoints = [[0.5, 0.4, 0.001]]
until = "reached"
then = "release"
"#;

const WAYPOINTS: &str = "name = \"w\"\nwaypoints = [[0.5, 0.4, 0.001], [0.6, 0.4, 0.001]]\n";

const CEM: &str = "horizon = 5\nsamples = 50\nelites = 10\niterations = 3\nparticles = 20\n\
                   action_bound_mps = 0.8\ninitial_std_mps = 0.4\n";

const PID: &str = "max_speed_mps = 0.8\nmax_integral_mps = 0.3\n\
                   [lateral]\nkp = 2.0\nki = 0.3\nkd = 0.2\n";

/// Numbers a hostile file would try.
fn hostile_number() -> impl Strategy<Value = &'static str> {
    prop::sample::select(vec![
        "nan",
        "inf",
        "-inf",
        "-1",
        "0",
        "1e308",
        "18446744073709551615",
        "99999999999999999999999",
        "-0.0",
        "1e-320",
    ])
}

/// `text` with its `k`-th number replaced by `number`.
fn replace_number(text: &str, k: usize, number: &str) -> String {
    let mut out = String::new();
    let mut seen = 0;
    let mut chars = text.char_indices().peekable();
    while let Some((i, c)) = chars.next() {
        let starts = (c.is_ascii_digit() || c == '-')
            && !text[..i].ends_with(|p: char| p.is_alphanumeric() || p == '_' || p == '.');
        if starts {
            let mut end = i + c.len_utf8();
            while let Some(&(j, d)) = chars.peek() {
                if d.is_ascii_alphanumeric() || d == '.' || d == '-' || d == '+' {
                    end = j + d.len_utf8();
                    chars.next();
                } else {
                    break;
                }
            }
            if seen == k {
                out.push_str(number);
            } else {
                out.push_str(&text[i..end]);
            }
            seen += 1;
        } else {
            out.push(c);
        }
    }
    out
}

fn parse_all(text: &str) {
    if let Ok(m) = Mission::parse(text, 0.25) {
        for leg in &m.legs {
            assert!(!leg.waypoints.is_empty());
            assert!(leg
                .waypoints
                .iter()
                .all(|w| (0.0..=1.0).contains(&w.u_frac) && w.area_frac > 0.0));
        }
    }
    if let Ok(w) = WaypointFile::parse(text) {
        assert!(w.waypoints.iter().all(|w| w.v_frac.is_finite()));
    }
    if let Ok(cem) = toml::from_str::<CemConfig>(text) {
        if cem.check(5).is_ok() {
            assert!(cem.samples <= skyhook_planner::mpc::MAX_CEM_SAMPLES);
            assert!(cem.action_bound_mps.is_finite() && cem.action_bound_mps > 0.0);
        }
    }
    if let Ok(pid) = toml::from_str::<PidConfig>(text) {
        if pid.check().is_ok() {
            assert!(pid.lateral.kp.is_finite() && pid.max_speed_mps <= 5.0);
        }
    }
}

proptest! {
    #[test]
    fn arbitrary_text_never_panics(text in "\\PC{0,400}") {
        parse_all(&text);
    }

    #[test]
    fn a_valid_file_with_one_hostile_number_is_refused_or_within_bounds(
        which in 0usize..4,
        k in 0usize..16,
        number in hostile_number(),
    ) {
        let base = [MISSION, WAYPOINTS, CEM, PID][which];
        parse_all(&replace_number(base, k, number));
    }

    #[test]
    fn a_truncated_file_never_panics(which in 0usize..4, cut in 0usize..400) {
        let base = [MISSION, WAYPOINTS, CEM, PID][which];
        let cut = (0..=cut.min(base.len())).rev().find(|&c| base.is_char_boundary(c)).unwrap();
        parse_all(&base[..cut]);
    }
}

#[test]
fn hostile_values_are_refused_naming_the_field() {
    let cem: CemConfig = toml::from_str("samples = 9223372036854775807\nelites = 10").unwrap();
    assert!(cem.check(5).unwrap_err().contains("samples"));
    let pid: PidConfig = toml::from_str("[depth]\nkp = nan\nki = 0.0\nkd = 0.0").unwrap();
    assert!(pid.check().unwrap_err().contains("depth.kp"));
    let e = Mission::parse(&MISSION.replace("timeout_s = 3", "timeout_s = inf"), 0.25).unwrap_err();
    assert!(e.contains("timeout_s"), "{e}");
    let e = WaypointFile::parse(&WAYPOINTS.replace("0.6", "nan")).unwrap_err();
    assert!(e.contains("waypoints[1]"), "{e}");
}
