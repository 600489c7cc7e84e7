//! The sim process refuses bad configuration before it joins the bus.

use std::process::Stdio;

use skyhook_bus::command_line::NodeArgs;
use skyhook_integration_tests::*;
use skyhook_sim::command_line::SimArgs;

fn run_sim_with(scenario: &str) -> (bool, String) {
    let dir = std::env::temp_dir().join(format!("skyhook-scenario-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join(format!("bad-{}.toml", scenario.len()));
    std::fs::write(&path, scenario).unwrap();
    let options = SimArgs {
        scenario: Some(path),
        ..SimArgs::default()
    };
    let output = std::process::Command::new(bin_path(SimArgs::PROGRAM))
        .args(options.to_args())
        // An unreachable hub: the sim must fail on the scenario before trying to connect.
        .env("SKYHOOK_CONNECT", "tcp/127.0.0.1:1")
        .stdin(Stdio::null())
        .output()
        .unwrap();
    (
        output.status.success(),
        String::from_utf8_lossy(&output.stderr).into_owned(),
    )
}

#[test]
fn bad_scenarios_are_refused_naming_the_field() {
    for (text, field) in [
        ("[cable]\nlength_m = 0.3\n", "seed"),
        ("seed = 1\n[cable]\nlength_m = -0.3\n", "cable.length_m"),
        (
            "seed = 1\n[drone]\nmass_kilograms = 0.08\n",
            "mass_kilograms",
        ),
        ("seed = 1\n[camera]\nfx_px = \"wide\"\n", "fx_px"),
    ] {
        let (ok, stderr) = run_sim_with(text);
        assert!(!ok, "accepted:\n{text}");
        assert!(
            stderr.contains(field),
            "the error does not name `{field}`:\n{stderr}"
        );
        assert!(
            !stderr.contains("joined the bus"),
            "started before refusing:\n{stderr}"
        );
    }
}
