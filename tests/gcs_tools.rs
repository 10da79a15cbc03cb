//! Ground-station tools against the sim-autopilot's ground-station stream
//! (`mavlink.autopilot_gcs_link`), as users point them at a PX4 SITL's port 14550:
//!
//! * MAVSDK (`pip install mavsdk`) reads the autopilot type, flight mode and arming, gets
//!   AUTOPILOT_VERSION and the parameter list, and arms with `action.arm()`;
//! * MAVProxy (`pip install MAVProxy`), driven headless through its command line on stdin,
//!   shows the mode and the parameters, refuses a bad PARAM_SET and arms;
//! * pymavlink sends MAVLink 1 (as ground stations do before they hear MAVLink 2) and is
//!   answered;
//! * during a `gecko hil` run, MAVSDK on the ground-station stream sees what the bridge's
//!   offboard start-up did: OFFBOARD and armed.
//!
//! Without the Python packages a test is skipped with the reason printed, except under
//! tests/run or CI (`gecko_testkit::peers_required`), where it fails; tests/install-peers
//! installs them.

// Tests may unwrap (clippy.toml allows it inside #[test] only; the helpers here too).
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use gecko_sim_autopilot::params::{COUNT, SPECS};
use gecko_testkit::{exe, free_udp_port, scratch};

/// Whether python3 can import `module` (from pip package `package`)
/// ([`gecko_testkit::have_python`]).
fn have_python(test: &str, module: &str, package: &str) -> bool {
    gecko_testkit::have_python(test, &format!("import {module}"), package)
}

fn peer(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("peers")
        .join(name)
}

/// configs/hil-udp.toml on free ports of 127.0.0.1, with the sim-autopilot's ground-station
/// stream sent to `gcs_port`; `extra` TOML in [mavlink]. The ground stations here sign
/// nothing, so it runs unsigned (on loopback, which is all that `insecure_unsigned` allows):
/// a signing autopilot refuses them, as a PX4 with signing on does
/// (`a_signing_autopilot_refuses_an_unsigned_ground_stations_commands`).
fn config(dir: &Path, gcs_port: u16, duration_s: f64, extra: &str) -> PathBuf {
    let gcs = format!(
        "insecure_unsigned = true\nautopilot_gcs_link = \"udpout:127.0.0.1:{gcs_port}\"\n{extra}"
    );
    gecko_testkit::hil_udp_config(dir, "hil-udp.toml", duration_s, &gcs).0
}

/// [`config`], signed with `dir/hil.key` (made here: the sim-autopilot may run without
/// `gecko hil`).
fn signed_config(dir: &Path, gcs_port: u16, duration_s: f64) -> PathBuf {
    let key = dir.join("hil.key");
    if !key.exists() {
        gecko_mavlink::keygen(&key).unwrap();
    }
    let gcs = format!("autopilot_gcs_link = \"udpout:127.0.0.1:{gcs_port}\"\n");
    gecko_testkit::hil_udp_config(dir, "hil-udp.toml", duration_s, &gcs).0
}

/// The sim-autopilot alone (no bridge: it waits, disarmed in HOLD, for up to 30 s), with
/// its report in `dir`.
struct Autopilot {
    child: Child,
    report: PathBuf,
}

impl Autopilot {
    /// Starts it under its own iceoryx2 prefix (`name`: the tests run side by side).
    fn start(name: &str, dir: &Path, config: &Path) -> Self {
        let report = dir.join("autopilot.json");
        let log = std::fs::File::create(dir.join("sim-autopilot.log")).unwrap();
        let child = Command::new(exe("gecko-sim-autopilot"))
            .arg("--config")
            .arg(config)
            .args(["--prefix", &gecko_testkit::prefix(name)])
            .arg("--report")
            .arg(&report)
            .env("RUST_LOG", "info")
            .env("NO_COLOR", "1")
            .stderr(log)
            .spawn()
            .unwrap();
        Autopilot { child, report }
    }

    /// Stops it (SIGTERM) and returns its report.
    fn stop(mut self) -> serde_json::Value {
        // A SIGTERM before it has set up its handler (under load, a test can be that quick)
        // would end it without its report: wait for it to say it runs.
        let log = self.report.with_file_name("sim-autopilot.log");
        let t0 = Instant::now();
        while t0.elapsed() < Duration::from_secs(20)
            && !std::fs::read_to_string(&log).is_ok_and(|l| l.contains("sim-autopilot running"))
        {
            std::thread::sleep(Duration::from_millis(20));
        }
        // Its exit writes the signing state and the report (fsync'ed): on a loaded machine
        // that can take seconds.
        let in_time = gecko_runtime::process::terminate(&mut self.child, Duration::from_secs(20));
        let status = self.child.wait();
        let text = std::fs::read_to_string(&self.report).unwrap_or_else(|e| {
            panic!(
                "no report from the sim-autopilot ({e}; it ended {status:?}, within 20 s of \
                 SIGTERM: {in_time}); its log:\n{}",
                std::fs::read_to_string(&log).unwrap_or_default()
            )
        });
        serde_json::from_str(&text).unwrap()
    }
}

impl Drop for Autopilot {
    fn drop(&mut self) {
        gecko_testkit::stop(&mut self.child);
    }
}

/// Runs `cmd`, waiting at most `limit`; its stdout.
fn output_within(mut cmd: Command, limit: Duration) -> String {
    let mut child = cmd
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let started = Instant::now();
    while child.try_wait().unwrap().is_none() {
        if started.elapsed() > limit {
            let _ = child.kill();
            break;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    let o = child.wait_with_output().unwrap();
    let out = String::from_utf8_lossy(&o.stdout).into_owned();
    assert!(
        o.status.success(),
        "{:?}: {}\nstdout: {out}\nstderr: {}",
        o.status,
        started.elapsed().as_secs_f64(),
        String::from_utf8_lossy(&o.stderr)
    );
    out
}

/// The version gecko-sim-autopilot reports in AUTOPILOT_VERSION: this workspace's.
fn version() -> Vec<u64> {
    env!("CARGO_PKG_VERSION")
        .split('.')
        .map(|p| p.parse().unwrap())
        .collect()
}

#[test]
fn mavsdk_reads_mode_arming_version_and_parameters_and_arms() {
    if !have_python("mavsdk", "mavsdk", "mavsdk") {
        return;
    }
    let dir = scratch("gcs-mavsdk");
    let gcs = free_udp_port();
    let ap = Autopilot::start("gcs-mavsdk", &dir, &config(&dir, gcs, 5.0, ""));
    let mut cmd = Command::new("python3");
    cmd.arg(peer("mavsdk_gcs.py"))
        .args(["--port", &gcs.to_string(), "--timeout", "20", "--arm"]);
    let out = output_within(cmd, Duration::from_secs(60));
    let line = out.lines().last().unwrap_or_default();
    let v: serde_json::Value = serde_json::from_str(line).unwrap_or_else(|e| panic!("{e}: {out}"));
    assert_eq!(v["autopilot_type"], "PX4", "{v}");
    assert_eq!(v["vehicle_type"], "MULTICOPTER", "{v}");
    // Before the bridge's start-up: disarmed in HOLD, as a PX4 on the ground.
    assert_eq!(v["flight_mode"], "HOLD", "{v}");
    assert_eq!(v["armed"], false, "{v}");
    let got: Vec<u64> = v["version"]
        .as_array()
        .unwrap_or_else(|| panic!("{v}"))
        .iter()
        .map(|x| x.as_u64().unwrap())
        .collect();
    assert_eq!(got, version(), "{v}");
    let params = v["float_params"].as_object().unwrap();
    assert_eq!(params.len(), COUNT, "{v}");
    for s in SPECS {
        assert!(params.contains_key(s.name), "{} missing: {v}", s.name);
    }
    let t = params["COM_OF_LOSS_T"].as_f64().unwrap();
    assert!((t - 0.1).abs() < 1e-6, "{v}");
    assert_eq!(v["arm"], "ok", "{v}");
    assert_eq!(v["armed_after"], true, "{v}");
    let r = ap.stop();
    assert!(r["gcs_frames"].as_u64().unwrap() > 0, "{r}");
    assert!(r["command_longs"].as_u64().unwrap() >= 2, "{r}");
    assert_eq!(r["armed"], true, "{r}");
    assert_eq!(r["steps"], 0, "nothing moves before OFFBOARD: {r}");
}

#[test]
fn mavproxy_shows_the_mode_and_the_parameters_refuses_a_bad_value_and_arms() {
    if !have_python("mavproxy", "MAVProxy", "MAVProxy") {
        return;
    }
    let dir = scratch("gcs-mavproxy");
    let gcs = free_udp_port();
    let ap = Autopilot::start("gcs-mavproxy", &dir, &config(&dir, gcs, 5.0, ""));
    // MAVProxy's own command line, read from stdin (it runs headless without a terminal);
    // parameters over the parameter protocol, not MAVLink FTP, which the sim-autopilot
    // does not serve.
    let mut mp = Command::new("mavproxy.py")
        .arg(format!("--master=udpin:127.0.0.1:{gcs}"))
        .arg(format!(
            "--state-basedir={}",
            dir.join("mavproxy").display()
        ))
        .arg("--nowait")
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut stdin = mp.stdin.take().unwrap();
    let script: [(u64, &str); 10] = [
        (3000, "set param_ftp 0"),
        (0, "param fetch"),
        (3000, "param show COM_OF_LOSS_T"),
        (0, "param show GK_*"),
        (0, "param show MC_*"),
        (0, "param set GK_GCS_ATT_HZ 500"),
        (1000, "param set GK_GCS_ATT_HZ 40"),
        (1000, "param show GK_GCS_ATT_HZ"),
        (0, "arm throttle"),
        (2000, "status HEARTBEAT"),
    ];
    for (wait_ms, line) in script {
        std::thread::sleep(Duration::from_millis(wait_ms));
        writeln!(stdin, "{line}").unwrap();
    }
    std::thread::sleep(Duration::from_millis(1000));
    drop(stdin);
    let started = Instant::now();
    while mp.try_wait().unwrap().is_none() && started.elapsed() < Duration::from_secs(20) {
        std::thread::sleep(Duration::from_millis(100));
    }
    let _ = mp.kill();
    let o = mp.wait_with_output().unwrap();
    let out = String::from_utf8_lossy(&o.stdout);
    // PX4's HOLD is AUTO.LOITER; pymavlink's PX4 mode table (MAVProxy's) calls it LOITER.
    assert!(out.contains("Mode LOITER"), "{out}");
    assert!(
        out.contains(&format!("Received {COUNT} parameters")),
        "{out}"
    );
    for s in SPECS {
        assert!(out.contains(s.name), "{} not shown: {out}", s.name);
    }
    // The refusal is told (STATUSTEXT, "AP: ...") and the value is unchanged; then set.
    assert!(out.contains("AP: GK_GCS_ATT_HZ = 500 refused"), "{out}");
    assert!(out.contains("GK_GCS_ATT_HZ    40.0"), "{out}");
    assert!(
        out.contains("COMPONENT_ARM_DISARM: ACCEPTED") && out.contains("ARMED"),
        "{out}"
    );
    let r = ap.stop();
    // MAVProxy sends a PARAM_SET again while the value it hears back is not the one it set.
    assert_eq!(r["params_set"], 1, "{r}");
    assert!(r["params_refused"].as_u64().unwrap() >= 1, "{r}");
    assert_eq!(r["armed"], true, "{r}");
}

/// Runs `script`, a pymavlink ground station, after a preamble that binds its socket `s` to
/// 127.0.0.1:`gcs`, waits for the autopilot's first datagram (its address is `ap`) and
/// imports `json`, `socket`, `time` and MAVLink 2 as `v2`; returns the JSON it prints.
fn ground_station(gcs: u16, script: &str) -> serde_json::Value {
    let preamble = format!(
        "import json, socket, time\n\
         from pymavlink.dialects.v20 import common as v2\n\
         s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)\n\
         s.bind((\"127.0.0.1\", {gcs}))\n\
         s.settimeout(10)\n\
         _, ap = s.recvfrom(4096)\n"
    );
    let mut cmd = Command::new("python3");
    cmd.args(["-c", &format!("{preamble}{script}")]);
    let out = output_within(cmd, Duration::from_secs(30));
    serde_json::from_str(out.trim()).unwrap_or_else(|e| panic!("{e}: {out}"))
}

#[test]
fn pymavlink_speaking_mavlink_1_is_answered_on_the_ground_station_stream() {
    if !have_python("pymavlink", "pymavlink", "pymavlink") {
        return;
    }
    let dir = scratch("gcs-v1");
    let gcs = free_udp_port();
    let ap = Autopilot::start("gcs-v1", &dir, &config(&dir, gcs, 5.0, ""));
    // A MAVLink 1 REQUEST_MESSAGE (AUTOPILOT_VERSION) and PARAM_REQUEST_READ from a
    // ground station; the answers (MAVLink 2) are parsed with pymavlink.
    let script = r#"
from pymavlink.dialects.v10 import common as v1
tx = v1.MAVLink(None, srcSystem=255, srcComponent=190)
rx = v2.MAVLink(None)
rx.robust_parsing = True
s.sendto(tx.command_long_encode(1, 1, v1.MAV_CMD_REQUEST_MESSAGE, 0, 148, 0, 0, 0, 0, 0, 0).pack(tx), ap)
s.sendto(tx.param_request_read_encode(1, 1, b"COM_OF_LOSS_T", -1).pack(tx), ap)
got = {}
until = time.monotonic() + 10
while time.monotonic() < until and not {"COMMAND_ACK", "AUTOPILOT_VERSION", "PARAM_VALUE"} <= set(got):
    data, _ = s.recvfrom(4096)
    for m in rx.parse_buffer(data) or []:
        if m.get_type() == "COMMAND_ACK":
            got["COMMAND_ACK"] = [m.command, m.result]
        elif m.get_type() == "PARAM_VALUE":
            got["PARAM_VALUE"] = [m.param_id, m.param_value]
        elif m.get_type() == "AUTOPILOT_VERSION":
            got["AUTOPILOT_VERSION"] = m.flight_sw_version
print(json.dumps(got))
"#;
    let v = ground_station(gcs, script);
    // MAV_CMD_REQUEST_MESSAGE (512) accepted (0), and what it asked for.
    assert_eq!(v["COMMAND_ACK"], serde_json::json!([512, 0]), "{v}");
    assert!(v["AUTOPILOT_VERSION"].as_u64().is_some(), "{v}");
    assert_eq!(v["PARAM_VALUE"][0], "COM_OF_LOSS_T", "{v}");
    let r = ap.stop();
    assert!(r["v1_frames"].as_u64().unwrap() >= 2, "{r}");
}

#[test]
fn a_signing_autopilot_refuses_an_unsigned_ground_stations_commands() {
    if !have_python("pymavlink", "pymavlink", "pymavlink") {
        return;
    }
    let dir = scratch("gcs-signed");
    let gcs = free_udp_port();
    let ap = Autopilot::start("gcs-signed", &dir, &signed_config(&dir, gcs, 5.0));
    // An unsigned MAVLink 2 ground station: arm, and a parameter. Its telemetry still comes
    // (the stream is heard), but no command is answered.
    let script = r#"
mav = v2.MAVLink(None, srcSystem=255, srcComponent=190)
mav.robust_parsing = True
got = {"heard": 0, "acks": 0, "params": 0}
until = time.monotonic() + 3
while time.monotonic() < until:
    s.sendto(mav.command_long_encode(1, 1, v2.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 21196, 0, 0, 0, 0, 0).pack(mav), ap)
    s.sendto(mav.param_set_encode(1, 1, b"COM_OF_LOSS_T", 60.0, 9).pack(mav), ap)
    try:
        data, _ = s.recvfrom(4096)
    except socket.timeout:
        continue
    for m in mav.parse_buffer(data) or []:
        got["heard"] += 1
        if m.get_type() == "COMMAND_ACK":
            got["acks"] += 1
        elif m.get_type() == "PARAM_VALUE":
            got["params"] += 1
print(json.dumps(got))
"#;
    let v = ground_station(gcs, script);
    assert!(v["heard"].as_u64().unwrap() > 0, "no telemetry: {v}");
    assert_eq!(v["acks"], 0, "an unsigned command was answered: {v}");
    assert_eq!(v["params"], 0, "an unsigned PARAM_SET was answered: {v}");
    let r = ap.stop();
    assert_eq!(r["armed"], false, "{r}");
    assert_eq!(r["gcs_frames"], 0, "{r}");
    assert!(r["gcs_refused"].as_u64().unwrap() >= 2, "{r}");
}

#[test]
fn during_a_hil_run_mavsdk_sees_the_bridges_offboard_start_up() {
    if !have_python("mavsdk", "mavsdk", "mavsdk") {
        return;
    }
    let dir = scratch("gcs-hil");
    let gcs = free_udp_port();
    let config = config(&dir, gcs, 10.0, "");
    let mut cmd = Command::new("python3");
    cmd.arg(peer("mavsdk_gcs.py")).args([
        "--port",
        &gcs.to_string(),
        "--timeout",
        "25",
        "--wait-mode",
        "OFFBOARD",
    ]);
    let watcher = std::thread::spawn(move || output_within(cmd, Duration::from_secs(60)));
    let out = dir.join("out");
    let o = Command::new(gecko_testkit::gecko_exe())
        .arg("hil")
        .arg("--config")
        .arg(&config)
        .arg("--out")
        .arg(&out)
        .arg("--no-plots")
        .output()
        .unwrap();
    assert!(
        o.status.success(),
        "{:?}: {}",
        o.status,
        String::from_utf8_lossy(&o.stderr)
    );
    let seen = watcher.join().unwrap();
    let v: serde_json::Value = serde_json::from_str(seen.lines().last().unwrap_or_default())
        .unwrap_or_else(|e| panic!("{e}: {seen}"));
    assert_eq!(v["flight_mode"], "OFFBOARD", "{v}");
    assert_eq!(v["armed"], true, "{v}");
    let s: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap();
    let a = &s["link"]["autopilot"];
    assert_eq!(a["armed"], true, "{a}");
    // Still in OFFBOARD at the end, unless a stall of a loaded machine past COM_OF_LOSS_T
    // put it in HOLD (as PX4) too late for the bridge's next request (reengage_offboard in
    // the HIL config) to bring it back.
    assert!(
        a["offboard"] == true || a["offboard_loss_events"].as_u64() > Some(0),
        "{a}"
    );
}
