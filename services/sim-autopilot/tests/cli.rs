//! The gecko-sim-autopilot binary's refusals (its HIL runs are in tests/hil.rs). Being an
//! integration test of this package, it also makes `cargo test --workspace` build the binary
//! that tests/hil.rs starts.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::process::Command;

fn sim_autopilot() -> Command {
    Command::new(env!("CARGO_BIN_EXE_gecko-sim-autopilot"))
}

fn config(name: &str) -> std::path::PathBuf {
    std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../configs")
        .join(name)
}

#[test]
fn help_names_the_config_table() {
    let o = sim_autopilot().arg("--help").output().unwrap();
    assert!(o.status.success());
    let text = String::from_utf8_lossy(&o.stdout);
    assert!(
        text.contains("[mavlink]") && text.contains("--report"),
        "{text}"
    );
}

#[test]
fn a_config_without_a_mavlink_table_is_refused() {
    let o = sim_autopilot()
        .arg("--config")
        .arg(config("paper.toml"))
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("no [mavlink] table"), "{err}");
}

#[test]
fn a_deployment_config_without_an_autopilot_link_is_refused() {
    let o = sim_autopilot()
        .arg("--config")
        .arg(config("deploy/bridge.toml"))
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("no autopilot_link"), "{err}");
}
