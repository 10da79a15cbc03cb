//! The fault matrix through the processes, one test per row (docs/realtime.md's fault table lists them with the
//! detection times these tests print; run with `-- --nocapture --test-threads 1` to see them):
//!
//! * bad state samples: a test publisher takes the plant's place and sends bad samples; the
//!   controller rejects each kind, counts it, goes to its failsafe when no valid state remains
//!   and comes back when valid state returns;
//! * SIGSTOP of the controller (a hang), SIGSTOP and SIGKILL of the plant (SIGKILL of the
//!   controller is in tests/stack.rs), each followed by the stack's recovery;
//! * a new plant receiving commands that answer the old plant's states (the moment before the
//!   controller sees the new plant): rejected, counted, never applied;
//! * latency added on the state stream (the plant's hidden `--fault-state-delay-us`), below
//!   and above the controller's stale-state watchdog;
//! * a joint QP that Clarabel does not solve (`filter.joint.max_iter = 1`): the braking paper-cascade
//!   fallback, counted, in the process and through the stack.
//!
//! The decisions themselves (which state is rejected, when a watchdog trips, to the tick) are
//! unit tests of the nodes with stepped time; these measure the rows through the processes,
//! with generous bounds. Start-up faults are in tests/startup.rs.

use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use gecko_msgs::{command_flags, node_kind, CommandSample, StateSample};
use gecko_runtime::{make_node, now_ns, publisher, subscriber, topic, Subscriber};
use gecko_testkit::{exits_within, fixture, ms, quantile, scratch, signal, spawn, Observer, Stack};

/// The bound on every detection time here: the watchdogs trip at 5 ms, this machine (2 shared
/// cores) has been seen to deschedule a process for up to 0.1 s; the times are printed.
const DETECTED_WITHIN_MS: f64 = 250.0;

#[test]
fn bad_states_are_rejected_counted_and_lead_to_failsafe_then_recovery() {
    let p = format!("gecko-test-{}-faults", std::process::id());
    gecko_runtime::quiet_iceoryx2();
    let node = make_node("gecko-test-faults").unwrap_or_else(|e| panic!("{e}"));
    let states = publisher::<topic::State>(&node, &p).unwrap_or_else(|e| panic!("{e}"));
    let commands = subscriber::<topic::Command>(&node, &p, 4096).unwrap_or_else(|e| panic!("{e}"));
    let health = subscriber::<topic::Health>(&node, &p, 256).unwrap_or_else(|e| panic!("{e}"));
    let mut controller = Command::new(gecko_testkit::gecko_exe())
        .args(["controller", "--prefix", &p, "--config"])
        .arg(gecko_testkit::config_path("paper.toml"))
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap_or_else(|e| panic!("{e}"));

    let mut seq = 0u64;
    let good = |seq: u64| StateSample {
        seq,
        stamp_ns: now_ns(),
        sim_time_s: 2.0 + seq as f64 * 1e-3,
        gamma: 0.26,
        z_dot: 0.1,
        ..Default::default()
    };
    let send = |s: StateSample| {
        let _ = states.publish(s);
    };
    // Collects commands for `d` while `feed` publishes one state per millisecond.
    let phase = |d: Duration, feed: &mut dyn FnMut() -> StateSample| -> Vec<CommandSample> {
        let mut got = Vec::new();
        let until = Instant::now() + d;
        while Instant::now() < until {
            send(feed());
            std::thread::sleep(Duration::from_millis(1));
            while let Ok(Some(c)) = commands.receive() {
                got.push(c.payload);
            }
        }
        got
    };
    // Phase 1: valid states, after the controller is up.
    let mut warm = phase(Duration::from_secs(3), &mut || {
        seq += 1;
        good(seq)
    });
    warm.retain(|c| c.publish_ns > 0);
    assert!(
        warm.len() > 100,
        "the controller did not answer valid states ({} commands)",
        warm.len()
    );
    assert!(
        warm.iter()
            .rev()
            .take(50)
            .filter(|c| c.flags & command_flags::FAILSAFE != 0)
            .count()
            < 25,
        "mostly failsafe on valid states"
    );

    // Phase 2: only bad states, every kind in turn.
    let last_good = seq;
    let mut k = 0u64;
    let bad_start = now_ns();
    let bad = phase(Duration::from_millis(300), &mut || {
        k += 1;
        let mut s = good(last_good + 1000 + k);
        match k % 7 {
            0 => s.y = f64::NAN,
            1 => s.z_dot = f64::INFINITY,
            2 => s.beta = 4.0,
            3 => s.y_dot = 50.0,
            4 => s.seq = 1,
            5 => s.stamp_ns = now_ns() + 1_000_000_000,
            _ => s.gamma = 1.7,
        }
        s
    });
    let first_failsafe = bad
        .iter()
        .find(|c| c.flags & command_flags::FAILSAFE != 0)
        .copied();
    let failsafe =
        first_failsafe.unwrap_or_else(|| panic!("no failsafe while only bad states arrived"));
    let detection_ms = failsafe.publish_ns.saturating_sub(bad_start) as f64 / 1e6;
    assert!(
        detection_ms < DETECTED_WITHIN_MS,
        "failsafe {detection_ms:.1} ms after the last valid state"
    );
    assert!(
        bad.iter().all(|c| c.state_seq <= last_good),
        "a command answered a bad state"
    );

    // Phase 3: a valid state stamped far in the past is stale: still failsafe.
    let old = phase(Duration::from_millis(50), &mut || {
        k += 1;
        StateSample {
            stamp_ns: now_ns() - 1_000_000_000,
            ..good(last_good + 2000 + k)
        }
    });
    assert!(
        old.iter()
            .rev()
            .take(10)
            .all(|c| c.flags & command_flags::FAILSAFE != 0),
        "a state 1 s old was used"
    );

    // Phase 4: valid states again: the control law resumes.
    let mut s4 = last_good + 10_000;
    let back = phase(Duration::from_millis(300), &mut || {
        s4 += 1;
        good(s4)
    });
    assert!(
        back.iter()
            .rev()
            .take(50)
            .filter(|c| c.flags & command_flags::FAILSAFE != 0)
            .count()
            < 25,
        "no recovery"
    );

    std::thread::sleep(Duration::from_millis(250));
    let rejected = rejected_by(&health, node_kind::CONTROLLER);
    // About 260 bad samples were sent, all of a kind the controller must reject on sight.
    assert!(
        rejected >= 150,
        "the controller counted only {rejected} rejected states"
    );
    eprintln!(
        "failsafe {detection_ms:.1} ms after the last valid state; {rejected} states rejected"
    );
    let _ = nix::sys::signal::kill(
        nix::unistd::Pid::from_raw(controller.id() as i32),
        nix::sys::signal::Signal::SIGTERM,
    );
    let _ = controller.wait();
}

/// The highest `rejected` count that `node` reported in the health samples received so far.
fn rejected_by(health: &Subscriber<topic::Health>, node: u8) -> u64 {
    let mut rejected = 0;
    while let Ok(Some(h)) = health.receive() {
        if h.payload.node == node {
            rejected = rejected.max(h.payload.rejected);
        }
    }
    rejected
}

#[test]
fn sigstop_of_the_controller_makes_the_plant_hold_and_it_follows_again_on_sigcont() {
    use nix::sys::signal::Signal;
    let mut stack = Stack::start("ctl-stop", &fixture("paper-60s.toml"), &[]);
    let o = &mut stack.o;
    o.wait_following("start");

    let stopped = signal(&stack.controller, Signal::SIGSTOP);
    let held = o.until(Duration::from_secs(2), |o| {
        o.step_after(stopped, true).is_some()
    });
    let continued = signal(&stack.controller, Signal::SIGCONT);
    assert!(
        held,
        "the plant did not hold while the controller was stopped"
    );
    let (hold, hold_at) = o
        .step_after(stopped, true)
        .unwrap_or_else(|| unreachable!());
    let detection = ms(hold_at.saturating_sub(stopped));
    let back = o.until(Duration::from_secs(5), |o| {
        o.truths
            .iter()
            .rev()
            .take(100)
            .filter(|t| t.seq > hold.seq)
            .count()
            == 100
            && o.truths.iter().rev().take(100).all(|t| t.holding == 0)
    });
    assert!(
        back,
        "the plant did not follow the controller again after SIGCONT"
    );
    let (_, follow_at) = o
        .step_after(continued, false)
        .unwrap_or_else(|| panic!("no step followed the controller after SIGCONT"));
    let resumed = ms(follow_at.saturating_sub(continued));
    assert!(
        detection <= DETECTED_WITHIN_MS,
        "the plant held {detection:.2} ms after the controller stopped"
    );
    eprintln!(
        "controller SIGSTOP: the plant holds {detection:.2} ms later; after SIGCONT it follows \
         the controller again {resumed:.2} ms later"
    );
    stack.stop();
}

#[test]
fn sigstop_and_sigkill_of_the_plant_make_the_controller_hold_and_a_new_plant_is_followed() {
    use nix::sys::signal::Signal;
    let mut stack = Stack::start("plant-stop", &fixture("paper-60s.toml"), &[]);
    let o = &mut stack.o;
    o.wait_following("start");

    // SIGSTOP: the state stops; the controller's stale-state watchdog trips.
    let stopped = signal(&stack.plant, Signal::SIGSTOP);
    let failsafe = o.failsafe_after(stopped, "plant stopped");
    let continued = signal(&stack.plant, Signal::SIGCONT);
    let stop_detection = ms(failsafe.publish_ns.saturating_sub(stopped));
    let back = o.until(Duration::from_secs(5), |o| {
        o.command_after(continued, false).is_some()
    });
    assert!(
        back,
        "the control law did not resume after SIGCONT of the plant"
    );
    let stop_resume = ms(o
        .command_after(continued, false)
        .map_or(u64::MAX, |c| c.publish_ns.saturating_sub(continued)));
    o.wait_following("after SIGCONT");

    // SIGKILL: the same watchdog; then a new plant (seq and time from 0 again) is followed.
    let last_seq = o.states.last().map_or(0, |(s, _)| s.seq);
    let killed = signal(&stack.plant, Signal::SIGKILL);
    let _ = stack.plant.wait();
    let failsafe = o.failsafe_after(killed, "plant killed");
    let kill_detection = ms(failsafe.publish_ns.saturating_sub(killed));
    std::thread::sleep(Duration::from_millis(200));
    o.drain();
    assert!(
        o.commands
            .iter()
            .filter(|c| c.publish_ns > failsafe.publish_ns)
            .all(|c| c.flags & command_flags::FAILSAFE != 0),
        "the control law ran without a plant"
    );
    let restarted = now_ns();
    stack.plant = spawn("plant", &stack.config, &stack.prefix, &[]);
    let o = &mut stack.o;
    let followed = o.until(Duration::from_secs(15), |o| {
        o.commands
            .iter()
            .filter(|c| {
                // Answers to the new plant's states (its seq starts at 0 again).
                c.state_stamp_ns > restarted
                    && c.state_seq < last_seq
                    && c.flags & command_flags::FAILSAFE == 0
            })
            .count()
            > 500
    });
    assert!(
        followed,
        "the controller did not follow the new plant (its seq starts at 0 again); controller \
         log:\n{}\nplant log:\n{}",
        stack.log_tail("controller"),
        stack.log_tail("plant")
    );
    o.wait_following("the new plant");
    for (what, v) in [("SIGSTOP", stop_detection), ("SIGKILL", kill_detection)] {
        assert!(
            v <= DETECTED_WITHIN_MS,
            "plant {what}: the controller's failsafe came {v:.2} ms later"
        );
    }
    eprintln!(
        "plant SIGSTOP: controller failsafe {stop_detection:.2} ms later, control law again \
         {stop_resume:.2} ms after SIGCONT; plant SIGKILL: failsafe {kill_detection:.2} ms later, \
         a new plant followed"
    );
    stack.stop();
}

/// A plant process that a test stops on drop (also on a failed assertion).
struct PlantOnly(Child);

impl Drop for PlantOnly {
    fn drop(&mut self) {
        gecko_runtime::process::terminate(&mut self.0, Duration::from_secs(5));
    }
}

#[test]
fn a_new_plant_does_not_apply_commands_that_answer_another_plants_states() {
    // In the moment between a plant's restart and the controller's first answer to it, the
    // controller still answers the last state of the plant that died: a failsafe hold for a
    // drone pitched into the wall, pitching it down. Applied to the new plant at pitch 0, the
    // first step tips it off the wall. A test publisher takes the controller's place.
    let dir = scratch("foreign-commands");
    let config = dir.join("paper-60s.toml");
    let text = std::fs::read_to_string(fixture("paper-60s.toml")).unwrap_or_default();
    std::fs::write(
        &config,
        gecko_testkit::rebase_extends(&text, &fixture("paper-60s.toml")),
    )
    .unwrap_or_else(|e| panic!("{e}"));
    let prefix = format!("gecko-test-{}-foreign", std::process::id());
    let mut o = Observer::new(&prefix);
    let node = make_node("gecko-test-old-controller").unwrap_or_else(|e| panic!("{e}"));
    let commands = publisher::<topic::Command>(&node, &prefix).unwrap_or_else(|e| panic!("{e}"));
    let health = subscriber::<topic::Health>(&node, &prefix, 256).unwrap_or_else(|e| panic!("{e}"));
    let mut seq = 0u64;
    let mut send = |state_seq: u64, state_stamp_ns: u64, pitch_torque: f64| {
        seq += 1;
        let c = CommandSample {
            seq,
            state_seq,
            state_stamp_ns,
            publish_ns: now_ns(),
            thrust_n: 9.0,
            torque_nm: [0.0, pitch_torque, 0.0],
            flags: command_flags::FAILSAFE,
            ..Default::default()
        };
        let _ = commands.publish(c);
        seq
    };
    // The state of a plant that is gone (stamped before the new one starts).
    let old_stamp = now_ns();
    std::thread::sleep(Duration::from_millis(5));
    let _plant = PlantOnly(spawn("plant", &config, &prefix, &[]));
    let mut last_old = 0;
    let until = Instant::now() + Duration::from_millis(800);
    while Instant::now() < until {
        last_old = send(30_000, old_stamp, -0.5);
        std::thread::sleep(Duration::from_millis(1));
        o.drain();
    }
    assert!(
        o.truths.iter().all(|t| t.detached == 0),
        "a command for another plant's state tipped the new plant off the wall"
    );
    assert!(
        o.truths.len() > 100,
        "the plant did not step ({} truths)",
        o.truths.len()
    );
    let followed_old = o.truths.iter().filter(|t| t.holding == 0).count();
    assert_eq!(
        followed_old, 0,
        "the new plant applied {followed_old} commands answering another plant's state"
    );
    std::thread::sleep(Duration::from_millis(200));
    let rejected = rejected_by(&health, node_kind::PLANT);
    assert!(
        rejected > 0,
        "the plant did not count the commands it rejected"
    );

    // Commands that answer the new plant's own states are followed.
    let first_own = last_old + 1;
    let until = Instant::now() + Duration::from_millis(300);
    while Instant::now() < until {
        o.drain();
        if let Some((s, _)) = o.states.last() {
            send(s.seq, s.stamp_ns, 0.0);
        }
        std::thread::sleep(Duration::from_millis(1));
    }
    o.drain();
    let followed_own = o
        .truths
        .iter()
        .filter(|t| t.holding == 0 && t.command_seq >= first_own)
        .count();
    assert!(
        followed_own > 50,
        "the plant followed only {followed_own} commands answering its own states"
    );
    eprintln!(
        "{rejected} commands for another plant's state rejected; {followed_own} steps then \
         followed commands answering the plant's own states"
    );
}

/// Runs the stack with the state stream delayed by `delay_us` from sim time 3 s; returns the
/// stopped stack with what it recorded, and the wall time at which the first delayed state was measured.
fn with_state_delay(delay_us: u64) -> (Stack, u64) {
    let delay = delay_us.to_string();
    let plant_args = [
        "--fault-state-delay-us",
        &delay,
        "--fault-state-delay-from-s",
        "3",
    ];
    let mut stack = Stack::start(
        &format!("delay-{delay_us}"),
        &fixture("paper-60s.toml"),
        &plant_args,
    );
    let onset_seq = 3000;
    let ran = stack.o.until(Duration::from_secs(20), |o| {
        o.states.iter().any(|(s, _)| s.seq > onset_seq + 2000)
    });
    let Stack {
        plant, controller, ..
    } = &mut stack;
    for c in [plant, controller] {
        gecko_runtime::process::terminate(c, Duration::from_secs(5));
    }
    stack.o.drain();
    assert!(ran, "delay {delay_us} us: the stack did not run 5 s");
    let o = &stack.o;
    let onset = o
        .states
        .iter()
        .find(|(s, _)| s.seq == onset_seq)
        .map(|(s, _)| s.stamp_ns)
        .unwrap_or_else(|| panic!("state {onset_seq} not seen"));
    // The knob really delays: each delayed state arrives at least its delay after its stamp.
    let arrivals: Vec<u64> = o
        .states
        .iter()
        .filter(|(s, _)| s.seq >= onset_seq)
        .map(|(s, at)| at.saturating_sub(s.stamp_ns))
        .collect();
    assert!(
        arrivals.iter().all(|&a| a >= delay_us * 1000),
        "a state arrived sooner than {delay_us} us after its stamp"
    );
    (stack, onset)
}

#[test]
fn state_latency_is_tolerated_below_the_stale_state_watchdog_and_trips_it_above() {
    let stale_ms = gecko_testkit::load("paper.toml").realtime.stale_state_ns as f64 / 1e6;
    // 2 ms: below the 5 ms watchdog (the state also waits up to one 1 ms tick).
    let (stack, onset) = with_state_delay(2000);
    let o = &stack.o;
    let window: Vec<&CommandSample> = o
        .commands
        .iter()
        .filter(|c| c.publish_ns > onset + 100_000_000 && c.publish_ns < onset + 2_000_000_000)
        .collect();
    assert!(window.len() > 1000, "{} commands", window.len());
    let failsafe_below = window
        .iter()
        .filter(|c| c.flags & command_flags::FAILSAFE != 0)
        .count() as f64
        / window.len() as f64;
    let mut ages: Vec<u64> = window
        .iter()
        .map(|c| c.publish_ns.saturating_sub(c.state_stamp_ns))
        .collect();
    ages.sort_unstable();
    let median_age = ms(ages[ages.len() / 2]);
    assert!(
        median_age >= 2.0,
        "commands answer states {median_age:.2} ms old: the delay did not apply"
    );
    assert!(
        failsafe_below < 0.25,
        "{:.0} % of the commands were failsafe with 2 ms of latency",
        100.0 * failsafe_below
    );

    // 10 ms: every state is older than the watchdog's 5 ms when it arrives.
    stack.stop();
    let (stack, onset) = with_state_delay(10_000);
    let o = &stack.o;
    let trip = o
        .command_after(onset, true)
        .unwrap_or_else(|| panic!("10 ms of state latency never tripped the watchdog"));
    let detection = ms(trip.publish_ns.saturating_sub(onset));
    let after: Vec<&CommandSample> = o
        .commands
        .iter()
        .filter(|c| c.publish_ns > onset + 20_000_000 && c.publish_ns < onset + 2_000_000_000)
        .collect();
    assert!(after.len() > 1000, "{} commands", after.len());
    assert!(
        after.iter().all(|c| c.flags & command_flags::FAILSAFE != 0),
        "a 10 ms old state was used by the control law"
    );
    // The plant does not apply them either: each answers a state more than its 5 ms
    // stale-command limit old, so it is late and the plant's own hold takes over.
    let held = o
        .truths
        .iter()
        .rev()
        .take(1000)
        .filter(|t| t.holding != 0)
        .count();
    assert!(
        held > 750,
        "the plant applied commands that answer 10 ms old states: {held} of 1000 steps held"
    );
    // It trips once the newest state is older than the threshold, without a long wait.
    assert!(
        detection <= DETECTED_WITHIN_MS,
        "failsafe {detection:.2} ms after the latency began (watchdog {stale_ms} ms)"
    );
    eprintln!(
        "state latency 2 ms: {:.1} % failsafe commands, median state age at the command \
         {median_age:.2} ms; 10 ms: failsafe {detection:.2} ms after the first late state, \
         then every command",
        100.0 * failsafe_below
    );
    stack.stop();
}

#[test]
fn a_joint_qp_that_clarabel_cannot_solve_falls_back_to_the_paper_cascade_and_is_counted() {
    use gecko_control::{Controller, FilterStatus};
    let mut s = gecko_testkit::load("paper.toml");
    s.controller.filter.joint_max_iter = 1;
    s.controller.filter.joint_fast_path = false;
    // In the process: every tick that calls Clarabel ends at max_iter (MaxIterations, not
    // Solved) and gets the braking paper cascade's answer within the same tick.
    let mut ctl = Controller::new(s.controller.clone()).unwrap_or_else(|e| panic!("{e}"));
    let mut plant = gecko_plant::Plant::new(s.plant, s.initial);
    let mut fallbacks = 0u64;
    // Tick times [us] of the fallback ticks and of the others.
    let (mut fallback_us, mut other_us) = (Vec::new(), Vec::new());
    let mut min_h_obst = f64::INFINITY;
    let steps = (s.duration_s / s.controller.dt_s).round() as u64;
    for k in 0..steps {
        let x = plant.state().measure();
        let started = Instant::now();
        let cmd = ctl.step(k as f64 * s.controller.dt_s, &x);
        let us = started.elapsed().as_secs_f64() * 1e6;
        if cmd.status == FilterStatus::SolverFallback {
            fallbacks += 1;
            fallback_us.push(us);
            assert_eq!(cmd.qp_iterations, 1, "tick {k}: Clarabel ran past max_iter");
        } else {
            other_us.push(us);
        }
        min_h_obst = min_h_obst.min(cmd.h_obst);
        let truth = plant.step(cmd.thrust_n, cmd.torque_nm);
        assert!(
            !truth.detached && !truth.non_finite && truth.slide_distance_m == 0.0,
            "tick {k}: the fallback lost the drone (slide {} m)",
            truth.slide_distance_m
        );
    }
    assert!(
        fallbacks > 1000,
        "only {fallbacks} fallbacks with max_iter = 1"
    );
    assert_eq!(ctl.counters().solver_fallback, fallbacks, "not counted");
    assert!(
        min_h_obst >= -0.02,
        "the fallback entered the obstacle: {min_h_obst}"
    );

    // Through the processes (lockstep: deterministic), from the config key: the same ticks
    // fall back, the commands say so, and the controller logs the count.
    let dir = scratch("qp");
    let config = fixture("qp-fails.toml");
    let p = format!("gecko-test-{}-qp", std::process::id());
    let mut run = Command::new(gecko_testkit::gecko_exe());
    run.args([
        "run",
        "--lockstep",
        "--no-plots",
        "--prefix",
        &p,
        "--config",
    ])
    .arg(&config)
    .arg("--out")
    .arg(&dir);
    let (code, stderr, _) = exits_within(run, Duration::from_secs(120));
    assert_eq!(code, Some(0), "{stderr}");
    let trace = std::fs::read_to_string(dir.join("trace.csv")).unwrap_or_default();
    let in_trace = trace
        .lines()
        .filter(|l| l.contains(",solver_fallback,"))
        .count() as u64;
    assert_eq!(in_trace, fallbacks, "fallback ticks through the stack");
    assert!(
        stderr.contains("joint QP not solved"),
        "the controller did not log its fallbacks"
    );
    eprintln!(
        "QP not solved (max_iter = 1): {fallbacks} of {steps} ticks fell back, each within its \
         tick (p50 / p99 {:.1} / {:.1} us; other ticks {:.1} / {:.1} us); min h_obst \
         {min_h_obst:+.4} m^2",
        quantile(&mut fallback_us, 0.5),
        quantile(&mut fallback_us, 0.99),
        quantile(&mut other_us, 0.5),
        quantile(&mut other_us, 0.99),
    );
}
