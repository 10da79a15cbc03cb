//! `gecko soak` for 30 s (docs/realtime.md's 10-minute figures come from
//! `gecko soak --minutes 10`): the stack runs the looping scenario, the report has every
//! figure, memory does not grow after the warm-up; and a process dying fails the soak.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

/// paper.toml with a 5 s pass, so that 30 s loop the scenario several times.
fn short_pass() -> PathBuf {
    gecko_testkit::fixture("paper-5s.toml")
}

fn soak(config: &Path, minutes: &str, out: &Path) -> Command {
    let mut cmd = Command::new(gecko_testkit::gecko_exe());
    cmd.args(["soak", "--minutes", minutes, "--config"])
        .arg(config)
        .arg("--out")
        .arg(out);
    cmd
}

fn f(v: &serde_json::Value, path: &[&str]) -> f64 {
    path.iter()
        .fold(v, |v, k| &v[*k])
        .as_f64()
        .unwrap_or_else(|| panic!("{} missing in soak.json: {v}", path.join(".")))
}

#[test]
fn a_30_s_soak_loops_the_scenario_and_its_memory_does_not_grow() {
    let dir = gecko_testkit::scratch("soak-30s");
    let config = short_pass();
    let out = soak(&config, "0.5", &dir)
        .output()
        .unwrap_or_else(|e| panic!("{e}"));
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = std::fs::read_to_string(dir.join("soak.json")).unwrap_or_else(|e| panic!("{e}"));
    let r: serde_json::Value = serde_json::from_str(&text).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(r["passed"], true, "{r}");
    assert!(f(&r, &["wall_s"]) >= 29.0, "{r}");
    // 30 s at 1 kHz, generously: the machine is shared.
    assert!(f(&r, &["controller", "ticks"]) > 15_000.0, "{r}");
    assert!(f(&r, &["plant", "steps"]) > 15_000.0, "{r}");
    assert!(f(&r, &["passes"]) >= 3.0, "the scenario did not loop: {r}");
    for p in ["controller", "plant", "soak_process"] {
        for k in ["start_kib", "after_warmup_kib", "end_kib", "max_kib"] {
            assert!(f(&r, &[p, "rss", k]) > 1000.0, "{p}.rss.{k}: {r}");
        }
    }
    for p in ["controller", "plant"] {
        assert!(
            f(&r, &[p, "rss", "growth_after_warmup_kib"]) <= 1024.0,
            "{p} grew: {r}"
        );
    }
    for k in [
        "deadline_misses",
        "stale_state_events",
        "failsafe_ticks",
        "rejected_states",
    ] {
        assert!(f(&r, &["controller", k]) >= 0.0);
    }
    for k in ["stale_command_events", "hold_steps"] {
        assert!(f(&r, &["plant", k]) >= 0.0);
    }
    // Every pass is the paper's scenario again: the joint filter keeps out of the obstacle.
    assert!(
        f(&r, &["truth", "min_h_obst"]) > -0.02,
        "min h_obst over the passes: {r}"
    );
    assert_eq!(r["truth"]["detached"], false);
    assert!(
        stdout.contains("| controller |") && stdout.contains("PASSED"),
        "{stdout}"
    );
    eprintln!("{stdout}");
}

/// The pid of the `gecko plant` whose command line names `prefix`.
fn plant_of(prefix: &str) -> Option<i32> {
    std::fs::read_dir("/proc").ok()?.flatten().find_map(|e| {
        let pid: i32 = e.file_name().to_str()?.parse().ok()?;
        let cmdline = std::fs::read(e.path().join("cmdline")).ok()?;
        let args: Vec<&[u8]> = cmdline.split(|b| *b == 0).collect();
        let is_plant = args.get(1) == Some(&&b"plant"[..]);
        let names = args.contains(&prefix.as_bytes());
        (is_plant && names).then_some(pid)
    })
}

#[test]
fn a_soak_whose_plant_dies_fails() {
    let dir = gecko_testkit::scratch("soak-dies");
    let config = short_pass();
    let child = soak(&config, "0.5", &dir)
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap_or_else(|e| panic!("{e}"));
    let prefix = format!("gecko-soak-{}", child.id());
    let until = Instant::now() + Duration::from_secs(10);
    let pid = loop {
        if let Some(pid) = plant_of(&prefix) {
            break pid;
        }
        assert!(Instant::now() < until, "no plant of {prefix} started");
        std::thread::sleep(Duration::from_millis(50));
    };
    std::thread::sleep(Duration::from_secs(3));
    nix::sys::signal::kill(
        nix::unistd::Pid::from_raw(pid),
        nix::sys::signal::Signal::SIGKILL,
    )
    .unwrap_or_else(|e| panic!("{e}"));
    let out = child.wait_with_output().unwrap_or_else(|e| panic!("{e}"));
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert_eq!(out.status.code(), Some(1), "{stdout}");
    assert!(
        stdout.contains("FAILED: plant exited during the soak"),
        "{stdout}"
    );
}
