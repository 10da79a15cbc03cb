//! HIL through the real binaries: `gecko hil` starts gecko-sim-autopilot, gecko-bridge and
//! the controller, talking MAVLink 2 over UDP or a serial pseudo-terminal. Each test writes
//! its own config (own UDP port or pty path, own iceoryx2 prefix), so they run side by side.
//!
//! Also: the bridge alone against a hostile link (random bytes, truncated frames, bad CRCs,
//! unknown ids, replayed signed frames), and the bridge's start-up refusals.

// Tests may unwrap (clippy.toml allows it inside #[test] only; the helpers here too).
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use gecko_control::WallState;
use gecko_mavlink::codec::Encoder;
use gecko_mavlink::frames::WallFrame;
use gecko_mavlink::messages;
use gecko_msgs::LinkSample;
use gecko_runtime::{make_node, subscriber, topic};
use gecko_testkit::{exe, free_udp_port, hil_config, hil_udp_config, scratch};

/// `text` without its terminal colour codes (ESC [ ... m).
fn strip_ansi(text: &str) -> String {
    let mut out = String::with_capacity(text.len());
    let mut chars = text.chars();
    while let Some(c) = chars.next() {
        if c == '\u{1b}' {
            for d in chars.by_ref() {
                if d == 'm' {
                    break;
                }
            }
        } else {
            out.push(c);
        }
    }
    out
}

/// Makes `dir/hil.key` (the key [`hil_config`] names) for a test that runs a process
/// without `gecko hil`; returns the key.
fn with_key(dir: &Path) -> [u8; 32] {
    let path = dir.join("hil.key");
    if !path.exists() {
        gecko_mavlink::keygen(&path).unwrap();
    }
    gecko_mavlink::load_key(&path).unwrap()
}

fn udp_config(dir: &Path, duration_s: f64) -> PathBuf {
    hil_udp_config(dir, "hil-udp.toml", duration_s, "").0
}

fn hil(config: &Path, out: &Path, extra: &[&str]) -> (serde_json::Value, std::process::Output) {
    let o = Command::new(gecko_testkit::gecko_exe())
        .arg("hil")
        .arg("--config")
        .arg(config)
        .arg("--out")
        .arg(out)
        .arg("--no-plots")
        .args(extra)
        .output()
        .unwrap();
    let text = std::fs::read_to_string(out.join("summary.json")).unwrap_or_else(|e| {
        panic!(
            "no summary ({e}); gecko hil said:\n{}\n{}",
            String::from_utf8_lossy(&o.stdout),
            String::from_utf8_lossy(&o.stderr)
        )
    });
    (serde_json::from_str(&text).unwrap(), o)
}

fn assert_safe(s: &serde_json::Value, o: &std::process::Output) {
    let f = |k: &str| s[k].as_f64().unwrap_or_else(|| panic!("{k} missing: {s}"));
    assert!(
        f("min_h_obst") >= 0.0 && f("min_h_slip") >= 0.0 && f("slip_distance_m") == 0.0,
        "unsafe HIL run: {s}\n{}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(o.status.success(), "{:?}", o.status);
}

fn check_hop(s: &serde_json::Value) {
    let lat = &s["mavlink_state_to_command_us"];
    assert!(lat["n"].as_u64().unwrap() > 1000, "{lat}");
    let (p50, p99, max) = (
        lat["p50"].as_f64().unwrap(),
        lat["p99"].as_f64().unwrap(),
        lat["max"].as_f64().unwrap(),
    );
    assert!(p50 > 0.0 && p50 <= p99 && p99 <= max, "{lat}");
    // The hop in two legs, from the recording: the bridge's state out -> the autopilot has
    // the command that answers it, and the controller's publish -> the same; the second is
    // part of the first. No plant-side keys: the sim-autopilot's are under `autopilot`.
    let l = &s["latency"];
    let p50_of = |k: &str| {
        assert!(l[k]["n"].as_u64().unwrap_or(0) > 1000, "latency.{k}: {l}");
        l[k]["p50"].as_f64().unwrap_or(-1.0)
    };
    let (whole, part) = (
        p50_of("bridge_state_to_autopilot_us"),
        p50_of("controller_publish_to_autopilot_us"),
    );
    assert!(0.0 < part && part <= whole, "{l}");
    for gone in ["state_to_command_us", "command_ipc_us", "plant_hold_steps"] {
        assert!(
            l.get(gone).is_none(),
            "latency.{gone} in a HIL summary: {l}"
        );
    }
    // Clean links: nothing corrupted, nothing refused. Signed, as shipped.
    assert_eq!(s["transport"]["signed"], true, "{s}");
    for end in ["bridge", "autopilot"] {
        let l = &s["link"][end];
        assert_eq!(l["crc_errors"], 0, "{end}: {l}");
        assert_eq!(l["unknown_ids"], 0, "{end}: {l}");
        assert_eq!(l["signature_failures"], 0, "{end}: {l}");
    }
    // Every command the bridge sent was stamped after the sim-autopilot started. (The bridge
    // may refuse as replays the states a pty buffered before it opened it: stamped before
    // its start.)
    assert_eq!(s["link"]["autopilot"]["replays"], 0, "{s}");
    assert!(s["link"]["bridge"]["commands_sent"].as_u64().unwrap() > 1000);
    assert!(s["link"]["bridge"]["timesync_rtt_us"].as_f64().unwrap() > 0.0);
}

#[test]
fn hil_over_udp_passes_the_safety_checks() {
    // As on a fresh clone: no key yet, `gecko hil` makes it (mode 0600) and signs with it.
    let dir = scratch("udp");
    let key = dir.join("hil.key");
    assert!(!key.exists());
    let (s, o) = hil(&udp_config(&dir, 20.0), &dir.join("out"), &[]);
    assert_safe(&s, &o);
    check_hop(&s);
    assert_eq!(s["duration_s"].as_f64(), Some(20.0), "{s}");
    // run.mcap beside trace.csv: the controller's view, the rig's truth, the link.
    let rec = gecko_record::reader::read_file(&dir.join("out/run.mcap")).unwrap();
    for t in [
        "/state",
        "/command",
        "/health",
        "/link",
        "/rig/state",
        "/rig/truth",
    ] {
        let n = rec
            .topics
            .iter()
            .find(|(n, _)| n == t)
            .map_or(0, |(_, n)| *n);
        assert!(n > 0, "{t} missing from run.mcap: {:?}", rec.topics);
    }
    assert!(rec.states.len() > 1000 && rec.commands.len() > 1000);
    use std::os::unix::fs::PermissionsExt;
    let mode = std::fs::metadata(&key).unwrap().permissions().mode() & 0o777;
    assert_eq!(mode, 0o600);
    // Both ends kept their signing timestamps beside the key.
    for role in ["bridge", "sim-autopilot"] {
        let state = std::fs::read_to_string(dir.join(format!("{role}.signing-state"))).unwrap();
        assert!(
            state.starts_with("gecko-signing-state 1\nsent 1 "),
            "{role}: {state}"
        );
        assert!(state.contains("\naccepted 1 1 "), "{role}: {state}");
    }
}

#[test]
fn hil_with_body_rate_set_points_keeps_both_barriers_through_the_autopilots_rate_loop() {
    // configs/hil-udp-rates.toml: the bridge sends SET_ATTITUDE_TARGET (#82, attitude
    // ignored) and the sim-autopilot's own rate loop makes the torque; the barriers are the
    // plant's truth.
    let dir = scratch("rates");
    let (config, _) = hil_udp_config(&dir, "hil-udp-rates.toml", 20.0, "");
    let (s, o) = hil(&config, &dir.join("out"), &[]);
    assert_safe(&s, &o);
    check_hop(&s);
    let ap = &s["link"]["autopilot"];
    // Every #82 the bridge sent was well formed: none refused, and they were followed.
    assert_eq!(ap["commands_rejected"], 0, "{s}");
    assert!(ap["commands"].as_u64().unwrap() > 1000, "{s}");
    assert_eq!(ap["rate_commands"], ap["commands"], "{s}");
    assert_eq!(s["transport"]["output"], "attitude_target_rates", "{s}");
    assert_eq!(s["detached"], false, "{s}");
}

#[test]
fn hil_with_the_planner_detours_over_mavlink_and_reaches_the_goal() {
    // The planner runs in the real-time controller process (its worker thread): the paper's
    // scenario over UDP passes the obstacle with room and ends at the goal.
    let dir = scratch("planner");
    let (s, o) = hil(
        &udp_config(&dir, 20.0),
        &dir.join("out"),
        &["--planner", "on"],
    );
    assert_safe(&s, &o);
    assert_eq!(s["planner"], true, "{s}");
    assert_eq!(s["goal_reached"], true, "{s}");
    // Without the planner the filter skims its 2 cm margin (+0.026 m^2); the detour keeps
    // about 7 cm (+0.07 m^2). A generous bound: the real-time run jitters.
    assert!(s["min_h_obst"].as_f64().unwrap() > 0.04, "{s}");
}

#[test]
fn hil_over_a_serial_pty_at_921600_baud_passes_the_safety_checks() {
    let dir = scratch("serial");
    let pty = dir.join("ttyAP");
    let config = hil_config(
        &dir,
        "hil-serial.toml",
        (
            &format!("serial:{}:921600", pty.display()),
            &format!("pty:{}", pty.display()),
        ),
        20.0,
        "",
    );
    let (s, o) = hil(&config, &dir.join("out"), &[]);
    assert_safe(&s, &o);
    check_hop(&s);
    assert!(s["transport"]["bridge"]
        .as_str()
        .unwrap()
        .starts_with("serial:"));
    assert!(!pty.exists(), "the sim-autopilot left its pty link behind");
}

#[test]
fn killing_the_controller_makes_the_bridge_hold_within_its_limit() {
    let dir = scratch("kill-controller");
    let (s, _) = hil(
        &udp_config(&dir, 8.0),
        &dir.join("out"),
        &["--kill-controller-at-s", "4"],
    );
    let f = &s["faults"][0];
    assert_eq!(f["killed"], "controller", "{s}");
    let ms = f["noticed_after_ms"]
        .as_f64()
        .unwrap_or_else(|| panic!("{f}"));
    // command_timeout_ms = 20 plus the bridge's send slot and scheduling (generous).
    assert!((15.0..250.0).contains(&ms), "hold after {ms} ms");
    let b = &s["link"]["bridge"];
    assert!(b["hold_sent"].as_u64().unwrap() > 1000, "{b}"); // ~4 s at 1 kHz
    assert!(b["command_stale_events"].as_u64().unwrap() >= 1, "{b}");
    // The autopilot kept getting commands (the bridge's hold); a shared machine can stall a
    // process past the 100 ms offboard-loss timeout, so this is said, not asserted.
    eprintln!(
        "offboard-loss events while the bridge held: {}",
        s["link"]["autopilot"]["offboard_loss_events"]
    );
}

#[test]
fn killing_the_bridge_fires_the_autopilots_offboard_loss_failsafe() {
    let dir = scratch("kill-bridge");
    let (s, _) = hil(
        &udp_config(&dir, 8.0),
        &dir.join("out"),
        &["--kill-bridge-at-s", "4"],
    );
    let a = &s["link"]["autopilot"];
    assert_eq!(a["offboard_loss_events"], 1, "{a}");
    let detect = a["offboard_loss_detect_ms"][0].as_f64().unwrap();
    // offboard_loss_timeout_ms = 100, checked every 1 ms step (the exact step is the
    // sim-autopilot node's unit test; across processes a generous bound).
    assert!(
        (100.0..400.0).contains(&detect),
        "failsafe {detect} ms after the last command"
    );
    assert!(a["hold_steps"].as_u64().unwrap() > 3000, "{a}");
    let f = &s["faults"][0];
    assert_eq!(f["killed"], "bridge");
    assert!(f["noticed_after_ms"].as_f64().is_some(), "{f}");
}

#[test]
fn hil_without_a_mavlink_table_is_refused() {
    let dir = scratch("no-mavlink");
    let o = Command::new(gecko_testkit::gecko_exe())
        .args(["hil", "--config"])
        .arg(gecko_testkit::config_path("paper.toml"))
        .arg("--out")
        .arg(&dir)
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("no [mavlink] table"), "{err}");
}

#[test]
fn a_serial_link_too_slow_for_the_command_rate_is_refused_at_start_up() {
    let dir = scratch("slow-serial");
    with_key(&dir);
    let config = hil_config(
        &dir,
        "hil-serial.toml",
        ("serial:/dev/null:57600", "pty:/tmp/unused"),
        1.0,
        "",
    );
    let o = Command::new(exe("gecko-bridge"))
        .arg("--config")
        .arg(&config)
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2));
    let err = String::from_utf8_lossy(&o.stderr);
    // Signed, as shipped: 68-byte frames (94 Hz would fit unsigned 55-byte ones).
    assert!(
        err.contains("57600 baud") && err.contains("68 B") && err.contains("at most 76 Hz"),
        "{err}"
    );
}

/// Plays the autopilot against a real gecko-bridge and mixes every kind of bad input into a
/// stream of good frames.
#[test]
fn the_bridge_drops_and_counts_bad_input_and_keeps_passing_good_frames() {
    let dir = scratch("bad-input");
    let port = free_udp_port();
    let key = [0x5au8; 32];
    let key_file = dir.join("hil.key");
    std::fs::write(&key_file, key).unwrap();
    use std::os::unix::fs::PermissionsExt;
    std::fs::set_permissions(&key_file, std::fs::Permissions::from_mode(0o600)).unwrap();
    let config = hil_config(
        &dir,
        "hil-udp.toml",
        (&format!("udpin:127.0.0.1:{port}"), "udpout:127.0.0.1:1"),
        1.0,
        &format!("signing_key_file = {:?}", key_file.display().to_string()),
    );
    let prefix = format!("gecko-hil-{}-bad", std::process::id());
    let node = make_node("hil-test").unwrap();
    let states = subscriber::<topic::State>(&node, &prefix, 4096).unwrap();
    let links = subscriber::<topic::Link>(&node, &prefix, 4096).unwrap();
    let mut bridge = Command::new(exe("gecko-bridge"))
        .arg("--config")
        .arg(&config)
        .arg("--prefix")
        .arg(&prefix)
        .env("RUST_LOG", "info")
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // Read as it comes, so that a chatty bridge can never block on a full pipe.
    let mut stderr = bridge.stderr.take().unwrap();
    let log = std::thread::spawn(move || {
        let mut text = String::new();
        std::io::Read::read_to_string(&mut stderr, &mut text).unwrap();
        text
    });

    let sock = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
    let to = format!("127.0.0.1:{port}");
    let mut good = Encoder::new(1, 1, Some(key), 1);
    let mut plain = Encoder::new(1, 1, None, 0);
    let frame = WallFrame::new(90f64.to_radians());
    let mut rng = 0x9e37_79b9_7f4a_7c15u64;
    let mut next = || {
        rng ^= rng << 13;
        rng ^= rng >> 7;
        rng ^= rng << 17;
        rng
    };
    let mut replay = Vec::new();
    let t0 = Instant::now();
    let mut k = 0u32;
    let mut sent_states = Vec::new();
    while t0.elapsed() < Duration::from_secs(3) {
        k += 1;
        let x = WallState {
            y: 0.001 * f64::from(k),
            z: 0.5,
            gamma: 0.2,
            ..Default::default()
        };
        let (att, pos) = messages::state_messages(&frame, &x, k);
        if k % 50 == 1 {
            sock.send_to(good.encode(&messages::autopilot_heartbeat(false)), &to)
                .unwrap();
        }
        let a = good.encode(&att).to_vec();
        let p = good.encode(&pos).to_vec();
        if k == 10 {
            replay = a.clone();
        }
        sock.send_to(&a, &to).unwrap();
        sock.send_to(&p, &to).unwrap();
        sent_states.push(x.y);
        // A flood of well-signed but impossible states (not finite): each is refused and
        // counted; the log says so once a second, not once a sample.
        let nan = WallState { y: f64::NAN, ..x };
        let (bad_att, bad_pos) = messages::state_messages(&frame, &nan, k);
        sock.send_to(good.encode(&bad_att), &to).unwrap();
        sock.send_to(good.encode(&bad_pos), &to).unwrap();
        // One bad datagram per good pair, of every kind in turn.
        let bad: Vec<u8> = match k % 6 {
            0 => (0..(next() % 300)).map(|_| next() as u8).collect(),
            1 => a[..a.len() / 2].to_vec(), // truncated
            2 => {
                let mut b = p.clone();
                b[12] ^= 0x40; // payload bit flip: CRC mismatch
                b
            }
            3 => {
                let mut b = a.clone();
                b[7] = 0xf0; // an id outside the dialect
                b[8] = 0xf0;
                b
            }
            4 if !replay.is_empty() => replay.clone(), // a replayed signed frame
            _ => plain.encode(&att).to_vec(),          // unsigned
        };
        sock.send_to(&bad, &to).unwrap();
        std::thread::sleep(Duration::from_millis(2));
    }
    std::thread::sleep(Duration::from_millis(300));
    let mut got = Vec::new();
    while let Some(s) = states.receive().unwrap() {
        got.push(s.payload);
    }
    let mut last = LinkSample::default();
    while let Some(l) = links.receive().unwrap() {
        last = l.payload;
    }
    assert!(bridge.try_wait().unwrap().is_none(), "the bridge died");
    gecko_runtime::process::terminate(&mut bridge, Duration::from_secs(3));
    let log = strip_ansi(&log.join().unwrap());
    let flood_s = t0.elapsed().as_secs_f64();
    // Nearly every good pair passed (the link comes up with the first heartbeat).
    assert!(
        got.len() as f64 >= 0.95 * sent_states.len() as f64,
        "{} of {} states republished; link {last:?}",
        got.len(),
        sent_states.len()
    );
    for s in &got {
        assert!(sent_states.iter().any(|y| (y - s.y).abs() < 1e-6), "{s:?}");
        assert!(
            (s.z - 0.5).abs() < 1e-6 && (s.gamma - 0.2).abs() < 1e-6,
            "{s:?}"
        );
    }
    let rounds = u64::from(k / 6);
    assert!(last.crc_errors >= rounds, "{last:?}"); // bit flips and truncations
    assert!(last.unknown_ids >= rounds / 2, "{last:?}");
    // Unsigned frames, and replays (each counted under its own reason).
    assert!(last.signature_failures >= rounds, "{last:?}");
    assert!(last.replays + 1 >= rounds, "{last:?}");
    assert_eq!(last.link, gecko_msgs::link_state::UP);
    // Every impossible state refused and counted, but logged at most once a second.
    assert!(
        last.rejected as f64 >= 0.95 * f64::from(k),
        "{} of {k} impossible states counted",
        last.rejected
    );
    let refused: Vec<&str> = log
        .lines()
        .filter(|l| l.contains("WARN") && l.contains("state messages refused"))
        .collect();
    let bound = flood_s.ceil() as usize + 1;
    assert!(
        !refused.is_empty() && refused.len() <= bound,
        "{} WARN lines for {} refused states in {flood_s:.1} s (at most {bound}):\n{log}",
        refused.len(),
        last.rejected
    );
    // After the first, each line says how many it stands for.
    assert!(
        refused[1..]
            .iter()
            .all(|l| l.contains("more_since_last_line") && !l.contains("more_since_last_line=0")),
        "{log}"
    );
    let warn_lines = log.lines().filter(|l| l.contains("WARN")).count();
    assert!(warn_lines <= bound + 5, "{warn_lines} WARN lines:\n{log}");
}

/// gecko-bridge.service is Type=notify with WatchdogSec: the bridge says READY=1 once its
/// services and link are open and pings from its loop.
#[test]
fn the_bridge_speaks_sd_notify() {
    use std::os::unix::net::UnixDatagram;
    let dir = scratch("notify");
    let path = dir.join("notify.sock");
    with_key(&dir);
    let sock = UnixDatagram::bind(&path).unwrap();
    sock.set_read_timeout(Some(Duration::from_secs(10)))
        .unwrap();
    let port = free_udp_port();
    let config = hil_config(
        &dir,
        "hil-udp.toml",
        (&format!("udpin:127.0.0.1:{port}"), "udpout:127.0.0.1:1"),
        1.0,
        "",
    );
    let mut bridge = Command::new(exe("gecko-bridge"))
        .arg("--config")
        .arg(&config)
        .arg("--prefix")
        .arg(format!("gecko-hil-{}-notify", std::process::id()))
        .env("NOTIFY_SOCKET", &path)
        .env("WATCHDOG_USEC", "100000")
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let mut buf = [0u8; 64];
    let mut recv = || {
        let n = sock.recv(&mut buf).unwrap();
        String::from_utf8_lossy(&buf[..n]).into_owned()
    };
    assert_eq!(recv(), "READY=1");
    let t0 = Instant::now();
    let mut pings = 0;
    while t0.elapsed() < Duration::from_millis(500) {
        assert_eq!(recv(), "WATCHDOG=1");
        pings += 1;
    }
    // Every half period (50 ms) while the loop runs, however loaded the machine.
    assert!(pings >= 3, "{pings} pings");
    gecko_runtime::process::terminate(&mut bridge, Duration::from_secs(3));
}

/// `gecko check-config` gives the bridge's own start-up errors: a key file others can read.
#[test]
fn check_config_refuses_a_key_file_others_can_read() {
    use std::os::unix::fs::PermissionsExt;
    let dir = scratch("check-key");
    let key = dir.join("hil.key");
    std::fs::write(&key, [1u8; 32]).unwrap();
    std::fs::set_permissions(&key, std::fs::Permissions::from_mode(0o644)).unwrap();
    let config = hil_config(
        &dir,
        "hil-udp.toml",
        ("udpin:127.0.0.1:9", "udpout:127.0.0.1:9"),
        1.0,
        &format!("signing_key_file = {:?}", key.display().to_string()),
    );
    let check = || {
        Command::new(gecko_testkit::gecko_exe())
            .arg("check-config")
            .arg(&config)
            .output()
            .unwrap()
    };
    let o = check();
    assert_eq!(o.status.code(), Some(2));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("hil.key") && err.contains("mode 0644"),
        "{err}"
    );
    std::fs::set_permissions(&key, std::fs::Permissions::from_mode(0o600)).unwrap();
    let o = check();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(String::from_utf8_lossy(&o.stdout).contains("signed"));
}

/// SIGSTOP of the controller (a hang) for 1 s: the bridge holds within its limit, then
/// forwards the controller's commands again when it continues.
#[test]
fn a_hung_controller_makes_the_bridge_hold_and_it_is_followed_again_after() {
    let dir = scratch("stop-controller");
    let (s, o) = hil(
        &udp_config(&dir, 7.0),
        &dir.join("out"),
        &["--stop-controller-at-s", "3"],
    );
    let f = &s["faults"][0];
    assert_eq!(
        (&f["killed"], &f["fault"]),
        (&"controller".into(), &"SIGSTOP for 1 s".into()),
        "{f}"
    );
    let ms = f["noticed_after_ms"]
        .as_f64()
        .unwrap_or_else(|| panic!("{f}"));
    assert!((15.0..250.0).contains(&ms), "hold after {ms} ms");
    let b = &s["link"]["bridge"];
    // About 1 s of holds at 1 kHz, not the rest of the run.
    let holds = b["hold_sent"].as_u64().unwrap();
    assert!((500..2500).contains(&holds), "{b}");
    eprintln!(
        "offboard-loss events while the bridge held: {}",
        s["link"]["autopilot"]["offboard_loss_events"]
    );
    // The hold brakes without sliding (services/control's hold test), and from the state the
    // hang left (1 s behind its target) the joint filter keeps both barriers.
    assert_safe(&s, &o);
}

/// SIGSTOP of the bridge for 1 s: the sim-autopilot's offboard-loss failsafe fires (HOLD, as
/// PX4), and, configured to (`reengage_offboard`), the bridge asks for OFFBOARD again when
/// it continues and the autopilot follows the commands again.
#[test]
fn a_hung_bridge_fires_the_offboard_loss_failsafe_until_it_continues() {
    let dir = scratch("stop-bridge");
    let (config, _) = hil_udp_config(&dir, "hil-udp.toml", 7.0, "reengage_offboard = true\n");
    let (s, _) = hil(&config, &dir.join("out"), &["--stop-bridge-at-s", "3"]);
    let a = &s["link"]["autopilot"];
    assert!(a["offboard_loss_events"].as_u64().unwrap() >= 1, "{a}");
    let detect = a["offboard_loss_detect_ms"][0].as_f64().unwrap();
    assert!(
        (100.0..400.0).contains(&detect),
        "failsafe {detect} ms after the last command"
    );
    // Held for about the 0.9 s between the failsafe and SIGCONT, then commands again.
    let holds = a["hold_steps"].as_u64().unwrap();
    assert!((500..2500).contains(&holds), "{a}");
    assert!(a["commands"].as_u64().unwrap() > 4000, "{a}");
}

/// Replay across a restart: a test peer plays the bridge against a real gecko-sim-autopilot,
/// records the signed commands it sends, and replays them to the sim-autopilot restarted. The
/// peer's signing clock runs 30 s ahead, so the recorded frames are newer than the restarted
/// end's start: only the timestamps it saved at exit can refuse them, and they do.
#[test]
fn commands_recorded_before_a_restart_are_refused_and_counted_by_the_restarted_sim_autopilot() {
    use gecko_mavlink::codec::{signing_now, Signer, SigningState};
    let dir = scratch("replay-restart");
    let key = with_key(&dir);
    let port = free_udp_port();
    let config = hil_config(
        &dir,
        "hil-udp.toml",
        ("udpin:127.0.0.1:9", &format!("udpout:127.0.0.1:{port}")),
        1.0,
        "",
    );
    let scenario = gecko_config::Scenario::from_file(&config).unwrap();
    let hover = messages::normalise(9.0, [0.0; 3], &scenario.controller.limits).unwrap();
    let command = messages::actuator_message(&hover, 0, 1, 1);
    let sock = std::net::UdpSocket::bind(("127.0.0.1", port)).unwrap();
    sock.set_read_timeout(Some(Duration::from_millis(20)))
        .unwrap();
    let ahead = SigningState {
        sent: Some((1, signing_now() + 3_000_000)),
        ..Default::default()
    };
    let mut peer = Encoder::with_signer(1, 191, Some(Signer::new(key, 1, &ahead, signing_now)));
    let prefix = format!("gecko-hil-{}-replay", std::process::id());
    let started = Instant::now();

    // Runs the sim-autopilot once: `first` go out as soon as it sends its first state, then
    // fresh commands until it ends. Returns its report and the fresh frames sent.
    let mut run = |n: u32, first: &[Vec<u8>], record: &mut Vec<Vec<u8>>| {
        let report = dir.join(format!("autopilot-{n}.json"));
        let mut ap = Command::new(exe("gecko-sim-autopilot"))
            .arg("--config")
            .arg(&config)
            .args(["--prefix", &prefix])
            .arg("--report")
            .arg(&report)
            .stderr(Stdio::null())
            .spawn()
            .unwrap();
        let mut buf = [0u8; 512];
        let t0 = Instant::now();
        let ap_addr = loop {
            assert!(
                t0.elapsed() < Duration::from_secs(20),
                "no state from the sim-autopilot"
            );
            if let Ok((_, from)) = sock.recv_from(&mut buf) {
                break from;
            }
        };
        for f in first {
            sock.send_to(f, ap_addr).unwrap();
        }
        // Give the replays time to be read and refused before anything fresh arrives.
        std::thread::sleep(Duration::from_millis(100));
        let mut fresh = 0u64;
        sock.set_nonblocking(true).unwrap();
        while ap.try_wait().unwrap().is_none() {
            assert!(
                t0.elapsed() < Duration::from_secs(30),
                "the sim-autopilot did not end"
            );
            let f = peer.encode(&command).to_vec();
            sock.send_to(&f, ap_addr).unwrap();
            if record.len() < 50 {
                record.push(f);
            }
            fresh += 1;
            if fresh % 200 == 10 {
                // PX4's start-up, as the bridge does it: OFFBOARD once set-points stream,
                // then arm (again every 200 commands until the run ends).
                for m in [
                    messages::set_mode_command(gecko_mavlink::px4::Px4Mode::OFFBOARD, 1, 1),
                    messages::arm_command(true, 1, 1),
                ] {
                    sock.send_to(peer.encode(&m), ap_addr).unwrap();
                }
            }
            // The states are not needed: drained so the socket never fills.
            while sock.recv_from(&mut buf).is_ok() {}
            std::thread::sleep(Duration::from_millis(1));
        }
        sock.set_nonblocking(false).unwrap();
        let text = std::fs::read_to_string(&report).unwrap();
        let r: serde_json::Value = serde_json::from_str(&text).unwrap();
        (r, fresh)
    };

    let mut recorded = Vec::new();
    let (first, _) = run(1, &[], &mut recorded);
    assert!(first["commands"].as_u64().unwrap() >= 50, "{first}");
    assert_eq!(first["replays"], 0, "{first}");
    let state = std::fs::read_to_string(dir.join("sim-autopilot.signing-state")).unwrap();
    assert!(state.contains("\naccepted 1 1 191 "), "{state}");

    let (second, fresh) = run(2, &recorded, &mut Vec::new());
    // The recorded frames were stamped after the restarted end's start (the peer's clock is
    // 30 s ahead): had the state not been kept, they would have passed.
    assert!(
        started.elapsed() < Duration::from_secs(25),
        "too slow for the 30 s lead of the peer's clock: the test proves nothing"
    );
    assert!(
        second["replays"].as_u64().unwrap() >= recorded.len() as u64,
        "{} recorded commands replayed: {second}",
        recorded.len()
    );
    let applied = second["commands"].as_u64().unwrap();
    assert!(
        applied >= 1 && applied <= fresh,
        "{applied} of {fresh} fresh: {second}"
    );
    assert_eq!(second["signature_failures"], 0, "{second}");
}
