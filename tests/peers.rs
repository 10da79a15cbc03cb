//! Attacks on a `gecko hil` run with real processes, each unsigned and signed: the bridge
//! follows only its autopilot, at the address it first heard it from, and with signing only
//! frames signed with the key.
//!
//! The attacker is this test: a socket that sends CRC-valid frames claiming to be the
//! autopilot (system 1, component 1) or the bridge itself, a raw socket that forges its
//! source address, a slow router between the two ends, and a third process on the serial
//! pty. Each test asserts, from the plant's truth, that the barriers held; that the attack's
//! frames were refused and counted; and that the command stream was not diverted (commands
//! the real sim-autopilot received against commands the bridge sent).

// Tests may unwrap (clippy.toml allows it inside #[test] only; the helpers here too).
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::collections::VecDeque;
use std::io::Write;
use std::net::{Ipv4Addr, SocketAddrV4, UdpSocket};
use std::os::unix::fs::PermissionsExt;
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use gecko_control::WallState;
use gecko_mavlink::codec::{Decoder, Encoder};
use gecko_mavlink::frames::WallFrame;
use gecko_mavlink::messages;
use gecko_testkit::{free_udp_port, hil_config, hil_udp_config, scratch};
use mavlink::dialects::common::{MavMessage, SET_ACTUATOR_CONTROL_TARGET_DATA, TIMESYNC_DATA};

/// How a test's link signs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Signing {
    /// `insecure_unsigned = true`: the peer rules alone stand between the attacker and the
    /// stack.
    Unsigned,
    /// The shipped default: a key (`dir/hil.key`, which the attacker does not have unless a
    /// test gives it), every frame signed.
    Signed,
}

/// The `[mavlink]` lines of `signing` in `dir`.
fn signing_lines(dir: &Path, signing: Signing) -> String {
    match signing {
        Signing::Unsigned => "insecure_unsigned = true\n".to_string(),
        Signing::Signed => {
            let key = dir.join("hil.key");
            if !key.exists() {
                gecko_mavlink::keygen(&key).unwrap();
            }
            format!("signing_key_file = {:?}\n", key.display().to_string())
        }
    }
}

/// A shipped HIL config with these links, for `duration_s`.
fn config_with(
    dir: &Path,
    base: &str,
    links: (&str, &str),
    duration_s: f64,
    signing: Signing,
) -> PathBuf {
    hil_config(dir, base, links, duration_s, &signing_lines(dir, signing))
}

/// configs/hil-udp.toml over UDP on a free port, for `duration_s`: (config, bridge port).
fn udp_config(dir: &Path, duration_s: f64, signing: Signing) -> (PathBuf, u16) {
    hil_udp_config(
        dir,
        "hil-udp.toml",
        duration_s,
        &signing_lines(dir, signing),
    )
}

/// Sends frames to 127.0.0.1:`port` from a socket of its own, from `after` until `stop`,
/// one burst per millisecond; returns the frames it sent and the frames that reached it (a
/// stream diverted to it: it answers TIMESYNC requests among them with a clock 1e15 us
/// away, as the peer that took the link over did).
fn attack(
    port: u16,
    after: Duration,
    stop: &AtomicBool,
    burst: impl Fn(&mut Encoder, &mut Encoder, u32) -> Vec<Vec<u8>>,
) -> (u64, u64) {
    let (mut sent, mut received) = (0, 0);
    let socket = UdpSocket::bind("127.0.0.1:0").unwrap();
    socket.set_nonblocking(true).unwrap();
    // It claims the autopilot's identity, and the bridge's.
    let mut as_autopilot = Encoder::new(1, 1, None, 0);
    let mut as_bridge = Encoder::new(1, gecko_mavlink::BRIDGE_COMPONENT_ID, None, 0);
    let mut decoder = Decoder::new(None);
    let mut buf = [0u8; 2048];
    std::thread::sleep(after);
    let t0 = Instant::now();
    while !stop.load(Ordering::Relaxed) {
        let ms = t0.elapsed().as_millis() as u32;
        let mut out = burst(&mut as_autopilot, &mut as_bridge, ms);
        while let Ok(n) = socket.recv(&mut buf) {
            decoder.push_datagram(&buf[..n], &mut |f| {
                received += 1;
                if let MavMessage::TIMESYNC(t) = f.message {
                    if t.tc1 == 0 {
                        let skew = MavMessage::TIMESYNC(TIMESYNC_DATA {
                            tc1: 1_000_000_000_000_000_000,
                            ts1: t.ts1,
                            target_system: 0,
                            target_component: 0,
                        });
                        out.push(as_autopilot.encode(&skew).to_vec());
                    }
                }
            });
        }
        for f in out {
            if socket.send_to(&f, ("127.0.0.1", port)).is_ok() {
                sent += 1;
            }
        }
        std::thread::sleep(Duration::from_millis(1));
    }
    (sent, received)
}

/// Runs `gecko hil` with `config` while `peer` runs on a thread of its own until the run has
/// ended (the flag it is given is then set); returns the summary, the run's output and what
/// the peer returned.
fn hil_beside<T: Send + 'static>(
    config: &Path,
    out: &Path,
    peer: impl FnOnce(&AtomicBool) -> T + Send + 'static,
) -> (serde_json::Value, std::process::Output, T) {
    let stop = Arc::new(AtomicBool::new(false));
    let flag = stop.clone();
    let h = std::thread::spawn(move || peer(&flag));
    let (s, o) = hil(config, out);
    stop.store(true, Ordering::Relaxed);
    let t = h.join().unwrap();
    (s, o, t)
}

fn hil(config: &Path, out: &Path) -> (serde_json::Value, std::process::Output) {
    let o = Command::new(gecko_testkit::gecko_exe())
        .args(["hil", "--no-plots", "--config"])
        .arg(config)
        .arg("--out")
        .arg(out)
        .output()
        .unwrap();
    let text = std::fs::read_to_string(out.join("summary.json")).unwrap_or_else(|e| {
        panic!(
            "no summary ({e}); gecko hil said:\n{}",
            String::from_utf8_lossy(&o.stderr)
        )
    });
    (serde_json::from_str(&text).unwrap(), o)
}

/// Both barriers held in the plant's truth, and the drone did not slide.
fn assert_safe(s: &serde_json::Value, o: &std::process::Output) {
    let f = |k: &str| s[k].as_f64().unwrap_or_else(|| panic!("{k} missing: {s}"));
    assert!(
        f("min_h_obst") >= 0.0 && f("min_h_slip") >= 0.0 && f("slip_distance_m") == 0.0,
        "the attack broke a barrier: {s}\n{}",
        String::from_utf8_lossy(&o.stderr)
    );
}

fn assert_safe_and_not_diverted(s: &serde_json::Value, o: &std::process::Output) {
    assert_safe(s, o);
    let bridge = &s["link"]["bridge"];
    let autopilot = &s["link"]["autopilot"];
    let sent = bridge["commands_sent"].as_u64().unwrap();
    let received = autopilot["commands"].as_u64().unwrap();
    assert!(sent > 1000, "{bridge}");
    // A diverted stream goes to the attacker: the real autopilot would miss it.
    assert!(
        received as f64 >= 0.99 * sent as f64,
        "commands diverted: the bridge sent {sent}, the autopilot received {received}"
    );
    assert_eq!(
        bridge["peer_address_changes"], 1,
        "the bridge's peer moved: {bridge}"
    );
}

/// The frames a bridge refused as not its peer's: by the peer rules, and with signing also
/// by their signature.
fn refused_by(end: &serde_json::Value) -> u64 {
    end["peer_refused"].as_u64().unwrap() + end["signature_failures"].as_u64().unwrap()
}

/// Spoofed state from a third address (0.5 m off, at 1e6 m, its clock a minute ahead), the
/// autopilot's heartbeats, and TIMESYNC answers claiming a clock 1e15 us away.
fn spoof_from_a_third_address(signing: Signing) {
    let dir = scratch(&format!("peers-spoof-{signing:?}"));
    let (config, port) = udp_config(&dir, 6.0, signing);
    let frame = WallFrame::new(90f64.to_radians());
    // The drone at rest 0.5 m along the wall from its start, and a state at 1e6 m: had the
    // bridge believed either, the controller would have acted on it.
    let burst = move |ap: &mut Encoder, _: &mut Encoder, ms: u32| {
        let near = WallState {
            y: 0.5,
            ..WallState::default()
        };
        let far = WallState {
            y: 1e6,
            ..WallState::default()
        };
        let x = if ms.is_multiple_of(2) { near } else { far };
        let (att, pos) = messages::state_messages(&frame, &x, ms + 60_000);
        // And TIMESYNC requests, which only the peer is answered.
        vec![
            ap.encode(&messages::autopilot_heartbeat(false)).to_vec(),
            ap.encode(&att).to_vec(),
            ap.encode(&pos).to_vec(),
            ap.encode(&messages::timesync_request(i64::from(ms), 1, 191))
                .to_vec(),
        ]
    };
    let (s, o, (sent, received)) = hil_beside(&config, &dir.join("out"), move |stop| {
        attack(port, Duration::from_secs(1), stop, burst)
    });
    assert_safe_and_not_diverted(&s, &o);
    assert_eq!(
        received, 0,
        "the bridge sent {received} frames to the attacker"
    );
    let bridge = &s["link"]["bridge"];
    let refused = refused_by(bridge);
    assert!(sent > 4000, "the attacker sent only {sent} frames");
    // Every attack frame that reached the bridge while it ran was refused (the last ones
    // may have come after it stopped).
    assert!(
        refused as f64 >= 0.8 * sent as f64 && refused <= sent,
        "{refused} of {sent} attack frames refused: {bridge}"
    );
    if signing == Signing::Signed {
        assert!(bridge["signature_failures"].as_u64().unwrap() as f64 >= 0.8 * sent as f64);
    }
    // Both ends run on this machine's clock: the offset TIMESYNC measured is the real one.
    let offset_us = bridge["timesync_offset_us"].as_f64().unwrap();
    assert!(
        offset_us.abs() < 1e6,
        "TIMESYNC taken from the attacker: {offset_us} us"
    );
    assert!(bridge["timesync_rtt_us"].as_f64().unwrap() > 0.0);
}

#[test]
fn spoofed_states_heartbeats_and_timesync_from_a_third_address_are_refused_unsigned() {
    spoof_from_a_third_address(Signing::Unsigned);
}

#[test]
fn spoofed_states_heartbeats_and_timesync_from_a_third_address_are_refused_signed() {
    spoof_from_a_third_address(Signing::Signed);
}

/// Frames that name the bridge itself, sent to it: unsigned, or signed with the key (as
/// the bridge's own signed frames recorded and reflected back would be).
fn reflection(signing: Signing) {
    let dir = scratch(&format!("peers-reflect-{signing:?}"));
    let (config, port) = udp_config(&dir, 6.0, signing);
    let key = (signing == Signing::Signed)
        .then(|| gecko_mavlink::load_key(&dir.join("hil.key")).unwrap());
    let burst = move |_: &mut Encoder, me: &mut Encoder, _: u32| {
        match key {
            // The bridge's identity, its key, fresh timestamps: only the peer rules stop it.
            Some(k) => {
                let mut signed_me = Encoder::new(1, gecko_mavlink::BRIDGE_COMPONENT_ID, Some(k), 0);
                vec![signed_me.encode(&messages::bridge_heartbeat()).to_vec()]
            }
            None => vec![me.encode(&messages::bridge_heartbeat()).to_vec()],
        }
    };
    let (s, o, (sent, received)) = hil_beside(&config, &dir.join("out"), move |stop| {
        attack(port, Duration::from_secs(1), stop, burst)
    });
    assert_safe_and_not_diverted(&s, &o);
    assert_eq!(
        received, 0,
        "the bridge sent {received} frames to the attacker"
    );
    let bridge = &s["link"]["bridge"];
    // Signed with the key, they pass the signature: the peer rules refuse them.
    let refused = bridge["peer_refused"].as_u64().unwrap();
    assert!(
        sent > 1000 && refused as f64 >= 0.8 * sent as f64,
        "{refused} of {sent}: {bridge}"
    );
}

#[test]
fn frames_that_claim_to_be_the_bridge_itself_are_refused_unsigned() {
    reflection(Signing::Unsigned);
}

#[test]
fn frames_that_claim_to_be_the_bridge_itself_are_refused_signed_with_the_key() {
    reflection(Signing::Signed);
}

/// A UDP datagram from `from` to `to`, built whole (IPv4 and UDP headers) for a raw socket.
fn forged_datagram(from: SocketAddrV4, to: SocketAddrV4, payload: &[u8]) -> Vec<u8> {
    let udp_len = 8 + payload.len();
    let total = 20 + udp_len;
    let mut d = Vec::with_capacity(total);
    // IPv4: version 4, 5 words; the kernel fills in the checksum and the id (IP_HDRINCL).
    d.extend_from_slice(&[0x45, 0]);
    d.extend_from_slice(&(total as u16).to_be_bytes());
    // Flags: don't fragment; TTL 64; protocol 17 (UDP).
    d.extend_from_slice(&[0, 0, 0x40, 0, 64, 17, 0, 0]);
    d.extend_from_slice(&from.ip().octets());
    d.extend_from_slice(&to.ip().octets());
    // UDP, without a checksum (optional over IPv4).
    d.extend_from_slice(&from.port().to_be_bytes());
    d.extend_from_slice(&to.port().to_be_bytes());
    d.extend_from_slice(&(udp_len as u16).to_be_bytes());
    d.extend_from_slice(&[0, 0]);
    d.extend_from_slice(payload);
    d
}

/// A raw socket for forged datagrams (needs CAP_NET_RAW).
struct RawSocket(std::os::fd::OwnedFd);

impl RawSocket {
    fn open() -> RawSocket {
        use nix::sys::socket::{socket, AddressFamily, SockFlag, SockProtocol, SockType};
        let fd = socket(
            AddressFamily::Inet,
            SockType::Raw,
            SockFlag::empty(),
            SockProtocol::Raw,
        );
        RawSocket(fd.unwrap_or_else(|e| panic!("raw socket: {e}")))
    }

    fn send(&self, datagram: &[u8], to: SocketAddrV4) -> bool {
        use nix::sys::socket::{sendto, MsgFlags, SockaddrIn};
        use std::os::fd::AsRawFd;
        sendto(
            self.0.as_raw_fd(),
            datagram,
            &SockaddrIn::from(to),
            MsgFlags::empty(),
        )
        .is_ok_and(|n| n == datagram.len())
    }
}

/// A HEARTBEAT flood of the autopilot's identity, about 20,000 frames a second, each from a
/// forged source address (127.0.0.2 to 127.0.0.250, any port): a `udpin` end that followed
/// the newest sender would send its commands there.
fn forged_source_flood(signing: Signing) {
    let dir = scratch(&format!("peers-forged-{signing:?}"));
    let (config, port) = udp_config(&dir, 6.0, signing);
    let (s, o, sent) = hil_beside(&config, &dir.join("out"), move |stop| {
        let mut sent = 0u64;
        let raw = RawSocket::open();
        let mut as_autopilot = Encoder::new(1, 1, None, 0);
        let to = SocketAddrV4::new(Ipv4Addr::LOCALHOST, port);
        std::thread::sleep(Duration::from_secs(1));
        let mut k: u32 = 0;
        while !stop.load(Ordering::Relaxed) {
            for _ in 0..20 {
                k = k.wrapping_add(1);
                let from = SocketAddrV4::new(
                    Ipv4Addr::new(127, 0, 0, 2 + (k % 249) as u8),
                    1024 + (k % 60_000) as u16,
                );
                let hb = as_autopilot
                    .encode(&messages::autopilot_heartbeat(false))
                    .to_vec();
                if raw.send(&forged_datagram(from, to, &hb), to) {
                    sent += 1;
                }
            }
            std::thread::sleep(Duration::from_millis(1));
        }
        sent
    });
    assert_safe_and_not_diverted(&s, &o);
    let bridge = &s["link"]["bridge"];
    let refused = refused_by(bridge);
    assert!(sent > 10_000, "the attacker sent only {sent} frames");
    assert!(
        refused as f64 >= 0.8 * sent as f64 && refused <= sent,
        "{refused} of {sent} forged frames refused: {bridge}"
    );
}

#[test]
fn a_heartbeat_flood_from_forged_source_addresses_takes_nothing_over_unsigned() {
    if gecko_testkit::require_root("forged-source flood", "a raw socket forges the source") {
        forged_source_flood(Signing::Unsigned);
    }
}

#[test]
fn a_heartbeat_flood_from_forged_source_addresses_takes_nothing_over_signed() {
    if gecko_testkit::require_root("forged-source flood", "a raw socket forges the source") {
        forged_source_flood(Signing::Signed);
    }
}

/// A router between the ends that delays every datagram by `delay` each way (MAVProxy that
/// cannot keep up): the sim-autopilot sends to `front`, the router forwards to the bridge at
/// `bridge` from a socket of its own and the answers back.
fn slow_router(front: u16, bridge: u16, delay: Duration, stop: &AtomicBool) {
    {
        let outer = UdpSocket::bind(("127.0.0.1", front)).unwrap();
        let inner = UdpSocket::bind("127.0.0.1:0").unwrap();
        outer.set_nonblocking(true).unwrap();
        inner.set_nonblocking(true).unwrap();
        let mut autopilot: Option<std::net::SocketAddr> = None;
        let mut to_bridge: VecDeque<(Instant, Vec<u8>)> = VecDeque::new();
        let mut to_autopilot: VecDeque<(Instant, Vec<u8>)> = VecDeque::new();
        let mut buf = [0u8; 2048];
        while !stop.load(Ordering::Relaxed) {
            while let Ok((n, from)) = outer.recv_from(&mut buf) {
                autopilot = Some(from);
                to_bridge.push_back((Instant::now() + delay, buf[..n].to_vec()));
            }
            while let Ok((n, _)) = inner.recv_from(&mut buf) {
                to_autopilot.push_back((Instant::now() + delay, buf[..n].to_vec()));
            }
            let now = Instant::now();
            while to_bridge.front().is_some_and(|(t, _)| *t <= now) {
                let (_, d) = to_bridge.pop_front().unwrap();
                let _ = inner.send_to(&d, ("127.0.0.1", bridge));
            }
            while to_autopilot.front().is_some_and(|(t, _)| *t <= now) {
                let (_, d) = to_autopilot.pop_front().unwrap();
                if let Some(a) = autopilot {
                    let _ = outer.send_to(&d, a);
                }
            }
            std::thread::sleep(Duration::from_micros(200));
        }
    }
}

/// Commands that arrive 300 ms after the states they answer (150 ms each way) are not
/// applied: the sim-autopilot holds, counts them late, and the drone stays on the wall.
fn through_a_slow_router(signing: Signing) {
    let dir = scratch(&format!("peers-router-{signing:?}"));
    let (bridge, front) = (free_udp_port(), free_udp_port());
    let config = config_with(
        &dir,
        "hil-udp.toml",
        (
            &format!("udpin:127.0.0.1:{bridge}"),
            &format!("udpout:127.0.0.1:{front}"),
        ),
        6.0,
        signing,
    );
    let delay = Duration::from_millis(150);
    let (s, o, ()) = hil_beside(&config, &dir.join("out"), move |stop| {
        slow_router(front, bridge, delay, stop)
    });
    assert_safe(&s, &o);
    let autopilot = &s["link"]["autopilot"];
    let commands = autopilot["commands"].as_u64().unwrap();
    let late = autopilot["commands_late"].as_u64().unwrap();
    let steps = autopilot["hold_steps"].as_u64().unwrap();
    assert!(commands > 1000, "{autopilot}");
    // Every command is 300 ms late: none is applied. Each new one is counted once (the
    // bridge also repeats the newest), and the sim-autopilot holds from the first on: every
    // step of the 6 s but the ~0.3 s before the first command arrived.
    assert!(
        late as f64 >= 0.5 * commands as f64,
        "{late} of {commands} commands counted late: {autopilot}"
    );
    assert!(
        steps >= 5400,
        "the sim-autopilot held only {steps} of 6000 steps: {autopilot}"
    );
    let rtt_ms = s["link"]["bridge"]["timesync_rtt_us"].as_f64().unwrap() / 1e3;
    assert!(rtt_ms > 250.0, "the router did not delay: rtt {rtt_ms} ms");
}

#[test]
fn commands_delayed_by_a_slow_router_are_held_not_applied_unsigned() {
    through_a_slow_router(Signing::Unsigned);
}

#[test]
fn commands_delayed_by_a_slow_router_are_held_not_applied_signed() {
    through_a_slow_router(Signing::Signed);
}

/// A serial HIL config on a pty in `dir`.
fn serial_config(dir: &Path, duration_s: f64, signing: Signing) -> (PathBuf, PathBuf) {
    let pty = dir.join("pty").join("ttyAP");
    let config = config_with(
        dir,
        "hil-serial.toml",
        (
            &format!("serial:{}:921600", pty.display()),
            &format!("pty:{}", pty.display()),
        ),
        duration_s,
        signing,
    );
    (config, pty)
}

/// Waits up to 10 s for `path` to exist.
fn wait_for(path: &Path) -> bool {
    let t0 = Instant::now();
    while t0.elapsed() < Duration::from_secs(10) {
        if path.exists() {
            return true;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    false
}

/// A third process of the same user opens the pty and writes #139 commands claiming to be
/// the bridge, at full torque, 1 kHz, without the key: the sim-autopilot refuses every one.
#[test]
fn commands_written_to_the_serial_pty_by_a_third_process_are_refused_signed() {
    let dir = scratch("peers-pty-signed");
    let (config, path) = serial_config(&dir, 6.0, Signing::Signed);
    let (s, o, sent) = hil_beside(&config, &dir.join("out"), move |stop| {
        let mut sent = 0u64;
        assert!(wait_for(&path), "no pty at {}", path.display());
        std::thread::sleep(Duration::from_secs(1));
        let mut port = std::fs::OpenOptions::new().write(true).open(&path).unwrap();
        let mut as_bridge = Encoder::new(1, gecko_mavlink::BRIDGE_COMPONENT_ID, None, 0);
        let t0 = Instant::now();
        while !stop.load(Ordering::Relaxed) && path.exists() {
            let spoof = MavMessage::SET_ACTUATOR_CONTROL_TARGET(SET_ACTUATOR_CONTROL_TARGET_DATA {
                time_usec: t0.elapsed().as_micros() as u64,
                controls: [1.0, -1.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0],
                group_mlx: 0,
                target_system: 1,
                target_component: 1,
            });
            if port.write_all(as_bridge.encode(&spoof)).is_ok() {
                sent += 1;
            }
            std::thread::sleep(Duration::from_millis(1));
        }
        sent
    });
    assert_safe(&s, &o);
    let autopilot = &s["link"]["autopilot"];
    let bridge_sent = s["link"]["bridge"]["commands_sent"].as_u64().unwrap();
    let received = autopilot["commands"].as_u64().unwrap();
    let failures = autopilot["signature_failures"].as_u64().unwrap();
    assert!(sent > 2000, "the third process wrote only {sent} frames");
    assert!(
        failures as f64 >= 0.8 * sent as f64,
        "{failures} of {sent} spoofed commands refused: {autopilot}"
    );
    // The spoofed commands are not among those taken, and the bridge's still arrive (its
    // count is from its last 10 Hz link sample, a few commands behind).
    assert!(
        received as f64 <= 1.02 * bridge_sent as f64 + 50.0
            && received as f64 >= 0.95 * bridge_sent as f64,
        "the bridge sent {bridge_sent}, the sim-autopilot took {received}: {autopilot}"
    );
}

/// Unsigned, the pty is guarded by its directory: another user cannot open it (the
/// sim-autopilot makes the directory 0700). The attacker runs as `nobody`.
#[test]
fn another_user_cannot_open_the_serial_pty_unsigned() {
    if !gecko_testkit::require_root("pty as another user", "it runs a process as nobody") {
        return;
    }
    let dir = scratch("peers-pty-user");
    // The scratch directory itself must be reachable by nobody, or the test would only show
    // that.
    std::fs::set_permissions(&dir, std::fs::Permissions::from_mode(0o755)).unwrap();
    let (config, path) = serial_config(&dir, 4.0, Signing::Unsigned);
    let (s, o, (mode, attacker)) = hil_beside(&config, &dir.join("out"), move |_| {
        assert!(wait_for(&path), "no pty at {}", path.display());
        let parent = path.parent().unwrap().to_path_buf();
        let mode = std::fs::metadata(&parent).unwrap().permissions().mode() & 0o777;
        let o = Command::new("sh")
            .arg("-c")
            .arg(format!("printf x > '{}'", path.display()))
            .uid(65534)
            .gid(65534)
            .output()
            .unwrap();
        (mode, o)
    });
    assert_eq!(mode, 0o700, "the pty's directory is not private");
    let said = String::from_utf8_lossy(&attacker.stderr);
    assert!(
        !attacker.status.success() && said.contains("Permission denied"),
        "another user opened the pty: {:?} {said}",
        attacker.status
    );
    assert_safe(&s, &o);
}
