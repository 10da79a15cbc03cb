//! Fault injection on the controller's input (issue 7's first rows): a test publisher takes the
//! plant's place and sends bad state samples; the controller must reject each kind, count it,
//! go to its failsafe when no valid state remains, and come back when valid state returns.

mod common;

use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use gecko_msgs::{
    command_flags, make_node, node_kind, now_ns, publisher, subscriber, CommandSample,
    HealthSample, StateSample, Topic,
};

#[test]
fn bad_states_are_rejected_counted_and_lead_to_failsafe_then_recovery() {
    let p = format!("gecko-test-{}-faults", std::process::id());
    gecko_msgs::quiet_iceoryx2();
    let node = make_node("gecko-test-faults").unwrap_or_else(|e| panic!("{e}"));
    let states =
        publisher::<StateSample>(&node, &p, Topic::State).unwrap_or_else(|e| panic!("{e}"));
    let commands = subscriber::<CommandSample>(&node, &p, Topic::Command, 4096)
        .unwrap_or_else(|e| panic!("{e}"));
    let health =
        subscriber::<HealthSample>(&node, &p, Topic::Health, 256).unwrap_or_else(|e| panic!("{e}"));
    let mut controller = Command::new(common::gecko_exe())
        .args(["controller", "--prefix", &p, "--config"])
        .arg(common::config_path("paper.toml"))
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap_or_else(|e| panic!("{e}"));

    let mut seq = 0u64;
    let good = |seq: u64| StateSample {
        seq,
        stamp_ns: now_ns(),
        sim_time_s: 2.0 + seq as f64 * 1e-3,
        gamma: 0.26,
        z_dot: 0.1,
        ..Default::default()
    };
    let send = |s: StateSample| {
        if let Ok(l) = states.loan_uninit() {
            let _ = l.write_payload(s).send();
        }
    };
    // Collects commands for `d` while `feed` publishes one state per millisecond.
    let phase = |d: Duration, feed: &mut dyn FnMut() -> StateSample| -> Vec<CommandSample> {
        let mut got = Vec::new();
        let until = Instant::now() + d;
        while Instant::now() < until {
            send(feed());
            std::thread::sleep(Duration::from_millis(1));
            while let Ok(Some(c)) = commands.receive() {
                got.push(*c.payload());
            }
        }
        got
    };
    // Phase 1: valid states, after the controller is up.
    let mut warm = phase(Duration::from_secs(3), &mut || {
        seq += 1;
        good(seq)
    });
    warm.retain(|c| c.publish_ns > 0);
    assert!(
        warm.len() > 100,
        "the controller did not answer valid states ({} commands)",
        warm.len()
    );
    assert!(
        warm.iter()
            .rev()
            .take(50)
            .all(|c| c.flags & command_flags::FAILSAFE == 0),
        "failsafe on valid states"
    );

    // Phase 2: only bad states, every kind in turn.
    let last_good = seq;
    let mut k = 0u64;
    let bad_start = now_ns();
    let bad = phase(Duration::from_millis(300), &mut || {
        k += 1;
        let mut s = good(last_good + 1000 + k);
        match k % 7 {
            0 => s.y = f64::NAN,
            1 => s.z_dot = f64::INFINITY,
            2 => s.beta = 4.0,
            3 => s.y_dot = 50.0,
            4 => s.seq = 1,
            5 => s.stamp_ns = now_ns() + 1_000_000_000,
            _ => s.gamma = 1.7,
        }
        s
    });
    let first_failsafe = bad
        .iter()
        .find(|c| c.flags & command_flags::FAILSAFE != 0)
        .copied();
    let failsafe =
        first_failsafe.unwrap_or_else(|| panic!("no failsafe while only bad states arrived"));
    let detection_ms = failsafe.publish_ns.saturating_sub(bad_start) as f64 / 1e6;
    assert!(
        detection_ms < 100.0,
        "failsafe {detection_ms:.1} ms after the last valid state"
    );
    assert!(
        bad.iter().all(|c| c.state_seq <= last_good),
        "a command answered a bad state"
    );

    // Phase 3: a valid state stamped far in the past is stale: still failsafe.
    let old = phase(Duration::from_millis(50), &mut || {
        k += 1;
        StateSample {
            stamp_ns: now_ns() - 1_000_000_000,
            ..good(last_good + 2000 + k)
        }
    });
    assert!(
        old.iter()
            .rev()
            .take(10)
            .all(|c| c.flags & command_flags::FAILSAFE != 0),
        "a state 1 s old was used"
    );

    // Phase 4: valid states again: the control law resumes.
    let mut s4 = last_good + 10_000;
    let back = phase(Duration::from_millis(300), &mut || {
        s4 += 1;
        good(s4)
    });
    assert!(
        back.iter()
            .rev()
            .take(50)
            .all(|c| c.flags & command_flags::FAILSAFE == 0),
        "no recovery"
    );

    std::thread::sleep(Duration::from_millis(250));
    let mut rejected = 0;
    while let Ok(Some(h)) = health.receive() {
        if h.payload().node == node_kind::CONTROLLER {
            rejected = rejected.max(h.payload().rejected);
        }
    }
    // About 260 bad samples were sent, all of a kind the controller must reject on sight.
    assert!(
        rejected >= 150,
        "the controller counted only {rejected} rejected states"
    );
    eprintln!(
        "failsafe {detection_ms:.1} ms after the last valid state; {rejected} states rejected"
    );
    let _ = nix::sys::signal::kill(
        nix::unistd::Pid::from_raw(controller.id() as i32),
        nix::sys::signal::Signal::SIGTERM,
    );
    let _ = controller.wait();
}
