//! The loopback plant process: [`crate::Plant`] behind iceoryx2.
//!
//! Inputs: `<prefix>/command` (newest sample). Outputs: `<prefix>/state` after every step,
//! `<prefix>/truth` for every step, `<prefix>/health` at 10 Hz. Real time: one step per 1 ms
//! on its own absolute CLOCK_MONOTONIC deadlines with the newest command; between steps it
//! polls for commands every 50 us so that their arrival time is measured. Lockstep: it steps
//! only once the command that answers its last state has arrived (deterministic).
//!
//! Watchdog: a command older than `[realtime] stale_command_ms` (or none yet) makes the plant
//! apply the controller's documented hold law itself ([`gecko_control::Controller::hold_command`]);
//! the event is counted, logged and flagged in the truth and health samples.
//!
//! Looping ([`PlantOptions::looping`], `gecko plant --looping`, what `gecko soak` runs): at the
//! end of the duration the scenario starts again from its initial state; seq goes on, the
//! state's `sim_time_s` goes back to 0 (the controller starts its law again when it sees that).
//! Test-only fault ([`PlantFaults`]): each state sample published a fixed time after it was
//! measured and stamped, added latency on the state stream for the controller's watchdog.

use std::collections::VecDeque;
use std::time::Duration;

use gecko_control::{Controller, ControllerParams, FilterMode};
use gecko_msgs::rt::RealtimeParams;
use gecko_msgs::{
    make_node, node_kind, now_ns, publisher, run_state, subscriber, CommandSample, HealthSample,
    Publisher, StateSample, Topic, TopicError, TruthSample,
};
use iceoryx2::port::update_connections::UpdateConnections;

use crate::{Plant, PlantParams, PlantState};

/// Why the plant process stopped with an error.
#[derive(Debug, thiserror::Error)]
pub enum LoopbackError {
    /// A node, service or port could not be opened.
    #[error(transparent)]
    Topic(#[from] TopicError),
    /// A port could not be created or used.
    #[error("iceoryx2: {0}")]
    Port(String),
    /// The hold law could not be built.
    #[error(transparent)]
    Control(#[from] gecko_control::ControlError),
    /// Lockstep: no command answered a state (a controller that is gone, or that rejected the
    /// state as not valid), so the plant would wait for ever.
    #[error("lockstep: no command answered state {seq} within {waited_s} s (is the controller running, and did it accept the state?)")]
    NoAnswer {
        /// The state's seq.
        seq: u64,
        /// How long the plant waited [s].
        waited_s: u64,
    },
}

/// Lockstep: how long the plant waits for the command that answers a state.
const LOCKSTEP_ANSWER_TIMEOUT_NS: u64 = 10_000_000_000;

fn port_err(e: impl std::fmt::Debug) -> LoopbackError {
    LoopbackError::Port(format!("{e:?}"))
}

/// How the plant is clocked.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PlantClocking {
    /// One step per period on its own clock.
    RealTime,
    /// One step per answering command.
    Lockstep,
}

/// How a plant run ended, and what it counted.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct PlantReport {
    /// Steps taken.
    pub steps: u64,
    /// Transitions into "command stale".
    pub stale_events: u64,
    /// Steps under the plant's own hold.
    pub hold_steps: u64,
    /// Commands rejected (not finite, not newer than the newest one, or answering a state
    /// older than this pass through the scenario: another plant's).
    pub rejected: u64,
    /// The drone left the wall.
    pub detached: bool,
    /// Stopped by SIGTERM/SIGINT before the end.
    pub interrupted: bool,
    /// Times the scenario started again from its initial state (looping).
    pub loops: u64,
}

/// Test-only faults of the plant process (hidden `gecko plant --fault-...` flags).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct PlantFaults {
    /// Each state sample is published this long after it was measured and stamped [ns]
    /// (0: no delay): latency added on the state stream. The physics does not wait for it.
    pub state_delay_ns: u64,
    /// The delay applies to the states from this simulated time on [s].
    pub state_delay_from_s: f64,
}

/// How the plant process runs, besides its scenario.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct PlantOptions {
    /// At the end of the duration, start again from the initial state (until stopped).
    pub looping: bool,
    /// Test-only faults.
    pub faults: PlantFaults,
}

/// The state publisher, with the test-only delay line in front of it. The queue is sized once
/// for the delay, so holding samples back allocates nothing per step.
struct StateOut {
    publisher: Publisher<StateSample>,
    delay_ns: u64,
    delay_from_s: f64,
    queue: VecDeque<StateSample>,
}

impl StateOut {
    fn new(publisher: Publisher<StateSample>, faults: &PlantFaults, period_ns: u64) -> Self {
        let held = if faults.state_delay_ns > 0 {
            (faults.state_delay_ns / period_ns.max(1)) as usize + 16
        } else {
            0
        };
        StateOut {
            publisher,
            delay_ns: faults.state_delay_ns,
            delay_from_s: faults.state_delay_from_s,
            queue: VecDeque::with_capacity(held),
        }
    }

    fn publish(&self, s: StateSample) -> Result<(), LoopbackError> {
        self.publisher
            .loan_uninit()
            .map_err(port_err)?
            .write_payload(s)
            .send()
            .map_err(port_err)?;
        Ok(())
    }

    /// Publishes `s` now, or queues it until its stamp plus the delay.
    fn send(&mut self, s: StateSample) -> Result<(), LoopbackError> {
        if self.delay_ns == 0 || s.sim_time_s < self.delay_from_s {
            return self.publish(s);
        }
        if self.queue.len() == self.queue.capacity() {
            // Cannot happen with the queue sized for the delay; never grow it on the hot path.
            if let Some(oldest) = self.queue.pop_front() {
                self.publish(oldest)?;
            }
        }
        self.queue.push_back(s);
        self.flush(now_ns())
    }

    /// Publishes the queued samples that are due.
    fn flush(&mut self, now: u64) -> Result<(), LoopbackError> {
        while let Some(s) = self.queue.front().copied() {
            if s.stamp_ns.saturating_add(self.delay_ns) > now {
                break;
            }
            self.queue.pop_front();
            self.publish(s)?;
        }
        Ok(())
    }
}

fn valid(c: &CommandSample) -> bool {
    c.thrust_n.is_finite() && c.torque_nm.iter().all(|t| t.is_finite())
}

/// The state sample of plant step `k` at `sim_time_s`, stamped `stamp_ns`.
pub fn state_sample(k: u64, sim_time_s: f64, s: &PlantState, stamp_ns: u64) -> StateSample {
    let x = s.measure();
    StateSample {
        seq: k,
        stamp_ns,
        sim_time_s,
        y: x.y,
        z: x.z,
        y_dot: x.y_dot,
        z_dot: x.z_dot,
        beta: x.beta,
        gamma: x.gamma,
        beta_dot: x.beta_dot,
        gamma_dot: x.gamma_dot,
    }
}

/// What a plant applied over one step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AppliedCommand {
    /// Thrust [N].
    pub thrust_n: f64,
    /// Body torque [N m].
    pub torque_nm: [f64; 3],
    /// [`TruthSample::command_seq`].
    pub command_seq: u64,
    /// [`TruthSample::command_received_ns`].
    pub received_ns: u64,
}

/// The truth sample of step `k`, which began in `before` with `applied` held over it; h_obst
/// is the nearest obstacle's, from the plant's own position.
pub fn truth_sample(
    k: u64,
    applied: &AppliedCommand,
    truth: &crate::Truth,
    before: &PlantState,
    obstacles: &[gecko_control::Obstacle],
    holding: bool,
) -> TruthSample {
    let h_obst = obstacles
        .iter()
        .map(|o| o.h(before.y, before.z))
        .fold(f64::INFINITY, f64::min);
    TruthSample {
        seq: k,
        command_seq: applied.command_seq,
        command_received_ns: applied.received_ns,
        thrust_n: applied.thrust_n,
        torque_nm: applied.torque_nm,
        lambda1: truth.lambda1,
        lambda2: truth.lambda2,
        h_slip: truth.h_slip,
        h_obst,
        slide_distance_m: truth.slide_distance_m,
        slide_speed_m_s: before.slide_speed,
        slipping: u8::from(truth.slipping),
        detached: u8::from(truth.detached),
        holding: u8::from(holding),
        _pad: [0; 5],
    }
}

/// What the plant process runs.
#[derive(Debug, Clone)]
pub struct LoopbackParams {
    /// The controller's parameters: the hold law, the obstacles (for the truth), the tick.
    pub controller: ControllerParams,
    /// The physics.
    pub plant: PlantParams,
    /// The initial state.
    pub initial: PlantState,
    /// Simulated duration [s].
    pub duration_s: f64,
    /// Watchdog thresholds and scheduling.
    pub realtime: RealtimeParams,
}

/// Runs the plant from the initial state for its duration.
pub fn run(
    scenario: &LoopbackParams,
    prefix: &str,
    clocking: PlantClocking,
) -> Result<PlantReport, LoopbackError> {
    run_with(scenario, prefix, clocking, PlantOptions::default())
}

/// [`run`], looping and with test-only faults as `options` say.
pub fn run_with(
    scenario: &LoopbackParams,
    prefix: &str,
    clocking: PlantClocking,
    options: PlantOptions,
) -> Result<PlantReport, LoopbackError> {
    gecko_msgs::quiet_iceoryx2();
    let rt = scenario.realtime;
    let mut hold_params = scenario.controller.clone();
    hold_params.filter.mode = FilterMode::None;
    let hold_law = Controller::new(hold_params)?;
    let obstacles = scenario.controller.obstacles.clone();
    let node = make_node("gecko-plant")?;
    let command_sub = subscriber::<CommandSample>(&node, prefix, Topic::Command, 1)?;
    let state_pub = publisher::<StateSample>(&node, prefix, Topic::State)?;
    let truth_pub = publisher::<TruthSample>(&node, prefix, Topic::Truth)?;
    let health_pub = publisher::<HealthSample>(&node, prefix, Topic::Health)?;
    if clocking == PlantClocking::RealTime {
        let got = gecko_msgs::rt::apply(rt.sched_fifo_priority, rt.cpu, rt.mlockall);
        tracing::info!(
            policy = got.policy,
            priority = got.priority,
            "plant scheduling"
        );
    }
    let dt = scenario.controller.dt_s;
    let period_ns = (dt * 1e9).round() as u64;
    let steps = (scenario.duration_s / dt).round() as u64;
    let mut plant = Plant::new(scenario.plant, scenario.initial);
    let mut report = PlantReport::default();
    let mut newest: Option<CommandSample> = None;
    let mut newest_received_ns = 0u64;
    let mut applied_seq: Option<u64> = None;
    let mut holding = false;
    let mut worst_age = 0u64;
    let mut next_health = now_ns();
    tracing::info!(
        prefix,
        ?clocking,
        steps,
        looping = options.looping,
        "plant running"
    );
    if options.faults.state_delay_ns > 0 {
        tracing::warn!(
            delay_us = options.faults.state_delay_ns / 1000,
            from_s = options.faults.state_delay_from_s,
            "test fault: state samples are published late"
        );
    }
    let mut state_out = StateOut::new(state_pub, &options.faults, period_ns);
    let mut notifier = gecko_msgs::notify::Notifier::from_env();
    notifier.ready();

    let publish_state = |out: &mut StateOut,
                         k: u64,
                         sim_time_s: f64,
                         s: &PlantState|
     -> Result<u64, LoopbackError> {
        let stamp = now_ns();
        out.send(state_sample(k, sim_time_s, s, stamp))?;
        Ok(stamp)
    };
    let mut state_stamp = publish_state(&mut state_out, 0, 0.0, plant.state())?;
    // A command is followed only if it answers a state of this pass through the scenario. One
    // that answers an older state (a previous plant's, kept by a controller that has not seen
    // this plant yet, or the previous pass's) was computed for another state: applied to this
    // one it can tip the drone off the wall within two steps (a pitch-down torque at pitch 0).
    let mut pass_start_ns = state_stamp;
    let mut waiting_since = state_stamp;
    let mut deadline = state_stamp + period_ns;
    let mut k = 0u64;
    // The step at which the current pass through the scenario began.
    let mut loop_start = 0u64;
    while options.looping || k < steps {
        // Collect commands until it is time to step (real time) or the answer is here (lockstep).
        loop {
            if node.wait(Duration::ZERO).is_err() {
                report.interrupted = true;
                break;
            }
            loop {
                match command_sub.receive() {
                    Ok(Some(sample)) => {
                        let c = *sample.payload();
                        // Order by the sample's own publish time, not by seq: a restarted
                        // controller starts its seq again at 1 and must still be followed.
                        if !valid(&c)
                            || c.state_stamp_ns < pass_start_ns
                            || newest.is_some_and(|n| c.publish_ns <= n.publish_ns)
                        {
                            report.rejected += 1;
                            continue;
                        }
                        newest = Some(c);
                        newest_received_ns = now_ns();
                    }
                    Ok(None) => break,
                    Err(e) => return Err(port_err(e)),
                }
            }
            let now = now_ns();
            state_out.flush(now)?;
            match clocking {
                PlantClocking::RealTime if now >= deadline => break,
                PlantClocking::RealTime => {
                    gecko_msgs::rt::sleep_until_ns(deadline.min(now + 50_000));
                }
                PlantClocking::Lockstep if newest.is_some_and(|c| c.state_seq == k) => break,
                PlantClocking::Lockstep => {
                    if now.saturating_sub(waiting_since) > LOCKSTEP_ANSWER_TIMEOUT_NS {
                        return Err(LoopbackError::NoAnswer {
                            seq: k,
                            waited_s: LOCKSTEP_ANSWER_TIMEOUT_NS / 1_000_000_000,
                        });
                    }
                    // A controller that subscribed after the last send gets it from the
                    // history only on the publisher's next action: offer it again.
                    if now.saturating_sub(state_stamp) > 1_000_000 {
                        state_out.publisher.update_connections().map_err(port_err)?;
                        state_stamp = now;
                    }
                    std::thread::sleep(Duration::from_micros(10))
                }
            }
        }
        if report.interrupted {
            break;
        }
        let now = now_ns();
        notifier.watchdog(now);
        let x = plant.state().measure();
        let fresh = match (clocking, newest) {
            (PlantClocking::Lockstep, Some(c)) => Some(c),
            (PlantClocking::RealTime, Some(c))
                if now.saturating_sub(c.publish_ns) <= rt.stale_command_ns =>
            {
                Some(c)
            }
            _ => None,
        };
        if let Some(c) = newest {
            worst_age = worst_age.max(now.saturating_sub(c.publish_ns));
        }
        let is_holding = fresh.is_none();
        if is_holding != holding {
            holding = is_holding;
            if holding {
                report.stale_events += 1;
                tracing::warn!(step = k, "command stale or missing: the plant holds");
            } else {
                tracing::info!(
                    step = k,
                    "fresh command: the plant follows the controller again"
                );
            }
        }
        let (thrust, torque, command_seq, received) = match fresh {
            Some(c) => {
                let first = applied_seq != Some(c.seq);
                applied_seq = Some(c.seq);
                (
                    c.thrust_n,
                    c.torque_nm,
                    c.seq,
                    if first { newest_received_ns } else { 0 },
                )
            }
            None => {
                report.hold_steps += 1;
                let h = hold_law.hold_command(&x);
                (h.thrust_n, h.torque_nm, u64::MAX, 0)
            }
        };
        let state_before = *plant.state();
        let truth = plant.step(thrust, torque);
        let applied = AppliedCommand {
            thrust_n: thrust,
            torque_nm: torque,
            command_seq,
            received_ns: received,
        };
        let t = truth_sample(k, &applied, &truth, &state_before, &obstacles, is_holding);
        truth_pub
            .loan_uninit()
            .map_err(port_err)?
            .write_payload(t)
            .send()
            .map_err(port_err)?;
        k += 1;
        report.steps = k;
        if truth.detached || truth.non_finite {
            report.detached = truth.detached;
            tracing::error!(
                step = k,
                detached = truth.detached,
                "plant stopped: the drone left the wall or the state is not finite"
            );
            break;
        }
        let new_pass = options.looping && k - loop_start >= steps;
        if new_pass {
            plant = Plant::new(scenario.plant, scenario.initial);
            loop_start = k;
            report.loops += 1;
            tracing::info!(
                step = k,
                loops = report.loops,
                "end of the scenario: it starts again from its initial state"
            );
        }
        let sim_time_s = (k - loop_start) as f64 * dt;
        state_stamp = publish_state(&mut state_out, k, sim_time_s, plant.state())?;
        if new_pass {
            // The last pass's command answered its last state, not this initial one.
            pass_start_ns = state_stamp;
            newest = None;
        }
        waiting_since = state_stamp;
        if now >= next_health {
            next_health = now + rt.health_period_ns;
            let h = health(
                &report,
                k,
                worst_age,
                if holding {
                    run_state::FAILSAFE
                } else {
                    run_state::RUNNING
                },
            );
            health_pub
                .loan_uninit()
                .map_err(port_err)?
                .write_payload(h)
                .send()
                .map_err(port_err)?;
        }
        deadline += period_ns;
        if clocking == PlantClocking::RealTime && now_ns() > deadline + period_ns {
            deadline = now_ns() + period_ns;
        }
    }
    notifier.stopping();
    let h = health(&report, k, worst_age, run_state::STOPPING);
    if let Ok(loaned) = health_pub.loan_uninit() {
        let _ = loaned.write_payload(h).send();
    }
    tracing::info!(?report, "plant stopped");
    Ok(report)
}

fn health(r: &PlantReport, last_seq: u64, worst_age: u64, state: u8) -> HealthSample {
    HealthSample {
        node: node_kind::PLANT,
        state,
        _pad: [0; 2],
        pid: std::process::id(),
        stamp_ns: now_ns(),
        ticks: r.steps,
        deadline_misses: 0,
        over_budget: 0,
        stale_events: r.stale_events,
        failsafe_ticks: r.hold_steps,
        rejected: r.rejected,
        worst_lateness_ns: 0,
        worst_compute_ns: 0,
        worst_input_age_ns: worst_age,
        last_seq,
    }
}
