//! gecko-bridge against pymavlink: an autopilot written with an implementation that is not
//! gecko's (tests/peers/pymavlink_autopilot.py) on one side of the UDP link, this test as the
//! controller on the iceoryx2 side.
//!
//! The test publishes commands of known thrust and torques on `<prefix>/command`; the peer
//! decodes the bridge's SET_ACTUATOR_CONTROL_TARGET (#139) frames and reports them. The peer
//! sends wall states (computed in Python from the frame conventions of bridge/mavlink/src/frames.rs)
//! as ATTITUDE_QUATERNION + LOCAL_POSITION_NED; the test reads what the bridge republished on
//! `<prefix>/state`. With signing, the bridge and the peer check each other's signatures.
//!
//! Needs python3 with pymavlink (tests/install-peers installs it). Without it the tests print why and
//! pass, except under tests/run or CI (`gecko_testkit::peers_required`): there they fail, so
//! the README's test command never skips them silently.
//!
//! Each test has its own UDP port, service prefix and scratch directory; the tests that run a
//! link take turns (one lock), so that a loaded two-core machine still keeps the 1 kHz loop.

// Tests may unwrap (clippy.toml allows it inside #[test] only; the helpers here too).
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::collections::HashMap;
use std::net::UdpSocket;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::Mutex;
use std::time::{Duration, Instant};

use gecko_control::ActuatorLimits;
use gecko_msgs::{link_state, CommandSample, LinkSample, StateSample};
use gecko_runtime::{make_node, now_ns, publisher, subscriber, topic};
use gecko_testkit::scratch;
use serde_json::Value;

/// The tests that run a link take turns.
static LINK_TESTS: Mutex<()> = Mutex::new(());

/// Seconds the peer runs.
const PEER_SECONDS: f64 = 4.0;
/// The peer's state pairs: time_boot_ms = ORIGIN_MS + k PERIOD_MS.
const ORIGIN_MS: u64 = 1000;
const PERIOD_MS: u64 = 5;
/// f32 precision of a normalised control (|v| <= 1) and of a republished state value.
const CONTROL_TOL: f64 = 1e-6;
const STATE_TOL: f64 = 1e-5;

/// Whether python3 with pymavlink is there ([`gecko_testkit::have_python`]).
fn have_pymavlink(test: &str) -> bool {
    gecko_testkit::have_python(
        test,
        "import os; os.environ['MAVLINK20'] = '1'; \
         import pymavlink, pymavlink.dialects.v20.common; print(pymavlink.__file__)",
        "pymavlink",
    )
}

fn peer_script() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("peers/pymavlink_autopilot.py")
}

/// The common.xml the Rust mavlink crate (=0.21.0, see the workspace Cargo.toml) was built
/// from, so that pymavlink's dialect has every field the bridge sends.
fn crate_common_xml() -> PathBuf {
    let cargo_home = std::env::var_os("CARGO_HOME")
        .map(PathBuf::from)
        .or_else(|| std::env::var_os("HOME").map(|h| PathBuf::from(h).join(".cargo")))
        .expect("neither CARGO_HOME nor HOME is set");
    let src = cargo_home.join("registry").join("src");
    let rel = "mavlink-0.21.0/mavlink/message_definitions/v1.0/common.xml";
    std::fs::read_dir(&src)
        .unwrap_or_else(|e| panic!("{}: {e}", src.display()))
        .filter_map(|d| d.ok())
        .map(|d| d.path().join(rel))
        .find(|p| p.exists())
        .unwrap_or_else(|| panic!("no {rel} under {}", src.display()))
}

fn prefix(name: &str) -> String {
    format!("gecko-interop-{}-{name}", std::process::id())
}

/// A UDP port nobody here has: the kernel's free one, never the same twice in this process.
fn free_udp_port() -> u16 {
    static HANDED_OUT: Mutex<Vec<u16>> = Mutex::new(Vec::new());
    let mut taken = HANDED_OUT.lock().unwrap_or_else(|e| e.into_inner());
    loop {
        let port = UdpSocket::bind("127.0.0.1:0")
            .unwrap()
            .local_addr()
            .unwrap()
            .port();
        if !taken.contains(&port) {
            taken.push(port);
            return port;
        }
    }
}

/// Writes a 32-byte key with the given mode.
fn write_key(path: &Path, key: &[u8; 32], mode: u32) {
    use std::os::unix::fs::PermissionsExt;
    std::fs::write(path, key).unwrap();
    std::fs::set_permissions(path, std::fs::Permissions::from_mode(mode)).unwrap();
}

fn key(seed: u8) -> [u8; 32] {
    std::array::from_fn(|i| (i as u8).wrapping_mul(37).wrapping_add(seed))
}

/// One link test's setup.
struct Setup {
    name: &'static str,
    dir: gecko_testkit::Scratch,
    config: PathBuf,
    port: u16,
    prefix: String,
    azimuth_deg: f64,
    limits: ActuatorLimits,
    scenario: gecko_config::Scenario,
}

/// configs/hil-udp.toml with the bridge on a free port, distinct torque limits per axis (so
/// that an axis mix-up shows), a command timeout that a loaded machine keeps, the given wall
/// azimuth and a signing key file, or none and `insecure_unsigned = true`.
fn setup(name: &'static str, azimuth_deg: f64, key_file: Option<&Path>) -> Setup {
    setup_with(name, azimuth_deg, key_file, "")
}

/// [`setup`] with more `[mavlink]` keys (`extra`, TOML lines).
fn setup_with(name: &'static str, azimuth_deg: f64, key_file: Option<&Path>, extra: &str) -> Setup {
    let dir = scratch(name);
    let port = free_udp_port();
    // hil-udp.toml signs with the user's hil.key: these tests sign with their own key, or
    // say explicitly that they run unsigned.
    let signing = key_file.map_or("insecure_unsigned = true\n".to_string(), |k| {
        format!("signing_key_file = {:?}\n", k.display().to_string())
    });
    // The peer's states are probes of the frame conversion, one arbitrary state after
    // another, not a drone's motion: the bridge's innovation gate (its speed and turn-rate
    // limits, `[sim]`) is opened wide so that it passes them (tests/peers.rs and the bridge's
    // unit tests check the gate itself).
    let config = gecko_testkit::extending(
        &dir,
        "interop.toml",
        &gecko_testkit::config_path("hil-udp.toml"),
        &format!(
            "[sim]\nmax_speed_m_s = 1.0e5\nmax_rate_rad_s = 1.0e6\n\n\
             [limits]\ntorque_max_nm = [0.6, 0.5, 0.4]\n\n[mavlink]\n\
             bridge_link = \"udpin:127.0.0.1:{port}\"\n\
             autopilot_link = \"udpout:127.0.0.1:{port}\"\n\
             command_timeout_ms = 250.0\nwall_azimuth_deg = {azimuth_deg:?}\n{signing}{extra}"
        ),
    );
    let scenario = gecko_config::Scenario::from_file(&config).unwrap_or_else(|e| panic!("{e}"));
    let m = scenario.mavlink.as_ref().unwrap();
    assert_eq!(m.system_id, 1);
    assert_eq!(m.autopilot_component_id, 1);
    Setup {
        name,
        dir,
        config,
        port,
        prefix: prefix(name),
        azimuth_deg,
        limits: scenario.controller.limits,
        scenario,
    }
}

/// Wall states for the peer: zeros first (pymavlink trims trailing zero bytes of a payload,
/// which the bridge must extend again), then values over the whole range of each field.
fn wall_states() -> Vec<[f64; 8]> {
    let mut v = vec![[0.0; 8], [0.3, 1.2, 0.0, 0.0, 0.5, 0.26, 0.0, 0.0]];
    for i in 2..97 {
        let t = i as f64;
        v.push([
            2.5 * (0.7 * t).sin(),
            3.0 * (0.3 * t).cos() + 1.0,
            0.5 * (1.3 * t).sin(),
            0.4 * (0.9 * t).cos(),
            3.0 * (0.41 * t).sin(),
            1.4 * (0.23 * t + 0.5).sin(),
            2.0 * (0.37 * t).cos(),
            -1.5 * (0.29 * t).sin(),
        ]);
    }
    v
}

const STATE_FIELDS: [&str; 8] = [
    "y",
    "z",
    "y_dot",
    "z_dot",
    "beta",
    "gamma",
    "beta_dot",
    "gamma_dot",
];

fn write_states(path: &Path, states: &[[f64; 8]]) {
    let list: Vec<Value> = states
        .iter()
        .map(|s| {
            Value::Object(
                STATE_FIELDS
                    .iter()
                    .zip(s)
                    .map(|(k, v)| (k.to_string(), Value::from(*v)))
                    .collect(),
            )
        })
        .collect();
    std::fs::write(path, serde_json::to_string(&list).unwrap()).unwrap();
}

/// Command k's thrust \[N\] and body torque [N m], all inside the limits of [`setup`]: the
/// thrusts of different k differ by far more than f32 precision (k times the golden ratio,
/// modulo 1, is spread evenly), so a frame tells which command it carries.
fn command(k: u64) -> (f64, [f64; 3]) {
    let t = k as f64;
    let thrust = 1.0 + 23.0 * (t * 0.618_033_988_749_894_9).fract();
    let torque = [
        0.55 * (0.0137 * t).sin(),
        0.45 * (0.0091 * t).cos(),
        -0.35 * (0.0053 * t + 0.3).sin(),
    ];
    (thrust, torque)
}

/// SET_ACTUATOR_CONTROL_TARGET group 0 as the issue defines it: roll, pitch, yaw torque about
/// forward (b3), right (b2), down (-b1), each over its limit, and thrust over its maximum.
fn expected_controls(k: u64, l: &ActuatorLimits) -> [f64; 4] {
    let (f, tau) = command(k);
    [
        tau[2] / l.torque_max_nm[2],
        tau[1] / l.torque_max_nm[1],
        -tau[0] / l.torque_max_nm[0],
        f / l.thrust_max_n,
    ]
}

/// What one link run gave.
struct Outcome {
    /// The peer's JSON report.
    report: Value,
    /// Every state sample the bridge published, in order.
    states: Vec<StateSample>,
    /// The bridge's newest link sample, after the peer stopped.
    link: LinkSample,
    /// The state_seq each published command k (index k - 1) answered.
    command_state_seq: Vec<u64>,
    /// sim_time_s of each state seq received.
    state_time: HashMap<u64, f64>,
    /// The bridge's log.
    bridge_log: String,
}

fn read_log(path: &Path) -> String {
    std::fs::read_to_string(path).unwrap_or_default()
}

fn spawn_bridge(s: &Setup) -> (Child, PathBuf) {
    let log = s.dir.join("bridge.log");
    let child = Command::new(gecko_testkit::exe("gecko-bridge"))
        .arg("--config")
        .arg(&s.config)
        .args(["--prefix", &s.prefix])
        .env("RUST_LOG", "info")
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(std::fs::File::create(&log).unwrap())
        .spawn()
        .unwrap();
    (child, log)
}

/// Runs the bridge and the peer (with `peer_key`: its signing key file), playing the
/// controller at 1 kHz until the peer stops; returns what both saw.
/// Runs the bridge against the pymavlink peer (signing with `peer_key`; `other_key`: the peer
/// also checks every received signature against it, by hand).
fn run_link(s: &Setup, peer_key: Option<&Path>, other_key: Option<&[u8; 32]>) -> Outcome {
    let node = make_node(&format!("interop-{}", s.name)).unwrap();
    let command_pub = publisher::<topic::Command>(&node, &s.prefix).unwrap();
    let state_sub =
        subscriber::<topic::State>(&node, &s.prefix, gecko_runtime::MAX_BUFFER).unwrap();
    let link_sub = subscriber::<topic::Link>(&node, &s.prefix, 64).unwrap();

    let (mut bridge, bridge_log) = spawn_bridge(s);
    // The bridge binds its port before it opens its topics: its first link sample means the
    // peer's first datagram will find it.
    let until = Instant::now() + Duration::from_secs(30);
    let mut link = None;
    while link.is_none() {
        if let Some(status) = bridge.try_wait().unwrap() {
            panic!(
                "gecko-bridge exited early ({status}):\n{}",
                read_log(&bridge_log)
            );
        }
        assert!(
            Instant::now() < until,
            "no link sample from gecko-bridge in 30 s:\n{}",
            read_log(&bridge_log)
        );
        while let Some(l) = link_sub.receive().unwrap() {
            link = Some(l.payload);
        }
        std::thread::sleep(Duration::from_millis(5));
    }

    let states_file = s.dir.join("states.json");
    write_states(&states_file, &wall_states());
    let report_file = s.dir.join("peer.json");
    let peer_log = s.dir.join("peer.log");
    let mut peer_cmd = Command::new("python3");
    peer_cmd
        .arg(peer_script())
        .args(["--port", &s.port.to_string()])
        .arg("--states")
        .arg(&states_file)
        .arg("--out")
        .arg(&report_file)
        .args(["--duration", &PEER_SECONDS.to_string()])
        .args(["--azimuth-deg", &s.azimuth_deg.to_string()])
        .args(["--time-origin-ms", &ORIGIN_MS.to_string()])
        .args(["--state-period-ms", &PERIOD_MS.to_string()])
        .arg("--mavlink-xml")
        .arg(crate_common_xml())
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(std::fs::File::create(&peer_log).unwrap());
    if let Some(k) = peer_key {
        peer_cmd.arg("--key-file").arg(k);
    }
    if let Some(k) = other_key {
        let hex: String = k.iter().map(|b| format!("{b:02x}")).collect();
        peer_cmd.arg("--also-check-key-hex").arg(hex);
    }
    let mut peer = peer_cmd.spawn().unwrap();

    // The controller: a fresh command every millisecond, answering the newest state.
    let mut states = Vec::new();
    let mut state_time = HashMap::new();
    let mut command_state_seq = Vec::new();
    let mut newest_seq = 0;
    let start = Instant::now();
    let mut peer_done: Option<Instant> = None;
    let mut next = now_ns();
    loop {
        let (thrust_n, torque_nm) = command(command_state_seq.len() as u64 + 1);
        command_state_seq.push(newest_seq);
        let c = CommandSample {
            seq: command_state_seq.len() as u64,
            state_seq: newest_seq,
            publish_ns: now_ns(),
            thrust_n,
            torque_nm,
            ..Default::default()
        };
        command_pub.publish(c).unwrap();
        while let Some(x) = state_sub.receive().unwrap() {
            let x = x.payload;
            newest_seq = x.seq;
            state_time.insert(x.seq, x.sim_time_s);
            states.push(x);
        }
        while let Some(l) = link_sub.receive().unwrap() {
            link = Some(l.payload);
        }
        match peer_done {
            None => {
                if let Some(status) = peer.try_wait().unwrap() {
                    assert!(
                        status.success(),
                        "the pymavlink peer failed ({status}):\n{}",
                        read_log(&peer_log)
                    );
                    peer_done = Some(Instant::now());
                }
            }
            // Long enough for the bridge's 10 Hz link samples to count the peer's last frames.
            Some(t) if t.elapsed() > Duration::from_millis(700) => break,
            Some(_) => {}
        }
        if start.elapsed() > Duration::from_secs_f64(PEER_SECONDS + 60.0) {
            let _ = peer.kill();
            panic!("the pymavlink peer did not stop:\n{}", read_log(&peer_log));
        }
        if let Some(status) = bridge.try_wait().unwrap() {
            panic!(
                "gecko-bridge exited while running ({status}):\n{}",
                read_log(&bridge_log)
            );
        }
        next += 1_000_000;
        let now = now_ns();
        if next < now {
            next = now; // late (a loaded machine): no burst to catch up
        }
        gecko_runtime::rt::sleep_until_ns(next);
    }
    let stopped = gecko_runtime::process::terminate(&mut bridge, Duration::from_secs(10));
    let bridge_log = read_log(&bridge_log);
    assert!(stopped, "gecko-bridge ignored SIGTERM:\n{bridge_log}");
    let status = bridge.wait().unwrap();
    assert!(status.success(), "gecko-bridge: {status}\n{bridge_log}");
    let report: Value =
        serde_json::from_str(&std::fs::read_to_string(&report_file).unwrap()).unwrap();
    assert!(
        report["dialect"]
            .as_str()
            .is_some_and(|d| d.starts_with("generated:")),
        "{}",
        report["dialect"]
    );
    assert_eq!(
        report["received"]["BAD_DATA"].as_u64().unwrap_or(0),
        0,
        "pymavlink could not parse some frames of the bridge: {}",
        report["bad_data"]
    );
    Outcome {
        report,
        states,
        link: link.unwrap(),
        command_state_seq,
        state_time,
        bridge_log,
    }
}

#[path = "interop/checks.rs"]
mod checks;
use checks::*;

#[test]
fn pymavlink_decodes_the_commands_and_the_bridge_republishes_its_states() {
    let name = "plain";
    if !have_pymavlink(name) {
        return;
    }
    let _turn = LINK_TESTS.lock().unwrap_or_else(|e| e.into_inner());
    let s = setup(name, 90.0, None);
    let o = run_link(&s, None, None);
    check_commands(&s, &o);
    check_states(&s, &o);
    check_clean_link(&o);
    assert!(o.report["signing"].is_null());
    assert!(actuator_frames(&o).iter().all(|f| f["signed"] == false));
    // Unsigned only because the config says so, and the bridge says it (at start; once a
    // minute after, which the node's unit test steps through).
    let warned = o
        .bridge_log
        .lines()
        .filter(|l| l.contains("MAVLink link UNSIGNED"))
        .count();
    assert_eq!(warned, 1, "{}", o.bridge_log);
}

#[test]
fn signed_link_with_the_right_key_verifies_both_ways() {
    let name = "signed";
    if !have_pymavlink(name) {
        return;
    }
    let _turn = LINK_TESTS.lock().unwrap_or_else(|e| e.into_inner());
    let dir = scratch(&format!("{name}-key"));
    let key_file = dir.join("link.key");
    write_key(&key_file, &key(1), 0o600);
    // Another wall azimuth: e1 and e2 both have north and east parts.
    let s = setup(name, 37.5, Some(&key_file));
    // The peer also checks the bridge's signatures against a wrong key: all must fail.
    let o = run_link(&s, Some(&key_file), Some(&key(2)));
    let sig = &o.report["signing"];
    let frames = actuator_frames(&o);
    eprintln!("{name}: peer signing {sig}");
    assert!(sig["good"].as_u64().unwrap() > 0, "{sig}");
    assert_eq!(sig["bad"], 0, "{sig}");
    assert_eq!(sig["unsigned"], 0, "{sig}");
    assert_eq!(sig["pymavlink_badsig_count"], 0, "{sig}");
    assert_eq!(sig["pymavlink_goodsig_count"], sig["good"], "{sig}");
    assert_eq!(sig["other_key"]["good"], 0, "{sig}");
    assert_eq!(sig["other_key"]["bad"], sig["good"], "{sig}");
    assert!(frames
        .iter()
        .all(|f| f["signed"] == true && f["verified"] == true));
    check_commands(&s, &o);
    check_states(&s, &o);
    check_clean_link(&o);
    assert!(
        !o.bridge_log.contains("UNSIGNED"),
        "a signed bridge warned about signing:\n{}",
        o.bridge_log
    );
}

#[test]
fn a_peer_with_the_wrong_key_is_refused_and_never_gets_the_command_stream() {
    let name = "wrongkey";
    if !have_pymavlink(name) {
        return;
    }
    let _turn = LINK_TESTS.lock().unwrap_or_else(|e| e.into_inner());
    let dir = scratch(&format!("{name}-key"));
    let bridge_key = dir.join("bridge.key");
    let peer_key = dir.join("peer.key");
    write_key(&bridge_key, &key(1), 0o600);
    write_key(&peer_key, &key(2), 0o600);
    let s = setup(name, 90.0, Some(&bridge_key));
    let o = run_link(&s, Some(&peer_key), None);
    let sig = &o.report["signing"];
    eprintln!("{name}: peer signing {sig}, bridge {:?}", o.link);
    // A udpin bridge answers only a sender whose frames it accepted: the wrong-key peer
    // never gets the command stream (nor anything else).
    assert_eq!(sig["good"], 0, "{sig}");
    assert_eq!(
        o.report["actuator"].as_array().map(Vec::len),
        Some(0),
        "{sig}"
    );
    check_refused(&o);
}

#[test]
fn an_unsigned_peer_is_refused_by_a_signing_bridge() {
    let name = "unsigned";
    if !have_pymavlink(name) {
        return;
    }
    let _turn = LINK_TESTS.lock().unwrap_or_else(|e| e.into_inner());
    let dir = scratch(&format!("{name}-key"));
    let bridge_key = dir.join("bridge.key");
    write_key(&bridge_key, &key(1), 0o600);
    let s = setup(name, 90.0, Some(&bridge_key));
    let o = run_link(&s, None, None);
    eprintln!("{name}: bridge {:?}", o.link);
    // Nothing it sent was accepted, so the bridge never answers it.
    assert_eq!(o.report["actuator"].as_array().map(Vec::len), Some(0));
    check_refused(&o);
}

#[test]
fn the_bridge_refuses_a_key_file_that_others_can_read() {
    let name = "keymode";
    let dir = scratch(&format!("{name}-key"));
    let key_file = dir.join("open.key");
    write_key(&key_file, &key(1), 0o644);
    let s = setup(name, 90.0, Some(&key_file));
    let (mut bridge, log) = spawn_bridge(&s);
    let until = Instant::now() + Duration::from_secs(30);
    let status = loop {
        if let Some(status) = bridge.try_wait().unwrap() {
            break status;
        }
        if Instant::now() > until {
            gecko_runtime::process::terminate(&mut bridge, Duration::from_secs(5));
            panic!(
                "gecko-bridge started with a 0644 key file:\n{}",
                read_log(&log)
            );
        }
        std::thread::sleep(Duration::from_millis(10));
    };
    let text = read_log(&log);
    assert_eq!(status.code(), Some(2), "{text}");
    assert!(
        text.contains(&key_file.display().to_string()) && text.contains("0644"),
        "the error does not name the key file and its mode:\n{text}"
    );
}

#[test]
fn pymavlink_decodes_the_body_rate_set_points_with_their_type_mask_and_units() {
    let name = "rates";
    if !have_pymavlink(name) {
        return;
    }
    let _turn = LINK_TESTS.lock().unwrap_or_else(|e| e.into_inner());
    let s = setup_with(name, 90.0, None, "output = \"attitude_target_rates\"\n");
    let o = run_link(&s, None, None);
    check_states(&s, &o);
    check_clean_link(&o);
    check_rate_commands(&s, &o);
}
