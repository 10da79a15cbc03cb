//! The real-time stack through the real binaries: `gecko run`, `gecko controller`,
//! `gecko plant`, talking over iceoryx2. Each test uses its own service prefix, so they run
//! side by side.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use gecko_msgs::TruthSample;
use gecko_runtime::{make_node, now_ns, open_topic, subscriber, topic};

use gecko_testkit::{prefix, scratch};

fn gecko() -> Command {
    Command::new(gecko_testkit::gecko_exe())
}

fn run_ok(cmd: &mut Command) -> String {
    let o = cmd.output().unwrap_or_else(|e| panic!("{e}"));
    let out = String::from_utf8_lossy(&o.stdout).into_owned();
    assert!(
        o.status.success(),
        "{cmd:?} failed ({:?}):\n{out}\n{}",
        o.status,
        String::from_utf8_lossy(&o.stderr)
    );
    out
}

fn read_trace(path: &Path) -> Vec<Vec<f64>> {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    text.lines()
        .skip(1)
        .map(|l| {
            l.split(',')
                .take(13)
                .map(|v| v.parse::<f64>().unwrap_or(f64::NAN))
                .collect()
        })
        .collect()
}

fn summary(dir: &Path) -> serde_json::Value {
    let text = std::fs::read_to_string(dir.join("summary.json")).unwrap_or_else(|e| panic!("{e}"));
    serde_json::from_str(&text).unwrap_or_else(|e| panic!("{e}"))
}

/// Runs `config` (a path) with `gecko sim` and `gecko run --lockstep` (with `extra`
/// arguments on both) and asserts the traces agree to 1e-9 row by row, `rows` of them.
/// Returns the scratch directory and the prefix.
fn lockstep_matches_sim(
    name: &str,
    config: &Path,
    extra: &[&str],
    rows: Option<usize>,
) -> (gecko_testkit::Scratch, String) {
    let dir = scratch(name);
    run_ok(
        gecko()
            .args(["sim", "--no-plots", "--config"])
            .arg(config)
            .args(extra)
            .arg("--out")
            .arg(dir.join("sim")),
    );
    let p = prefix(name);
    run_ok(
        gecko()
            .args([
                "run",
                "--lockstep",
                "--no-plots",
                "--prefix",
                &p,
                "--config",
            ])
            .arg(config)
            .args(extra)
            .arg("--out")
            .arg(dir.join("run")),
    );
    let (sim, run) = (
        read_trace(&dir.join("sim/trace.csv")),
        read_trace(&dir.join("run/trace.csv")),
    );
    if let Some(n) = rows {
        assert_eq!(sim.len(), n);
    }
    assert_eq!(run.len(), sim.len(), "every step recorded");
    // Columns: t, y, z, yd, zd, y', z', beta, gamma, beta', gamma', V, slide speed.
    let worst = sim
        .iter()
        .zip(&run)
        .flat_map(|(a, b)| a.iter().zip(b).map(|(x, y)| (x - y).abs()))
        .fold(0.0, f64::max);
    assert!(worst <= 1e-9, "largest state difference {worst}");
    (dir, p)
}

#[test]
fn lockstep_run_with_the_planner_gives_the_same_trajectory_as_sim() {
    // The plan is made on the controller's worker thread and adopted at a fixed tick: the
    // process run is as deterministic as the in-process one (switchbacks, reversals).
    let config = gecko_testkit::config_path("switchback.toml");
    let (dir, _p) = lockstep_matches_sim("planned", &config, &[], Some(20_000));
    let (sim, run) = (summary(&dir.join("sim")), summary(&dir.join("run")));
    assert_eq!(sim["goal_reached"], true, "{sim}");
    assert_eq!(run["goal_reached"], true, "{run}");
    assert_eq!(run["planner"], true);
}

#[test]
fn a_run_goes_on_past_its_duration_until_the_goal_and_stops_there() {
    // sim.duration_s = 10, the goal is reached at about 11.2 s: both the in-process run and
    // the processes go on to it and end on the same step.
    let config = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("fixtures/late-goal.toml");
    let (dir, _p) = lockstep_matches_sim("late", &config, &[], None);
    let s = summary(&dir.join("run"));
    assert_eq!(s["goal_reached"], true, "{s}");
    let t = s["duration_s"].as_f64().unwrap_or(0.0);
    assert!(t > 10.5 && t < 20.0, "ran {t} s");
}

#[test]
fn lockstep_run_gives_the_same_trajectory_as_sim() {
    let (dir, p) = lockstep_matches_sim(
        "lockstep",
        &gecko_testkit::config_path("paper.toml"),
        &[],
        Some(20_000),
    );
    let s = summary(&dir.join("run"));
    for key in ["state_to_command_us", "command_ipc_us", "tick_lateness_us"] {
        for q in ["p50", "p99", "p999", "max"] {
            assert!(
                s["latency"][key][q].is_number(),
                "latency.{key}.{q} missing: {}",
                s["latency"]
            );
        }
    }
    for key in [
        "deadline_misses",
        "stale_state_events",
        "stale_command_events",
        "failsafe_ticks",
    ] {
        assert!(s["latency"][key].is_u64(), "latency.{key} missing");
    }
    // A clean stop leaves no service of this stack behind.
    let services = std::fs::read_dir("/tmp/iceoryx2/services")
        .map(|d| d.flatten().collect::<Vec<_>>())
        .unwrap_or_default();
    for e in services {
        let text = std::fs::read_to_string(e.path()).unwrap_or_default();
        assert!(
            !text.contains(&p),
            "{} of {p} left after a clean stop",
            e.path().display()
        );
    }
}

#[test]
fn real_time_run_passes_the_safety_checks_and_reports_latency() {
    let dir = scratch("realtime");
    let p = prefix("realtime");
    let out = run_ok(
        gecko()
            .args(["run", "--no-plots", "--prefix", &p, "--config"])
            .arg(gecko_testkit::config_path("paper.toml"))
            .arg("--out")
            .arg(&dir),
    );
    let s = summary(&dir);
    assert!(s["min_h_obst"].as_f64().is_some_and(|v| v >= 0.0), "{out}");
    assert!(s["min_h_slip"].as_f64().is_some_and(|v| v >= 0.0), "{out}");
    assert_eq!(s["slip_distance_m"].as_f64(), Some(0.0));
    assert!(
        s["final_tracking_error_m"]
            .as_f64()
            .is_some_and(|v| v < 0.05),
        "{out}"
    );
    let l = &s["latency"];
    assert!(
        l["state_to_command_us"]["n"]
            .as_u64()
            .is_some_and(|n| n > 10_000),
        "{l}"
    );
    assert!(l["tick_lateness_us"]["p50"]
        .as_f64()
        .is_some_and(|v| v >= 0.0));
}

fn spawn(role: &str, config: &Path, p: &str) -> Child {
    gecko()
        .args([role, "--prefix", p, "--config"])
        .arg(config)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap_or_else(|e| panic!("{e}"))
}

fn stop(mut c: Child) {
    gecko_runtime::process::terminate(&mut c, Duration::from_secs(5));
}

#[test]
fn sigkill_of_the_controller_makes_the_plant_hold_and_a_new_controller_takes_over() {
    let config = gecko_testkit::fixture("paper-60s.toml");
    let p = prefix("sigkill");
    gecko_runtime::quiet_iceoryx2();
    let node = make_node("gecko-test-observer").unwrap_or_else(|e| panic!("{e}"));
    let truths = subscriber::<topic::Truth>(&node, &p, 4096).unwrap_or_else(|e| panic!("{e}"));
    let states = subscriber::<topic::State>(&node, &p, 4096).unwrap_or_else(|e| panic!("{e}"));
    let _commands = open_topic::<topic::Command>(&node, &p).unwrap_or_else(|e| panic!("{e}"));

    let controller = spawn("controller", &config, &p);
    let plant = spawn("plant", &config, &p);
    let stamps = std::cell::RefCell::new(std::collections::HashMap::new());
    // Wait until the plant follows the controller.
    let poll =
        |until: Instant, pred: &mut dyn FnMut(&TruthSample) -> bool| -> Option<TruthSample> {
            while Instant::now() < until {
                while let Ok(Some(s)) = states.receive() {
                    stamps
                        .borrow_mut()
                        .insert(s.payload.seq, s.payload.stamp_ns);
                }
                while let Ok(Some(t)) = truths.receive() {
                    if pred(&t.payload) {
                        return Some(t.payload);
                    }
                }
                std::thread::sleep(Duration::from_micros(200));
            }
            None
        };
    let following = poll(Instant::now() + Duration::from_secs(10), &mut |t| {
        t.seq > 1500 && t.holding == 0
    });
    assert!(
        following.is_some(),
        "the plant never followed the controller"
    );
    // `gecko status` sees both processes of this stack, and only this stack's.
    let status = run_ok(gecko().args(["status", "--wait-s", "0.5", "--prefix", &p]));
    assert!(
        status.contains("controller") && status.contains("plant") && status.contains("running"),
        "{status}"
    );
    let other = gecko()
        .args(["status", "--wait-s", "0.3", "--prefix", &prefix("nobody")])
        .output()
        .unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(
        other.status.code(),
        Some(1),
        "{}",
        String::from_utf8_lossy(&other.stdout)
    );
    let mut controller = controller;
    controller.kill().unwrap_or_else(|e| panic!("{e}"));
    let killed_ns = now_ns();
    let _ = controller.wait();
    let hold = poll(Instant::now() + Duration::from_secs(2), &mut |t| {
        t.holding != 0
    })
    .unwrap_or_else(|| panic!("the plant never held after the controller died"));
    let hold_stamp = stamps.borrow().get(&hold.seq).copied().unwrap_or(u64::MAX);
    let detection_ms = hold_stamp.saturating_sub(killed_ns) as f64 / 1e6;
    // The exact tick is the loopback node's unit test; across processes on a shared machine
    // only a generous bound holds (a process can be descheduled for 0.1 s).
    assert!(
        detection_ms <= 250.0,
        "stale commands detected {detection_ms:.2} ms after the kill"
    );

    // A new controller cleans the dead node's resources, reopens the services and takes over.
    let second = spawn("controller", &config, &p);
    let resumed = poll(Instant::now() + Duration::from_secs(10), &mut |t| {
        t.seq > hold.seq && t.holding == 0
    });
    assert!(resumed.is_some(), "the new controller did not take over");
    stop(second);
    stop(plant);
    eprintln!("stale commands detected {detection_ms:.2} ms after SIGKILL");
}

#[test]
fn two_stacks_with_different_prefixes_do_not_cross() {
    let dir = scratch("two");
    let config = gecko_testkit::config_path("paper.toml");
    let mut runs = Vec::new();
    for filter in ["joint", "paper"] {
        let p = prefix(&format!("two-{filter}"));
        let child = gecko()
            .args([
                "run",
                "--lockstep",
                "--no-plots",
                "--filter",
                filter,
                "--prefix",
                &p,
                "--config",
            ])
            .arg(&config)
            .arg("--out")
            .arg(dir.join(filter))
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap_or_else(|e| panic!("{e}"));
        runs.push(child);
    }
    for mut c in runs {
        assert!(c.wait().unwrap_or_else(|e| panic!("{e}")).success());
    }
    for filter in ["joint", "paper"] {
        run_ok(
            gecko()
                .args(["sim", "--no-plots", "--filter", filter, "--config"])
                .arg(&config)
                .arg("--out")
                .arg(dir.join(format!("sim-{filter}"))),
        );
        let (a, b) = (
            summary(&dir.join(filter)),
            summary(&dir.join(format!("sim-{filter}"))),
        );
        assert_eq!(a["filter"], filter);
        for key in [
            "min_h_obst",
            "min_h_slip",
            "final_tracking_error_m",
            "peak_thrust_n",
        ] {
            let (x, y) = (
                a[key].as_f64().unwrap_or(f64::NAN),
                b[key].as_f64().unwrap_or(f64::NAN),
            );
            assert!((x - y).abs() <= 1e-9, "{filter} {key}: run {x} vs sim {y}");
        }
    }
}

#[test]
fn ctrl_c_stops_gecko_run_cleanly_and_keeps_what_it_recorded() {
    let dir = scratch("sigint");
    let p = prefix("sigint");
    let mut run = gecko()
        .args(["run", "--no-plots", "--prefix", &p, "--config"])
        .arg(gecko_testkit::config_path("paper.toml"))
        .arg("--out")
        .arg(&dir)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap_or_else(|e| panic!("{e}"));
    std::thread::sleep(Duration::from_millis(2500));
    nix::sys::signal::kill(
        nix::unistd::Pid::from_raw(run.id() as i32),
        nix::sys::signal::Signal::SIGINT,
    )
    .unwrap_or_else(|e| panic!("{e}"));
    let until = Instant::now() + Duration::from_secs(15);
    let status = loop {
        if let Some(s) = run.try_wait().unwrap_or(None) {
            break s;
        }
        assert!(Instant::now() < until, "gecko run did not stop on SIGINT");
        std::thread::sleep(Duration::from_millis(20));
    };
    assert!(
        status.code().is_some(),
        "killed by a signal instead of stopping: {status:?}"
    );
    let rows = read_trace(&dir.join("trace.csv")).len();
    assert!(
        rows > 500 && rows < 20_000,
        "{rows} rows recorded before the interrupt"
    );
    // run.mcap was closed too: a complete file with at least the states of those rows.
    let mcap = gecko_record::reader::read_file(&dir.join("run.mcap")).unwrap();
    assert!(
        mcap.states.len() >= rows,
        "{} states, {rows} rows",
        mcap.states.len()
    );
    let services = std::fs::read_dir("/tmp/iceoryx2/services")
        .map(|d| d.flatten().collect::<Vec<_>>())
        .unwrap_or_default();
    for e in services {
        assert!(
            !std::fs::read_to_string(e.path())
                .unwrap_or_default()
                .contains(&p),
            "{} left behind",
            e.path().display()
        );
    }
}
