//! `gecko record`: a live stack's topics to an MCAP file; `gecko replay`: a recording's state
//! stream through the controller, its commands compared with the recorded ones.
//!
//! The recorder is its own process with its own subscribers (buffers of
//! [`gecko_runtime::MAX_BUFFER`] samples, drained every millisecond): the stack's real-time
//! loops do not know it is there. Its memory is the writer's chunk, whatever the duration.

use std::path::Path;
use std::time::{Duration, Instant};

use anyhow::{Context, Result};

use gecko_config::Scenario;
use gecko_record::{topics, RunRecorder};
use gecko_runtime::{make_node, subscriber, topic, MAX_BUFFER};

/// How often the recorder drains its subscribers.
const DRAIN_EVERY: Duration = Duration::from_millis(1);

/// Records the stack under `prefix` to `out` until SIGINT/SIGTERM or `duration_s`; the file
/// is closed (summary and indexes written) either way. Exit 1 if nothing was received.
pub fn record(prefix: &str, out: &Path, duration_s: Option<f64>) -> Result<std::process::ExitCode> {
    if let Some(d) = duration_s {
        anyhow::ensure!(
            d.is_finite() && d > 0.0,
            "--duration-s must be a positive number of seconds, not {d}"
        );
    }
    if let Some(dir) = out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    }
    gecko_runtime::quiet_iceoryx2();
    let node = make_node("gecko-record")?;
    let rig = format!("{prefix}/rig");
    let states = subscriber::<topic::State>(&node, prefix, MAX_BUFFER)?;
    let commands = subscriber::<topic::Command>(&node, prefix, MAX_BUFFER)?;
    let truths = subscriber::<topic::Truth>(&node, prefix, MAX_BUFFER)?;
    let health = subscriber::<topic::Health>(&node, prefix, MAX_BUFFER)?;
    let links = subscriber::<topic::Link>(&node, prefix, MAX_BUFFER)?;
    let rig_states = subscriber::<topic::State>(&node, &rig, MAX_BUFFER)?;
    let rig_truths = subscriber::<topic::Truth>(&node, &rig, MAX_BUFFER)?;
    let mut w = RunRecorder::create(
        out,
        &[
            ("source", "gecko record"),
            ("prefix", prefix),
            (
                "clock",
                "CLOCK_MONOTONIC: log_time when the recorder took the sample",
            ),
        ],
    )
    .with_context(|| format!("cannot create {}", out.display()))?;
    let err = |e: gecko_runtime::PortError| anyhow::anyhow!(e);
    let drain = |w: &mut RunRecorder| -> Result<()> {
        while let Some(s) = states.receive().map_err(err)? {
            w.write(topics::STATE, s.received_ns, &s.payload);
        }
        while let Some(s) = commands.receive().map_err(err)? {
            w.write(topics::COMMAND, s.received_ns, &s.payload);
        }
        while let Some(s) = truths.receive().map_err(err)? {
            w.write(topics::TRUTH, s.received_ns, &s.payload);
        }
        while let Some(s) = health.receive().map_err(err)? {
            w.write(topics::HEALTH, s.received_ns, &s.payload);
        }
        while let Some(s) = links.receive().map_err(err)? {
            w.write(topics::LINK, s.received_ns, &s.payload);
        }
        while let Some(s) = rig_states.receive().map_err(err)? {
            w.write(topics::RIG_STATE, s.received_ns, &s.payload);
        }
        while let Some(s) = rig_truths.receive().map_err(err)? {
            w.write(topics::RIG_TRUTH, s.received_ns, &s.payload);
        }
        Ok(())
    };
    let started = Instant::now();
    let until = duration_s.map(|d| started + Duration::from_secs_f64(d));
    tracing::info!(prefix, out = %out.display(), "recording (Ctrl-C to stop)");
    let mut last_progress = Instant::now();
    let stopped_by = loop {
        drain(&mut w)?;
        if node.wait(Duration::ZERO).is_err() {
            break "a termination request";
        }
        if until.is_some_and(|u| Instant::now() >= u) {
            break "--duration-s";
        }
        if w.failed() {
            break "a write error";
        }
        if last_progress.elapsed() > Duration::from_secs(1) {
            last_progress = Instant::now();
            eprint!(
                "\r  {:6.1} s, {} messages",
                started.elapsed().as_secs_f64(),
                w.messages()
            );
        }
        std::thread::sleep(DRAIN_EVERY);
    };
    drain(&mut w)?;
    let n = w.messages();
    w.finish()
        .with_context(|| format!("cannot write {}", out.display()))?;
    eprintln!();
    println!(
        "recorded {n} messages of {prefix} in {:.1} s (stopped by {stopped_by}) to {}",
        started.elapsed().as_secs_f64(),
        out.display()
    );
    if n == 0 {
        println!("nothing was received: no stack with prefix {prefix} is running");
        return Ok(std::process::ExitCode::from(1));
    }
    Ok(std::process::ExitCode::SUCCESS)
}

/// Replays `file` through the controller of `scenario`, writes `out/replay.json`; exit 1 if
/// the commands differ.
pub fn replay(
    scenario: &Scenario,
    file: &Path,
    out: &Path,
    tolerance: f64,
) -> Result<std::process::ExitCode> {
    anyhow::ensure!(
        tolerance.is_finite() && tolerance >= 0.0,
        "--tolerance must be a number >= 0, not {tolerance}"
    );
    let streams = gecko_record::reader::read_file(file)
        .with_context(|| format!("cannot replay {}", file.display()))?;
    anyhow::ensure!(
        !streams.commands.is_empty(),
        "cannot replay {}: no messages on /command, nothing to compare the replay with",
        file.display()
    );
    let report =
        gecko_record::replay::replay(scenario, &streams.states, &streams.commands, tolerance)?;
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    let path = out.join("replay.json");
    std::fs::write(&path, serde_json::to_string_pretty(&report)? + "\n")
        .with_context(|| format!("cannot write {}", path.display()))?;
    println!(
        "replayed {} states of {}: {} commands compared, max difference {:e}{}, {} tick(s) differ beyond {:e}",
        report.ticks,
        file.display(),
        report.compared,
        report.max_command_diff,
        report
            .max_command_diff_field
            .as_ref()
            .map(|f| format!(" ({f})"))
            .unwrap_or_default(),
        report.differing_ticks,
        report.tolerance,
    );
    if let Some(d) = &report.first_difference {
        println!(
            "first difference at tick {} (state seq {}, t = {:.3} s): {} recorded {} replayed {}",
            d.tick, d.state_seq, d.sim_time_s, d.field, d.recorded, d.replayed
        );
    }
    if report.unanswered_in_replay > 0 {
        println!(
            "{} recorded state(s) were not answered by the replayed controller (rejected)",
            report.unanswered_in_replay
        );
    }
    println!("wrote {}", path.display());
    Ok(if report.identical {
        std::process::ExitCode::SUCCESS
    } else {
        std::process::ExitCode::from(1)
    })
}
