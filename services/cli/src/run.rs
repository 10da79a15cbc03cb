//! `gecko run`: the paper's scenario through the real processes.
//!
//! Starts the controller and the plant as child processes (`gecko controller`, `gecko plant`),
//! records every state, command, truth and health sample through its own iceoryx2
//! subscribers (writing them to run.mcap as they come), stops the children cleanly at the end
//! (and on Ctrl-C), and writes the same trace.csv, summary.json and plots as `gecko sim`,
//! with a `latency` object added.

use std::path::{Path, PathBuf};
use std::process::{Child, Command as Process};
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use hdrhistogram::Histogram;
use serde_json::json;

use gecko_config::Scenario;
use gecko_control::{Command, FilterStatus};
use gecko_msgs::{command_flags, node_kind, CommandSample, HealthSample, StateSample, TruthSample};
use gecko_plant::{PlantState, Truth};
use gecko_record::{topics, RunRecorder};
use gecko_runtime::{make_node, subscriber, topic};
use gecko_sim::{Summary, TraceRow};

/// What `gecko run` was asked to do.
pub struct RunArgs {
    /// The scenario file (passed on to the children).
    pub config: PathBuf,
    /// Output directory.
    pub out: PathBuf,
    /// Lockstep instead of real time.
    pub lockstep: bool,
    /// Service-name prefix.
    pub prefix: String,
    /// Filter override, passed to the controller.
    pub filter: Option<&'static str>,
    /// `--planner` for the controller, if given.
    pub planner: Option<&'static str>,
    /// Skip the plots.
    pub no_plots: bool,
}

/// Everything the recorder saw.
#[derive(Default)]
pub struct Recording {
    /// State samples in arrival order.
    pub states: Vec<StateSample>,
    /// Command samples.
    pub commands: Vec<CommandSample>,
    /// Truth samples.
    pub truths: Vec<TruthSample>,
    /// Health samples.
    pub health: Vec<HealthSample>,
    /// Why run.mcap could not be written, if it could not: reported after the other outputs.
    pub mcap_error: Option<String>,
}

fn spawn(exe: &Path, role: &str, args: &RunArgs, extra: &[&str]) -> Result<Child> {
    let mut p = Process::new(exe);
    p.arg(role)
        .arg("--config")
        .arg(&args.config)
        .arg("--prefix")
        .arg(&args.prefix);
    if args.lockstep {
        p.arg("--lockstep");
    }
    p.args(extra);
    p.spawn()
        .with_context(|| format!("cannot start {} {role}", exe.display()))
}

/// Stops a child with SIGTERM (SIGKILL after 3 s).
pub fn terminate(child: &mut Child, name: &str) {
    if !gecko_runtime::process::terminate(child, Duration::from_secs(3)) {
        tracing::warn!("{name} did not stop on SIGTERM within 3 s: killed");
    }
}

/// Creates `path` for a recording of the real processes (made by `source`, on
/// CLOCK_MONOTONIC: log_time is when this process took the sample from its port).
pub fn open_mcap(path: &Path, source: &str, scenario: &Scenario) -> Result<RunRecorder> {
    RunRecorder::create(
        path,
        &[
            ("source", source),
            ("scenario", &scenario.name),
            (
                "clock",
                "CLOCK_MONOTONIC: log_time when the recorder took the sample",
            ),
        ],
    )
    .with_context(|| format!("cannot create {}", path.display()))
}

/// Closes a run's recording; the error, if it could not be written.
pub fn finish_mcap(mcap: RunRecorder, path: &Path) -> Option<String> {
    match mcap.finish() {
        Ok(_) => None,
        Err(e) => {
            let e = format!("cannot write {}: {e}", path.display());
            tracing::error!("{e}; the other outputs are written");
            Some(e)
        }
    }
}

/// Runs the stack and records it (also to `run.mcap` in the output directory, as it goes).
pub fn record(args: &RunArgs, scenario: &Scenario) -> Result<Recording> {
    gecko_runtime::quiet_iceoryx2();
    let node = make_node("gecko-run")?;
    let big = gecko_runtime::MAX_BUFFER;
    let states = subscriber::<topic::State>(&node, &args.prefix, big)?;
    let commands = subscriber::<topic::Command>(&node, &args.prefix, big)?;
    let truths = subscriber::<topic::Truth>(&node, &args.prefix, big)?;
    let health = subscriber::<topic::Health>(&node, &args.prefix, big)?;
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("cannot create {}", args.out.display()))?;
    let mcap_path = args.out.join("run.mcap");
    let mut mcap = open_mcap(&mcap_path, "gecko run", scenario)?;
    let exe = std::env::current_exe().context("cannot find the gecko executable")?;
    let mut extra = Vec::new();
    if let Some(f) = args.filter {
        extra.extend(["--filter", f]);
    }
    if let Some(p) = args.planner {
        extra.extend(["--planner", p]);
    }
    let mut controller = spawn(&exe, "controller", args, &extra)?;
    // The plant may go on past the duration (sim.goal_time_factor); the recorder stops the
    // stack once the goal is reached after it, and `trace` cuts the run where `gecko sim`
    // would have ended it.
    let longest = format!("{}", scenario.duration_s * scenario.goal_time_factor);
    let mut plant = spawn(&exe, "plant", args, &["--duration-s", &longest])?;
    let (goal, _) = gecko_sim::goal_of(scenario);
    let ticks = (scenario.duration_s / scenario.controller.dt_s).round() as u64;
    let at_goal = |s: &StateSample| {
        s.seq >= ticks && (s.y - goal[0]).hypot(s.z - goal[1]) <= scenario.goal_tolerance_m
    };
    let expected = (scenario.duration_s / scenario.controller.dt_s).round() as usize;
    let mut rec = Recording {
        states: Vec::with_capacity(expected + 1),
        commands: Vec::with_capacity(expected + 16),
        truths: Vec::with_capacity(expected),
        health: Vec::new(),
        mcap_error: None,
    };
    let started = Instant::now();
    let mut last_progress = Instant::now();
    let mut interrupted = false;
    let drain = |rec: &mut Recording, mcap: &mut RunRecorder| -> Result<()> {
        while let Some(s) = states.receive().map_err(|e| anyhow::anyhow!("{e:?}"))? {
            mcap.write(topics::STATE, s.received_ns, &s.payload);
            rec.states.push(s.payload);
        }
        while let Some(s) = commands.receive().map_err(|e| anyhow::anyhow!("{e:?}"))? {
            mcap.write(topics::COMMAND, s.received_ns, &s.payload);
            rec.commands.push(s.payload);
        }
        while let Some(s) = truths.receive().map_err(|e| anyhow::anyhow!("{e:?}"))? {
            mcap.write(topics::TRUTH, s.received_ns, &s.payload);
            rec.truths.push(s.payload);
        }
        while let Some(s) = health.receive().map_err(|e| anyhow::anyhow!("{e:?}"))? {
            mcap.write(topics::HEALTH, s.received_ns, &s.payload);
            rec.health.push(s.payload);
        }
        Ok(())
    };
    loop {
        drain(&mut rec, &mut mcap)?;
        if node.wait(Duration::ZERO).is_err() {
            interrupted = true;
            eprintln!();
            tracing::warn!("interrupted: stopping the stack");
            break;
        }
        if rec.states.last().is_some_and(at_goal) {
            break;
        }
        if let Some(status) = plant.try_wait()? {
            if !status.success() {
                terminate(&mut controller, "controller");
                bail!("the plant process failed: {status}");
            }
            break;
        }
        if let Some(status) = controller.try_wait()? {
            terminate(&mut plant, "plant");
            bail!("the controller process exited early: {status}");
        }
        if last_progress.elapsed() > Duration::from_millis(500) {
            last_progress = Instant::now();
            let t = rec.states.last().map_or(0.0, |s| s.sim_time_s);
            eprint!(
                "\r  t = {t:6.2} / {:.1} s simulated, {:5.1} s wall, {} states, {} commands",
                scenario.duration_s,
                started.elapsed().as_secs_f64(),
                rec.states.len(),
                rec.commands.len()
            );
        }
        std::thread::sleep(Duration::from_micros(200));
    }
    eprintln!();
    std::thread::sleep(Duration::from_millis(20));
    drain(&mut rec, &mut mcap)?;
    terminate(&mut plant, "plant");
    terminate(&mut controller, "controller");
    std::thread::sleep(Duration::from_millis(20));
    drain(&mut rec, &mut mcap)?;
    rec.mcap_error = finish_mcap(mcap, &mcap_path);
    if interrupted {
        tracing::warn!("the run was interrupted; writing what was recorded");
    }
    Ok(rec)
}

/// The controller's command as it published it; `None` for a filter status byte that is no
/// [`FilterStatus`] (the row then has the plant's applied values only, and is counted).
fn command_of(c: &CommandSample) -> Option<Command> {
    let status = FilterStatus::try_from(c.filter_status).ok()?;
    Some(Command {
        thrust_n: c.thrust_n,
        torque_nm: c.torque_nm,
        tau_beta: c.tau_beta,
        tau_gamma: c.tau_gamma,
        accel: c.accel,
        nominal: (c.nominal[0], c.nominal[1], c.nominal[2]),
        h_obst: c.h_obst,
        h_slip: c.h_slip,
        status,
        slack: c.slack,
        qp_iterations: 0,
        saturated: c.flags & command_flags::SATURATED != 0,
        pressing: c.flags & command_flags::PRESSING != 0,
        reference: c.reference_m,
    })
}

/// The trace of a recorded run: one row per plant step, joined by seq.
pub fn trace(rec: &Recording, scenario: &Scenario) -> Vec<TraceRow> {
    let p = &scenario.controller;
    let dt = p.dt_s;
    let mut state_by_seq = vec![None; rec.truths.len() + 1];
    for s in &rec.states {
        if let Some(slot) = state_by_seq.get_mut(s.seq as usize) {
            *slot = Some(*s);
        }
    }
    let mut rows = Vec::with_capacity(rec.truths.len());
    let mut cmd_idx = 0usize;
    let mut unknown_status = 0u64;
    let mut sorted: Vec<&CommandSample> = rec.commands.iter().collect();
    sorted.sort_by_key(|c| c.seq);
    for t in &rec.truths {
        let Some(Some(s)) = state_by_seq.get(t.seq as usize) else {
            continue;
        };
        let (sb, cb) = s.beta.sin_cos();
        let state = PlantState {
            y: s.y,
            z: s.z,
            beta: s.beta,
            gamma: s.gamma,
            speed: -sb * s.y_dot + cb * s.z_dot,
            slide_speed: t.slide_speed_m_s,
            beta_dot: s.beta_dot,
            gamma_dot: s.gamma_dot,
        };
        let mut cmd = if t.command_seq == u64::MAX {
            Command {
                thrust_n: t.thrust_n,
                torque_nm: t.torque_nm,
                ..Command::default()
            }
        } else {
            while cmd_idx < sorted.len() && sorted[cmd_idx].seq < t.command_seq {
                cmd_idx += 1;
            }
            let published = sorted
                .get(cmd_idx)
                .filter(|c| c.seq == t.command_seq)
                .map(|c| command_of(c));
            match published {
                Some(Some(c)) => c,
                Some(None) => {
                    unknown_status += 1;
                    Command {
                        thrust_n: t.thrust_n,
                        torque_nm: t.torque_nm,
                        ..Command::default()
                    }
                }
                None => Command {
                    thrust_n: t.thrust_n,
                    torque_nm: t.torque_nm,
                    ..Command::default()
                },
            }
        };
        // The applied values are the plant's (the command may have been the hold's).
        cmd.thrust_n = t.thrust_n;
        cmd.torque_nm = t.torque_nm;
        let truth = Truth {
            lambda1: t.lambda1,
            lambda2: t.lambda2,
            h_slip: t.h_slip,
            slipping: t.slipping != 0,
            slide_distance_m: t.slide_distance_m,
            detached: t.detached != 0,
            non_finite: false,
        };
        let time = t.seq as f64 * dt;
        rows.push(TraceRow::new(
            time,
            &state,
            &cmd,
            &truth,
            gecko_sim::trace::target_at(scenario, time),
            p,
        ));
    }
    if unknown_status > 0 {
        tracing::warn!(
            commands = unknown_status,
            "recorded commands with a filter status that is no FilterStatus: their trace rows have the applied values only"
        );
    }
    // Where `gecko sim` ends the run: after the first step from the duration's last on
    // that starts at the goal.
    let (goal, _) = gecko_sim::goal_of(scenario);
    let ticks = (scenario.duration_s / dt).round() as usize;
    if let Some(end) = rows.iter().position(|r| {
        (r.t / dt).round() as usize + 1 >= ticks
            && (r.state.y - goal[0]).hypot(r.state.z - goal[1]) <= scenario.goal_tolerance_m
    }) {
        rows.truncate(end + 1);
    }
    rows
}

/// p50, p99, p999 and max of a histogram of nanoseconds, in microseconds.
pub fn percentiles(h: &Histogram<u64>) -> serde_json::Value {
    let us = |v: u64| v as f64 / 1000.0;
    if h.is_empty() {
        return json!({"n": 0, "p50": null, "p99": null, "p999": null, "max": null});
    }
    json!({
        "n": h.len(),
        "p50": us(h.value_at_quantile(0.5)),
        "p99": us(h.value_at_quantile(0.99)),
        "p999": us(h.value_at_quantile(0.999)),
        "max": us(h.max()),
    })
}

/// Each command's two hops to where it was applied, from its state's stamp and from its
/// publish: a truth's receipt of the command paired with the command by seq.
fn hops(rec: &Recording) -> Result<(Histogram<u64>, Histogram<u64>)> {
    let new_hist = || Histogram::<u64>::new_with_bounds(1, 60_000_000_000, 3);
    let (mut from_state, mut from_publish) = (new_hist()?, new_hist()?);
    let by_seq: std::collections::HashMap<u64, &CommandSample> =
        rec.commands.iter().map(|c| (c.seq, c)).collect();
    for t in rec.truths.iter().filter(|t| t.command_received_ns > 0) {
        if let Some(c) = by_seq.get(&t.command_seq) {
            let at = t.command_received_ns;
            from_state.saturating_record(at.saturating_sub(c.state_stamp_ns).max(1));
            from_publish.saturating_record(at.saturating_sub(c.publish_ns).max(1));
        }
    }
    Ok((from_state, from_publish))
}

/// The controller's part of the `latency` object: its ticks' lateness and its watchdogs.
fn controller_latency(rec: &Recording) -> Result<serde_json::Map<String, serde_json::Value>> {
    let mut late = Histogram::<u64>::new_with_bounds(1, 60_000_000_000, 3)?;
    for c in &rec.commands {
        late.saturating_record(c.tick_lateness_ns.max(1));
    }
    let ctl = last_health(rec, node_kind::CONTROLLER);
    let v = json!({
        "tick_lateness_us": percentiles(&late),
        "deadline_misses": ctl.deadline_misses,
        "stale_state_events": ctl.stale_events,
        "failsafe_ticks": ctl.failsafe_ticks,
        "rejected_states": ctl.rejected,
    });
    Ok(v.as_object().cloned().unwrap_or_default())
}

/// The newest health sample of a node kind (zeros if it sent none).
fn last_health(rec: &Recording, kind: u8) -> HealthSample {
    rec.health
        .iter()
        .rev()
        .find(|h| h.node == kind)
        .copied()
        .unwrap_or_default()
}

/// The `latency` object of summary.json: the plant's receipt of each command, from its
/// state's sample time and from its publish over iceoryx2; the controller's and the plant's
/// watchdogs.
pub fn latency(rec: &Recording) -> Result<serde_json::Value> {
    let (s2c, ipc) = hops(rec)?;
    let plant = last_health(rec, node_kind::PLANT);
    let mut m = controller_latency(rec)?;
    m.insert("state_to_command_us".into(), percentiles(&s2c));
    m.insert("command_ipc_us".into(), percentiles(&ipc));
    m.insert("stale_command_events".into(), json!(plant.stale_events));
    m.insert("plant_hold_steps".into(), json!(plant.failsafe_ticks));
    m.insert("rejected_commands".into(), json!(plant.rejected));
    Ok(serde_json::Value::Object(m))
}

/// The `latency` object of a HIL run's summary.json (`rec` the rig's recording, its truths
/// joined to the controller's commands): the sim-autopilot's receipt of each command, from
/// the bridge's publish of the state it answers and from the controller's publish (both
/// include the MAVLink hop back); the controller's watchdogs. The autopilot's own counts
/// are in the summary's `autopilot` object.
pub fn hil_latency(rec: &Recording) -> Result<serde_json::Value> {
    let (from_state, from_publish) = hops(rec)?;
    let mut m = controller_latency(rec)?;
    m.insert(
        "bridge_state_to_autopilot_us".into(),
        percentiles(&from_state),
    );
    m.insert(
        "controller_publish_to_autopilot_us".into(),
        percentiles(&from_publish),
    );
    Ok(serde_json::Value::Object(m))
}

/// Writes trace.csv, summary.json (with latency) and plots; returns the summary.
pub fn write(args: &RunArgs, scenario: &Scenario, rec: &Recording) -> Result<Summary> {
    let extra = vec![("latency".to_string(), latency(rec)?)];
    write_outputs(&args.out, args.no_plots, scenario, rec, extra)
}

/// Writes trace.csv, summary.json (the summary and the `extra` objects) and plots of a
/// recorded run; returns the summary.
pub fn write_outputs(
    out: &Path,
    no_plots: bool,
    scenario: &Scenario,
    rec: &Recording,
    extra: Vec<(String, serde_json::Value)>,
) -> Result<Summary> {
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    let rows = trace(rec, scenario);
    let detached = rows.last().is_some_and(|r| r.truth.detached);
    let slack_ticks = rows
        .iter()
        .filter(|r| r.cmd.status == FilterStatus::SlackUsed)
        .count() as u64;
    let summary = Summary::from_trace(
        &rows,
        scenario,
        scenario.controller.filter.mode,
        None,
        detached,
        slack_ticks,
    );
    gecko_sim::trace::write_csv(&out.join("trace.csv"), &rows)?;
    let mut value = serde_json::to_value(&summary)?;
    if let Some(obj) = value.as_object_mut() {
        for (k, v) in extra {
            obj.insert(k, v);
        }
    }
    std::fs::write(
        out.join("summary.json"),
        serde_json::to_string_pretty(&value)? + "\n",
    )?;
    if !no_plots {
        gecko_sim::plot::write_plots(out, &rows, &scenario.controller.obstacles)?;
    }
    if let Some(e) = &rec.mcap_error {
        bail!("{e} (trace.csv, summary.json and the plots are written)");
    }
    Ok(summary)
}
