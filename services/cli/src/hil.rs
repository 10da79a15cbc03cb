//! `gecko hil`: the paper's scenario with the controller talking MAVLink to a simulated
//! autopilot, the way it will talk to the real one.
//!
//! Starts `gecko-sim-autopilot` (the plant behind a MAVLink link), `gecko-bridge` and
//! `gecko controller` as processes, records the rig's true state and truth
//! (`<prefix>/rig/...`), the controller's commands, the bridge's link health and everyone's
//! health (all of it also to run.mcap as it comes, the bridge's state on `/state`, the rig's
//! on `/rig/state` and `/rig/truth`), and writes what `gecko run` writes plus the MAVLink hop: `mavlink_state_to_command_us`
//! (measured by the sim-autopilot, from a state's send to the receipt of the first command
//! answering it) and the link counters of both ends.
//!
//! Test-only fault injection (hidden flags): SIGKILL the controller or the bridge at a
//! simulated time; the summary's `faults` object says when the other end noticed.

use std::path::{Path, PathBuf};
use std::process::{Child, Command as Process};
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use serde_json::json;

use gecko_config::{LinkAddress, Scenario};
use gecko_msgs::{LinkSample, StateSample};
use gecko_record::{topics, RunRecorder};
use gecko_runtime::{make_node, now_ns, subscriber, topic};

use crate::run::{self, Recording};

/// What `gecko hil` was asked to do.
pub struct HilArgs {
    /// The scenario file with its \[mavlink\] table.
    pub config: PathBuf,
    /// Output directory.
    pub out: PathBuf,
    /// Service-name prefix.
    pub prefix: String,
    /// Filter override, passed to the controller.
    pub filter: Option<&'static str>,
    /// `--planner` for the controller, if given.
    pub planner: Option<&'static str>,
    /// Skip the plots.
    pub no_plots: bool,
    /// SIGKILL the controller at this simulated time \[s\].
    pub kill_controller_at_s: Option<f64>,
    /// SIGKILL the bridge at this simulated time \[s\].
    pub kill_bridge_at_s: Option<f64>,
    /// SIGSTOP the controller for [`PAUSE`] at this simulated time \[s\].
    pub stop_controller_at_s: Option<f64>,
    /// SIGSTOP the bridge for [`PAUSE`] at this simulated time \[s\].
    pub stop_bridge_at_s: Option<f64>,
}

/// How long a stopped (SIGSTOP) process stays stopped before SIGCONT.
pub const PAUSE: Duration = Duration::from_secs(1);

fn signal(child: &Child, sig: nix::sys::signal::Signal) -> Result<()> {
    let pid = nix::unistd::Pid::from_raw(i32::try_from(child.id()).context("pid out of range")?);
    nix::sys::signal::kill(pid, sig).with_context(|| format!("cannot send {sig} to {pid}"))
}

/// A sibling executable of this one (cargo puts every binary of the workspace together).
fn sibling(name: &str) -> Result<PathBuf> {
    let exe = std::env::current_exe().context("cannot find the gecko executable")?;
    let path = exe.with_file_name(name);
    if !path.exists() {
        bail!(
            "{} not found next to {}: build the workspace (cargo build --release --workspace)",
            path.display(),
            exe.display()
        );
    }
    Ok(path)
}

fn spawn(exe: &Path, args: &[&std::ffi::OsStr]) -> Result<Child> {
    Process::new(exe)
        .args(args)
        .spawn()
        .with_context(|| format!("cannot start {}", exe.display()))
}

/// HIL signs like the drone, with a key of this user's that is never committed: a missing
/// key file is made here with `gecko keygen`'s code (mode 0600, never overwriting one), so
/// that a fresh clone runs with no manual step. Both ends read it; they keep their signing
/// timestamps beside it, so a replay across runs is refused too. (A deployment never makes
/// its key: gecko-bridge refuses to start without one.)
fn make_hil_key(m: &gecko_config::MavlinkParams) -> Result<()> {
    let Some(key) = &m.signing_key_file else {
        return Ok(());
    };
    if std::fs::symlink_metadata(key).is_ok() {
        return Ok(());
    }
    match gecko_mavlink::keygen(key) {
        Ok(()) => {
            tracing::info!(key = %key.display(), "made a fresh HIL signing key");
            Ok(())
        }
        // Another run made it in the meantime: theirs is as good.
        Err(_) if key.exists() => Ok(()),
        Err(e) => Err(e).context("gecko hil signs its link and could not make the key"),
    }
}

/// What the recorder kept, besides a [`Recording`].
struct HilRecording {
    /// The controller's view: the bridge's state samples.
    bridge_states: Vec<StateSample>,
    /// The rig's true states, by autopilot step.
    rig: Recording,
    /// The bridge's link health.
    links: Vec<LinkSample>,
    /// When a fault was injected \[ns\], by name.
    killed: Vec<(&'static str, u64, f64)>,
}

/// Runs the HIL stack and writes its outputs; returns the summary and whether it is safe.
pub fn run(args: &HilArgs, scenario: &Scenario) -> Result<gecko_sim::Summary> {
    let m = scenario.mavlink.as_ref().with_context(|| {
        format!(
            "{}: no [mavlink] table; gecko hil needs one (see configs/hil-udp.toml)",
            args.config.display()
        )
    })?;
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("cannot create {}", args.out.display()))?;
    make_hil_key(m)?;
    let autopilot_exe = sibling("gecko-sim-autopilot")?;
    let bridge_exe = sibling("gecko-bridge")?;
    let gecko_exe = std::env::current_exe().context("cannot find the gecko executable")?;
    let report_path = args.out.join("autopilot.json");
    let _ = std::fs::remove_file(&report_path);

    gecko_runtime::quiet_iceoryx2();
    let node = make_node("gecko-hil")?;
    let big = gecko_runtime::MAX_BUFFER;
    let rig_prefix = format!("{}/rig", args.prefix);
    let p = args.prefix.as_str();
    let states = subscriber::<topic::State>(&node, p, big)?;
    let commands = subscriber::<topic::Command>(&node, p, big)?;
    let health = subscriber::<topic::Health>(&node, p, big)?;
    let links = subscriber::<topic::Link>(&node, p, big)?;
    let rig_states = subscriber::<topic::State>(&node, &rig_prefix, big)?;
    let rig_truths = subscriber::<topic::Truth>(&node, &rig_prefix, big)?;

    let mcap_path = args.out.join("run.mcap");
    let mut mcap = run::open_mcap(&mcap_path, "gecko hil", scenario)?;

    let config = args.config.as_os_str();
    let prefix = std::ffi::OsStr::new(p);
    let mut autopilot = spawn(
        &autopilot_exe,
        &[
            "--config".as_ref(),
            config,
            "--prefix".as_ref(),
            prefix,
            "--report".as_ref(),
            report_path.as_os_str(),
        ],
    )?;
    // The bridge opens the autopilot's pseudo-terminal as its serial port: wait for it.
    if let Some(LinkAddress::Pty(path)) = &m.autopilot_link {
        let t0 = Instant::now();
        while !path.exists() {
            if let Some(status) = autopilot.try_wait()? {
                bail!("the sim-autopilot exited before its pty was ready: {status}");
            }
            if t0.elapsed() > Duration::from_secs(10) {
                run::terminate(&mut autopilot, "sim-autopilot");
                bail!(
                    "the sim-autopilot's pty {} did not appear in 10 s",
                    path.display()
                );
            }
            std::thread::sleep(Duration::from_millis(5));
        }
    }
    let mut bridge = spawn(
        &bridge_exe,
        &["--config".as_ref(), config, "--prefix".as_ref(), prefix],
    )?;
    let mut controller_args: Vec<&std::ffi::OsStr> = vec![
        "controller".as_ref(),
        "--config".as_ref(),
        config,
        "--prefix".as_ref(),
        prefix,
    ];
    if let Some(f) = args.filter {
        controller_args.push("--filter".as_ref());
        controller_args.push(std::ffi::OsStr::new(f));
    }
    if let Some(p) = args.planner {
        controller_args.push("--planner".as_ref());
        controller_args.push(std::ffi::OsStr::new(p));
    }
    let mut controller = spawn(&gecko_exe, &controller_args)?;

    let steps = (scenario.duration_s / scenario.controller.dt_s).round() as usize;
    let mut rec = HilRecording {
        bridge_states: Vec::with_capacity(steps + 16),
        rig: Recording {
            states: Vec::with_capacity(steps + 1),
            commands: Vec::with_capacity(steps + 16),
            truths: Vec::with_capacity(steps),
            health: Vec::new(),
            mcap_error: None,
        },
        links: Vec::new(),
        killed: Vec::new(),
    };
    let err = |e: gecko_runtime::PortError| anyhow::anyhow!(e);
    let drain = |rec: &mut HilRecording, mcap: &mut RunRecorder| -> Result<()> {
        while let Some(s) = states.receive().map_err(err)? {
            mcap.write(topics::STATE, s.received_ns, &s.payload);
            rec.bridge_states.push(s.payload);
        }
        while let Some(s) = commands.receive().map_err(err)? {
            mcap.write(topics::COMMAND, s.received_ns, &s.payload);
            rec.rig.commands.push(s.payload);
        }
        while let Some(s) = health.receive().map_err(err)? {
            mcap.write(topics::HEALTH, s.received_ns, &s.payload);
            rec.rig.health.push(s.payload);
        }
        while let Some(s) = links.receive().map_err(err)? {
            mcap.write(topics::LINK, s.received_ns, &s.payload);
            rec.links.push(s.payload);
        }
        while let Some(s) = rig_states.receive().map_err(err)? {
            mcap.write(topics::RIG_STATE, s.received_ns, &s.payload);
            rec.rig.states.push(s.payload);
        }
        while let Some(s) = rig_truths.receive().map_err(err)? {
            mcap.write(topics::RIG_TRUTH, s.received_ns, &s.payload);
            rec.rig.truths.push(s.payload);
        }
        Ok(())
    };
    let stop_all = |a: &mut Child, b: &mut Child, c: &mut Child| {
        run::terminate(c, "controller");
        run::terminate(b, "bridge");
        run::terminate(a, "sim-autopilot");
    };
    let started = Instant::now();
    let mut last_progress = Instant::now();
    let (mut controller_dead, mut bridge_dead) = (false, false);
    // (name, resume at) of a stopped process.
    let mut paused: Option<(&'static str, Instant)> = None;
    let (mut controller_stopped, mut bridge_stopped) = (false, false);
    loop {
        drain(&mut rec, &mut mcap)?;
        if node.wait(Duration::ZERO).is_err() {
            eprintln!();
            tracing::warn!("interrupted: stopping the stack");
            break;
        }
        if let Some(status) = autopilot.try_wait()? {
            if status.code() == Some(2) {
                stop_all(&mut autopilot, &mut bridge, &mut controller);
                bail!("the sim-autopilot failed: {status}");
            }
            break;
        }
        if !bridge_dead {
            if let Some(status) = bridge.try_wait()? {
                stop_all(&mut autopilot, &mut bridge, &mut controller);
                bail!("the bridge exited early: {status}");
            }
        }
        if !controller_dead {
            if let Some(status) = controller.try_wait()? {
                stop_all(&mut autopilot, &mut bridge, &mut controller);
                bail!("the controller exited early: {status}");
            }
        }
        let t = rec.rig.states.last().map_or(0.0, |s| s.sim_time_s);
        if !controller_dead && args.kill_controller_at_s.is_some_and(|k| t >= k) {
            controller.kill().context("cannot kill the controller")?;
            rec.killed.push(("controller", now_ns(), t));
            controller_dead = true;
            tracing::warn!(t_s = t, "fault injection: controller killed (SIGKILL)");
        }
        if !bridge_dead && args.kill_bridge_at_s.is_some_and(|k| t >= k) {
            bridge.kill().context("cannot kill the bridge")?;
            rec.killed.push(("bridge", now_ns(), t));
            bridge_dead = true;
            tracing::warn!(t_s = t, "fault injection: bridge killed (SIGKILL)");
        }
        for (name, at, done, child) in [
            (
                "controller",
                args.stop_controller_at_s,
                &mut controller_stopped,
                &controller,
            ),
            (
                "bridge",
                args.stop_bridge_at_s,
                &mut bridge_stopped,
                &bridge,
            ),
        ] {
            if !*done && paused.is_none() && at.is_some_and(|a| t >= a) {
                signal(child, nix::sys::signal::Signal::SIGSTOP)?;
                *done = true;
                paused = Some((name, Instant::now() + PAUSE));
                rec.killed.push((name, now_ns(), t));
                tracing::warn!(
                    t_s = t,
                    "fault injection: {name} stopped (SIGSTOP) for {PAUSE:?}"
                );
            }
        }
        if let Some((name, until)) = paused {
            if Instant::now() >= until {
                let child = if name == "controller" {
                    &controller
                } else {
                    &bridge
                };
                signal(child, nix::sys::signal::Signal::SIGCONT)?;
                paused = None;
                tracing::warn!("fault injection: {name} continued (SIGCONT)");
            }
        }
        if last_progress.elapsed() > Duration::from_millis(500) {
            last_progress = Instant::now();
            eprint!(
                "\r  t = {t:6.2} / {:.1} s simulated, {:5.1} s wall, {} states, {} commands",
                scenario.duration_s,
                started.elapsed().as_secs_f64(),
                rec.bridge_states.len(),
                rec.rig.commands.len()
            );
        }
        std::thread::sleep(Duration::from_micros(200));
    }
    eprintln!();
    std::thread::sleep(Duration::from_millis(20));
    drain(&mut rec, &mut mcap)?;
    stop_all(&mut autopilot, &mut bridge, &mut controller);
    let _ = autopilot.wait();
    drain(&mut rec, &mut mcap)?;
    rec.rig.mcap_error = run::finish_mcap(mcap, &mcap_path);
    write(args, scenario, rec, &report_path)
}

/// Rewrites the truths' `command_seq` from "the autopilot step the command answered" to the
/// controller's command seq, so that the trace joins as in `gecko run`.
fn join_commands(rec: &mut HilRecording, dt: f64) {
    use std::collections::HashMap;
    let step_of_bridge_seq: HashMap<u64, u64> = rec
        .bridge_states
        .iter()
        .map(|s| (s.seq, (s.sim_time_s / dt).round() as u64))
        .collect();
    let mut command_for_step: HashMap<u64, u64> = HashMap::new();
    for c in &rec.rig.commands {
        if let Some(step) = step_of_bridge_seq.get(&c.state_seq) {
            command_for_step.entry(*step).or_insert(c.seq);
        }
    }
    for t in rec.rig.truths.iter_mut() {
        if t.command_seq != u64::MAX {
            // Unknown answers (step 0, the bridge's own hold) join nothing: the trace then
            // shows the applied values without the controller's filter data.
            // (Command seqs start at 1, so 0 joins nothing.)
            t.command_seq = match command_for_step.get(&t.command_seq) {
                Some(seq) if t.command_seq > 0 => *seq,
                _ => 0,
            };
        }
    }
}

fn write(
    args: &HilArgs,
    scenario: &Scenario,
    mut rec: HilRecording,
    report_path: &Path,
) -> Result<gecko_sim::Summary> {
    let report: serde_json::Value = match std::fs::read_to_string(report_path) {
        Ok(text) => serde_json::from_str(&text).with_context(|| {
            format!("{}: not the sim-autopilot's report", report_path.display())
        })?,
        Err(e) => bail!(
            "the sim-autopilot wrote no report ({}: {e}); see its log above",
            report_path.display()
        ),
    };
    join_commands(&mut rec, scenario.controller.dt_s);
    let last_link = rec.links.last().copied().unwrap_or_default();
    let mut faults = Vec::new();
    for (what, at_ns, t) in &rec.killed {
        let noticed = match *what {
            // The bridge's first hold after the controller died.
            "controller" => rec
                .links
                .iter()
                .map(|l| l.command_stale_since_ns)
                .find(|&s| s >= *at_ns)
                .map(|s| (s - at_ns) as f64 / 1e6),
            // The sim-autopilot's offboard-loss failsafe, as its health says.
            _ => rec
                .rig
                .health
                .iter()
                .find(|h| {
                    h.node == gecko_msgs::node_kind::SIM_AUTOPILOT
                        && h.stamp_ns >= *at_ns
                        && h.state == gecko_msgs::run_state::FAILSAFE
                })
                .map(|h| (h.stamp_ns - at_ns) as f64 / 1e6),
        };
        let stopped = (*what == "controller" && args.stop_controller_at_s.is_some())
            || (*what == "bridge" && args.stop_bridge_at_s.is_some());
        faults.push(json!({
            "fault": if stopped { "SIGSTOP for 1 s" } else { "SIGKILL" },
            "killed": what,
            "at_s": t,
            "noticed_after_ms": noticed,
            "noticed_by": if *what == "controller" { "bridge (hold sent)" } else { "sim-autopilot (offboard-loss failsafe, seen at its 10 Hz health)" },
        }));
    }
    let link = json!({
        "bridge": {
            "frames_ok": last_link.frames_ok,
            "crc_errors": last_link.crc_errors,
            "unknown_ids": last_link.unknown_ids,
            "seq_lost": last_link.seq_lost,
            "signature_failures": last_link.signature_failures,
            "replays": last_link.replays,
            "rejected": last_link.rejected,
            "commands_sent": last_link.commands_sent,
            "clamped": last_link.clamped,
            "hold_sent": last_link.hold_sent,
            "command_stale_events": last_link.command_stale_events,
            "link_lost_events": last_link.link_lost_events,
            "states_published": last_link.states_published,
            "timesync_rtt_us": last_link.timesync_rtt_ns as f64 / 1e3,
            "timesync_offset_us": last_link.timesync_offset_ns as f64 / 1e3,
            "peer_refused": last_link.peer_refused,
            "peer_address_changes": last_link.peer_address_changes,
            "autopilot_clock_jumps": last_link.autopilot_clock_jumps,
            "implausible": gecko_msgs::plausible::StateRejection::ALL
                .iter()
                .map(|r| (r.key().to_string(), json!(last_link.implausible_by[*r as usize])))
                .collect::<serde_json::Map<_, _>>(),
            "gcs_sent": last_link.gcs_sent,
            "gcs_dropped": last_link.gcs_dropped,
            "gcs_throttled": last_link.gcs_throttled,
            "gcs_received": last_link.gcs_received,
            "gcs_to_autopilot": last_link.gcs_to_autopilot,
        },
        "autopilot": {
            "frames_ok": report["frames_ok"],
            "crc_errors": report["crc_errors"],
            "unknown_ids": report["unknown_ids"],
            "seq_lost": report["seq_lost"],
            "signature_failures": report["signature_failures"],
            "replays": report["replays"],
            "truncated": report["truncated"],
            "peer_refused": report["peer_refused"],
            "peer_address_changes": report["peer_address_changes"],
            "commands": report["commands"],
            "rate_commands": report["rate_commands"],
            "commands_rejected": report["commands_rejected"],
            "commands_late": report["commands_late"],
            "states_sent": report["states_sent"],
            "send_dropped": report["send_dropped"],
            "offboard_loss_events": report["offboard_loss_events"],
            "offboard_loss_detect_ms": report["offboard_loss_detect_ms"],
            "hold_steps": report["hold_steps"],
            "armed": report["armed"],
            "offboard": report["offboard"],
            "command_longs": report["command_longs"],
            "commands_refused": report["commands_refused"],
        },
    });
    let extra = vec![
        ("latency".to_string(), run::hil_latency(&rec.rig)?),
        (
            "mavlink_state_to_command_us".to_string(),
            report["mavlink_state_to_command_us"].clone(),
        ),
        ("link".to_string(), link),
        ("faults".to_string(), serde_json::Value::Array(faults)),
        (
            "transport".to_string(),
            json!({
                "bridge": scenario.mavlink.as_ref().map(|m| m.bridge_link.to_string()),
                "autopilot": scenario.mavlink.as_ref().and_then(|m| m.autopilot_link.as_ref()).map(|a| a.to_string()),
                "signed": scenario.mavlink.as_ref().is_some_and(|m| m.signing_key_file.is_some()),
                "gcs": scenario.mavlink.as_ref().map(|m| m.gcs_links.iter().map(|l| l.to_string()).collect::<Vec<_>>()).unwrap_or_default(),
                "output": scenario.mavlink.as_ref().map(|m| m.output.name()),
            }),
        ),
    ];
    run::write_outputs(&args.out, args.no_plots, scenario, &rec.rig, extra)
}
