//! `gecko bench e2e`: sensor-to-actuator latency through the running stack, clocked against
//! state-triggered, in one run: from a state's sample time in the plant to the arrival in
//! the plant of the command that answers it (`gecko plant` and `gecko controller` in real
//! time, over iceoryx2), and the CPU each process used.
//!
//! * `clocked`: the controller ticks on its own 1 ms clock with the newest state, and no
//!   process spins (`[realtime] trigger = "clock"`, `spin_us = 0`): a state waits up to a
//!   period for its tick, and the plant's 50 us polls time the command's arrival. How long
//!   it waits is the phase of the controller's clock against the plant's steps, which each
//!   start draws: the mode's run is [`CLOCKED_STARTS`] fresh starts, pooled.
//! * `state-triggered`: the controller answers each state as it arrives, and both processes
//!   poll without sleeping around the input they expect (`trigger = "state"`, the config's
//!   `spin_us`).
//!
//! * `state-triggered, pinned`: as `state-triggered`, with the deployment's scheduling (the
//!   systemd units): the plant on CPU 0 at SCHED_FIFO 70, the controller on CPU 1 at
//!   SCHED_FIFO 80, both with mlockall. Where the kernel refuses FIFO (no CAP_SYS_NICE) the
//!   row is still measured and a note says it ran on the default scheduler.
//!
//! Each mode runs the scenario's config with only those keys changed (a config of the run's
//! own per process that extends it). A mode whose stack ran but delivered fewer than half the commands
//! it should (a loaded machine) keeps what it measured: its row is marked `(disturbed)` and
//! a note says why.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use gecko_runtime::{make_node, subscriber, topic};

use crate::{clock_ticks_per_second, row, steal_seconds, BenchError, Report, DISTURBED_SUFFIX};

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
    /// State-triggered, each process on its own core at SCHED_FIFO, as deployed.
    Pinned,
}

/// The two processes of the stack.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Role {
    Controller,
    Plant,
}

impl Role {
    fn name(self) -> &'static str {
        match self {
            Role::Controller => "controller",
            Role::Plant => "plant",
        }
    }

    /// The process's CPU and SCHED_FIFO priority as deployed (configs/deploy/*.toml and the
    /// systemd units; both with mlockall).
    fn deployed(self) -> (usize, u8) {
        match self {
            Role::Controller => (1, 80),
            Role::Plant => (0, 70),
        }
    }
}

impl Mode {
    /// The row's name.
    pub fn name(self) -> &'static str {
        match self {
            Mode::Clocked => "clocked",
            Mode::StateTriggered => "state-triggered",
            Mode::Pinned => "state-triggered, pinned",
        }
    }

    /// The `[realtime]` keys this mode sets over the scenario's config for one process.
    fn realtime_toml(self, role: Role) -> String {
        match self {
            Mode::Clocked => "trigger = \"clock\"\nspin_us = 0.0\n".into(),
            Mode::StateTriggered => "trigger = \"state\"\n".into(),
            Mode::Pinned => {
                let (cpu, priority) = role.deployed();
                format!(
                    "trigger = \"state\"\ncpu = {cpu}\nsched_fifo_priority = {priority}\nmlockall = true\n"
                )
            }
        }
    }

    /// A file name for the mode's derived configs.
    fn slug(self) -> &'static str {
        match self {
            Mode::Clocked => "clocked",
            Mode::StateTriggered => "state-triggered",
            Mode::Pinned => "pinned",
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

/// What one mode measured.
struct Measured {
    state_to_command_ns: Vec<u64>,
    publish_to_plant_ns: Vec<u64>,
    controller_cpu: f64,
    plant_cpu: f64,
    /// The hypervisor's steal over the run, as a share of all the machine's CPU time.
    steal: Option<f64>,
    expected: usize,
    /// Whether the controller and the plant ran at SCHED_FIFO.
    fifo: (bool, bool),
    /// The state -> command p50 of each start \[us\].
    start_p50_us: Vec<f64>,
}

/// Whether the main thread of process `pid` runs at SCHED_FIFO.
#[allow(unsafe_code)]
fn is_fifo(pid: u32) -> bool {
    let Ok(pid) = libc::pid_t::try_from(pid) else {
        return false;
    };
    // SAFETY: sched_getscheduler only reads a process's policy; an unknown pid gives -1.
    unsafe { libc::sched_getscheduler(pid) == libc::SCHED_FIFO }
}

/// How many fresh starts the clocked mode's run is split into. Its latency is set by the
/// phase of the controller's clock against the plant's steps, which each start draws anew
/// (uniform over a period): one start measures one phase, from about 0.1 to 1 ms at p50.
pub const CLOCKED_STARTS: usize = 10;

/// The shortest start the clocked mode's run is split into \[s\]: a process's start-up
/// (about 0.1 s) is then a small part of it.
const MIN_START_S: f64 = 2.0;

impl Measured {
    /// Adds another start's measurements.
    fn pool(&mut self, other: Measured, weight: (f64, f64)) {
        let (a, b) = weight;
        self.state_to_command_ns.extend(other.state_to_command_ns);
        self.publish_to_plant_ns.extend(other.publish_to_plant_ns);
        self.controller_cpu = (self.controller_cpu * a + other.controller_cpu * b) / (a + b);
        self.plant_cpu = (self.plant_cpu * a + other.plant_cpu * b) / (a + b);
        self.steal = self
            .steal
            .zip(other.steal)
            .map(|(x, y)| (x * a + y * b) / (a + b));
        self.expected += other.expected;
        self.fifo = (self.fifo.0 && other.fifo.0, self.fifo.1 && other.fifo.1);
        self.start_p50_us.extend(other.start_p50_us);
    }
}

/// What the runs start and where their configs go: the gecko executable, the scenario's
/// config and a directory of the run's own.
#[derive(Clone, Copy)]
struct Setup<'a> {
    exe: &'a Path,
    config: &'a Path,
    dir: &'a Path,
}

/// Runs one mode for `seconds` in all (clocked: in up to [`CLOCKED_STARTS`] starts of at
/// least [`MIN_START_S`]) and measures every command that reaches the plant.
fn measure(setup: Setup, mode: Mode, seconds: f64) -> Result<Measured, BenchError> {
    let starts = if mode == Mode::Clocked {
        ((seconds / MIN_START_S) as usize).clamp(1, CLOCKED_STARTS)
    } else {
        1
    };
    let each = seconds / starts as f64;
    let mut pooled = measure_once(setup, mode, each)?;
    for k in 1..starts {
        let next = measure_once(setup, mode, each)?;
        pooled.pool(next, (k as f64, 1.0));
    }
    Ok(pooled)
}

/// Runs one mode once for `seconds` and measures every command that reaches the plant.
fn measure_once(setup: Setup, mode: Mode, seconds: f64) -> Result<Measured, BenchError> {
    let Setup { exe, config, dir } = setup;
    let derive = |role: Role| -> Result<PathBuf, BenchError> {
        let path = dir.join(format!("{}-{}.toml", mode.slug(), role.name()));
        let text = format!(
            "# gecko bench e2e, mode {}, the {}: the scenario with only these keys changed.\nextends = {:?}\n\n[realtime]\n{}",
            mode.name(),
            role.name(),
            config.display().to_string(),
            mode.realtime_toml(role)
        );
        std::fs::write(&path, text).map_err(|source| BenchError::Write {
            path: path.display().to_string(),
            source,
        })?;
        Ok(path)
    };
    let (controller_cfg, plant_cfg) = (derive(Role::Controller)?, derive(Role::Plant)?);
    let scenario = gecko_config::Scenario::from_file(&controller_cfg).map_err(other)?;
    gecko_config::Scenario::from_file(&plant_cfg).map_err(other)?;
    let prefix = format!("gecko-bench-e2e-{}-{}", std::process::id(), mode.slug());
    let node = make_node("gecko-bench-e2e").map_err(other)?;
    let big = gecko_runtime::MAX_BUFFER;
    let truths = subscriber::<topic::Truth>(&node, &prefix, big).map_err(other)?;
    let commands = subscriber::<topic::Command>(&node, &prefix, big).map_err(other)?;
    let controller = spawn(exe, "controller", &controller_cfg, &prefix, &[])?;
    let mut plant = spawn(
        exe,
        "plant",
        &plant_cfg,
        &prefix,
        &["--duration-s".into(), seconds.to_string()],
    )?;
    let (cpid, ppid) = (controller.id(), plant.id());
    let mut fifo = (false, false);
    let mut fifo_checked = false;
    let mut sent = std::collections::HashMap::new();
    let mut arrivals = Vec::new();
    let started = Instant::now();
    let steal_before = steal_seconds();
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
            if !fifo_checked && started.elapsed() > Duration::from_secs(1) {
                // Each process sets its own scheduling at start; read what it got.
                fifo = (is_fifo(cpid), is_fifo(ppid));
                fifo_checked = true;
            }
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
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get()) as f64;
    let steal = steal_before
        .zip(steal_seconds())
        .map(|(a, b)| (b - a).max(0.0) / (wall * cores));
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
        steal,
        expected: (seconds / scenario.controller.dt_s) as usize,
        fifo,
        start_p50_us: Vec::new(),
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
    m.start_p50_us
        .push(row("", m.state_to_command_ns.iter().copied()).p50_us);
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
    for mode in [Mode::Clocked, Mode::StateTriggered, Mode::Pinned] {
        let setup = Setup {
            exe,
            config: &config,
            dir: dir.path(),
        };
        let m = measure(setup, mode, seconds)?;
        if m.start_p50_us.len() > 1 {
            let lo = m.start_p50_us.iter().copied().fold(f64::INFINITY, f64::min);
            let hi = m.start_p50_us.iter().copied().fold(0.0, f64::max);
            report.notes.push(format!(
                "{}: {} starts of {:.1} s each, pooled (the controller's clock against the \
                 plant's steps has the phase a start draws); p50 of one start from {lo:.0} to \
                 {hi:.0} us",
                mode.name(),
                m.start_p50_us.len(),
                seconds / m.start_p50_us.len() as f64
            ));
        }
        if mode == Mode::Pinned && m.fifo != (true, true) {
            report.notes.push(format!(
                "warning: {} did not run at SCHED_FIFO (controller {}, plant {}): the kernel \
                 refused it (CAP_SYS_NICE?); its row is the default scheduler's, pinned",
                mode.name(),
                m.fifo.0,
                m.fifo.1
            ));
        }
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
            if let Some(steal) = m.steal {
                r.extra
                    .push(("host steal [%]".into(), (steal * 1e4).round() / 100.0));
            }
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
         process over the run's wall time (100 % = one core). Host steal: the CPU time the \
         hypervisor gave to others while this machine had work, over all its CPU time (the \
         VM's share of the tail that no setting here removes). The MAVLink hop is measured by \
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

    #[test]
    fn the_pinned_mode_schedules_each_process_as_its_deployment_config_does() {
        let deploy = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs/deploy");
        for role in [Role::Controller, Role::Plant] {
            let file = deploy.join(format!("{}.toml", role.name()));
            let s = gecko_config::Scenario::from_file(&file).unwrap_or_else(|e| panic!("{e}"));
            let (cpu, priority) = role.deployed();
            assert_eq!(
                (
                    s.realtime.cpu,
                    s.realtime.sched_fifo_priority,
                    s.realtime.mlockall
                ),
                (Some(cpu), priority, true),
                "{}",
                file.display()
            );
        }
    }
}
