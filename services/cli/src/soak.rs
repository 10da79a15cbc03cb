//! `gecko soak`: the real-time stack (`gecko controller`, `gecko plant --looping`) for M
//! minutes on a looping scenario, watched through its health and truth topics.
//!
//! Reports the resident memory (VmRSS of `/proc/<pid>/status`) of each process at start, at the
//! end of the warm-up and at the end, the deadline misses and the watchdog events (stale state
//! in the controller, stale command in the plant, the ticks and steps spent holding), and the
//! plant's safety figures over every pass. Fails (exit 1) when the controller's or the plant's
//! memory grows by more than the allowed amount after the warm-up (the first minute, or a third
//! of a shorter run), when a process dies, when the drone leaves the wall, or when the plant
//! followed the controller on fewer than 90 % of its steps.

use std::path::{Path, PathBuf};
use std::process::{Child, Command as Process};
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use serde_json::json;

use gecko_config::Scenario;
use gecko_msgs::{node_kind, HealthSample};
use gecko_runtime::{make_node, subscriber, topic};

/// What `gecko soak` was asked to do.
pub struct SoakArgs {
    /// The scenario (its duration is one pass of the loop).
    pub config: PathBuf,
    /// How long \[min\].
    pub minutes: f64,
    /// Memory is compared from this point on \[s\] (at most a third of the run).
    pub warmup_s: f64,
    /// Growth allowed after the warm-up \[KiB\].
    pub max_growth_kib: u64,
    /// Where soak.json goes.
    pub out: PathBuf,
    /// Service-name prefix.
    pub prefix: String,
}

/// Resident memory of one process over the soak \[KiB\].
#[derive(Debug, Clone, Copy, Default)]
struct Rss {
    start: u64,
    warm: u64,
    end: u64,
    max: u64,
}

impl Rss {
    fn growth(&self) -> i64 {
        self.end as i64 - self.warm as i64
    }
}

/// VmRSS of a process \[KiB\], from `/proc/<pid>/status`.
pub fn vm_rss_kib(pid: u32) -> Result<u64> {
    let path = format!("/proc/{pid}/status");
    let text = std::fs::read_to_string(&path).with_context(|| format!("cannot read {path}"))?;
    text.lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))
        .and_then(|v| v.split_whitespace().next())
        .and_then(|v| v.parse().ok())
        .with_context(|| format!("no VmRSS in {path}"))
}

fn spawn(exe: &Path, role: &str, args: &SoakArgs, extra: &[&str]) -> Result<Child> {
    Process::new(exe)
        .arg(role)
        .arg("--config")
        .arg(&args.config)
        .arg("--prefix")
        .arg(&args.prefix)
        .args(extra)
        .spawn()
        .with_context(|| format!("cannot start {} {role}", exe.display()))
}

/// What the soak saw of the plant's truth.
#[derive(Debug, Clone, Copy)]
struct Safety {
    steps: u64,
    holding_steps: u64,
    min_h_obst: f64,
    max_slide_m: f64,
    detached: bool,
}

/// Runs the soak; prints its report and writes `<out>/soak.json`. Returns whether it passed.
pub fn run(args: &SoakArgs, scenario: &Scenario) -> Result<bool> {
    anyhow::ensure!(
        args.minutes.is_finite() && args.minutes > 0.0,
        "--minutes must be > 0, got {}",
        args.minutes
    );
    gecko_runtime::quiet_iceoryx2();
    gecko_runtime::preflight::check()?;
    let total = Duration::from_secs_f64(args.minutes * 60.0);
    let warmup = Duration::from_secs_f64(args.warmup_s.max(0.0).min(total.as_secs_f64() / 3.0));
    let node = make_node("gecko-soak")?;
    let health = subscriber::<topic::Health>(&node, &args.prefix, 256)?;
    let truths = subscriber::<topic::Truth>(&node, &args.prefix, gecko_runtime::MAX_BUFFER)?;
    let exe = std::env::current_exe().context("cannot find the gecko executable")?;
    let mut children = vec![
        ("controller", spawn(&exe, "controller", args, &[])?),
        ("plant", spawn(&exe, "plant", args, &["--looping"])?),
    ];
    let result = watch(
        args,
        scenario,
        &node,
        &health,
        &truths,
        &mut children,
        total,
        warmup,
    );
    // The plant first, so that it does not hold on a controller that stopped before it.
    for (name, child) in children.iter_mut().rev() {
        if !gecko_runtime::process::terminate(child, Duration::from_secs(3)) {
            tracing::warn!("{name} did not stop on SIGTERM within 3 s: killed");
        }
    }
    let mut watched = result?;
    // The processes' last health (written as they stop) has their final counters.
    std::thread::sleep(Duration::from_millis(50));
    while let Some(h) = health.receive().map_err(|e| anyhow::anyhow!("{e:?}"))? {
        watched.take(&h.payload);
    }
    report(args, scenario, &watched, warmup)
}

/// Everything the watch loop collected.
struct Watched {
    wall_s: f64,
    controller: HealthSample,
    plant: HealthSample,
    pids: (u32, u32),
    rss: [Rss; 3],
    safety: Safety,
    died: Option<String>,
}

impl Watched {
    fn take(&mut self, h: &HealthSample) {
        if h.node == node_kind::CONTROLLER && h.pid == self.pids.0 {
            self.controller = *h;
        } else if h.node == node_kind::PLANT && h.pid == self.pids.1 {
            self.plant = *h;
        }
    }
}

#[allow(clippy::too_many_arguments)]
fn watch(
    args: &SoakArgs,
    scenario: &Scenario,
    node: &iceoryx2::node::Node<iceoryx2::service::ipc::Service>,
    health: &gecko_runtime::Subscriber<gecko_runtime::topic::Health>,
    truths: &gecko_runtime::Subscriber<gecko_runtime::topic::Truth>,
    children: &mut [(&'static str, Child)],
    total: Duration,
    warmup: Duration,
) -> Result<Watched> {
    let pids: Vec<u32> = children.iter().map(|(_, c)| c.id()).collect();
    let mut w = Watched {
        wall_s: 0.0,
        controller: HealthSample::default(),
        plant: HealthSample::default(),
        pids: (pids[0], pids[1]),
        rss: [Rss::default(); 3],
        safety: Safety {
            steps: 0,
            holding_steps: 0,
            min_h_obst: f64::INFINITY,
            max_slide_m: 0.0,
            detached: false,
        },
        died: None,
    };
    let drain = |w: &mut Watched| -> Result<()> {
        while let Some(h) = health.receive().map_err(|e| anyhow::anyhow!("{e:?}"))? {
            w.take(&h.payload);
        }
        while let Some(t) = truths.receive().map_err(|e| anyhow::anyhow!("{e:?}"))? {
            let t = &t.payload;
            let s = &mut w.safety;
            s.steps += 1;
            s.holding_steps += u64::from(t.holding != 0);
            s.min_h_obst = s.min_h_obst.min(t.h_obst);
            s.max_slide_m = s.max_slide_m.max(t.slide_distance_m);
            s.detached |= t.detached != 0;
        }
        Ok(())
    };
    // Both processes up: each has published health.
    let up_until = Instant::now() + Duration::from_secs(15);
    while w.controller.ticks == 0 || w.plant.ticks == 0 {
        drain(&mut w)?;
        for (name, child) in children.iter_mut() {
            if let Some(status) = child.try_wait()? {
                bail!("{name} exited at start-up: {status}");
            }
        }
        if Instant::now() > up_until {
            bail!("the controller and the plant did not both start within 15 s");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    let me = std::process::id();
    let all = [w.pids.0, w.pids.1, me];
    // A process that has just died (a zombie has no VmRSS) keeps its last figures; the
    // watch loop notices the death itself.
    let sample = |rss: &mut [Rss; 3], warm: bool| {
        for (r, pid) in rss.iter_mut().zip(all) {
            if let Ok(v) = vm_rss_kib(pid) {
                r.end = v;
                r.max = r.max.max(v);
                if warm {
                    r.warm = v;
                }
            }
        }
    };
    for (r, pid) in w.rss.iter_mut().zip(all) {
        let v = vm_rss_kib(pid)?;
        *r = Rss {
            start: v,
            warm: v,
            end: v,
            max: v,
        };
    }
    let started = Instant::now();
    let steps_per_pass = (scenario.duration_s / scenario.controller.dt_s).round() as u64;
    eprintln!(
        "soak: {:.1} min of {} (one pass {:.0} s), prefix {}, memory compared after {:.0} s",
        total.as_secs_f64() / 60.0,
        args.config.display(),
        scenario.duration_s,
        args.prefix,
        warmup.as_secs_f64()
    );
    let mut warm_taken = false;
    let mut next_sample = Instant::now();
    let mut next_progress = Instant::now() + Duration::from_secs(10);
    while started.elapsed() < total {
        drain(&mut w)?;
        if node.wait(Duration::ZERO).is_err() {
            bail!("interrupted");
        }
        for (name, child) in children.iter_mut() {
            if let Some(status) = child.try_wait()? {
                w.died = Some(format!("{name} exited during the soak: {status}"));
            }
        }
        if w.died.is_some() {
            break;
        }
        if Instant::now() >= next_sample {
            next_sample += Duration::from_secs(1);
            let warm = !warm_taken && started.elapsed() >= warmup;
            sample(&mut w.rss, warm);
            warm_taken |= warm;
        }
        if Instant::now() >= next_progress {
            next_progress += Duration::from_secs(10);
            eprintln!(
                "  {:5.0} s: {} passes, controller {} ticks ({} misses, {} stale), plant {} \
                 steps ({} held), RSS controller {} KiB, plant {} KiB",
                started.elapsed().as_secs_f64(),
                w.plant.ticks / steps_per_pass.max(1),
                w.controller.ticks,
                w.controller.deadline_misses,
                w.controller.stale_events,
                w.plant.ticks,
                w.plant.failsafe_ticks,
                w.rss[0].end,
                w.rss[1].end,
            );
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    if w.died.is_none() {
        sample(&mut w.rss, false);
        for (name, child) in children.iter_mut() {
            if let Some(status) = child.try_wait()? {
                w.died = Some(format!("{name} exited during the soak: {status}"));
            }
        }
    }
    w.wall_s = started.elapsed().as_secs_f64();
    Ok(w)
}

fn report(args: &SoakArgs, scenario: &Scenario, w: &Watched, warmup: Duration) -> Result<bool> {
    let c = &w.controller;
    let p = &w.plant;
    let steps_per_pass = (scenario.duration_s / scenario.controller.dt_s).round() as u64;
    let limit = args.max_growth_kib as i64;
    let mut failures = Vec::new();
    if let Some(d) = &w.died {
        failures.push(d.clone());
    }
    for (name, r) in [("controller", &w.rss[0]), ("plant", &w.rss[1])] {
        if r.growth() > limit {
            failures.push(format!(
                "{name} memory grew by {} KiB after the warm-up (allowed {limit} KiB)",
                r.growth()
            ));
        }
    }
    if w.safety.detached {
        failures.push("the drone left the wall".into());
    }
    let followed = if p.ticks > 0 {
        1.0 - p.failsafe_ticks as f64 / p.ticks as f64
    } else {
        0.0
    };
    if followed < 0.9 {
        failures.push(format!(
            "the plant followed the controller on only {:.1} % of its steps",
            100.0 * followed
        ));
    }
    let passed = failures.is_empty();
    let rss_json = |r: &Rss| {
        json!({"start_kib": r.start, "after_warmup_kib": r.warm, "end_kib": r.end,
               "max_kib": r.max, "growth_after_warmup_kib": r.growth()})
    };
    let value = json!({
        "config": args.config.display().to_string(),
        "minutes": args.minutes,
        "wall_s": w.wall_s,
        "warmup_s": warmup.as_secs_f64(),
        "max_growth_kib": args.max_growth_kib,
        "passes": p.ticks / steps_per_pass.max(1),
        "controller": {
            "ticks": c.ticks, "deadline_misses": c.deadline_misses, "over_budget": c.over_budget,
            "stale_state_events": c.stale_events, "failsafe_ticks": c.failsafe_ticks,
            "rejected_states": c.rejected, "worst_lateness_us": c.worst_lateness_ns as f64 / 1e3,
            "worst_compute_us": c.worst_compute_ns as f64 / 1e3,
            "rss": rss_json(&w.rss[0]),
        },
        "plant": {
            "steps": p.ticks, "stale_command_events": p.stale_events,
            "hold_steps": p.failsafe_ticks, "rejected_commands": p.rejected,
            "worst_command_age_us": p.worst_input_age_ns as f64 / 1e3,
            "rss": rss_json(&w.rss[1]),
        },
        "soak_process": {"rss": rss_json(&w.rss[2])},
        "truth": {
            "steps_seen": w.safety.steps,
            "min_h_obst": w.safety.min_h_obst,
            "max_slide_m": w.safety.max_slide_m,
            "detached": w.safety.detached,
        },
        "passed": passed,
        "failures": failures,
    });
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("cannot create {}", args.out.display()))?;
    let path = args.out.join("soak.json");
    std::fs::write(&path, serde_json::to_string_pretty(&value)? + "\n")
        .with_context(|| format!("cannot write {}", path.display()))?;

    println!(
        "soak of {:.1} min ({:.0} s wall, {} passes of {}), memory compared after {:.0} s",
        args.minutes,
        w.wall_s,
        p.ticks / steps_per_pass.max(1),
        args.config.display(),
        warmup.as_secs_f64()
    );
    println!();
    println!("| process | RSS start [KiB] | after warm-up | end | max | growth after warm-up |");
    println!("|---|---|---|---|---|---|");
    for (name, r) in [
        ("controller", &w.rss[0]),
        ("plant", &w.rss[1]),
        ("gecko soak (observer)", &w.rss[2]),
    ] {
        println!(
            "| {name} | {} | {} | {} | {} | {:+} KiB |",
            r.start,
            r.warm,
            r.end,
            r.max,
            r.growth()
        );
    }
    println!();
    println!(
        "controller: {} ticks, {} deadline misses, {} over budget, {} stale-state events, {} \
         failsafe ticks, {} rejected states, worst lateness {:.0} us",
        c.ticks,
        c.deadline_misses,
        c.over_budget,
        c.stale_events,
        c.failsafe_ticks,
        c.rejected,
        c.worst_lateness_ns as f64 / 1e3
    );
    println!(
        "plant: {} steps, {} stale-command events, {} hold steps, {} rejected commands",
        p.ticks, p.stale_events, p.failsafe_ticks, p.rejected
    );
    println!(
        "truth: min h_obst {:+.4} m^2, max slide {:.4} m, detached {}",
        w.safety.min_h_obst, w.safety.max_slide_m, w.safety.detached
    );
    if passed {
        println!("PASSED");
    } else {
        for f in &failures {
            println!("FAILED: {f}");
        }
    }
    println!("wrote {}", path.display());
    Ok(passed)
}
