//! Keys that only make sense together are refused together, with an error naming both.

mod common;

use std::path::Path;

use gecko_config::{ConfigError, Scenario};

/// paper.toml (with `hil`: and hil-udp.toml's `[mavlink]` table, which is what hil-udp.toml
/// adds to it) with these replacements, as one text.
fn config(hil: bool, edits: &[(&str, &str)]) -> String {
    let read = |name: &str| {
        std::fs::read_to_string(common::configs().join(name)).unwrap_or_else(|e| panic!("{e}"))
    };
    let name = if hil { "hil-udp.toml" } else { "paper.toml" };
    let mut text = read("paper.toml");
    if hil {
        let hil_udp = read("hil-udp.toml");
        let at = hil_udp
            .find("\n[mavlink]")
            .unwrap_or_else(|| panic!("hil-udp.toml has no [mavlink] table"));
        text.push_str(&hil_udp[at..]);
    }
    for (find, replace) in edits {
        assert!(text.contains(find), "{name} has no {find:?}");
        text = text.replacen(find, replace, 1);
    }
    text
}

/// Asserts that the edits are refused, naming `key` as the bad one and `other` in the reason.
fn refused(hil: bool, edits: &[(&str, &str)], key: &str, other: &str) {
    let err = Scenario::from_toml(&config(hil, edits), Path::new("configs/case.toml"))
        .err()
        .unwrap_or_else(|| panic!("{edits:?} was accepted"));
    let msg = err.to_string();
    match &err {
        ConfigError::Invalid { key: k, .. } => assert_eq!(k, key, "{msg}"),
        e => panic!("{edits:?}: not an Invalid error: {e}"),
    }
    assert!(
        msg.contains(other),
        "{edits:?}: {msg:?} does not name {other}"
    );
    assert!(msg.contains("configs/case.toml"), "{msg}");
}

fn accepted(hil: bool, edits: &[(&str, &str)]) {
    if let Err(e) = Scenario::from_toml(&config(hil, edits), Path::new("configs/case.toml")) {
        panic!("{edits:?}: {e}");
    }
}

#[test]
fn a_100_hz_state_with_a_5_ms_stale_state_watchdog_is_refused() {
    // The example: the controller would spend half its ticks in failsafe.
    let rate = ("rate_hz = 1000.0", "rate_hz = 100.0");
    let slack = [
        ("stale_command_ms = 5.0", "stale_command_ms = 20.0"),
        ("compute_budget_us = 500.0", "compute_budget_us = 500.0"),
    ];
    refused(
        false,
        &[rate, slack[0]],
        "realtime.stale_state_ms",
        "controller.rate_hz",
    );
    accepted(
        false,
        &[
            rate,
            slack[0],
            ("stale_state_ms = 5.0", "stale_state_ms = 20.0"),
        ],
    );
}

#[test]
fn with_mavlink_the_stale_state_watchdog_is_checked_against_the_state_stream() {
    let slow = ("state_rate_hz = 1000.0", "state_rate_hz = 250.0");
    refused(
        true,
        &[slow],
        "realtime.stale_state_ms",
        "mavlink.state_rate_hz",
    );
    accepted(
        true,
        &[slow, ("stale_state_ms = 5.0", "stale_state_ms = 8.0")],
    );
}

#[test]
fn a_stale_command_watchdog_shorter_than_two_controller_periods_is_refused() {
    refused(
        false,
        &[("stale_command_ms = 5.0", "stale_command_ms = 1.5")],
        "realtime.stale_command_ms",
        "controller.rate_hz",
    );
    accepted(
        false,
        &[("stale_command_ms = 5.0", "stale_command_ms = 2.0")],
    );
}

#[test]
fn a_compute_budget_above_the_tick_period_is_refused() {
    refused(
        false,
        &[("compute_budget_us = 500.0", "compute_budget_us = 1500.0")],
        "realtime.compute_budget_us",
        "controller.rate_hz",
    );
    accepted(
        false,
        &[("compute_budget_us = 500.0", "compute_budget_us = 1000.0")],
    );
}

#[test]
fn mavlink_rates_above_the_controllers_are_refused() {
    let rate = ("rate_hz = 1000.0", "rate_hz = 500.0");
    let stale = ("stale_state_ms = 5.0", "stale_state_ms = 5.0");
    refused(
        true,
        &[
            rate,
            stale,
            ("state_rate_hz = 1000.0", "state_rate_hz = 500.0"),
        ],
        "mavlink.command_rate_hz",
        "controller.rate_hz",
    );
    refused(
        true,
        &[
            rate,
            ("command_rate_hz = 1000.0", "command_rate_hz = 500.0"),
        ],
        "mavlink.state_rate_hz",
        "controller.rate_hz",
    );
}

#[test]
fn mavlink_timeouts_shorter_than_two_command_periods_are_refused() {
    let slow = ("command_rate_hz = 1000.0", "command_rate_hz = 50.0");
    refused(
        true,
        &[slow],
        "mavlink.command_timeout_ms",
        "mavlink.command_rate_hz",
    );
    let timeout = ("command_timeout_ms = 20.0", "command_timeout_ms = 40.0");
    accepted(true, &[slow, timeout]);
    refused(
        true,
        &[
            ("command_rate_hz = 1000.0", "command_rate_hz = 10.0"),
            ("command_timeout_ms = 20.0", "command_timeout_ms = 200.0"),
        ],
        "mavlink.offboard_loss_timeout_ms",
        "mavlink.command_rate_hz",
    );
}

#[test]
fn a_heartbeat_timeout_within_one_heartbeat_period_is_refused() {
    let err = Scenario::from_toml(
        &config(
            true,
            &[(
                "heartbeat_timeout_ms = 1500.0",
                "heartbeat_timeout_ms = 900.0",
            )],
        ),
        Path::new("c.toml"),
    )
    .err()
    .map(|e| e.to_string())
    .unwrap_or_default();
    assert!(err.contains("mavlink.heartbeat_timeout_ms"), "{err:?}");
}

#[test]
fn the_older_pairs_still_name_both_keys() {
    refused(
        false,
        &[("mu_kinetic = 0.4", "mu_kinetic = 0.6")],
        "wall.mu_kinetic",
        "wall.mu_static",
    );
    refused(
        false,
        &[("thrust_min_n = 0.0", "thrust_min_n = 30.0")],
        "limits.thrust_max_n",
        "limits.thrust_min_n",
    );
    refused(
        false,
        &[("enabled = false", "enabled = true\nspeed_m_s = 0.5")],
        "planner.speed_m_s",
        "filter.joint.max_speed_m_s",
    );
}

#[test]
fn a_link_with_neither_a_key_nor_insecure_unsigned_is_refused() {
    let key = "signing_key_file = \"hil.key\"";
    refused(
        true,
        &[(key, "")],
        "mavlink.signing_key_file",
        "insecure_unsigned = true",
    );
    // Both at once contradict each other.
    refused(
        true,
        &[(
            key,
            "signing_key_file = \"hil.key\"\ninsecure_unsigned = true",
        )],
        "mavlink.insecure_unsigned",
        "hil.key",
    );
    // Unsigned only when said.
    accepted(true, &[(key, "insecure_unsigned = true")]);
    accepted(true, &[]);
}

#[test]
fn a_working_area_that_is_empty_or_leaves_out_the_start_is_refused() {
    let wall = "mu_kinetic = 0.4";
    accepted(
        false,
        &[(wall, "mu_kinetic = 0.4\narea_m = [-5.0, 5.0, -1.0, 20.0]")],
    );
    refused(
        false,
        &[(wall, "mu_kinetic = 0.4\narea_m = [5.0, -5.0, -1.0, 20.0]")],
        "wall.area_m",
        "y_min < y_max",
    );
    // The paper's start is (0, 0).
    refused(
        false,
        &[(wall, "mu_kinetic = 0.4\narea_m = [1.0, 5.0, -1.0, 20.0]")],
        "initial.position_m",
        "outside wall.area_m",
    );
}

#[test]
fn ground_station_links_are_parsed_and_checked() {
    let key = "signing_key_file = \"hil.key\"";
    let with = |extra: &str| format!("{key}\n{extra}");
    let gcs = |links: &str| with(&format!("gcs_links = [{links}]"));
    let s = Scenario::from_toml(
        &config(
            true,
            &[(
                key,
                &gcs("\"udpout:127.0.0.1:14550\", \"udpin:0.0.0.0:14551\""),
            )],
        ),
        Path::new("configs/case.toml"),
    )
    .unwrap_or_else(|e| panic!("{e}"));
    let m = s.mavlink.unwrap();
    assert_eq!(m.gcs_links.len(), 2);
    assert_eq!(m.gcs_links[0].to_string(), "udpout:127.0.0.1:14550");
    assert_eq!(
        (m.gcs_rate_hz, m.gcs_forward_to_autopilot, m.gcs_signed),
        (10.0, false, false)
    );
    // None by default.
    let s = Scenario::from_toml(&config(true, &[]), Path::new("configs/case.toml")).unwrap();
    assert!(s.mavlink.unwrap().gcs_links.is_empty());
    refused(
        true,
        &[(key, &gcs("\"udp:1.2.3.4:5\""))],
        "mavlink.gcs_links[0]",
        "udpout:HOST:PORT",
    );
    refused(
        true,
        &[(
            key,
            &gcs("\"udpout:127.0.0.1:14550\", \"udpin:127.0.0.1:14550\""),
        )],
        "mavlink.gcs_links[1]",
        "repeats the address of mavlink.gcs_links[0]",
    );
    // The autopilot link's own address, whichever end or direction.
    refused(
        true,
        &[(key, &gcs("\"udpout:127.0.0.1:14540\""))],
        "mavlink.gcs_links[0]",
        "autopilot link",
    );
    refused(
        true,
        &[(key, &gcs("\"pty:/tmp/x\""))],
        "mavlink.gcs_links[0]",
        "pty:",
    );
    refused(
        true,
        &[(key, &with("gcs_rate_hz = 0.0"))],
        "mavlink.gcs_rate_hz",
        "(0, 100]",
    );
    // Forwarding a ground station's frames to a signed autopilot needs them signed.
    refused(
        true,
        &[(key, &with("gcs_forward_to_autopilot = true"))],
        "mavlink.gcs_forward_to_autopilot",
        "gcs_signed",
    );
    accepted(
        true,
        &[(
            key,
            &with("gcs_forward_to_autopilot = true\ngcs_signed = true"),
        )],
    );
    refused(
        true,
        &[(key, "insecure_unsigned = true\ngcs_signed = true")],
        "mavlink.gcs_signed",
        "signing_key_file",
    );
    accepted(
        true,
        &[(
            key,
            "insecure_unsigned = true\ngcs_forward_to_autopilot = true",
        )],
    );
}

#[test]
fn body_rates_with_a_horizon_that_the_rate_loop_does_not_match_warn() {
    let rates = |extra: &str| {
        let text = config(
            true,
            &[(
                "\n[mavlink]\n",
                &format!("\n[mavlink]\noutput = \"attitude_target_rates\"\n{extra}"),
            )],
        );
        Scenario::from_toml(&text, Path::new("configs/case.toml"))
            .unwrap_or_else(|e| panic!("{e}"))
            .warnings
    };
    let horizon = |w: &Vec<String>| w.iter().any(|l| l.contains("rate_horizon_ms"));
    // The defaults match (the loop tuned for the paper's drone, 6 ms).
    assert!(!horizon(&rates("")), "{:?}", rates(""));
    // PX4's default gains with the default horizon do not; with their own horizon they do.
    let px4 = "rate_p = [0.15, 0.15, 0.2]\nrate_d = [0.003, 0.003, 0.0]\n";
    assert!(horizon(&rates(px4)));
    assert!(!horizon(&rates(&format!(
        "{px4}rate_horizon_ms = [171.7, 59.0, 94.3]\n"
    ))));
    // A P of 0 gives no torque at all.
    assert!(horizon(&rates("rate_p = [0.0, 1.14, 3.732]\n")));
}

#[test]
fn a_ground_station_stream_on_the_offboard_links_address_is_refused() {
    let gcs = "# autopilot_gcs_link = \"udpout:127.0.0.1:14550\"";
    accepted(
        true,
        &[(gcs, "autopilot_gcs_link = \"udpout:127.0.0.1:14550\"")],
    );
    refused(
        true,
        &[(gcs, "autopilot_gcs_link = \"udpout:127.0.0.1:14540\"")],
        "mavlink.autopilot_gcs_link",
        "must differ from autopilot_link",
    );
    refused(
        true,
        &[(gcs, "autopilot_gcs_link = \"udp:14550\"")],
        "mavlink.autopilot_gcs_link",
        "udpin:HOST:PORT",
    );
}

#[test]
fn an_unsigned_link_that_commands_the_drone_must_be_one_only_this_machine_reaches() {
    let key = "signing_key_file = \"hil.key\"";
    let unsigned = "insecure_unsigned = true";
    let bridge = "bridge_link = \"udpin:127.0.0.1:14540\"";
    // Loopback unsigned: accepted (the tests' own HIL configs).
    accepted(true, &[(key, unsigned)]);
    // On the network: refused, naming the link.
    refused(
        true,
        &[
            (key, unsigned),
            (bridge, "bridge_link = \"udpin:192.0.2.7:14540\""),
        ],
        "mavlink.bridge_link",
        "reachable from the network",
    );
    // Signed, the same address is accepted.
    accepted(true, &[(bridge, "bridge_link = \"udpin:192.0.2.7:14540\"")]);
    // A ground-station link on the network is fine unsigned while it does not reach the
    // autopilot, and refused once it does.
    let gcs = format!("{unsigned}\ngcs_links = [\"udpin:0.0.0.0:14550\"]");
    accepted(true, &[(key, &gcs)]);
    refused(
        true,
        &[(key, &format!("{gcs}\ngcs_forward_to_autopilot = true"))],
        "mavlink.gcs_links",
        "reachable from the network",
    );
}
