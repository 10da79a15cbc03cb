//! The loopback plant process: the plant rig ([`gecko_plant::Rig`]) as a node on gecko's
//! runtime.
//!
//! Inputs: `<prefix>/command` (newest sample). Outputs: `<prefix>/state` after every step,
//! `<prefix>/truth` for every step, `<prefix>/health` at 10 Hz. Real time: one step per
//! period on absolute deadlines with the newest command; after a step the command port is
//! read without sleeping for `[realtime] spin_us` (`spin_late_us` while the command is late)
//! or until the command that answers the step's state has come, then every 50 us, so that the arrival of a command is measured. Lockstep: it steps only once
//! the command that answers its last state has arrived (deterministic).
//!
//! The decisions are [`LoopbackNode`]'s `update`, with time injected:
//! * a command older than `[realtime] stale_command_ms` (or none yet), or one that answers a
//!   state older than that (late: counted), makes the rig hold; the event is counted, logged
//!   and flagged in the truth and health samples;
//! * a command is followed only if it answers a state of this pass through the scenario and
//!   is newer (by its publish time: a restarted controller starts its seq again) than the
//!   newest one; others are refused and counted;
//! * lockstep: a state not answered within 10 s is an error (no controller, or one that
//!   refused the state); a state not answered within 1 ms is offered again, for a controller
//!   that subscribed after it was sent;
//! * looping ([`PlantOptions::looping`], `gecko soak`): at the end of the duration the
//!   scenario starts again from its initial state; seq goes on, `sim_time_s` goes back to 0.
//!
//! Test-only fault ([`PlantFaults`]): each state sample published a fixed time after it was
//! measured and stamped, latency on the state stream for the controller's watchdog. The
//! delay line is the ports', not the node's: the node's decisions do not see it.

pub mod cli;

use std::collections::VecDeque;

use gecko_config::RealtimeParams;
use gecko_control::ControllerParams;
use gecko_msgs::{node_kind, run_state, CommandSample, HealthSample, StateSample, TruthSample};
use gecko_plant::{Follow, PlantParams, PlantState, Rig};
use gecko_runtime::executor::{
    self, Clocking, Inbox, LoopFaults, Node, Ports, Schedule, Step, Tick,
};
use gecko_runtime::{
    make_node, now_ns, publisher, subscriber, topic, IpcNode, PortError, Publisher, Received,
    Subscriber,
};

/// Why the plant process stopped with an error.
#[derive(Debug, thiserror::Error)]
pub enum LoopbackError {
    /// A node, topic or port failed.
    #[error(transparent)]
    Port(#[from] PortError),
    /// The hold law could not be built.
    #[error(transparent)]
    Control(#[from] gecko_control::ControlError),
    /// Lockstep: no command answered a state (a controller that is gone, or that rejected the
    /// state as not valid), so the plant would wait for ever.
    #[error("lockstep: no command answered state {seq} within {waited_s} s (is the controller running, and did it accept the state?)")]
    NoAnswer {
        /// The state's seq.
        seq: u64,
        /// How long the plant waited \[s\].
        waited_s: u64,
    },
}

/// Lockstep: how long the plant waits for the command that answers a state.
pub const LOCKSTEP_ANSWER_TIMEOUT_NS: u64 = 10_000_000_000;
/// Lockstep: a state unanswered this long is offered again.
pub const REOFFER_AFTER_NS: u64 = 1_000_000;
/// Real time: how often the command port is read between steps.
pub const POLL_NS: u64 = 50_000;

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
    /// Commands not followed because the state they answer was older than
    /// `stale_command_ms` (the hold took over).
    pub late_commands: u64,
}

/// Test-only faults of the plant process (hidden `gecko plant --fault-...` flags).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct PlantFaults {
    /// Each state sample is published this long after it was measured and stamped \[ns\]
    /// (0: no delay): latency added on the state stream. The physics does not wait for it.
    pub state_delay_ns: u64,
    /// The delay applies to the states from this simulated time on \[s\].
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

/// What the plant process runs.
#[derive(Debug, Clone)]
pub struct LoopbackParams {
    /// The controller's parameters: the hold law, the obstacles (for the truth), the tick.
    pub controller: ControllerParams,
    /// The physics.
    pub plant: PlantParams,
    /// The initial state.
    pub initial: PlantState,
    /// Simulated duration \[s\].
    pub duration_s: f64,
    /// Watchdog thresholds and scheduling.
    pub realtime: RealtimeParams,
}

/// The commands that arrived since the last update.
pub type LoopbackInputs = Inbox<Received<CommandSample>, 64>;

/// What one update sends.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct LoopbackOutputs {
    /// The step's truth.
    pub truth: Option<TruthSample>,
    /// The state after the step (or the initial one).
    pub state: Option<StateSample>,
    /// Health, at its period.
    pub health: Option<HealthSample>,
    /// Lockstep: offer the last state again to late subscribers.
    pub reoffer_state: bool,
}

/// The loopback plant's decisions.
#[derive(Debug)]
pub struct LoopbackNode {
    rig: Rig,
    clocking: Clocking,
    looping: bool,
    steps_per_pass: u64,
    dt_s: f64,
    stale_command_ns: u64,
    health_period_ns: u64,
    newest: Option<Received<CommandSample>>,
    pass_start_ns: u64,
    state_stamp_ns: u64,
    waiting_since_ns: u64,
    loop_start: u64,
    next_health_ns: u64,
    worst_age_ns: u64,
    report: PlantReport,
    /// The seq of the last command counted as late.
    late_counted: Option<u64>,
}

impl LoopbackNode {
    /// A plant at its initial state.
    pub fn new(
        params: &LoopbackParams,
        clocking: Clocking,
        looping: bool,
    ) -> Result<Self, LoopbackError> {
        let dt_s = params.controller.dt_s;
        Ok(LoopbackNode {
            rig: Rig::new(&params.controller, params.plant, params.initial)?,
            clocking,
            looping,
            steps_per_pass: (params.duration_s / dt_s).round() as u64,
            dt_s,
            stale_command_ns: params.realtime.stale_command_ns,
            health_period_ns: params.realtime.health_period_ns,
            newest: None,
            pass_start_ns: 0,
            state_stamp_ns: 0,
            waiting_since_ns: 0,
            loop_start: 0,
            next_health_ns: 0,
            worst_age_ns: 0,
            report: PlantReport::default(),
            late_counted: None,
        })
    }

    /// What it counted so far.
    pub fn report(&self) -> PlantReport {
        PlantReport {
            steps: self.rig.steps(),
            stale_events: self.rig.hold_events(),
            hold_steps: self.rig.hold_steps(),
            ..self.report
        }
    }

    fn take_commands(&mut self, inputs: &mut LoopbackInputs) {
        for r in inputs.as_slice() {
            let c = &r.payload;
            let valid = c.thrust_n.is_finite() && c.torque_nm.iter().all(|t| t.is_finite());
            if !valid
                || c.state_stamp_ns < self.pass_start_ns
                || self
                    .newest
                    .is_some_and(|n| c.publish_ns <= n.payload.publish_ns)
            {
                self.report.rejected += 1;
                continue;
            }
            self.newest = Some(*r);
        }
        self.report.rejected += inputs.dropped;
        inputs.dropped = 0;
        inputs.clear();
    }

    fn health(&self, now_ns: u64, state: u8) -> HealthSample {
        let r = self.report();
        HealthSample {
            node: node_kind::PLANT,
            state,
            _pad: [0; 2],
            pid: std::process::id(),
            stamp_ns: now_ns,
            ticks: r.steps,
            deadline_misses: 0,
            over_budget: 0,
            stale_events: r.stale_events,
            failsafe_ticks: r.hold_steps,
            rejected: r.rejected,
            worst_lateness_ns: 0,
            worst_compute_ns: 0,
            worst_input_age_ns: self.worst_age_ns,
            last_seq: r.steps,
        }
    }
}

impl Node for LoopbackNode {
    type Inputs = LoopbackInputs;
    type Outputs = LoopbackOutputs;
    type Error = LoopbackError;

    /// The initial state, stamped `now_ns`.
    fn start(&mut self, now_ns: u64) -> Option<LoopbackOutputs> {
        self.pass_start_ns = now_ns;
        self.state_stamp_ns = now_ns;
        self.waiting_since_ns = now_ns;
        self.next_health_ns = now_ns;
        Some(LoopbackOutputs {
            state: Some(self.rig.state_sample(0.0, now_ns)),
            ..Default::default()
        })
    }

    fn update(
        &mut self,
        tick: Tick,
        inputs: &mut LoopbackInputs,
    ) -> Result<Step<LoopbackOutputs>, LoopbackError> {
        let now = tick.now_ns;
        self.take_commands(inputs);
        let k = self.rig.steps();
        if self.clocking == Clocking::Lockstep
            && self.newest.is_none_or(|c| c.payload.state_seq != k)
        {
            if now.saturating_sub(self.waiting_since_ns) > LOCKSTEP_ANSWER_TIMEOUT_NS {
                return Err(LoopbackError::NoAnswer {
                    seq: k,
                    waited_s: LOCKSTEP_ANSWER_TIMEOUT_NS / 1_000_000_000,
                });
            }
            if now.saturating_sub(self.state_stamp_ns) > REOFFER_AFTER_NS {
                self.state_stamp_ns = now;
                return Ok(Step::Publish(LoopbackOutputs {
                    reoffer_state: true,
                    ..Default::default()
                }));
            }
            return Ok(Step::Wait);
        }
        // Real time: a command is followed while it is young and answers a young state (one
        // that answers an old state acts on a drone that has moved since: late, counted).
        let fresh = match (self.clocking, self.newest) {
            (Clocking::Lockstep, Some(c)) => Some(c),
            (_, Some(c)) if now.saturating_sub(c.payload.publish_ns) <= self.stale_command_ns => {
                let late = now.saturating_sub(c.payload.state_stamp_ns) > self.stale_command_ns;
                if late && self.late_counted != Some(c.payload.seq) {
                    self.late_counted = Some(c.payload.seq);
                    self.report.late_commands += 1;
                }
                (!late).then_some(c)
            }
            _ => None,
        };
        if let Some(c) = self.newest {
            self.worst_age_ns = self
                .worst_age_ns
                .max(now.saturating_sub(c.payload.publish_ns));
        }
        let step = self.rig.step(fresh.map(|c| Follow {
            thrust_n: c.payload.thrust_n,
            torque_nm: c.payload.torque_nm,
            command_seq: c.payload.seq,
            id: c.payload.seq,
            received_ns: c.received_ns,
        }));
        match step.hold_changed {
            Some(true) => tracing::warn!(step = k, "command stale or missing: the plant holds"),
            Some(false) => tracing::info!(
                step = k,
                "fresh command: the plant follows the controller again"
            ),
            None => {}
        }
        let mut out = LoopbackOutputs {
            truth: Some(step.truth),
            ..Default::default()
        };
        let k = self.rig.steps();
        if step.ended {
            self.report.detached = step.truth.detached != 0;
            tracing::error!(
                step = k,
                detached = self.report.detached,
                "plant stopped: the drone left the wall or the state is not finite"
            );
            return Ok(Step::Last(out));
        }
        let new_pass = self.looping && k - self.loop_start >= self.steps_per_pass;
        if new_pass {
            self.rig.restart();
            self.loop_start = k;
            self.report.loops += 1;
            tracing::info!(
                step = k,
                loops = self.report.loops,
                "end of the scenario: it starts again from its initial state"
            );
        }
        let sim_time_s = (k - self.loop_start) as f64 * self.dt_s;
        out.state = Some(self.rig.state_sample(sim_time_s, now));
        self.state_stamp_ns = now;
        self.waiting_since_ns = now;
        if new_pass {
            // The last pass's command answered its last state, not this initial one.
            self.pass_start_ns = now;
            self.newest = None;
        }
        if now >= self.next_health_ns {
            self.next_health_ns = now + self.health_period_ns;
            let state = if self.rig.holding() {
                run_state::FAILSAFE
            } else {
                run_state::RUNNING
            };
            out.health = Some(self.health(now, state));
        }
        if !self.looping && k >= self.steps_per_pass {
            return Ok(Step::Last(out));
        }
        Ok(Step::Publish(out))
    }

    fn finish(&mut self, now_ns: u64) -> Option<LoopbackOutputs> {
        Some(LoopbackOutputs {
            health: Some(self.health(now_ns, run_state::STOPPING)),
            ..Default::default()
        })
    }

    /// The command that answers the last state is expected as soon as that state is out, so
    /// that its arrival is taken (and timed) the moment it comes.
    fn expected_ns(&self, inputs: &LoopbackInputs) -> Option<u64> {
        let k = self.rig.steps();
        let answers = |c: &Received<CommandSample>| c.payload.state_seq == k;
        let answered =
            self.newest.as_ref().is_some_and(answers) || inputs.as_slice().iter().any(answers);
        (self.clocking == Clocking::RealTime && !answered).then_some(self.state_stamp_ns)
    }
}

/// The plant's iceoryx2 ports, with the test-only delay line in front of the state
/// publisher. The queue is sized once for the delay, so holding samples back allocates
/// nothing per step.
pub struct LoopbackPorts {
    node: IpcNode,
    commands: Subscriber<topic::Command>,
    state: Publisher<topic::State>,
    truth: Publisher<topic::Truth>,
    health: Publisher<topic::Health>,
    delay_ns: u64,
    delay_from_s: f64,
    queue: VecDeque<StateSample>,
}

impl LoopbackPorts {
    /// Opens the plant's ports under `prefix`.
    pub fn open(prefix: &str, faults: &PlantFaults, period_ns: u64) -> Result<Self, PortError> {
        let node = make_node("gecko-plant")?;
        let held = if faults.state_delay_ns > 0 {
            (faults.state_delay_ns / period_ns.max(1)) as usize + 16
        } else {
            0
        };
        Ok(LoopbackPorts {
            commands: subscriber::<topic::Command>(&node, prefix, 1)?,
            state: publisher::<topic::State>(&node, prefix)?,
            truth: publisher::<topic::Truth>(&node, prefix)?,
            health: publisher::<topic::Health>(&node, prefix)?,
            node,
            delay_ns: faults.state_delay_ns,
            delay_from_s: faults.state_delay_from_s,
            queue: VecDeque::with_capacity(held),
        })
    }

    /// Publishes `s` now, or queues it until its stamp plus the delay.
    fn send_state(&mut self, s: StateSample, now: u64) -> Result<(), PortError> {
        if self.delay_ns == 0 || s.sim_time_s < self.delay_from_s {
            return self.state.publish(s);
        }
        if self.queue.len() == self.queue.capacity() {
            // Cannot happen with the queue sized for the delay; never grow it on the hot path.
            if let Some(oldest) = self.queue.pop_front() {
                self.state.publish(oldest)?;
            }
        }
        self.queue.push_back(s);
        self.flush(now)
    }

    /// Publishes the queued samples that are due.
    fn flush(&mut self, now: u64) -> Result<(), PortError> {
        while let Some(s) = self.queue.front().copied() {
            if s.stamp_ns.saturating_add(self.delay_ns) > now {
                break;
            }
            self.queue.pop_front();
            self.state.publish(s)?;
        }
        Ok(())
    }
}

impl Ports<LoopbackNode> for LoopbackPorts {
    type Error = LoopbackError;

    fn read(&mut self, now_ns: u64, inputs: &mut LoopbackInputs) -> Result<(), LoopbackError> {
        while let Some(r) = self.commands.receive()? {
            inputs.push(r);
        }
        self.flush(now_ns)?;
        Ok(())
    }

    fn write(&mut self, now_ns: u64, out: &LoopbackOutputs) -> Result<(), LoopbackError> {
        if let Some(t) = out.truth {
            self.truth.publish(t)?;
        }
        if let Some(s) = out.state {
            self.send_state(s, now_ns)?;
        }
        if let Some(h) = out.health {
            self.health.publish(h)?;
        }
        if out.reoffer_state {
            self.state.update_connections()?;
        }
        Ok(())
    }

    fn interrupted(&self) -> bool {
        self.node.wait(std::time::Duration::ZERO).is_err()
    }
}

/// Runs the plant from the initial state for its duration.
pub fn run(
    scenario: &LoopbackParams,
    prefix: &str,
    clocking: Clocking,
) -> Result<PlantReport, LoopbackError> {
    run_with(scenario, prefix, clocking, PlantOptions::default())
}

/// [`run`], looping and with test-only faults as `options` say.
pub fn run_with(
    scenario: &LoopbackParams,
    prefix: &str,
    clocking: Clocking,
    options: PlantOptions,
) -> Result<PlantReport, LoopbackError> {
    let rt = scenario.realtime;
    let period_ns = (scenario.controller.dt_s * 1e9).round() as u64;
    let mut node = LoopbackNode::new(scenario, clocking, options.looping)?;
    let mut ports = LoopbackPorts::open(prefix, &options.faults, period_ns)?;
    if clocking == Clocking::RealTime {
        let got = gecko_runtime::rt::apply(rt.sched_fifo_priority, rt.cpu, rt.mlockall);
        tracing::info!(
            policy = got.policy,
            priority = got.priority,
            "plant scheduling"
        );
    }
    tracing::info!(
        prefix,
        ?clocking,
        steps = node.steps_per_pass,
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
    let schedule = Schedule {
        clocking,
        period_ns,
        poll_ns: POLL_NS,
        spin_ns: rt.spin_ns,
        spin_late_ns: rt.spin_late_ns,
        idle_ns: 10_000,
    };
    let mut inputs = LoopbackInputs::default();
    let ended = executor::run(
        &mut node,
        &mut ports,
        &mut inputs,
        schedule,
        LoopFaults::default(),
        now_ns,
    )?;
    let report = PlantReport {
        interrupted: ended.interrupted,
        ..node.report()
    };
    tracing::info!(?report, "plant stopped");
    Ok(report)
}

#[cfg(test)]
mod tests;
