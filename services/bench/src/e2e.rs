//! `gecko bench e2e`: sensor-to-actuator latency through the running stack: from a state's
//! sample time in the plant to the arrival in the plant of the command that answers it
//! (`gecko plant` and `gecko controller` in real time, over iceoryx2).

use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use gecko_runtime::{make_node, subscriber, topic};

use crate::{row, BenchError, Report};

fn other(e: impl std::fmt::Display) -> BenchError {
    BenchError::Other(e.to_string())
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

/// Runs the stack for `seconds` of real time and measures every command that reaches the plant.
pub fn run(exe: &Path, config: &Path, seconds: f64) -> Result<Report, BenchError> {
    gecko_runtime::quiet_iceoryx2();
    let prefix = format!("gecko-bench-e2e-{}", std::process::id());
    let node = make_node("gecko-bench-e2e").map_err(other)?;
    let big = gecko_runtime::MAX_BUFFER;
    let truths = subscriber::<topic::Truth>(&node, &prefix, big).map_err(other)?;
    let commands = subscriber::<topic::Command>(&node, &prefix, big).map_err(other)?;
    let controller = spawn(exe, "controller", config, &prefix, &[])?;
    let plant = spawn(
        exe,
        "plant",
        config,
        &prefix,
        &["--duration-s".into(), seconds.to_string()],
    )?;
    let mut sent = std::collections::HashMap::new();
    let mut arrivals = Vec::new();
    let mut plant = plant;
    let deadline = Instant::now() + Duration::from_secs_f64(seconds + 10.0);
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
        if matches!(plant.try_wait(), Ok(Some(_))) || Instant::now() > deadline {
            break;
        }
        std::thread::sleep(Duration::from_micros(200));
    }
    stop(plant);
    stop(controller);
    while let Ok(Some(c)) = commands.receive() {
        let c = c.payload;
        sent.insert(c.seq, (c.state_stamp_ns, c.publish_ns));
    }
    let (mut s2c, mut ipc) = (Vec::new(), Vec::new());
    for (seq, recv) in arrivals {
        if let Some((state_stamp, publish)) = sent.get(&seq) {
            s2c.push(recv.saturating_sub(*state_stamp));
            ipc.push(recv.saturating_sub(*publish));
        }
    }
    if s2c.is_empty() {
        return Err(other("no command reached the plant: the stack did not run"));
    }
    let mut report = Report::new("e2e");
    report
        .settings
        .push(("seconds".into(), seconds.to_string()));
    report
        .settings
        .push(("config".into(), config.display().to_string()));
    report.rows.push(row(
        "state sample -> its command at the plant (iceoryx2)",
        s2c,
    ));
    report
        .rows
        .push(row("command publish -> at the plant (iceoryx2)", ipc));
    report.notes.push(
        "The plant polls for commands every 50 us between its 1 ms steps, so arrival is timed to 50 us; \
         state -> command also waits for the controller's next tick (up to one period). The MAVLink hop \
         is measured by `gecko hil` (summary.json `mavlink_state_to_command_us`)."
            .into(),
    );
    Ok(report)
}
