//! The bridge's ground-station link (`[mavlink] gcs_links`) against a ground station written
//! with pymavlink (tests/peers/pymavlink_gcs.py), during a `gecko hil` run: what it hears
//! (the bridge's HEARTBEAT, SYS_STATUS, STATUSTEXT and NAMED_VALUE_FLOAT as component 191,
//! the autopilot's telemetry under the autopilot's ids at a bounded rate), and that what it
//! sends does not reach the autopilot unless `gcs_forward_to_autopilot` says so.
//!
//! Needs python3 with pymavlink (tests/install-peers installs it). Without it the tests print why and
//! pass, except under tests/run or CI (`gecko_testkit::peers_required`): there they fail, so
//! the README's test command never skips them silently.

// Tests may unwrap (clippy.toml allows it inside #[test] only; the helpers here too).
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::Mutex;

use gecko_testkit::{free_udp_port, scratch};
use serde_json::Value;

/// The HIL runs take turns: each is a 1 kHz stack of three processes.
static HIL_RUNS: Mutex<()> = Mutex::new(());

/// Whether python3 with pymavlink is there ([`gecko_testkit::have_python`]).
fn have_pymavlink(test: &str) -> bool {
    gecko_testkit::have_python(
        test,
        "import os; os.environ['MAVLINK20'] = '1'; import pymavlink.dialects.v20.common",
        "pymavlink",
    )
}

/// configs/hil-udp.toml on free ports, with one ground-station link to `gcs_port` and
/// `extra` in its `[mavlink]` table; signed with `dir/hil.key` unless `extra` says otherwise.
fn config(dir: &Path, gcs_port: u16, duration_s: f64, extra: &str) -> PathBuf {
    let gcs = format!("gcs_links = [\"udpout:127.0.0.1:{gcs_port}\"]\n{extra}");
    gecko_testkit::hil_udp_config(dir, "hil-udp.toml", duration_s, &gcs).0
}

fn start_gcs(dir: &Path, port: u16, key: Option<&[u8; 32]>) -> (Child, PathBuf) {
    let report = dir.join("gcs.json");
    let script = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("peers/pymavlink_gcs.py");
    let mut cmd = Command::new("python3");
    cmd.arg(script);
    if let Some(k) = key {
        let hex: String = k.iter().map(|b| format!("{b:02x}")).collect();
        cmd.args(["--key-hex", &hex]);
    }
    let child = cmd
        .args(["--port", &port.to_string()])
        .arg("--out")
        .arg(&report)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(std::fs::File::create(dir.join("gcs.log")).unwrap())
        .spawn()
        .unwrap();
    // Its port is bound before the bridge starts, so that it hears the link come up.
    let mut child = child;
    let mut line = String::new();
    let stdout = child.stdout.take().unwrap();
    std::io::BufRead::read_line(&mut std::io::BufReader::new(stdout), &mut line).unwrap();
    assert_eq!(line.trim(), "ready", "the ground station did not start");
    (child, report)
}

/// Runs `gecko hil` with a pymavlink ground station listening on its gcs link; returns the
/// summary and the ground station's report.
fn hil_with_gcs(name: &str, duration_s: f64, extra: &str, args: &[&str]) -> (Value, Value) {
    let _turn = HIL_RUNS.lock().unwrap_or_else(|e| e.into_inner());
    let dir = scratch(name);
    let gcs_port = free_udp_port();
    let config = config(&dir, gcs_port, duration_s, extra);
    // With gcs_signed the ground station has the link's key (made here, as `gecko hil`
    // would on first use).
    let key = extra.contains("gcs_signed = true").then(|| {
        let path = dir.join("hil.key");
        gecko_mavlink::keygen(&path).unwrap();
        gecko_mavlink::load_key(&path).unwrap()
    });
    let (mut gcs, report) = start_gcs(&dir, gcs_port, key.as_ref());
    let out = dir.join("out");
    let o = Command::new(gecko_testkit::gecko_exe())
        .arg("hil")
        .arg("--config")
        .arg(&config)
        .arg("--out")
        .arg(&out)
        .arg("--no-plots")
        .args(args)
        .output()
        .unwrap();
    // The ground station stops 2 s after the bridge fell silent.
    let status = gcs.wait().unwrap();
    let log = std::fs::read_to_string(dir.join("gcs.log")).unwrap_or_default();
    assert!(
        status.success(),
        "the ground station failed: {status}\n{log}"
    );
    assert!(
        o.status.success(),
        "gecko hil failed: {:?}\n{}",
        o.status,
        String::from_utf8_lossy(&o.stderr)
    );
    let summary = std::fs::read_to_string(out.join("summary.json")).unwrap();
    let report = std::fs::read_to_string(&report).unwrap_or_else(|e| panic!("{e}\n{log}"));
    (
        serde_json::from_str(&summary).unwrap(),
        serde_json::from_str(&report).unwrap(),
    )
}

/// The count and the rate [Hz] of one sender's messages of `what` ("1/1/HEARTBEAT").
fn rate(g: &Value, what: &str) -> (u64, f64) {
    let e = &g["by_type"][what];
    let n = e["n"].as_u64().unwrap_or(0);
    let span = e["last_s"].as_f64().unwrap_or(0.0) - e["first_s"].as_f64().unwrap_or(0.0);
    (
        n,
        if span > 0.0 {
            (n - 1) as f64 / span
        } else {
            0.0
        },
    )
}

#[test]
fn a_ground_station_hears_the_bridge_and_the_autopilot_and_cannot_command_it() {
    if !have_pymavlink("gcs") {
        return;
    }
    // The controller hangs (SIGSTOP) for 1 s at 3 s: a failsafe event the bridge reports.
    let (s, g) = hil_with_gcs("gcs-listen", 8.0, "", &["--stop-controller-at-s", "3"]);
    let b = &s["link"]["bridge"];
    let a = &s["link"]["autopilot"];

    // The bridge as an onboard controller, component 191: HEARTBEAT at 1 Hz.
    let beats = g["heartbeats"].as_array().unwrap();
    assert!(beats.len() >= 6, "{} heartbeats: {g}", beats.len());
    for h in beats {
        assert_eq!(h["type"], 18, "MAV_TYPE_ONBOARD_CONTROLLER: {h}");
        assert_eq!(h["autopilot"], 8, "MAV_AUTOPILOT_INVALID: {h}");
    }
    let (_, hz) = rate(&g, "1/191/HEARTBEAT");
    assert!((0.7..1.5).contains(&hz), "bridge heartbeat at {hz} Hz");
    // ACTIVE (4) while the loop runs; CRITICAL (5) while the controller hung.
    let status: Vec<u64> = beats
        .iter()
        .map(|h| h["system_status"].as_u64().unwrap())
        .collect();
    assert!(status.contains(&4), "never ACTIVE: {status:?}");
    let sys = g["sys_status"].as_array().unwrap();
    assert!(sys.len() >= 6, "{sys:?}");
    let last = &sys[sys.len() - 1];
    assert_eq!(last["voltage_battery"], 65535, "no battery: {last}");
    assert!(
        last["errors_count"][0].as_u64().unwrap() >= 1,
        "command-stale events: {last}"
    );

    // STATUSTEXT for the link and the hang, in order.
    let texts: Vec<&str> = g["texts"]
        .as_array()
        .unwrap()
        .iter()
        .map(|t| t["text"].as_str().unwrap())
        .collect();
    let at = |t: &str| {
        texts
            .iter()
            .position(|x| x.starts_with(t))
            .unwrap_or_else(|| panic!("no {t:?} in {texts:?}"))
    };
    assert!(at("autopilot link up") < at("controller stale, bridge holds"));
    let stale = g["texts"][at("controller stale, bridge holds")]["severity"].as_u64();
    assert_eq!(stale, Some(2), "MAV_SEVERITY_CRITICAL");
    assert!(
        texts
            .iter()
            .rposition(|x| x.starts_with("controller commands forwarded"))
            .unwrap()
            > at("controller stale, bridge holds"),
        "{texts:?}"
    );

    // NAMED_VALUE_FLOAT: the controller's figures, plausible against the rig's truth.
    let values = g["values"].as_array().unwrap();
    let of = |name: &str| -> Vec<f64> {
        values
            .iter()
            .filter(|v| v["name"] == name)
            .map(|v| v["value"].as_f64().unwrap())
            .collect()
    };
    let (h_obst, h_slip, qp) = (of("h_obst_min"), of("h_slip_min"), of("qp_status"));
    // 5 Hz over about 7 s of commands.
    assert!(h_obst.len() >= 20, "{} h_obst_min values", h_obst.len());
    assert!(h_slip.len() >= 20 && qp.len() >= 20, "{values:?}");
    let min_belief = h_obst.iter().copied().fold(f64::INFINITY, f64::min);
    let min_truth = s["min_h_obst"].as_f64().unwrap();
    assert!(
        (min_belief - min_truth).abs() < 0.05,
        "the controller's least h_obst {min_belief} vs the rig's {min_truth}"
    );
    assert!(
        h_slip.iter().all(|h| h.is_finite() && *h > -1.0),
        "{h_slip:?}"
    );
    assert!(
        qp.iter()
            .all(|q| (0.0..=5.0).contains(q) && q.fract() == 0.0),
        "{qp:?}"
    );

    // The autopilot's telemetry under the autopilot's ids, at most gcs_rate_hz (10) per id.
    for what in ["ATTITUDE_QUATERNION", "LOCAL_POSITION_NED"] {
        let (n, hz) = rate(&g, &format!("1/1/{what}"));
        assert!(
            n >= 40 && (5.0..=11.0).contains(&hz),
            "{what}: {n} at {hz} Hz"
        );
    }
    let (n, hz) = rate(&g, "1/1/HEARTBEAT");
    assert!(n >= 5 && hz < 1.5, "autopilot heartbeat: {n} at {hz} Hz");
    assert!(b["gcs_throttled"].as_u64().unwrap() > 10_000, "{b}");
    assert!(b["gcs_sent"].as_u64().unwrap() > 200, "{b}");

    // What the ground station sent was counted and dropped: nothing reached the
    // autopilot (its gate refused nothing, it refused no command), and the frames that
    // pretend to be the autopilot were never taken as its state or heartbeat.
    let sent = g["sent"]["gcs"].as_u64().unwrap() + g["sent"]["spoofed"].as_u64().unwrap();
    assert!(sent >= 100, "{g}");
    let received = b["gcs_received"].as_u64().unwrap();
    assert!(received * 10 >= sent * 9, "received {received} of {sent}");
    assert_eq!(b["gcs_to_autopilot"], 0, "{b}");
    assert_eq!(a["peer_refused"], 0, "{a}");
    assert_eq!(a["commands_rejected"], 0, "{a}");
    assert_eq!(b["rejected"], 0, "a spoofed state was taken: {b}");
    assert_eq!(b["link_lost_events"], 0, "{b}");
    assert!(s["transport"]["gcs"][0]
        .as_str()
        .unwrap()
        .starts_with("udpout:"));
    eprintln!(
        "ground station: {} heartbeats, {} STATUSTEXT, {} NAMED_VALUE_FLOAT, #31 at {:.1} Hz, \
         #32 at {:.1} Hz, least h_obst {min_belief:.4} (rig {min_truth:.4}); bridge: {b}",
        beats.len(),
        texts.len(),
        values.len(),
        rate(&g, "1/1/ATTITUDE_QUATERNION").1,
        rate(&g, "1/1/LOCAL_POSITION_NED").1,
    );
}

#[test]
fn with_gcs_forward_to_autopilot_the_ground_stations_frames_reach_the_autopilot() {
    if !have_pymavlink("gcs-forward") {
        return;
    }
    // Unsigned: on a signed link forwarding needs gcs_signed (see docs/config.md).
    let (s, g) = hil_with_gcs(
        "gcs-forward",
        4.0,
        "insecure_unsigned = true\ngcs_forward_to_autopilot = true\n",
        &[],
    );
    let b = &s["link"]["bridge"];
    let a = &s["link"]["autopilot"];
    let from_gcs = g["sent"]["gcs"].as_u64().unwrap();
    let forwarded = b["gcs_to_autopilot"].as_u64().unwrap();
    // The ground station's own frames (255, 190) are forwarded, and the sim-autopilot's
    // peer gate refuses them (they are not the bridge's); those that claim the vehicle's
    // system id are not forwarded even so.
    assert!(
        forwarded >= from_gcs * 9 / 10 && forwarded <= from_gcs,
        "{forwarded} of {from_gcs}: {b}"
    );
    assert!(
        a["peer_refused"].as_u64().unwrap() >= forwarded * 9 / 10,
        "{a}"
    );
    assert_eq!(b["rejected"], 0, "{b}");
}

#[test]
fn with_gcs_signed_the_ground_station_checks_the_bridge_and_only_its_signed_frames_are_forwarded() {
    if !have_pymavlink("gcs-signed") {
        return;
    }
    let (s, g) = hil_with_gcs(
        "gcs-signed",
        4.0,
        "gcs_signed = true\ngcs_forward_to_autopilot = true\n",
        &[],
    );
    let b = &s["link"]["bridge"];
    let a = &s["link"]["autopilot"];
    // Everything the bridge sent verified with the key: pymavlink refuses what does not.
    assert_eq!(g["signed"], true);
    assert_eq!(g["badsig"], 0, "{g}");
    assert_eq!(g["unsigned"], 0, "{g}");
    assert!(g["goodsig"].as_u64().unwrap() > 50, "{g}");
    assert!(g["heartbeats"].as_array().unwrap().len() >= 2, "{g}");
    let (n, hz) = rate(&g, "1/1/ATTITUDE_QUATERNION");
    assert!(n >= 20 && hz <= 11.0, "{n} at {hz} Hz");
    // The ground station's signed frames (255, 190) were forwarded (and the sim-autopilot's
    // gate refused them: not the bridge's); its unsigned ones that pretend to be the vehicle
    // were refused by the link's decoder: not even counted as received.
    let from_gcs = g["sent"]["gcs"].as_u64().unwrap();
    let forwarded = b["gcs_to_autopilot"].as_u64().unwrap();
    assert!(from_gcs >= 20, "{g}");
    assert!(
        forwarded >= from_gcs * 9 / 10 && forwarded <= from_gcs,
        "{forwarded} of {from_gcs}: {b}"
    );
    assert_eq!(b["gcs_received"], forwarded, "{b}");
    assert!(
        a["peer_refused"].as_u64().unwrap() >= forwarded * 9 / 10,
        "{a}"
    );
    assert_eq!(a["signature_failures"], 0, "{a}");
    assert_eq!(b["rejected"], 0, "{b}");
}
