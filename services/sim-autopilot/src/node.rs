//! The sim-autopilot's decisions: one autopilot period per update, time injected, no I/O.
//!
//! Each update takes the frames that arrived since the last one (each with its arrival
//! time) and then, for its period:
//! 1. sends the state of step k (ATTITUDE_QUATERNION + LOCAL_POSITION_NED, every
//!    `state_every` periods), remembering the step so the first command answering it
//!    measures the round trip (the ports report when the pair actually left);
//! 2. ends the run once the scenario's steps are done;
//! 3. watches the set-points: none for COM_OF_LOSS_T (`mavlink.offboard_loss_timeout_ms`)
//!    in OFFBOARD -> HOLD and the failsafe ([`Vehicle`], PX4's rules; counted, logged, told
//!    by STATUSTEXT, the detection time recorded);
//! 4. until it is first armed in OFFBOARD, waits (the initial state is re-sent) and gives up
//!    after [`WAIT_FOR_OFFBOARD_NS`];
//! 5. steps the rig with the newest valid command while armed in OFFBOARD, with the hold law
//!    otherwise (or when that command answers a state too old), with the motors off after a
//!    forced disarm;
//! 6. sends the rig's state and truth, the heartbeat at 1 Hz, the streams of SYS_STATUS,
//!    ATTITUDE and LOCAL_POSITION_NED at their parameters' rates, the parameter list it was
//!    asked for, and the health at its period.
//!
//! COMMAND_LONG (arm, mode, message intervals, message requests) is answered with
//! COMMAND_ACK in the update the command arrived, on the link it came from; so are
//! PARAM_REQUEST_READ and PARAM_SET (PARAM_VALUE). Either link (the offboard link, the
//! ground-station stream) can send them; only the offboard link's set-points move the rig.

use gecko_config::Scenario;
use gecko_control::ActuatorLimits;
use gecko_mavlink::codec::Frame;
use gecko_mavlink::frames::WallFrame;
use gecko_mavlink::messages;
use gecko_mavlink::px4::Px4Mode;
use gecko_mavlink::BRIDGE_COMPONENT_ID;
use gecko_msgs::{node_kind, run_state, HealthSample, StateSample, TruthSample};
use gecko_plant::{Follow, Rig};
use gecko_runtime::executor::{Node, Step, Tick};
use gecko_runtime::ratelimit::RateLimit;
use hdrhistogram::Histogram;
use mavlink::dialects::common::{
    MavCmd, MavMessage, MavParamType, MavProtocolCapability, MavResult, MavSeverity,
    MavSysStatusSensor, AUTOPILOT_VERSION_DATA, COMMAND_LONG_DATA, PARAM_VALUE_DATA,
    SYS_STATUS_DATA,
};

use crate::params::{self, Params, SPECS};
use crate::rate_loop::RateLoop;
use crate::vehicle::{Transition, Vehicle};
use crate::{AutopilotError, AutopilotReport, Percentiles, Settings};

/// The link a frame came from or a message goes to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub enum LinkId {
    /// `mavlink.autopilot_link`: the bridge's, 1 kHz.
    #[default]
    Offboard,
    /// `mavlink.autopilot_gcs_link`: the ground station's, tens of Hz.
    Gcs,
}

/// Messages one update sends beside the state, the heartbeat and the truth (answers,
/// streams, STATUSTEXT).
pub const OUTBOX: usize = 24;

/// PARAM_VALUE sent per update while a PARAM_REQUEST_LIST is answered (PX4 spreads the list
/// over time too), so a long table never fills the outbox.
const PARAMS_PER_UPDATE: usize = 4;

/// The messages of one update, each with its link, in room fixed at compile time.
#[derive(Debug, Clone, PartialEq)]
pub struct Outbox {
    items: [Option<(LinkId, MavMessage)>; OUTBOX],
    len: usize,
    /// Messages that found it full.
    pub dropped: u64,
}

impl Default for Outbox {
    fn default() -> Self {
        Outbox {
            items: std::array::from_fn(|_| None),
            len: 0,
            dropped: 0,
        }
    }
}

impl Outbox {
    /// Queues `message` for `link`; when full, drops and counts it.
    pub fn push(&mut self, link: LinkId, message: MavMessage) {
        match self.items.get_mut(self.len) {
            Some(slot) => {
                *slot = Some((link, message));
                self.len += 1;
            }
            None => self.dropped += 1,
        }
    }

    /// The queued messages, in order.
    pub fn iter(&self) -> impl Iterator<Item = &(LinkId, MavMessage)> {
        self.items[..self.len].iter().flatten()
    }

    /// How many are queued.
    pub fn len(&self) -> usize {
        self.len
    }

    /// None queued.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }
}

/// What a STATUSTEXT is about: each kind has its own rate limit, so that a flood of one
/// (refused commands) never hides another (a failsafe).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Text {
    /// Offboard loss, set-points stopping while disarmed.
    Failsafe = 0,
    /// The end of the offboard-loss failsafe.
    Recovered = 1,
    /// Armed, disarmed.
    Arming = 2,
    /// A command or parameter refused.
    Refusal = 3,
}

/// What a stream sends.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum StreamKind {
    SysStatus,
    Attitude,
    Position,
}

/// The streams: each its rate parameter, its link, its message (and its id, for
/// SET_MESSAGE_INTERVAL).
const STREAMS: [(usize, LinkId, StreamKind, u32); 5] = [
    (
        params::GCS_ATTITUDE_HZ,
        LinkId::Gcs,
        StreamKind::Attitude,
        ATTITUDE_ID,
    ),
    (
        params::GCS_POSITION_HZ,
        LinkId::Gcs,
        StreamKind::Position,
        LOCAL_POSITION_NED_ID,
    ),
    (
        params::GCS_SYS_STATUS_HZ,
        LinkId::Gcs,
        StreamKind::SysStatus,
        SYS_STATUS_ID,
    ),
    (
        params::OFFBOARD_SYS_STATUS_HZ,
        LinkId::Offboard,
        StreamKind::SysStatus,
        SYS_STATUS_ID,
    ),
    (
        params::OFFBOARD_ATTITUDE_HZ,
        LinkId::Offboard,
        StreamKind::Attitude,
        ATTITUDE_ID,
    ),
];

/// Message ids it sends on request (MAV_CMD_REQUEST_MESSAGE) and streams.
const HEARTBEAT_ID: u32 = 0;
const SYS_STATUS_ID: u32 = 1;
const ATTITUDE_ID: u32 = 30;
const ATTITUDE_QUATERNION_ID: u32 = 31;
const LOCAL_POSITION_NED_ID: u32 = 32;
const AUTOPILOT_VERSION_ID: u32 = 148;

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

/// A decoded frame, when it arrived and on which link.
#[derive(Debug, Clone)]
pub struct Arrived {
    /// The frame.
    pub frame: Frame,
    /// When the ports took it from the link \[ns\].
    pub received_ns: u64,
    /// The link it came on.
    pub link: LinkId,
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
        self.push_from(frame, received_ns, LinkId::Offboard);
    }

    /// Keeps `frame`, which arrived at `received_ns` on `link`; when full, drops and counts
    /// it.
    pub fn push_from(&mut self, frame: Frame, received_ns: u64, link: LinkId) {
        if self.frames.len() >= MAX_FRAMES {
            self.dropped += 1;
            return;
        }
        self.frames.push(Arrived {
            frame,
            received_ns,
            link,
        });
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
/// state to the recorder, the heartbeat on both links, the messages, the health.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct AutopilotOutputs {
    /// The state of this period's step, at the state rate.
    pub state: Option<StateMessages>,
    /// The truth of the step taken.
    pub truth: Option<TruthSample>,
    /// The rig's state after the step (or the initial one), for `<prefix>/rig/state`.
    pub rig_state: Option<StateSample>,
    /// HEARTBEAT, at 1 Hz, on both links.
    pub heartbeat: Option<MavMessage>,
    /// Answers, streams and STATUSTEXT, each to its link.
    pub messages: Outbox,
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
    /// Arming and mode (PX4's rules).
    vehicle: Vehicle,
    /// The parameters (COM_OF_LOSS_T, the stream rates).
    params: Params,
    /// A ground-station stream is configured.
    gcs: bool,
    /// When each of [`STREAMS`] is due next \[ns\].
    stream_due: [u64; STREAMS.len()],
    /// A PARAM_REQUEST_LIST being answered: its link and the next index (PARAM_VALUE is
    /// not addressed).
    param_list: Option<(LinkId, usize)>,
    /// STATUSTEXT: at most one a second of each [`Text`].
    status_log: [RateLimit; 4],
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
            vehicle: Vehicle::default(),
            params: Params::new(m),
            gcs: m.autopilot_gcs_link.is_some(),
            stream_due: [0; STREAMS.len()],
            param_list: None,
            status_log: [RateLimit::per_second(); 4],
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
    fn take_inputs(&mut self, now: u64, inputs: &mut AutopilotInputs, out: &mut Outbox) {
        if let Some(s) = inputs.state_sent.take() {
            self.sent_ns[(s.step % SENT_RING as u64) as usize] = (s.step, s.sent_ns);
            self.last_sent = Some(s);
        }
        for a in &inputs.frames {
            match (&a.frame.message, a.link) {
                (
                    MavMessage::SET_ACTUATOR_CONTROL_TARGET(_) | MavMessage::SET_ATTITUDE_TARGET(_),
                    LinkId::Offboard,
                ) => {
                    self.on_frame(&a.frame, a.received_ns);
                }
                (
                    MavMessage::SET_ACTUATOR_CONTROL_TARGET(_) | MavMessage::SET_ATTITUDE_TARGET(_),
                    LinkId::Gcs,
                ) => {
                    // Set-points come from the bridge only, never from a ground station.
                    self.report.commands_rejected += 1;
                }
                _ => self.on_request(&a.frame, a.received_ns, a.link, out),
            }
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

    /// The offboard-loss timeout now (COM_OF_LOSS_T) \[ns\].
    fn offboard_loss_timeout_ns(&self) -> u64 {
        (f64::from(self.params.get(params::COM_OF_LOSS_T)) * 1e9) as u64
    }

    /// Valid set-points arrive at `now`: the newest is younger than COM_OF_LOSS_T.
    fn setpoints_at(&self, now: u64) -> bool {
        self.newest
            .is_some_and(|n| now.saturating_sub(n.received_ns) <= self.offboard_loss_timeout_ns())
    }

    fn for_us(&self, target_system: u8, target_component: u8) -> bool {
        target_system == self.system_id
            && (target_component == self.component_id || target_component == 0)
    }

    /// The links a message for everyone goes to.
    fn each_link(&self) -> &'static [LinkId] {
        if self.gcs {
            &[LinkId::Offboard, LinkId::Gcs]
        } else {
            &[LinkId::Offboard]
        }
    }

    /// STATUSTEXT on every link, at most one a second of each kind (the others are
    /// counted).
    fn status(
        &mut self,
        now: u64,
        kind: Text,
        severity: MavSeverity,
        text: &str,
        out: &mut Outbox,
    ) {
        if self.status_log[kind as usize].allow(now).is_none() {
            self.report.statustexts_suppressed += 1;
            return;
        }
        self.report.statustexts_sent += 1;
        for &link in self.each_link() {
            out.push(link, messages::statustext(severity, text));
        }
    }

    /// Answers what is not a set-point: commands, parameters. Others are ignored (TIMESYNC
    /// requests are answered on arrival, [`timesync_reply`]).
    fn on_request(&mut self, f: &Frame, now: u64, link: LinkId, out: &mut Outbox) {
        let from = (f.header.system_id as u8, f.header.component_id);
        match &f.message {
            MavMessage::COMMAND_LONG(c) if self.for_us(c.target_system, c.target_component) => {
                let result = self.on_command(c, now, link, out);
                self.report.command_longs += 1;
                if result != MavResult::MAV_RESULT_ACCEPTED {
                    self.report.commands_refused += 1;
                }
                tracing::info!(
                    command = ?c.command,
                    param1 = c.param1,
                    ?result,
                    ?link,
                    "COMMAND_LONG answered"
                );
                out.push(
                    link,
                    messages::command_ack(c.command, result, from.0, from.1),
                );
            }
            MavMessage::COMMAND_INT(c) if self.for_us(c.target_system, c.target_component) => {
                // No command is taken in COMMAND_INT form here (PX4 takes some).
                self.report.command_longs += 1;
                self.report.commands_refused += 1;
                out.push(
                    link,
                    messages::command_ack(
                        c.command,
                        MavResult::MAV_RESULT_UNSUPPORTED,
                        from.0,
                        from.1,
                    ),
                );
            }
            MavMessage::PARAM_REQUEST_LIST(r)
                if self.for_us(r.target_system, r.target_component) =>
            {
                self.param_list = Some((link, 0));
            }
            MavMessage::PARAM_REQUEST_READ(r)
                if self.for_us(r.target_system, r.target_component) =>
            {
                let i = match usize::try_from(r.param_index) {
                    Ok(i) => (i < params::COUNT).then_some(i),
                    Err(_) => r.param_id.to_str().ok().and_then(Params::index_of),
                };
                if let Some(i) = i {
                    out.push(link, self.param_value(i));
                }
            }
            MavMessage::PARAM_SET(p) if self.for_us(p.target_system, p.target_component) => {
                let name = p.param_id.to_str().unwrap_or("");
                let result = if p.param_type == MavParamType::MAV_PARAM_TYPE_REAL32 {
                    self.params.set(name, p.param_value)
                } else {
                    Err(params::ParamError::NotReal32(name.to_string()))
                };
                match result {
                    Ok(i) => {
                        self.report.params_set += 1;
                        tracing::info!(param = name, value = p.param_value, "parameter set");
                        self.param_changed(i, now);
                        out.push(link, self.param_value(i));
                    }
                    Err(e) => {
                        self.report.params_refused += 1;
                        tracing::warn!("PARAM_SET: {e}");
                        // The protocol's answer to a refused set: the value unchanged.
                        if let Some(i) = Params::index_of(name) {
                            out.push(link, self.param_value(i));
                        }
                        self.status(
                            now,
                            Text::Refusal,
                            MavSeverity::MAV_SEVERITY_WARNING,
                            &e.to_string(),
                            out,
                        );
                    }
                }
            }
            _ => {}
        }
    }

    /// A COMMAND_LONG for this autopilot: its result (the ACK is sent by the caller), and
    /// what it asked for. (MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES is deprecated for
    /// REQUEST_MESSAGE, but ground stations still send it first.)
    #[allow(deprecated)]
    fn on_command(
        &mut self,
        c: &COMMAND_LONG_DATA,
        now: u64,
        link: LinkId,
        out: &mut Outbox,
    ) -> MavResult {
        match c.command {
            MavCmd::MAV_CMD_COMPONENT_ARM_DISARM => {
                let was = self.vehicle.armed();
                let r = self.vehicle.arm_disarm(c.param1, c.param2);
                if r == MavResult::MAV_RESULT_ACCEPTED && was != self.vehicle.armed() {
                    let text = if self.vehicle.armed() {
                        "Armed"
                    } else if self.vehicle.motors_off() {
                        "Disarmed by force in flight: motors off"
                    } else {
                        "Disarmed"
                    };
                    tracing::warn!("{text}");
                    self.status(now, Text::Arming, MavSeverity::MAV_SEVERITY_INFO, text, out);
                } else if r == MavResult::MAV_RESULT_DENIED && c.param1 == 0.0 {
                    self.status(
                        now,
                        Text::Refusal,
                        MavSeverity::MAV_SEVERITY_CRITICAL,
                        "Disarming denied: on the wall (force: param2 21196)",
                        out,
                    );
                }
                r
            }
            MavCmd::MAV_CMD_DO_SET_MODE => {
                let setpoints = self.setpoints_at(now);
                let before = self.vehicle.mode();
                let r = self
                    .vehicle
                    .set_mode(c.param1, c.param2, c.param3, setpoints);
                if r == MavResult::MAV_RESULT_TEMPORARILY_REJECTED {
                    self.status(
                        now,
                        Text::Refusal,
                        MavSeverity::MAV_SEVERITY_CRITICAL,
                        "Switching to Offboard is currently not available",
                        out,
                    );
                } else if self.vehicle.mode() != before {
                    tracing::warn!(mode = ?self.vehicle.mode(), "mode changed");
                }
                r
            }
            MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL => {
                self.set_interval(c.param1, c.param2, link, now)
            }
            MavCmd::MAV_CMD_REQUEST_MESSAGE => match self.requested(c.param1) {
                Some(m) => {
                    out.push(link, m);
                    MavResult::MAV_RESULT_ACCEPTED
                }
                None => MavResult::MAV_RESULT_DENIED,
            },
            MavCmd::MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES if c.param1 == 1.0 => {
                out.push(link, self.autopilot_version());
                MavResult::MAV_RESULT_ACCEPTED
            }
            MavCmd::MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES => MavResult::MAV_RESULT_DENIED,
            _ => MavResult::MAV_RESULT_UNSUPPORTED,
        }
    }

    /// MAV_CMD_SET_MESSAGE_INTERVAL: message id `p1`, interval `p2` \[us\] (-1: off, 0: the
    /// default); it sets the stream's rate parameter, within its range.
    fn set_interval(&mut self, p1: f32, p2: f32, link: LinkId, now: u64) -> MavResult {
        let Some(&(i, ..)) = STREAMS
            .iter()
            .find(|(_, l, _, id)| *l == link && p1 == *id as f32)
        else {
            return MavResult::MAV_RESULT_DENIED;
        };
        let hz = if p2 == -1.0 {
            0.0
        } else if p2 == 0.0 {
            SPECS[i].default
        } else if p2 > 0.0 && p2.is_finite() {
            1e6 / p2
        } else {
            return MavResult::MAV_RESULT_DENIED;
        };
        match self.params.set_index(i, hz) {
            Ok(_) => {
                self.param_changed(i, now);
                MavResult::MAV_RESULT_ACCEPTED
            }
            Err(e) => {
                tracing::warn!("SET_MESSAGE_INTERVAL: {e}");
                MavResult::MAV_RESULT_DENIED
            }
        }
    }

    /// A new value of parameter `i` takes effect at once.
    fn param_changed(&mut self, i: usize, now: u64) {
        if Params::is_rate_gain(i) {
            let gains = self.params.rate_loop(self.rate_loop.params());
            self.rate_loop.set_params(gains);
        }
        for (due, (p, ..)) in self.stream_due.iter_mut().zip(STREAMS) {
            if p == i {
                *due = now;
            }
        }
    }

    /// The message MAV_CMD_REQUEST_MESSAGE asks for (param1: its id), if it is one it sends.
    fn requested(&self, id: f32) -> Option<MavMessage> {
        let x = self.rig.state().measure();
        let t = (self.rig.steps() * self.dt_ms) as u32;
        let id = (id.is_finite() && id.fract() == 0.0 && id >= 0.0).then_some(id as u32)?;
        match id {
            AUTOPILOT_VERSION_ID => Some(self.autopilot_version()),
            HEARTBEAT_ID => Some(self.px4_heartbeat()),
            SYS_STATUS_ID => Some(self.sys_status()),
            ATTITUDE_ID => Some(messages::attitude_message(&self.frame, &x, t)),
            ATTITUDE_QUATERNION_ID => Some(messages::state_messages(&self.frame, &x, t).0),
            LOCAL_POSITION_NED_ID => Some(messages::state_messages(&self.frame, &x, t).1),
            _ => None,
        }
    }

    fn px4_heartbeat(&self) -> MavMessage {
        messages::px4_heartbeat(
            self.vehicle.mode(),
            self.vehicle.armed(),
            self.vehicle.failsafe(),
        )
    }

    /// AUTOPILOT_VERSION: MAVLink 2 and parameters encoded bytewise (as PX4's; all are
    /// REAL32 here, so both encodings agree); the version is this crate's.
    fn autopilot_version(&self) -> MavMessage {
        let mut v = env!("CARGO_PKG_VERSION")
            .split('.')
            .map(|p| p.parse::<u32>().unwrap_or(0).min(255));
        let mut part = || v.next().unwrap_or(0);
        // PX4's encoding: major, minor, patch, type (0xFF: release).
        let sw = (part() << 24) | (part() << 16) | (part() << 8) | 0xFF;
        MavMessage::AUTOPILOT_VERSION(AUTOPILOT_VERSION_DATA {
            capabilities: MavProtocolCapability::MAV_PROTOCOL_CAPABILITY_MAVLINK2
                | MavProtocolCapability::MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE,
            flight_sw_version: sw,
            ..Default::default()
        })
    }

    /// SYS_STATUS: the sensors and controllers a simulated vehicle has, all healthy (the
    /// rate controller disabled in a failsafe); no battery (unknown values, as the spec
    /// says).
    fn sys_status(&self) -> MavMessage {
        let present = MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_3D_GYRO
            | MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_3D_ACCEL
            | MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
            | MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
            | MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS;
        let mut enabled = present;
        if !self.vehicle.armed() {
            enabled.remove(MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS);
        }
        MavMessage::SYS_STATUS(SYS_STATUS_DATA {
            onboard_control_sensors_present: present,
            onboard_control_sensors_enabled: enabled,
            onboard_control_sensors_health: present,
            voltage_battery: u16::MAX,
            current_battery: -1,
            battery_remaining: -1,
            ..Default::default()
        })
    }

    /// PARAM_VALUE of parameter `i`.
    fn param_value(&self, i: usize) -> MavMessage {
        let mut id = [0u8; 16];
        let name = SPECS[i].name.as_bytes();
        id[..name.len()].copy_from_slice(name);
        MavMessage::PARAM_VALUE(PARAM_VALUE_DATA {
            param_value: self.params.get(i),
            param_count: params::COUNT as u16,
            param_index: i as u16,
            param_id: id.into(),
            param_type: MavParamType::MAV_PARAM_TYPE_REAL32,
        })
    }

    /// The streams due at `now`, and the next part of a parameter list being sent.
    fn streams(&mut self, now: u64, out: &mut Outbox) {
        let x = self.rig.state().measure();
        let t = (self.rig.steps() * self.dt_ms) as u32;
        for (n, &(p, link, kind, _)) in STREAMS.iter().enumerate() {
            let hz = self.params.get(p);
            if hz <= 0.0 || now < self.stream_due[n] || (link == LinkId::Gcs && !self.gcs) {
                continue;
            }
            self.stream_due[n] = now + (1e9 / f64::from(hz)) as u64;
            out.push(
                link,
                match kind {
                    StreamKind::SysStatus => self.sys_status(),
                    StreamKind::Attitude => messages::attitude_message(&self.frame, &x, t),
                    StreamKind::Position => messages::state_messages(&self.frame, &x, t).1,
                },
            );
        }
        if let Some((link, next)) = self.param_list {
            let end = (next + PARAMS_PER_UPDATE).min(params::COUNT);
            for i in next..end {
                out.push(link, self.param_value(i));
            }
            self.param_list = (end < params::COUNT).then_some((link, end));
        }
    }

    /// Watches the set-points (PX4's offboard loss) and tells what changed.
    fn watch_offboard(&mut self, now: u64, out: &mut Outbox) {
        let setpoints = self.setpoints_at(now);
        let since = self.newest.map_or(0, |n| now.saturating_sub(n.received_ns));
        let k = self.rig.steps();
        match self.vehicle.watch(setpoints) {
            Some(Transition::FailsafeEntered) => {
                self.report.offboard_loss_events += 1;
                self.report.offboard_loss_detect_ms.push(since as f64 / 1e6);
                tracing::warn!(
                    step = k,
                    since_last_command_ms = since as f64 / 1e6,
                    "offboard loss: HOLD, the autopilot holds"
                );
                self.status(
                    now,
                    Text::Failsafe,
                    MavSeverity::MAV_SEVERITY_CRITICAL,
                    "Failsafe: offboard lost, HOLD",
                    out,
                );
            }
            Some(Transition::LeftOffboard) => {
                tracing::warn!(step = k, "set-points stopped while disarmed: HOLD");
                self.status(
                    now,
                    Text::Failsafe,
                    MavSeverity::MAV_SEVERITY_WARNING,
                    "Offboard set-points stopped: HOLD",
                    out,
                );
            }
            Some(Transition::FailsafeCleared) => {
                tracing::info!(step = k, "offboard commands again; the mode stays HOLD");
                self.status(
                    now,
                    Text::Recovered,
                    MavSeverity::MAV_SEVERITY_INFO,
                    "Offboard set-points again: HOLD until OFFBOARD is asked",
                    out,
                );
            }
            None => {}
        }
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
    fn heartbeat(&mut self, now: u64) -> Option<MavMessage> {
        if now < self.next_heartbeat_ns {
            return None;
        }
        self.next_heartbeat_ns = now + HEARTBEAT_PERIOD_NS;
        Some(self.px4_heartbeat())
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
        let mut out = AutopilotOutputs::default();
        self.take_inputs(now, inputs, &mut out.messages);
        let k = self.rig.steps();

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
        self.watch_offboard(now, &mut out.messages);
        let following = self.vehicle.following();
        self.report.armed = self.vehicle.armed();
        self.report.offboard = self.vehicle.mode() == Px4Mode::OFFBOARD;
        self.streams(now, &mut out.messages);
        self.report.outbox_dropped += out.messages.dropped;
        if !self.vehicle.flying() {
            // Until it is first armed in OFFBOARD the scenario has not started: the state
            // stays the initial one and is re-sent.
            if now.saturating_sub(self.start_ns) > WAIT_FOR_OFFBOARD_NS {
                return Err(AutopilotError::NoOffboard {
                    waited_s: WAIT_FOR_OFFBOARD_NS / 1_000_000_000,
                    link: self.link.clone(),
                });
            }
            out.heartbeat = self.heartbeat(now);
            return Ok(Step::Publish(out));
        }
        // A command is followed only while the state it answers is young: one that answers
        // an old state acts on a drone that has moved since.
        let fresh = self.newest.filter(|_| following).and_then(|newest| {
            let late = self
                .answered_state_age(&newest, now)
                .is_some_and(|a| a > self.stale_command_ns);
            if late && self.late_counted != Some(newest.id) {
                self.late_counted = Some(newest.id);
                self.report.commands_late += 1;
            }
            (!late).then_some(newest)
        });
        let torque = self.torque_of(fresh.as_ref(), k);
        let command = if self.vehicle.motors_off() {
            // Disarmed by force in flight: no thrust, no torque.
            Some(Follow {
                thrust_n: 0.0,
                torque_nm: [0.0; 3],
                command_seq: 0,
                id: 0,
                received_ns: 0,
            })
        } else {
            fresh.map(|c| Follow {
                thrust_n: c.thrust_n,
                torque_nm: torque,
                command_seq: c.answers_step,
                id: c.id,
                received_ns: c.received_ns,
            })
        };
        let step = self.rig.step(command);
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
        out.heartbeat = self.heartbeat(now);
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
