//! Attacks from a third address on a `gecko hil` run over UDP, with real processes: the
//! bridge follows only its autopilot, at the address it first heard it from.
//!
//! The attacker is a socket of this test: it sends CRC-valid frames that claim to be the
//! autopilot (system 1, component 1), and frames that claim to be the bridge itself. Each
//! test asserts, from the plant's truth, that the barriers held; that the attack's frames
//! were refused and counted; and that the command stream was not diverted (commands the
//! real sim-autopilot received against commands the bridge sent).

// Tests may unwrap (clippy.toml allows it inside #[test] only; the helpers here too).
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::net::UdpSocket;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use gecko_control::WallState;
use gecko_mavlink::codec::Encoder;
use gecko_mavlink::frames::WallFrame;
use gecko_mavlink::messages;
use gecko_testkit::{free_udp_port, scratch};

/// A shipped HIL config over UDP on a free port, for `duration_s`, unsigned: (config,
/// bridge port). Unsigned is where the peer rules alone stand between the attacker and the
/// stack (with signing, the attacker's frames fail their signature first).
fn udp_config(dir: &Path, duration_s: f64) -> (PathBuf, u16) {
    let port = free_udp_port();
    let config = gecko_testkit::extending(
        dir,
        "hil-udp.toml",
        &gecko_testkit::config_path("hil-udp.toml"),
        &format!(
            "[sim]\nduration_s = {duration_s:.1}\n\n[mavlink]\ninsecure_unsigned = true\nbridge_link = \"udpin:127.0.0.1:{port}\"\nautopilot_link = \"udpout:127.0.0.1:{port}\"\n"
        ),
    );
    (config, port)
}

/// Sends frames to 127.0.0.1:`port` from a socket of its own, from `after` until `stop`,
/// one burst per millisecond; counts the frames sent.
fn attacker(
    port: u16,
    after: Duration,
    stop: Arc<AtomicBool>,
    burst: impl Fn(&mut Encoder, &mut Encoder, u32) -> Vec<Vec<u8>> + Send + 'static,
) -> (std::thread::JoinHandle<()>, Arc<AtomicU64>) {
    let sent = Arc::new(AtomicU64::new(0));
    let count = sent.clone();
    let h = std::thread::spawn(move || {
        let socket = UdpSocket::bind("127.0.0.1:0").unwrap();
        // It claims the autopilot's identity, and the bridge's.
        let mut as_autopilot = Encoder::new(1, 1, None, 0);
        let mut as_bridge = Encoder::new(1, gecko_mavlink::BRIDGE_COMPONENT_ID, None, 0);
        std::thread::sleep(after);
        let t0 = Instant::now();
        while !stop.load(Ordering::Relaxed) {
            let ms = t0.elapsed().as_millis() as u32;
            for f in burst(&mut as_autopilot, &mut as_bridge, ms) {
                if socket.send_to(&f, ("127.0.0.1", port)).is_ok() {
                    count.fetch_add(1, Ordering::Relaxed);
                }
            }
            std::thread::sleep(Duration::from_millis(1));
        }
    });
    (h, sent)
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

fn assert_safe_and_not_diverted(s: &serde_json::Value, o: &std::process::Output) {
    let f = |k: &str| s[k].as_f64().unwrap_or_else(|| panic!("{k} missing: {s}"));
    assert!(
        f("min_h_obst") >= 0.0 && f("min_h_slip") >= 0.0 && f("slip_distance_m") == 0.0,
        "the attack broke a barrier: {s}\n{}",
        String::from_utf8_lossy(&o.stderr)
    );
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

#[test]
fn spoofed_states_and_heartbeats_from_a_third_address_are_refused_and_counted() {
    let dir = scratch("peers-spoof");
    let (config, port) = udp_config(&dir, 6.0);
    let stop = Arc::new(AtomicBool::new(false));
    let frame = WallFrame::new(90f64.to_radians());
    // The drone at rest 0.5 m along the wall from its start, and a state at 1e6 m: had the
    // bridge believed either, the controller would have acted on it.
    let (h, sent) = attacker(
        port,
        Duration::from_secs(1),
        stop.clone(),
        move |ap, _, ms| {
            let near = WallState {
                y: 0.5,
                ..WallState::default()
            };
            let far = WallState {
                y: 1e6,
                ..WallState::default()
            };
            let x = if ms % 2 == 0 { near } else { far };
            let (att, pos) = messages::state_messages(&frame, &x, ms + 60_000);
            vec![
                ap.encode(&messages::autopilot_heartbeat(false)).to_vec(),
                ap.encode(&att).to_vec(),
                ap.encode(&pos).to_vec(),
            ]
        },
    );
    let (s, o) = hil(&config, &dir.join("out"));
    stop.store(true, Ordering::Relaxed);
    h.join().unwrap();
    assert_safe_and_not_diverted(&s, &o);
    let sent = sent.load(Ordering::Relaxed);
    let refused = s["link"]["bridge"]["peer_refused"].as_u64().unwrap();
    assert!(sent > 3000, "the attacker sent only {sent} frames");
    // Every attack frame that reached the bridge while it ran was refused (the last ones
    // may have come after it stopped).
    assert!(
        refused as f64 >= 0.8 * sent as f64 && refused <= sent,
        "{refused} of {sent} attack frames refused"
    );
}

#[test]
fn frames_that_claim_to_be_the_bridge_itself_are_refused() {
    let dir = scratch("peers-reflect");
    let (config, port) = udp_config(&dir, 6.0);
    let stop = Arc::new(AtomicBool::new(false));
    let (h, sent) = attacker(port, Duration::from_secs(1), stop.clone(), |_, me, _| {
        vec![me.encode(&messages::bridge_heartbeat()).to_vec()]
    });
    let (s, o) = hil(&config, &dir.join("out"));
    stop.store(true, Ordering::Relaxed);
    h.join().unwrap();
    assert_safe_and_not_diverted(&s, &o);
    let sent = sent.load(Ordering::Relaxed);
    let refused = s["link"]["bridge"]["peer_refused"].as_u64().unwrap();
    assert!(
        sent > 1000 && refused as f64 >= 0.8 * sent as f64,
        "{refused} of {sent}"
    );
}
