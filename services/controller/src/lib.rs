//! gecko's controller process: a 1 kHz loop around [`gecko_control::Controller`].
//!
//! Inputs: `<prefix>/state` (newest sample, never blocks). Outputs: `<prefix>/command` (one per
//! tick), `<prefix>/health` (10 Hz). Real time: ticks on absolute CLOCK_MONOTONIC deadlines
//! (clock_nanosleep, not iceoryx2's WaitSet, whose timeouts round up to the millisecond).
//! Lockstep: answers each new state once, as soon as it arrives.
//!
//! Watchdogs (thresholds in the config's `[realtime]`): tick lateness, deadline misses,
//! compute over budget, state age. On a stale or missing state, or after N consecutive
//! misses, the loop publishes the failsafe hold ([`gecko_control::Controller::hold_command`])
//! from the newest valid state, says so on its health topic and in the log, and goes back to
//! the control law as soon as fresh state returns. Input states that are not finite, not
//! physical, stamped in the future or whose seq goes backwards are rejected and counted
//! ([`validate_state`]); seq is compared per publisher, so a restarted plant (a new publisher,
//! seq from 0 again) is followed.
//!
//! The control law restarts (the controller is built again: its trajectory clock, held heading
//! and the joint filter's last thrust) when the state's `sim_time_s` goes back or a new
//! publisher sends the state: a looping plant (`gecko soak`) or a restarted one. That rebuild
//! allocates (once per restart, not per tick) and is counted (`resets`).
//!
//! A joint-QP answer that Clarabel did not solve (its status not Solved/AlmostSolved, e.g.
//! `MaxIterations`, or our own row check failed) is replaced by the paper cascade, braking,
//! within the same tick (`FilterStatus::SolverFallback` on the command); the loop counts those
//! ticks (`solver_fallbacks`) and logs the count. Before any port is opened, [`preflight::check`]
//! refuses to start on a /dev/shm without room or on iceoryx2 directories of another user.

pub mod preflight;

use std::time::Duration;

use gecko_config::Scenario;
use gecko_control::{Command, FilterStatus, WallState};
use gecko_msgs::{
    command_flags, make_node, node_kind, now_ns, publisher, run_state, subscriber, CommandSample,
    HealthSample, StateSample, Topic, TopicError,
};
use gecko_planner::pilot::{Pilot, PlanWait};

/// Why the controller process stopped with an error.
#[derive(Debug, thiserror::Error)]
pub enum ControllerError {
    /// The control core could not be built.
    #[error(transparent)]
    Control(#[from] gecko_control::ControlError),
    /// The controller with its planner could not be built.
    #[error(transparent)]
    Pilot(#[from] gecko_planner::pilot::PilotError),
    /// A node, service or port could not be opened.
    #[error(transparent)]
    Topic(#[from] TopicError),
    /// A port could not be created or used.
    #[error("iceoryx2: {0}")]
    Port(String),
    /// A start-up check failed.
    #[error(transparent)]
    Preflight(#[from] preflight::PreflightError),
}

fn port_err(e: impl std::fmt::Debug) -> ControllerError {
    ControllerError::Port(format!("{e:?}"))
}

/// How the loop is clocked.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Clocking {
    /// Every tick on its own absolute deadline.
    RealTime,
    /// One command per new state, as soon as it arrives.
    Lockstep,
}

/// What the loop counted, also published as health.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Counters {
    /// Ticks run.
    pub ticks: u64,
    /// Ticks started later than `deadline_miss_ns`.
    pub deadline_misses: u64,
    /// Ticks computing longer than the budget.
    pub over_budget: u64,
    /// Transitions into "state stale".
    pub stale_events: u64,
    /// Ticks that published the failsafe hold.
    pub failsafe_ticks: u64,
    /// Input states rejected.
    pub rejected: u64,
    /// Ticks whose joint-QP answer was rejected and replaced by the paper cascade, braking.
    pub solver_fallbacks: u64,
    /// Restarts of the control law (state time went back, or a new state publisher).
    pub resets: u64,
    /// Worst lateness [ns].
    pub worst_lateness_ns: u64,
    /// Worst compute [ns].
    pub worst_compute_ns: u64,
    /// Worst state age at use [ns].
    pub worst_input_age_ns: u64,
}

/// Limits a state sample must respect to be used.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StateLimits {
    /// |p'| above this is not physical [m/s].
    pub max_speed_m_s: f64,
    /// A sample time more than this ahead of the receiver's clock is refused [ns].
    pub max_future_ns: u64,
}

/// Checks a state sample from outside: finite, physical, newer than the last one, and not
/// stamped in the future. (A stamp far in the past is caught by the staleness watchdog.)
pub fn validate_state(
    s: &StateSample,
    last_seq: Option<u64>,
    limits: &StateLimits,
    now_ns: u64,
) -> Result<WallState, &'static str> {
    let x = WallState {
        y: s.y,
        z: s.z,
        y_dot: s.y_dot,
        z_dot: s.z_dot,
        beta: s.beta,
        gamma: s.gamma,
        beta_dot: s.beta_dot,
        gamma_dot: s.gamma_dot,
    };
    if !x.is_finite() || !s.sim_time_s.is_finite() {
        return Err("not finite");
    }
    if s.beta.abs() > std::f64::consts::PI
        || s.gamma.abs() >= std::f64::consts::FRAC_PI_2
        || s.y_dot.hypot(s.z_dot) > limits.max_speed_m_s
    {
        return Err("not physical");
    }
    if s.stamp_ns > now_ns.saturating_add(limits.max_future_ns) {
        return Err("stamped in the future");
    }
    if last_seq.is_some_and(|l| s.seq <= l) {
        return Err("seq not increasing");
    }
    Ok(x)
}

/// Test-only faults the loop can be asked to inject (hidden CLI flags).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Faults {
    /// After this many ticks the loop hangs (sleeps forever without ticking or pinging the
    /// systemd watchdog), to test that a hung loop is noticed.
    pub hang_after_ticks: Option<u64>,
}

/// The newest valid state, with the publisher it came from.
#[derive(Debug, Clone, Copy)]
struct Latest {
    sample: StateSample,
    state: WallState,
    origin: u128,
}

/// Runs the controller loop until SIGTERM/SIGINT. Returns its counters.
pub fn run(
    scenario: &Scenario,
    prefix: &str,
    clocking: Clocking,
) -> Result<Counters, ControllerError> {
    run_with_faults(scenario, prefix, clocking, Faults::default())
}

/// [`run`], with test-only faults.
pub fn run_with_faults(
    scenario: &Scenario,
    prefix: &str,
    clocking: Clocking,
    faults: Faults,
) -> Result<Counters, ControllerError> {
    gecko_msgs::quiet_iceoryx2();
    preflight::check()?;
    let rt = scenario.realtime;
    let wait = match clocking {
        Clocking::RealTime => PlanWait::Never,
        Clocking::Lockstep => PlanWait::Deterministic,
    };
    let new_pilot = || Pilot::new(scenario.controller.clone(), scenario.goal_time_s(), wait);
    let mut controller = new_pilot()?;
    let node = make_node("gecko-controller")?;
    let state_sub = subscriber::<StateSample>(&node, prefix, Topic::State, 1)?;
    let command_pub = publisher::<CommandSample>(&node, prefix, Topic::Command)?;
    let health_pub = publisher::<HealthSample>(&node, prefix, Topic::Health)?;
    if clocking == Clocking::RealTime {
        let got = gecko_msgs::rt::apply(rt.sched_fifo_priority, rt.cpu, rt.mlockall);
        tracing::info!(
            policy = got.policy,
            priority = got.priority,
            "controller scheduling"
        );
    }
    tracing::info!(
        prefix,
        ?clocking,
        filter = scenario.controller.filter.mode.name(),
        "controller running"
    );
    let mut notifier = gecko_msgs::notify::Notifier::from_env();
    notifier.ready();

    let period_ns = (scenario.controller.dt_s * 1e9).round() as u64;
    let limits = StateLimits {
        max_speed_m_s: scenario.divergence.max_speed_m_s,
        max_future_ns: 1_000_000,
    };
    let mut c = Counters::default();
    let mut latest: Option<Latest> = None;
    let mut logged_fallbacks = 0u64;
    let mut last_answered: Option<u64> = None;
    let mut seq = 0u64;
    let mut stale = false;
    let mut consecutive_misses = 0u32;
    let mut next_health = now_ns();
    let mut deadline = now_ns() + period_ns;
    loop {
        let lateness = match clocking {
            Clocking::RealTime => {
                gecko_msgs::rt::sleep_until_ns(deadline);
                now_ns().saturating_sub(deadline)
            }
            Clocking::Lockstep => 0,
        };
        if node.wait(Duration::ZERO).is_err() {
            break;
        }
        let woke = now_ns();
        notifier.watchdog(woke);
        if faults.hang_after_ticks.is_some_and(|n| c.ticks >= n) {
            tracing::error!(ticks = c.ticks, "test fault: the loop hangs");
            loop {
                std::thread::sleep(Duration::from_secs(3600));
            }
        }
        // Newest valid state; never blocks.
        let mut restart = false;
        loop {
            match state_sub.receive() {
                Ok(Some(sample)) => {
                    let s = *sample.payload();
                    let origin = sample.origin().value();
                    let same = latest.filter(|l| l.origin == origin);
                    match validate_state(&s, same.map(|l| l.sample.seq), &limits, now_ns()) {
                        Ok(x) => {
                            restart |= latest.is_some_and(|l| {
                                l.origin != origin || s.sim_time_s < l.sample.sim_time_s
                            });
                            latest = Some(Latest {
                                sample: s,
                                state: x,
                                origin,
                            });
                        }
                        Err(why) => {
                            c.rejected += 1;
                            tracing::warn!(seq = s.seq, why, "state rejected");
                        }
                    }
                }
                Ok(None) => break,
                Err(e) => return Err(port_err(e)),
            }
        }
        if restart {
            // Time went back or another plant took over: the scenario starts again.
            controller = new_pilot()?;
            c.resets += 1;
            last_answered = None;
            tracing::info!(
                resets = c.resets,
                "state time went back or a new state publisher: the control law starts again"
            );
        }
        if clocking == Clocking::Lockstep {
            // Answer each state once; wait briefly for the next one.
            let fresh = latest.is_some_and(|l| last_answered.is_none_or(|a| l.sample.seq > a));
            if !fresh {
                std::thread::sleep(Duration::from_micros(10));
                continue;
            }
        }
        c.ticks += 1;
        if lateness > rt.deadline_miss_ns {
            c.deadline_misses += 1;
            consecutive_misses += 1;
        } else {
            consecutive_misses = 0;
        }
        c.worst_lateness_ns = c.worst_lateness_ns.max(lateness);
        let Some(Latest {
            sample: s,
            state: x,
            ..
        }) = latest
        else {
            // Nothing to hold from yet: the plant holds on its own while no command comes.
            deadline += period_ns;
            continue;
        };
        let age = woke.saturating_sub(s.stamp_ns);
        c.worst_input_age_ns = c.worst_input_age_ns.max(age);
        let state_stale = clocking == Clocking::RealTime && age > rt.stale_state_ns;
        let failsafe = state_stale || consecutive_misses >= rt.failsafe_after_misses;
        if state_stale != stale {
            stale = state_stale;
            if stale {
                c.stale_events += 1;
                tracing::warn!(age_us = age / 1000, "state stale: failsafe hold");
            } else {
                tracing::info!("fresh state again: control law resumes");
            }
        }
        let cmd = if failsafe {
            c.failsafe_ticks += 1;
            controller.hold_command(&x)
        } else {
            controller.step(s.sim_time_s, &x)
        };
        c.solver_fallbacks += u64::from(cmd.status == FilterStatus::SolverFallback);
        let compute = now_ns().saturating_sub(woke);
        c.worst_compute_ns = c.worst_compute_ns.max(compute);
        c.over_budget += u64::from(compute > rt.compute_budget_ns);
        seq += 1;
        let sample = command_sample(seq, &s, &cmd, lateness, failsafe);
        let loaned = command_pub.loan_uninit().map_err(port_err)?;
        loaned.write_payload(sample).send().map_err(port_err)?;
        last_answered = Some(s.seq);

        if woke >= next_health {
            next_health = woke + rt.health_period_ns;
            if c.solver_fallbacks > logged_fallbacks {
                tracing::warn!(
                    new = c.solver_fallbacks - logged_fallbacks,
                    total = c.solver_fallbacks,
                    "joint QP not solved: the paper cascade, braking, answered instead"
                );
                logged_fallbacks = c.solver_fallbacks;
            }
            let h = health(
                &c,
                seq,
                if failsafe {
                    run_state::FAILSAFE
                } else {
                    run_state::RUNNING
                },
            );
            let loaned = health_pub.loan_uninit().map_err(port_err)?;
            loaned.write_payload(h).send().map_err(port_err)?;
        }
        if clocking == Clocking::RealTime {
            deadline += period_ns;
            let now = now_ns();
            if now > deadline + period_ns {
                // Overran by more than a period: skip the missed deadlines rather than burst.
                let behind = (now - deadline) / period_ns;
                deadline += behind * period_ns;
            }
        }
    }
    notifier.stopping();
    let h = health(&c, seq, run_state::STOPPING);
    if let Ok(loaned) = health_pub.loan_uninit() {
        let _ = loaned.write_payload(h).send();
    }
    tracing::info!(?c, "controller stopped");
    Ok(c)
}

fn command_sample(
    seq: u64,
    s: &StateSample,
    cmd: &Command,
    lateness_ns: u64,
    failsafe: bool,
) -> CommandSample {
    let mut flags = 0;
    if failsafe {
        flags |= command_flags::FAILSAFE;
    }
    if cmd.pressing {
        flags |= command_flags::PRESSING;
    }
    if cmd.saturated {
        flags |= command_flags::SATURATED;
    }
    CommandSample {
        seq,
        state_seq: s.seq,
        state_stamp_ns: s.stamp_ns,
        publish_ns: now_ns(),
        tick_lateness_ns: lateness_ns,
        thrust_n: cmd.thrust_n,
        torque_nm: cmd.torque_nm,
        tau_beta: cmd.tau_beta,
        tau_gamma: cmd.tau_gamma,
        accel: cmd.accel,
        nominal: [cmd.nominal.0, cmd.nominal.1, cmd.nominal.2],
        h_obst: cmd.h_obst,
        h_slip: cmd.h_slip,
        reference_m: cmd.reference,
        slack: cmd.slack,
        filter_status: cmd.status as u8,
        flags,
        _pad: [0; 6],
    }
}

fn health(c: &Counters, last_seq: u64, state: u8) -> HealthSample {
    HealthSample {
        node: node_kind::CONTROLLER,
        state,
        _pad: [0; 2],
        pid: std::process::id(),
        stamp_ns: now_ns(),
        ticks: c.ticks,
        deadline_misses: c.deadline_misses,
        over_budget: c.over_budget,
        stale_events: c.stale_events,
        failsafe_ticks: c.failsafe_ticks,
        rejected: c.rejected,
        worst_lateness_ns: c.worst_lateness_ns,
        worst_compute_ns: c.worst_compute_ns,
        worst_input_age_ns: c.worst_input_age_ns,
        last_seq,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const LIMITS: StateLimits = StateLimits {
        max_speed_m_s: 5.0,
        max_future_ns: 1_000_000,
    };
    const NOW: u64 = 10_000_000_000;

    fn ok_state() -> StateSample {
        StateSample {
            seq: 5,
            gamma: 0.3,
            stamp_ns: NOW,
            ..Default::default()
        }
    }

    fn check(s: StateSample, last: Option<u64>) -> Result<WallState, &'static str> {
        validate_state(&s, last, &LIMITS, NOW)
    }

    #[test]
    fn bad_states_are_rejected() {
        assert!(check(ok_state(), Some(4)).is_ok());
        assert_eq!(
            check(
                StateSample {
                    y: f64::NAN,
                    ..ok_state()
                },
                None
            ),
            Err("not finite")
        );
        assert_eq!(
            check(
                StateSample {
                    z_dot: f64::INFINITY,
                    ..ok_state()
                },
                None
            ),
            Err("not finite")
        );
        assert_eq!(
            check(
                StateSample {
                    sim_time_s: f64::NAN,
                    ..ok_state()
                },
                None
            ),
            Err("not finite")
        );
        assert_eq!(
            check(
                StateSample {
                    beta: 3.5,
                    ..ok_state()
                },
                None
            ),
            Err("not physical")
        );
        assert_eq!(
            check(
                StateSample {
                    gamma: 1.6,
                    ..ok_state()
                },
                None
            ),
            Err("not physical")
        );
        assert_eq!(
            check(
                StateSample {
                    y_dot: 4.0,
                    z_dot: 4.0,
                    ..ok_state()
                },
                None
            ),
            Err("not physical")
        );
        assert_eq!(check(ok_state(), Some(5)), Err("seq not increasing"));
        assert_eq!(check(ok_state(), Some(9)), Err("seq not increasing"));
        assert_eq!(
            check(
                StateSample {
                    stamp_ns: NOW + 2_000_000,
                    ..ok_state()
                },
                None
            ),
            Err("stamped in the future")
        );
        assert!(check(
            StateSample {
                stamp_ns: NOW + 500_000,
                ..ok_state()
            },
            None
        )
        .is_ok());
    }
}
