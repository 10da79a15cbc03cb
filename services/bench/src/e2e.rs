//! `gecko bench e2e`: sensor-to-actuator latency through the running stack, clocked against
//! state-triggered, in one run: from a state's sample time in the plant to the arrival in
//! the plant of the command that answers it (`gecko plant` and `gecko controller` in real
//! time, over iceoryx2), and the CPU each process used.
//!
//! * `clocked`: the controller ticks on its own 1 ms clock with the newest state, and no
//!   process spins (`[realtime] trigger = "clock"`, `spin_us = 0`): a state waits up to a
//!   period for its tick, and the plant's 50 us polls time the command's arrival.
//! * `state-triggered`: the controller answers each state as it arrives, and both processes
//!   poll without sleeping around the input they expect (`trigger = "state"`, the config's
//!   `spin_us`).
//!
//! Each mode runs the scenario's config with only those keys changed (a config of the run's
//! own that extends it). A mode whose stack ran but delivered fewer than half the commands
//! it should (a loaded machine) keeps what it measured: its row is marked `(disturbed)` and
//! a note says why.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use gecko_runtime::{make_node, subscriber, topic};

use crate::{row, BenchError, Report, DISTURBED_SUFFIX};

fn other(e: impl std::fmt::Display) -> BenchError {
    BenchError::Other(e.to_string())
}

/// One mode of the stack.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mode {
    /// The controller ticks on its clock; nothing spins.
    Clocked,
    /// The controller answers each state; the processes spin around expected inputs.
    StateTriggered,
}

impl Mode {
    /// The row's name.
    pub fn name(self) -> &'static str {
        match self {
            Mode::Clocked => "clocked",
            Mode::StateTriggered => "state-triggered",
        }
    }

    /// The `[realtime]` keys this mode sets over the scenario's config.
    fn realtime_toml(self) -> &'static str {
        match self {
            Mode::Clocked => "trigger = \"clock\"\nspin_us = 0.0\n",
            Mode::StateTriggered => "trigger = \"state\"\n",
        }
    }
}

fn spawn(
    exe: &Path,
    role: &str,
    config: &Path,
    prefix: &str,
    extra: &[String],
) -> Result<Child, BenchError> {
    Command::new(exe)
        .args([role, "--prefix", prefix, "--config"])
        .arg(config)
        .args(extra)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .map_err(|e| other(format!("cannot start gecko {role}: {e}")))
}

fn stop(mut c: Child) {
    gecko_runtime::process::terminate(&mut c, Duration::from_secs(3));
}

/// CPU time a process has used so far (user + system) \[s\], from /proc/PID/stat.
pub fn cpu_seconds(pid: u32) -> Option<f64> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    cpu_seconds_of(&stat, clock_ticks_per_second())
}

/// utime + stime of a /proc/PID/stat line \[s\]; the fields after the command, which is in
/// parentheses and may hold spaces.
fn cpu_seconds_of(stat: &str, ticks_per_s: f64) -> Option<f64> {
    let after = &stat[stat.rfind(')')? + 1..];
    let mut fields = after.split_whitespace();
    // After the command: state (3), then fields 4.., utime is field 14 and stime 15.
    let utime: f64 = fields.nth(11)?.parse().ok()?;
    let stime: f64 = fields.next()?.parse().ok()?;
    Some((utime + stime) / ticks_per_s)
}

#[allow(unsafe_code)]
fn clock_ticks_per_second() -> f64 {
    // SAFETY: sysconf only reads a system constant.
    let t = unsafe { libc::sysconf(libc::_SC_CLK_TCK) };
    if t > 0 {
        t as f64
    } else {
        100.0
    }
}

/// What one mode measured.
struct Measured {
    state_to_command_ns: Vec<u64>,
    publish_to_plant_ns: Vec<u64>,
    controller_cpu: f64,
    plant_cpu: f64,
    expected: usize,
}

/// Runs one mode for `seconds` and measures every command that reaches the plant.
fn measure(
    exe: &Path,
    config: &Path,
    mode: Mode,
    seconds: f64,
    dir: &Path,
) -> Result<Measured, BenchError> {
    let derived: PathBuf = dir.join(format!("{}.toml", mode.name()));
    let text = format!(
        "# gecko bench e2e, mode {}: the scenario with only these keys changed.\nextends = {:?}\n\n[realtime]\n{}",
        mode.name(),
        config.display().to_string(),
        mode.realtime_toml()
    );
    std::fs::write(&derived, text).map_err(|source| BenchError::Write {
        path: derived.display().to_string(),
        source,
    })?;
    let scenario = gecko_config::Scenario::from_file(&derived).map_err(other)?;
    let prefix = format!("gecko-bench-e2e-{}-{}", std::process::id(), mode.name());
    let node = make_node("gecko-bench-e2e").map_err(other)?;
    let big = gecko_runtime::MAX_BUFFER;
    let truths = subscriber::<topic::Truth>(&node, &prefix, big).map_err(other)?;
    let commands = subscriber::<topic::Command>(&node, &prefix, big).map_err(other)?;
    let controller = spawn(exe, "controller", &derived, &prefix, &[])?;
    let mut plant = spawn(
        exe,
        "plant",
        &derived,
        &prefix,
        &["--duration-s".into(), seconds.to_string()],
    )?;
    let (cpid, ppid) = (controller.id(), plant.id());
    let mut sent = std::collections::HashMap::new();
    let mut arrivals = Vec::new();
    let started = Instant::now();
    let deadline = started + Duration::from_secs_f64(seconds + 10.0);
    let (mut cpu_c, mut cpu_p) = (0.0, 0.0);
    let mut next_cpu = started;
    loop {
        while let Ok(Some(c)) = commands.receive() {
            let c = c.payload;
            sent.insert(c.seq, (c.state_stamp_ns, c.publish_ns));
        }
        while let Ok(Some(t)) = truths.receive() {
            let t = t.payload;
            if t.command_received_ns > 0 {
                arrivals.push((t.command_seq, t.command_received_ns));
            }
        }
        if Instant::now() >= next_cpu {
            // The last reading before the plant ends counts (a reaped process has no stat).
            cpu_c = cpu_seconds(cpid).unwrap_or(cpu_c);
            cpu_p = cpu_seconds(ppid).unwrap_or(cpu_p);
            next_cpu += Duration::from_millis(100);
        }
        if matches!(plant.try_wait(), Ok(Some(_))) || Instant::now() > deadline {
            break;
        }
        std::thread::sleep(Duration::from_micros(200));
    }
    let wall = started.elapsed().as_secs_f64();
    stop(plant);
    stop(controller);
    while let Ok(Some(c)) = commands.receive() {
        let c = c.payload;
        sent.insert(c.seq, (c.state_stamp_ns, c.publish_ns));
    }
    let mut m = Measured {
        state_to_command_ns: Vec::new(),
        publish_to_plant_ns: Vec::new(),
        controller_cpu: cpu_c / wall,
        plant_cpu: cpu_p / wall,
        expected: (seconds / scenario.controller.dt_s) as usize,
    };
    for (seq, recv) in arrivals {
        if let Some((state_stamp, publish)) = sent.get(&seq) {
            m.state_to_command_ns
                .push(recv.saturating_sub(*state_stamp));
            m.publish_to_plant_ns.push(recv.saturating_sub(*publish));
        }
    }
    if m.state_to_command_ns.is_empty() {
        return Err(other(format!(
            "{}: no command reached the plant: the stack did not run",
            mode.name()
        )));
    }
    Ok(m)
}

/// Runs the stack in both modes, `seconds` of real time each, and reports them side by side.
pub fn run(exe: &Path, config: &Path, seconds: f64) -> Result<Report, BenchError> {
    gecko_runtime::quiet_iceoryx2();
    let config =
        std::fs::canonicalize(config).map_err(|e| other(format!("{}: {e}", config.display())))?;
    let dir = tempfile::tempdir().map_err(other)?;
    let mut report = Report::new("e2e");
    report
        .settings
        .push(("seconds".into(), seconds.to_string()));
    report
        .settings
        .push(("config".into(), config.display().to_string()));
    for mode in [Mode::Clocked, Mode::StateTriggered] {
        let m = measure(exe, &config, mode, seconds, dir.path())?;
        let mut r = row(mode.name(), m.state_to_command_ns.iter().copied());
        let mut ipc = row(
            format!("{}: command publish -> at the plant", mode.name()),
            m.publish_to_plant_ns.iter().copied(),
        );
        for r in [&mut r, &mut ipc] {
            r.extra.push((
                "controller CPU [%]".into(),
                (m.controller_cpu * 1e3).round() / 10.0,
            ));
            r.extra
                .push(("plant CPU [%]".into(), (m.plant_cpu * 1e3).round() / 10.0));
        }
        if m.state_to_command_ns.len() * 2 < m.expected {
            report.notes.push(format!(
                "warning: {} is disturbed: {} of the {} commands expected reached the plant \
                 (a loaded machine?); its percentiles are over those",
                mode.name(),
                m.state_to_command_ns.len(),
                m.expected
            ));
            r.name.push_str(DISTURBED_SUFFIX);
            ipc.name.push_str(DISTURBED_SUFFIX);
        }
        report.rows.push(r);
        report.rows.push(ipc);
    }
    report.ratios_to(Mode::Clocked.name());
    report.notes.push(
        "Rows `clocked` and `state-triggered`: a state's sample time in the plant -> the \
         arrival in the plant of the command that answers it. CPU: user + system time of each \
         process over the run's wall time (100 % = one core). The MAVLink hop is measured by \
         `gecko hil` (summary.json `mavlink_state_to_command_us`)."
            .into(),
    );
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cpu_time_is_read_past_a_command_with_spaces_and_parentheses() {
        // Fields 14 and 15 (utime, stime) are 250 and 50 ticks.
        let stat = "1234 (gecko (a b)) S 1 1234 1234 0 -1 4194560 100 0 0 0 250 50 0 0 20 0 1 0";
        assert_eq!(cpu_seconds_of(stat, 100.0), Some(3.0));
        assert_eq!(cpu_seconds_of("1234 (x) S 1", 100.0), None);
        assert!(cpu_seconds(std::process::id()).is_some_and(|s| s >= 0.0));
    }
}
