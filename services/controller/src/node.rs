//! The controller's decisions: one tick per call, time injected, no ports.

use gecko_config::{RealtimeParams, Scenario};
use gecko_control::{Command, FilterStatus, WallState};
use gecko_msgs::{command_flags, node_kind, run_state, CommandSample, HealthSample, StateSample};
use gecko_planner::pilot::{Pilot, PlanWait};
use gecko_runtime::executor::{Cadence, Clocking, Inbox, Node, Step, Tick};
use gecko_runtime::ratelimit::RateLimit;
use gecko_runtime::Received;

use crate::ControllerError;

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
    /// Input states rejected (all reasons, and the inbox's overflow).
    pub rejected: u64,
    /// Input states rejected, by reason ([`StateRejection::ALL`]'s order).
    pub rejected_by: [u64; StateRejection::COUNT],
    /// Ticks whose joint-QP answer was rejected and replaced by the paper cascade, braking.
    pub solver_fallbacks: u64,
    /// Restarts of the control law (state time went back, or a new state publisher).
    pub resets: u64,
    /// Worst lateness \[ns\].
    pub worst_lateness_ns: u64,
    /// Worst compute \[ns\].
    pub worst_compute_ns: u64,
    /// Worst state age at use \[ns\].
    pub worst_input_age_ns: u64,
}

pub use gecko_msgs::plausible::{StateLimits, StateRejection};

/// [`gecko_msgs::plausible::check`], and the state it carries.
pub fn validate_state(
    s: &StateSample,
    prev: Option<&StateSample>,
    limits: &StateLimits,
    now_ns: u64,
) -> Result<WallState, StateRejection> {
    gecko_msgs::plausible::check(s, prev, limits, now_ns)?;
    Ok(s.wall_state())
}

/// The states that arrived since the last tick.
pub type ControllerInputs = Inbox<Received<StateSample>, 16>;

/// What one tick sends.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct ControllerOutputs {
    /// The command (its `publish_ns` is stamped by the port as it leaves).
    pub command: Option<CommandSample>,
    /// Health, at its period.
    pub health: Option<HealthSample>,
}

/// The newest valid state, with the publisher it came from.
#[derive(Debug, Clone, Copy)]
struct Latest {
    sample: StateSample,
    state: WallState,
    origin: u128,
    received_ns: u64,
}

/// The controller's decisions.
#[derive(Debug)]
pub struct ControllerNode {
    pilot: Pilot,
    clocking: Clocking,
    rt: RealtimeParams,
    limits: StateLimits,
    c: Counters,
    latest: Option<Latest>,
    /// When the next state is due (state-triggered: the spin window's centre).
    cadence: Cadence<16>,
    last_answered: Option<u64>,
    seq: u64,
    stale: bool,
    failsafe: bool,
    consecutive_misses: u32,
    next_health_ns: u64,
    logged_fallbacks: u64,
    /// One "state rejected" line a second under a flood.
    rejected_log: RateLimit,
}

impl ControllerNode {
    /// The controller of `scenario`, clocked as `clocking`: in lockstep the planner's answer
    /// is awaited deterministically, in real time a tick never waits for it.
    pub fn new(scenario: &Scenario, clocking: Clocking) -> Result<Self, ControllerError> {
        let wait = match clocking {
            Clocking::RealTime | Clocking::Triggered => PlanWait::Never,
            Clocking::Lockstep => PlanWait::Deterministic,
        };
        let params = scenario.controller.clone();
        let goal_time_s = scenario.goal_time_s();
        let period_ns = (params.dt_s * 1e9).round() as u64;
        Ok(ControllerNode {
            pilot: Pilot::new(params, goal_time_s, wait)?,
            clocking,
            rt: scenario.realtime,
            limits: scenario.state_limits(),
            c: Counters::default(),
            latest: None,
            cadence: Cadence::new(period_ns),
            last_answered: None,
            seq: 0,
            stale: false,
            failsafe: false,
            consecutive_misses: 0,
            next_health_ns: 0,
            logged_fallbacks: 0,
            rejected_log: RateLimit::per_second(),
        })
    }

    /// What it counted so far.
    pub fn counters(&self) -> Counters {
        self.c
    }

    /// Takes the arrived states: validates each, keeps the newest valid one, and says whether
    /// the control law must start again.
    fn take_states(&mut self, now_ns: u64, inputs: &mut ControllerInputs) -> bool {
        let mut restart = false;
        for r in inputs.as_slice() {
            let s = r.payload;
            let same = self.latest.filter(|l| l.origin == r.origin);
            match validate_state(&s, same.as_ref().map(|l| &l.sample), &self.limits, now_ns) {
                Ok(x) => {
                    restart |= self.latest.is_some_and(|l| {
                        l.origin != r.origin || s.sim_time_s < l.sample.sim_time_s
                    });
                    self.latest = Some(Latest {
                        sample: s,
                        state: x,
                        origin: r.origin,
                        received_ns: r.received_ns,
                    });
                    self.cadence.arrived(r.received_ns);
                }
                Err(why) => {
                    self.c.rejected += 1;
                    self.c.rejected_by[why as usize] += 1;
                    if let Some(more) = self.rejected_log.allow(now_ns) {
                        tracing::warn!(
                            seq = s.seq,
                            why = why.name(),
                            more_since_last_line = more,
                            total = self.c.rejected,
                            "state rejected"
                        );
                    }
                }
            }
        }
        self.c.rejected += inputs.dropped;
        inputs.dropped = 0;
        inputs.clear();
        restart
    }

    fn health(&self, now_ns: u64, state: u8) -> HealthSample {
        let c = &self.c;
        HealthSample {
            node: node_kind::CONTROLLER,
            state,
            _pad: [0; 2],
            pid: std::process::id(),
            stamp_ns: now_ns,
            ticks: c.ticks,
            deadline_misses: c.deadline_misses,
            over_budget: c.over_budget,
            stale_events: c.stale_events,
            failsafe_ticks: c.failsafe_ticks,
            rejected: c.rejected,
            worst_lateness_ns: c.worst_lateness_ns,
            worst_compute_ns: c.worst_compute_ns,
            worst_input_age_ns: c.worst_input_age_ns,
            last_seq: self.seq,
        }
    }
}

impl Node for ControllerNode {
    type Inputs = ControllerInputs;
    type Outputs = ControllerOutputs;
    type Error = ControllerError;

    fn update(
        &mut self,
        tick: Tick,
        inputs: &mut ControllerInputs,
    ) -> Result<Step<ControllerOutputs>, ControllerError> {
        let now = tick.now_ns;
        if self.take_states(now, inputs) {
            // Time went back or another plant took over: the scenario starts again.
            // In place: no thread joined, no solver rebuilt, nothing of ours allocated.
            self.pilot.restart();
            self.c.resets += 1;
            self.last_answered = None;
            tracing::info!(
                resets = self.c.resets,
                "state time went back or a new state publisher: the control law starts again"
            );
        }
        // Lockstep and state-triggered answer each state once; state-triggered also answers
        // its watchdog update while the state is stale, with the failsafe.
        let fresh = self
            .latest
            .is_some_and(|l| self.last_answered.is_none_or(|a| l.sample.seq > a));
        let stale_now = self
            .latest
            .is_none_or(|l| now.saturating_sub(l.sample.stamp_ns) > self.rt.stale_state_ns);
        let answer = match self.clocking {
            Clocking::RealTime => true,
            Clocking::Triggered => fresh || stale_now,
            Clocking::Lockstep => fresh,
        };
        if !answer {
            return Ok(Step::Wait);
        }
        // A triggered update is as late as the state it answers waited for it.
        let lateness_ns = match (self.clocking, self.latest) {
            (Clocking::Triggered, Some(l)) if fresh => now.saturating_sub(l.received_ns),
            _ => tick.lateness_ns,
        };
        self.c.ticks += 1;
        if lateness_ns > self.rt.deadline_miss_ns {
            self.c.deadline_misses += 1;
            self.consecutive_misses += 1;
        } else {
            self.consecutive_misses = 0;
        }
        self.c.worst_lateness_ns = self.c.worst_lateness_ns.max(lateness_ns);
        let Some(Latest {
            sample: s,
            state: x,
            ..
        }) = self.latest
        else {
            // Nothing to hold from yet: the plant holds on its own while no command comes.
            return Ok(Step::Wait);
        };
        let age = now.saturating_sub(s.stamp_ns);
        self.c.worst_input_age_ns = self.c.worst_input_age_ns.max(age);
        let state_stale = self.clocking != Clocking::Lockstep && stale_now;
        let failsafe = state_stale || self.consecutive_misses >= self.rt.failsafe_after_misses;
        self.failsafe = failsafe;
        if state_stale != self.stale {
            self.stale = state_stale;
            if state_stale {
                self.c.stale_events += 1;
                tracing::warn!(age_us = age / 1000, "state stale: failsafe hold");
            } else {
                tracing::info!("fresh state again: control law resumes");
            }
        }
        let cmd = if failsafe {
            self.c.failsafe_ticks += 1;
            self.pilot.hold_command(&x)
        } else {
            self.pilot.step(s.sim_time_s, &x)
        };
        self.c.solver_fallbacks += u64::from(cmd.status == FilterStatus::SolverFallback);
        self.seq += 1;
        let mut out = ControllerOutputs {
            command: Some(command_sample(
                self.seq,
                (s.seq, s.stamp_ns),
                &cmd,
                lateness_ns,
                failsafe,
            )),
            health: None,
        };
        self.last_answered = Some(s.seq);
        if now >= self.next_health_ns {
            self.next_health_ns = now + self.rt.health_period_ns;
            if self.c.solver_fallbacks > self.logged_fallbacks {
                tracing::warn!(
                    new = self.c.solver_fallbacks - self.logged_fallbacks,
                    total = self.c.solver_fallbacks,
                    "joint QP not solved: the paper cascade, braking, answered instead"
                );
                self.logged_fallbacks = self.c.solver_fallbacks;
            }
            let state = if failsafe {
                run_state::FAILSAFE
            } else {
                run_state::RUNNING
            };
            out.health = Some(self.health(now, state));
        }
        Ok(Step::Publish(out))
    }

    /// A new state (valid or not: the update decides) is answered at once.
    fn triggered(&self, inputs: &ControllerInputs) -> bool {
        !inputs.is_empty()
    }

    /// The next state is expected on the plant's schedule: a period after the newest on-time
    /// arrival ([`Cadence`]).
    fn expected_ns(&self, _inputs: &ControllerInputs) -> Option<u64> {
        match self.clocking {
            Clocking::Triggered => self.cadence.expected_ns(),
            Clocking::RealTime | Clocking::Lockstep => None,
        }
    }

    fn computed(&mut self, compute_ns: u64) {
        self.c.worst_compute_ns = self.c.worst_compute_ns.max(compute_ns);
        self.c.over_budget += u64::from(compute_ns > self.rt.compute_budget_ns);
    }

    fn finish(&mut self, now_ns: u64) -> Option<ControllerOutputs> {
        Some(ControllerOutputs {
            command: None,
            health: Some(self.health(now_ns, run_state::STOPPING)),
        })
    }
}

/// The command message `seq` for the controller's answer `cmd` to the state (seq, stamp)
/// `answers`: what the controller node publishes (and `gecko sim`'s recording writes).
/// `publish_ns` is left 0 for the ports to stamp.
pub fn command_sample(
    seq: u64,
    answers: (u64, u64),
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
        state_seq: answers.0,
        state_stamp_ns: answers.1,
        publish_ns: 0,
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

#[cfg(test)]
mod tests;
