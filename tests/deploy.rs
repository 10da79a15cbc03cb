//! Deployment: the systemd units verify, the notify protocol (READY=1, WATCHDOG=1, and the
//! pings stop when the loop hangs), and SCHED_FIFO as the process really runs it.

use std::io::Read;
use std::os::unix::net::UnixDatagram;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

fn gecko_path() -> PathBuf {
    gecko_testkit::gecko_exe()
}

fn repo(p: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..").join(p)
}

fn scratch(name: &str) -> gecko_testkit::Scratch {
    gecko_testkit::scratch(&format!("deploy-{name}"))
}

#[test]
fn systemd_units_verify() {
    let dir = scratch("units");
    let exe = gecko_path();
    for unit in [
        "gecko-controller.service",
        "gecko-plant.service",
        "gecko-bridge.service",
        "gecko.target",
    ] {
        // The units name the installed path; verify them against the binary just built.
        let text = std::fs::read_to_string(repo("systemd").join(unit))
            .unwrap_or_else(|e| panic!("{unit}: {e}"));
        std::fs::write(
            dir.join(unit),
            text.replace("/usr/local/bin/gecko", &exe.display().to_string()),
        )
        .unwrap_or_else(|e| panic!("{e}"));
    }
    let o = Command::new("systemd-analyze")
        .arg("verify")
        .args([
            "gecko-controller.service",
            "gecko-plant.service",
            "gecko-bridge.service",
            "gecko.target",
        ])
        .current_dir(&dir)
        .output()
        .unwrap_or_else(|e| {
            panic!("systemd-analyze is missing (tests/install-peers installs it): {e}")
        });
    assert!(
        o.status.success(),
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
}

fn recv_within(sock: &UnixDatagram, t: Duration) -> Option<String> {
    sock.set_read_timeout(Some(t)).ok()?;
    let mut buf = [0u8; 256];
    let n = sock.recv(&mut buf).ok()?;
    Some(String::from_utf8_lossy(&buf[..n]).into_owned())
}

#[test]
fn controller_speaks_sd_notify_and_its_pings_stop_when_the_loop_hangs() {
    let dir = scratch("notify");
    let path = dir.join("notify.sock");
    let sock = UnixDatagram::bind(&path).unwrap_or_else(|e| panic!("{e}"));
    let mut child = gecko_testkit::KillOnDrop(
        Command::new(gecko_path())
            .args(["controller", "--fault-hang-after-ticks", "400", "--prefix"])
            .arg(format!("gecko-test-{}-notify", std::process::id()))
            .arg("--config")
            .arg(gecko_testkit::config_path("paper.toml"))
            .env("NOTIFY_SOCKET", &path)
            .env("WATCHDOG_USEC", "100000")
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap_or_else(|e| panic!("{e}")),
    );
    assert_eq!(
        recv_within(&sock, Duration::from_secs(10)).as_deref(),
        Some("READY=1")
    );
    // Pings every half watchdog period (50 ms) while the loop runs (400 ticks = 0.4 s).
    let mut pings = 0;
    let started = Instant::now();
    let mut last_ping = Instant::now();
    while started.elapsed() < Duration::from_secs(3) {
        match recv_within(&sock, Duration::from_millis(600)) {
            Some(m) if m == "WATCHDOG=1" => {
                pings += 1;
                last_ping = Instant::now();
            }
            Some(other) => panic!("unexpected notification {other:?}"),
            None => break,
        }
    }
    assert!(pings >= 3, "only {pings} watchdog pings before the hang");
    // The loop hung: no ping for 600 ms (systemd, with WatchdogSec=100ms, would have killed it).
    assert!(last_ping.elapsed() >= Duration::from_millis(500));
    assert!(
        child.try_wait().unwrap_or(None).is_none(),
        "the hung controller should still be there"
    );
    drop(child);
}

/// The scheduling policy of a process, from /proc/<pid>/stat (field 41).
fn policy_of(pid: u32) -> Option<u32> {
    let mut s = String::new();
    std::fs::File::open(format!("/proc/{pid}/stat"))
        .ok()?
        .read_to_string(&mut s)
        .ok()?;
    let after_comm = &s[s.rfind(')')? + 2..];
    after_comm.split(' ').nth(38)?.parse().ok()
}

fn with_realtime(config: &Path, dir: &Path, priority: u8) -> PathBuf {
    gecko_testkit::extending(
        dir,
        "fifo.toml",
        config,
        &format!("[realtime]\nsched_fifo_priority = {priority}"),
    )
}

#[test]
fn controller_runs_with_the_scheduling_policy_its_config_asks_for() {
    let dir = scratch("fifo");
    let config = with_realtime(&gecko_testkit::config_path("paper.toml"), &dir, 50);
    let log = dir.join("stderr.log");
    let mut child = Command::new(gecko_path())
        .args(["controller", "--prefix"])
        .arg(format!("gecko-test-{}-fifo", std::process::id()))
        .arg("--config")
        .arg(&config)
        .stdout(Stdio::null())
        .stderr(std::fs::File::create(&log).unwrap_or_else(|e| panic!("{e}")))
        .spawn()
        .unwrap_or_else(|e| panic!("{e}"));
    std::thread::sleep(Duration::from_millis(700));
    let policy = policy_of(child.id());
    let _ = nix::sys::signal::kill(
        nix::unistd::Pid::from_raw(child.id() as i32),
        nix::sys::signal::Signal::SIGTERM,
    );
    let _ = child.wait();
    let stderr = std::fs::read_to_string(&log).unwrap_or_default();
    // SCHED_FIFO is 1; where the machine refuses it, the process must say so and run anyway.
    if policy != Some(1) {
        assert!(
            stderr.contains("real-time setting refused"),
            "policy {policy:?} and no warning:\n{stderr}"
        );
    }
    assert!(
        stderr.contains("SCHED_FIFO") || stderr.contains("refused"),
        "{stderr}"
    );
}
