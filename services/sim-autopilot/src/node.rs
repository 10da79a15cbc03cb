//! The sim-autopilot's decisions: one autopilot period per update, time injected, no I/O.
//!
//! Each update takes the frames that arrived since the last one (each with its arrival
//! time) and then, for its period:
//! 1. sends the state of step k (ATTITUDE_QUATERNION + LOCAL_POSITION_NED, every
//!    `state_every` periods), remembering the step so the first command answering it
//!    measures the round trip (the ports report when the pair actually left);
//! 2. ends the run once the scenario's steps are done;
//! 3. before the first valid command, waits (the initial state is re-sent, the heartbeat
//!    says "no failsafe") and gives up after [`WAIT_FOR_OFFBOARD_NS`];
//! 4. steps the rig with the newest valid command, or lets it hold when that command is
//!    older than `mavlink.offboard_loss_timeout_ms` (counted, logged, the detection time
//!    recorded);
//! 5. sends the rig's state and truth, the heartbeat at 1 Hz and the health at its period.

use gecko_config::Scenario;
use gecko_control::ActuatorLimits;
use gecko_mavlink::codec::Frame;
use gecko_mavlink::frames::WallFrame;
use gecko_mavlink::messages;
use gecko_mavlink::BRIDGE_COMPONENT_ID;
use gecko_msgs::{node_kind, run_state, HealthSample, StateSample, TruthSample};
use gecko_plant::{Follow, Rig};
use gecko_runtime::executor::{Node, Step, Tick};
use gecko_runtime::ratelimit::RateLimit;
use hdrhistogram::Histogram;
use mavlink::dialects::common::MavMessage;

use crate::rate_loop::RateLoop;
use crate::{AutopilotError, AutopilotReport, Percentiles, Settings};

/// How long the autopilot waits for the first offboard command before it gives up \[ns\].
pub const WAIT_FOR_OFFBOARD_NS: u64 = 30_000_000_000;

/// The heartbeat's period \[ns\] (MAVLink's 1 Hz).
pub const HEARTBEAT_PERIOD_NS: u64 = 1_000_000_000;

/// The send times of recent states, by step, to measure the answers.
const SENT_RING: usize = 4096;

/// The most frames kept between two updates (the ports stop reading the link before the
/// inbox could overflow; what is left waits in the link's buffer).
pub const MAX_FRAMES: usize = 512;

/// Failsafe events whose detection times are kept without growing the report's list.
const DETECTIONS_RESERVED: usize = 64;

/// A decoded frame and when it arrived.
#[derive(Debug, Clone)]
pub struct Arrived {
    /// The frame.
    pub frame: Frame,
    /// When the ports took it from the link \[ns\].
    pub received_ns: u64,
}

/// When the ports sent the state messages of a step.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct StateSent {
    /// The autopilot step whose state it was.
    pub step: u64,
    /// When the pair had left \[ns\].
    pub sent_ns: u64,
}

/// What the ports deliver between two updates: the frames as they arrived (oldest first),
/// in room reserved once, and the send time of the last state.
#[derive(Debug)]
pub struct AutopilotInputs {
    frames: Vec<Arrived>,
    /// The last state pair's send time, from the ports.
    pub state_sent: Option<StateSent>,
    /// Frames dropped because the inbox was full (the ports keep this at 0).
    pub dropped: u64,
}

impl Default for AutopilotInputs {
    fn default() -> Self {
        AutopilotInputs {
            frames: Vec::with_capacity(MAX_FRAMES),
            state_sent: None,
            dropped: 0,
        }
    }
}

impl AutopilotInputs {
    /// Keeps `frame`, which arrived at `received_ns`; when full, drops and counts it (the
    /// room reserved is never grown).
    pub fn push(&mut self, frame: Frame, received_ns: u64) {
        if self.frames.len() >= MAX_FRAMES {
            self.dropped += 1;
            return;
        }
        self.frames.push(Arrived { frame, received_ns });
    }

    /// How many more frames it can keep.
    pub fn room(&self) -> usize {
        MAX_FRAMES.saturating_sub(self.frames.len())
    }

    /// The kept frames, oldest first.
    pub fn frames(&self) -> &[Arrived] {
        &self.frames
    }
}

/// The state of one step, as the pair of MAVLink messages that carries it.
#[derive(Debug, Clone, PartialEq)]
pub struct StateMessages {
    /// The autopilot step (its `time_boot_ms` is `step * dt_ms`).
    pub step: u64,
    /// ATTITUDE_QUATERNION (#31).
    pub attitude: MavMessage,
    /// LOCAL_POSITION_NED (#32).
    pub position: MavMessage,
}

/// What one update sends, in this order: the state on the link, the truth and the rig's
/// state to the recorder, the heartbeat on the link, the health.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct AutopilotOutputs {
    /// The state of this period's step, at the state rate.
    pub state: Option<StateMessages>,
    /// The truth of the step taken.
    pub truth: Option<TruthSample>,
    /// The rig's state after the step (or the initial one), for `<prefix>/rig/state`.
    pub rig_state: Option<StateSample>,
    /// HEARTBEAT, at 1 Hz.
    pub heartbeat: Option<MavMessage>,
    /// Health, at its period.
    pub health: Option<HealthSample>,
}

/// The answer to a TIMESYNC request (tc1 = 0) that arrived at `received_ns`: our clock in
/// tc1, addressed to its sender; `None` for any other frame. The ports answer as the
/// request arrives rather than at the next update, so the peer's round trip and clock
/// offset are not skewed by the wait for a period.
pub fn timesync_reply(f: &Frame, received_ns: u64) -> Option<MavMessage> {
    match &f.message {
        MavMessage::TIMESYNC(t) if t.tc1 == 0 => Some(messages::timesync_answer(
            t,
            received_ns as i64,
            f.header.system_id as u8,
            f.header.component_id,
        )),
        _ => None,
    }
}

/// The newest valid command.
#[derive(Debug, Clone, Copy)]
struct Applied {
    thrust_n: f64,
    /// #139's torque (unused under a #82: the rate loop makes the torque).
    torque_nm: [f64; 3],
    /// #82's body-rate set-point, roll, pitch, yaw [rad/s].
    rates_frd: Option<[f64; 3]>,
    /// The autopilot step whose state it answers (0: unknown).
    answers_step: u64,
    received_ns: u64,
    /// Tells one command from the next (the count of commands taken).
    id: u64,
}

/// What an offboard command says about whom it is for, and the time of the state it answers.
#[derive(Debug, Clone, Copy)]
struct Addressed {
    /// #139's group is 0 (#82 has none).
    group_ok: bool,
    target_system: u8,
    target_component: u8,
    time_usec: u64,
}

impl Addressed {
    fn of_actuator(c: &mavlink::dialects::common::SET_ACTUATOR_CONTROL_TARGET_DATA) -> Self {
        Addressed {
            group_ok: c.group_mlx == 0,
            target_system: c.target_system,
            target_component: c.target_component,
            time_usec: c.time_usec,
        }
    }

    fn of_attitude(t: &mavlink::dialects::common::SET_ATTITUDE_TARGET_DATA) -> Self {
        Addressed {
            group_ok: true,
            target_system: t.target_system,
            target_component: t.target_component,
            time_usec: u64::from(t.time_boot_ms) * 1000,
        }
    }
}

/// The sim-autopilot's decisions.
#[derive(Debug)]
pub struct AutopilotNode {
    rig: Rig,
    frame: WallFrame,
    limits: ActuatorLimits,
    system_id: u8,
    component_id: u8,
    dt_s: f64,
    dt_ms: u64,
    state_every: u64,
    steps: u64,
    offboard_loss_timeout_ns: u64,
    health_period_ns: u64,
    link: String,
    pid: u32,
    report: AutopilotReport,
    latency: Histogram<u64>,
    sent_ns: Box<[(u64, u64)]>,
    newest: Option<Applied>,
    start_ns: u64,
    next_heartbeat_ns: u64,
    next_health_ns: u64,
    periods: u64,
    /// The newest state pair sent: its step and send time.
    last_sent: Option<StateSent>,
    /// A command answering a state older than this is late \[ns\].
    stale_command_ns: u64,
    /// The id of the last command counted as late.
    late_counted: Option<u64>,
    /// No command for longer than the offboard-loss timeout.
    offboard_lost: bool,
    /// One line a second per reason under a flood: frames dropped, commands not for us or
    /// out of range, commands answering a state not sent.
    dropped_log: RateLimit,
    invalid_log: RateLimit,
    unsent_log: RateLimit,
    /// The rate loop for #82 (body-rate) commands.
    rate_loop: RateLoop,
    /// A #82 rate beyond this is refused [rad/s].
    rate_max_rad_s: f64,
}

impl AutopilotNode {
    /// The autopilot of `scenario`, its rig at the initial state.
    pub fn new(scenario: &Scenario, settings: &Settings) -> Result<Self, AutopilotError> {
        let m = &settings.mavlink;
        let mut report = AutopilotReport::default();
        report.offboard_loss_detect_ms.reserve(DETECTIONS_RESERVED);
        Ok(AutopilotNode {
            rig: Rig::new(&scenario.controller, scenario.plant, scenario.initial)?,
            frame: WallFrame::new(m.wall_azimuth_rad),
            limits: scenario.controller.limits,
            system_id: m.system_id,
            component_id: m.autopilot_component_id,
            dt_s: scenario.controller.dt_s,
            dt_ms: settings.dt_ms,
            state_every: settings.state_every,
            steps: settings.steps,
            offboard_loss_timeout_ns: m.offboard_loss_timeout_ns,
            health_period_ns: scenario.realtime.health_period_ns,
            link: settings.link.to_string(),
            pid: std::process::id(),
            report,
            latency: Histogram::<u64>::new_with_bounds(1, 60_000_000_000, 3)
                .map_err(|e| AutopilotError::Config(e.to_string()))?,
            sent_ns: vec![(u64::MAX, 0u64); SENT_RING].into_boxed_slice(),
            newest: None,
            start_ns: 0,
            next_heartbeat_ns: 0,
            next_health_ns: 0,
            periods: 0,
            last_sent: None,
            stale_command_ns: scenario.realtime.stale_command_ns,
            late_counted: None,
            offboard_lost: false,
            dropped_log: RateLimit::per_second(),
            invalid_log: RateLimit::per_second(),
            unsent_log: RateLimit::per_second(),
            rate_loop: RateLoop::new(
                m.rate_loop,
                gecko_mavlink::frames::torque_to_frd(scenario.controller.limits.torque_max_nm)
                    .map(f64::abs),
            ),
            rate_max_rad_s: m.rate_max_rad_s,
        })
    }

    /// What it counted so far, with the round-trip percentiles (the link's counters and
    /// `interrupted` are the ports' and the executor's).
    pub fn report(&self) -> AutopilotReport {
        AutopilotReport {
            mavlink_state_to_command_us: Percentiles::of(&self.latency),
            ..self.report.clone()
        }
    }

    /// Takes what arrived: the last state's send time first (a command answering it can
    /// only come after it), then the frames in their order.
    fn take_inputs(&mut self, now: u64, inputs: &mut AutopilotInputs) {
        if let Some(s) = inputs.state_sent.take() {
            self.sent_ns[(s.step % SENT_RING as u64) as usize] = (s.step, s.sent_ns);
            self.last_sent = Some(s);
        }
        for a in &inputs.frames {
            self.on_frame(&a.frame, a.received_ns);
        }
        inputs.frames.clear();
        if inputs.dropped > 0 {
            if let Some(more) = self.dropped_log.allow(now) {
                tracing::warn!(
                    dropped = inputs.dropped,
                    more_since_last_line = more,
                    "frames dropped: the inbox was full"
                );
            }
            inputs.dropped = 0;
        }
    }

    /// Takes a SET_ACTUATOR_CONTROL_TARGET that is for this autopilot, valid and answers a
    /// state it has sent; counts the others as rejected. Other messages are ignored
    /// (TIMESYNC requests are answered on arrival, [`timesync_reply`]).
    fn on_frame(&mut self, f: &Frame, now: u64) {
        // #139 (torque) or #82 (body rates, attitude ignored; `rate_loop`).
        let (c, command) = match &f.message {
            MavMessage::SET_ACTUATOR_CONTROL_TARGET(c) => (
                Addressed::of_actuator(c),
                messages::denormalise(&c.controls, &self.limits).map(|(f, t)| (f, t, None)),
            ),
            MavMessage::SET_ATTITUDE_TARGET(t) => (
                Addressed::of_attitude(t),
                messages::rate_command(t, &self.limits, self.rate_max_rad_s)
                    .ok()
                    .map(|(f, w)| (f, [0.0; 3], Some(gecko_mavlink::frames::rates_to_frd(w)))),
            ),
            _ => return,
        };
        let for_us = c.group_ok
            && c.target_system == self.system_id
            && (c.target_component == self.component_id || c.target_component == 0)
            && f.header.component_id == BRIDGE_COMPONENT_ID;
        let Some((thrust_n, torque_nm, rates_frd)) = for_us.then_some(command).flatten() else {
            self.report.commands_rejected += 1;
            if let Some(more) = self.invalid_log.allow(now) {
                tracing::warn!(
                    from_system = f.header.system_id,
                    from_component = f.header.component_id,
                    more_since_last_line = more,
                    total = self.report.commands_rejected,
                    "command refused: not for this autopilot, not from the bridge, or out of range"
                );
            }
            return;
        };
        let answers_step = c.time_usec / 1000 / self.dt_ms;
        if answers_step > self.rig.steps() {
            // It answers a state this autopilot has not sent: another run's (the bridge
            // forwarding, for a moment, what the controller said to the autopilot before
            // a restart). Applied here, it would act on a state it was not computed for.
            self.report.commands_rejected += 1;
            if let Some(more) = self.unsent_log.allow(now) {
                tracing::warn!(
                    answers_step,
                    step = self.rig.steps(),
                    more_since_last_line = more,
                    total = self.report.commands_rejected,
                    "command refused: it answers a state this autopilot has not sent"
                );
            }
            return;
        }
        self.report.commands += 1;
        self.report.rate_commands += u64::from(rates_frd.is_some());
        if c.time_usec > 0 {
            let (step, sent) = self.sent_ns[(answers_step % SENT_RING as u64) as usize];
            // Only the first command answering a state measures the round trip.
            let first = self.newest.is_none_or(|n| n.answers_step < answers_step);
            if step == answers_step && first {
                self.latency
                    .saturating_record(now.saturating_sub(sent).max(1));
            }
        }
        self.newest = Some(Applied {
            thrust_n,
            torque_nm,
            rates_frd,
            answers_step: if c.time_usec > 0 { answers_step } else { 0 },
            received_ns: now,
            id: self.report.commands,
        });
    }

    /// The torque of step `k` under `c`: #139's own, or the rate loop's for a #82 set-point,
    /// from the rig's body rate now (the loop is reset while no #82 is followed).
    fn torque_of(&mut self, c: Option<&Applied>, k: u64) -> [f64; 3] {
        let Some(c) = c else {
            self.rate_loop.reset();
            return [0.0; 3];
        };
        let Some(sp) = c.rates_frd else {
            self.rate_loop.reset();
            return c.torque_nm;
        };
        let s = self.rig.state();
        let omega = gecko_control::model::body_rate(s.beta_dot, s.gamma, s.gamma_dot);
        let rate = gecko_mavlink::frames::rates_to_frd(omega.into());
        let t = self.rate_loop.update(k * self.dt_ms * 1_000_000, sp, rate);
        gecko_mavlink::frames::torque_from_frd(t)
    }

    /// How old the state that `c` answers is at `now` (None: it names no state, as the
    /// bridge's own hold does, or one too old to be remembered).
    fn answered_state_age(&self, c: &Applied, now: u64) -> Option<u64> {
        if c.answers_step == 0 {
            return None;
        }
        let (step, sent) = self.sent_ns[(c.answers_step % SENT_RING as u64) as usize];
        (step == c.answers_step).then(|| now.saturating_sub(sent))
    }

    /// The heartbeat, if one is due at `now`.
    fn heartbeat(&mut self, now: u64, holding: bool) -> Option<MavMessage> {
        if now < self.next_heartbeat_ns {
            return None;
        }
        self.next_heartbeat_ns = now + HEARTBEAT_PERIOD_NS;
        Some(messages::autopilot_heartbeat(holding))
    }

    fn health(&self, now: u64, holding: bool) -> HealthSample {
        let k = self.rig.steps();
        HealthSample {
            node: node_kind::SIM_AUTOPILOT,
            pid: self.pid,
            stamp_ns: now,
            state: if holding {
                run_state::FAILSAFE
            } else {
                run_state::RUNNING
            },
            ticks: k,
            stale_events: self.report.offboard_loss_events,
            failsafe_ticks: self.report.hold_steps,
            rejected: self.report.commands_rejected,
            last_seq: k,
            ..Default::default()
        }
    }
}

impl Node for AutopilotNode {
    type Inputs = AutopilotInputs;
    type Outputs = AutopilotOutputs;
    type Error = AutopilotError;

    /// Starts the clocks at `now_ns`; the initial rig state.
    fn start(&mut self, now_ns: u64) -> Option<AutopilotOutputs> {
        self.start_ns = now_ns;
        self.next_heartbeat_ns = now_ns;
        self.next_health_ns = now_ns;
        Some(AutopilotOutputs {
            rig_state: Some(self.rig.state_sample(0.0, now_ns)),
            ..Default::default()
        })
    }

    fn update(
        &mut self,
        tick: Tick,
        inputs: &mut AutopilotInputs,
    ) -> Result<Step<AutopilotOutputs>, AutopilotError> {
        let now = tick.now_ns;
        self.take_inputs(now, inputs);
        let k = self.rig.steps();
        let mut out = AutopilotOutputs::default();

        // The state of step k, to the bridge (at the state rate), then the step.
        self.periods += 1;
        if self.periods % self.state_every == 0 {
            let x = self.rig.state().measure();
            let (attitude, position) =
                messages::state_messages(&self.frame, &x, (k * self.dt_ms) as u32);
            out.state = Some(StateMessages {
                step: k,
                attitude,
                position,
            });
            self.report.states_sent += 1;
        }
        if k >= self.steps {
            return Ok(Step::Last(out));
        }
        let Some(newest) = self.newest else {
            // Before the first offboard command the scenario has not started (as before
            // arming into offboard mode): the state stays the initial one and is re-sent.
            if now.saturating_sub(self.start_ns) > WAIT_FOR_OFFBOARD_NS {
                return Err(AutopilotError::NoOffboard {
                    waited_s: WAIT_FOR_OFFBOARD_NS / 1_000_000_000,
                    link: self.link.clone(),
                });
            }
            out.heartbeat = self.heartbeat(now, false);
            return Ok(Step::Publish(out));
        };
        let since = now.saturating_sub(newest.received_ns);
        // A command is followed only while the state it answers is young: one that answers
        // an old state acts on a drone that has moved since.
        let state_age = self.answered_state_age(&newest, now);
        let late = state_age.is_some_and(|a| a > self.stale_command_ns);
        if late && self.late_counted != Some(newest.id) {
            self.late_counted = Some(newest.id);
            self.report.commands_late += 1;
        }
        let lost = since > self.offboard_loss_timeout_ns;
        if lost != self.offboard_lost {
            self.offboard_lost = lost;
            if lost {
                self.report.offboard_loss_events += 1;
                self.report.offboard_loss_detect_ms.push(since as f64 / 1e6);
                tracing::warn!(
                    step = k,
                    since_last_command_ms = since as f64 / 1e6,
                    "offboard loss: the autopilot holds"
                );
            } else {
                tracing::info!(step = k, "offboard commands again");
            }
        }
        let fresh = (!lost && !late).then_some(newest);
        let torque = self.torque_of(fresh.as_ref(), k);
        let step = self.rig.step(fresh.map(|c| Follow {
            thrust_n: c.thrust_n,
            torque_nm: torque,
            command_seq: c.answers_step,
            id: c.id,
            received_ns: c.received_ns,
        }));
        let holding = self.rig.holding();
        self.report.hold_steps = self.rig.hold_steps();
        out.truth = Some(step.truth);
        let k = self.rig.steps();
        self.report.steps = k;
        if step.ended {
            self.report.detached = step.truth.detached != 0;
            tracing::error!(
                step = k,
                "the drone left the wall or the state is not finite"
            );
            return Ok(Step::Last(out));
        }
        out.rig_state = Some(self.rig.state_sample(k as f64 * self.dt_s, now));
        out.heartbeat = self.heartbeat(now, holding);
        if now >= self.next_health_ns {
            self.next_health_ns = now + self.health_period_ns;
            out.health = Some(self.health(now, holding));
        }
        Ok(Step::Publish(out))
    }

    /// The autopilot sends no last health: its run is over when the loop ends.
    fn finish(&mut self, _now_ns: u64) -> Option<AutopilotOutputs> {
        None
    }

    /// The command that answers the newest state is expected as soon as that state is sent,
    /// so that its arrival (the round trip) is taken the moment it comes.
    fn expected_ns(&self, inputs: &AutopilotInputs) -> Option<u64> {
        let sent = inputs.state_sent.or(self.last_sent)?;
        let answered = self.newest.is_some_and(|n| n.answers_step >= sent.step)
            || inputs.frames.iter().any(|a| {
                matches!(
                    a.frame.message,
                    MavMessage::SET_ACTUATOR_CONTROL_TARGET(_) | MavMessage::SET_ATTITUDE_TARGET(_)
                )
            });
        (!answered).then_some(sent.sent_ns)
    }
}

#[cfg(test)]
mod tests;
