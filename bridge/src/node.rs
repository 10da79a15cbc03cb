//! The bridge's decisions, one update per tick with the time injected: what goes to the
//! autopilot, what goes on gecko's topics, the watchdogs, and PX4's offboard start-up
//! ([`offboard`]). No ports, no clock, no allocation per update.

use std::convert::Infallible;

use gecko_config::{MavlinkParams, OutputMode, Scenario};
use gecko_control::{ActuatorLimits, Controller, FilterMode, WallState};
use gecko_mavlink::codec::Frame;
use gecko_mavlink::frames::WallFrame;
use gecko_mavlink::mavlink_params;
use gecko_mavlink::messages::{self, Normalised, RateTarget};
use gecko_msgs::plausible::StateLimits;
use gecko_msgs::{
    link_state, node_kind, plausible, run_state, CommandSample, HealthSample, LinkSample,
    StateSample,
};
use gecko_runtime::executor::{Inbox, Node, Step, Tick};
use gecko_runtime::ratelimit::RateLimit;
use gecko_runtime::Received;
use mavlink::dialects::common::{
    MavMessage, ATTITUDE_QUATERNION_DATA, LOCAL_POSITION_NED_DATA, TIMESYNC_DATA,
};

use crate::gcs::{GcsOutputs, GcsReporter, GcsView};
use crate::BridgeError;

pub mod offboard;
use offboard::{OffboardCounters, OffboardStart, Requests};

/// The command budget refills this much faster than `command_rate_hz` (1/50 = 2 %). The
/// controller's commands come at the link's own rate, so a budget of exactly that rate has
/// no slack: each repeat slot sent in a gap of theirs (a late controller) or a clock a few
/// ppm fast on the autopilot's side spends credit that never comes back, and from then on
/// every command waits as long as the deficit (in HIL up to a period, for seconds). The 2 %
/// pays a repeat back within 50 periods; the serial budget (`check_serial_budget`) keeps 10 %
/// of the link free, of which heartbeats and TIMESYNC use far less than the other 8 %.
pub const RATE_TOLERANCE_INV: i64 = 50;

/// The most frames one update takes. The ports stop reading the link when the inbox is full
/// (the rest waits in the socket or the tty), so this bounds the update's outputs.
pub const FRAMES_PER_UPDATE: usize = 64;
/// The most state samples one update can publish: each needs both of a pair, and only the
/// first can complete a half kept from the update before.
pub const STATES_PER_UPDATE: usize = FRAMES_PER_UPDATE / 2 + 1;
/// The bridge's HEARTBEAT period, while the controller's commands are fresh \[ns\].
pub const HEARTBEAT_PERIOD_NS: u64 = 1_000_000_000;
/// The period of the bridge's TIMESYNC requests \[ns\].
pub const TIMESYNC_PERIOD_NS: u64 = 500_000_000;
/// How often a bridge running unsigned (`insecure_unsigned`) says so \[ns\].
pub const UNSIGNED_WARNING_PERIOD_NS: u64 = 60_000_000_000;
/// State seqs remembered with their autopilot time, to stamp the commands that answer them.
const SEQ_RING: usize = 1024;
/// The commands kept between two updates (the port takes the newest; two is plenty).
const COMMANDS_PER_UPDATE: usize = 8;

/// A decoded frame and when the ports read it \[ns\].
#[derive(Debug, Clone)]
pub struct Arrived {
    /// The frame.
    pub frame: Frame,
    /// When it was read \[ns\].
    pub at_ns: u64,
}

/// The frames decoded since the last update, oldest first: room for [`FRAMES_PER_UPDATE`],
/// allocated once. (The runtime's [`Inbox`] holds `Copy` samples; a frame is not `Copy`.)
#[derive(Debug)]
pub struct FrameInbox {
    items: Vec<Arrived>,
    /// Frames dropped because the inbox was full (only the frames of one datagram beyond
    /// the room: the ports read no more once it is full).
    pub dropped: u64,
}

impl Default for FrameInbox {
    fn default() -> Self {
        FrameInbox {
            items: Vec::with_capacity(FRAMES_PER_UPDATE),
            dropped: 0,
        }
    }
}

impl FrameInbox {
    /// Keeps `frame`, read at `at_ns`; drops and counts it when full (never grows).
    pub fn push(&mut self, frame: Frame, at_ns: u64) {
        if self.items.len() < FRAMES_PER_UPDATE {
            self.items.push(Arrived { frame, at_ns });
        } else {
            self.dropped += 1;
        }
    }

    /// Frames it can still take.
    pub fn room(&self) -> usize {
        FRAMES_PER_UPDATE - self.items.len()
    }

    /// The kept frames, oldest first.
    pub fn as_slice(&self) -> &[Arrived] {
        &self.items
    }

    /// Forgets the kept frames (the drop count stays; the room stays allocated).
    pub fn clear(&mut self) {
        self.items.clear();
    }

    /// Number of kept frames.
    pub fn len(&self) -> usize {
        self.items.len()
    }

    /// No frame kept.
    pub fn is_empty(&self) -> bool {
        self.items.is_empty()
    }
}

/// What the ports deliver to an update.
#[derive(Debug, Default)]
pub struct BridgeInputs {
    /// The controller's commands since the last update.
    pub commands: Inbox<Received<CommandSample>, COMMANDS_PER_UPDATE>,
    /// The frames decoded from the link since the last update.
    pub frames: FrameInbox,
    /// The link is open (false while a failed link waits to be reopened).
    pub link_open: bool,
    /// The link failed since the last update (an I/O error: the ports closed it and reopen
    /// it every second). The update consumes it.
    pub link_failed: bool,
}

/// The command of one slot: SET_ACTUATOR_CONTROL_TARGET (#139), or SET_ATTITUDE_TARGET (#82)
/// with body rates under `mavlink.output = "attitude_target_rates"`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ActuatorCommand {
    /// The normalised controls (sent as #139 unless `rates` is set).
    pub controls: Normalised,
    /// The body-rate set-point from the same thrust and torque ([`crate::rates`]), sent as
    /// #82 instead of #139.
    pub rates: Option<RateTarget>,
    /// The autopilot's time of the state the command answers \[us\] (0: a hold, or too old).
    pub time_usec: u64,
    /// The autopilot's system id.
    pub target_system: u8,
    /// The autopilot's component id.
    pub target_component: u8,
    /// The bridge's own hold, not the controller's command.
    pub hold: bool,
}

impl ActuatorCommand {
    /// The message.
    pub fn message(&self) -> MavMessage {
        match &self.rates {
            Some(r) => messages::attitude_target_message(
                r,
                (self.time_usec / 1000) as u32,
                self.target_system,
                self.target_component,
            ),
            None => messages::actuator_message(
                &self.controls,
                self.time_usec,
                self.target_system,
                self.target_component,
            ),
        }
    }
}

/// The answer to a TIMESYNC request (tc1 = 0).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct TimesyncAnswer {
    /// The request's ts1.
    pub request_ts1: i64,
    /// Our clock when the request was read \[ns\].
    pub now_ns: i64,
    /// The requester's system id.
    pub target_system: u8,
    /// The requester's component id.
    pub target_component: u8,
}

impl TimesyncAnswer {
    /// The message.
    pub fn message(&self) -> MavMessage {
        let request = TIMESYNC_DATA {
            tc1: 0,
            ts1: self.request_ts1,
            ..Default::default()
        };
        messages::timesync_answer(
            &request,
            self.now_ns,
            self.target_system,
            self.target_component,
        )
    }
}

/// A TIMESYNC request to the autopilot.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TimesyncRequest {
    /// Our clock \[ns\], the ts1 its answer carries back.
    pub now_ns: i64,
    /// The autopilot's system id.
    pub target_system: u8,
    /// The autopilot's component id.
    pub target_component: u8,
}

impl TimesyncRequest {
    /// The message.
    pub fn message(&self) -> MavMessage {
        messages::timesync_request(self.now_ns, self.target_system, self.target_component)
    }
}

/// What one update asks the ports to send.
#[derive(Debug, Clone, Default)]
pub struct BridgeOutputs {
    /// `<prefix>/state`, oldest first.
    pub states: Inbox<StateSample, STATES_PER_UPDATE>,
    /// TIMESYNC answers, in the order of the requests.
    pub timesync_answers: Inbox<TimesyncAnswer, FRAMES_PER_UPDATE>,
    /// The command slot's SET_ACTUATOR_CONTROL_TARGET.
    pub command: Option<ActuatorCommand>,
    /// The bridge's HEARTBEAT ([`messages::bridge_heartbeat`]).
    pub heartbeat: bool,
    /// The periodic TIMESYNC request.
    pub timesync_request: Option<TimesyncRequest>,
    /// PX4's offboard start-up: MAV_CMD_DO_SET_MODE OFFBOARD and arm, when due.
    pub offboard: Requests,
    /// `<prefix>/link`, at the health period. The link's own counters (frames, CRC errors,
    /// unknown ids, lost frames, signature failures, commands sent) are the ports': they
    /// fill them in as they publish it.
    pub link: Option<LinkSample>,
    /// `<prefix>/health`, at the health period.
    pub health: Option<HealthSample>,
    /// The bridge's own messages to the ground stations (`mavlink.gcs_links` only).
    pub gcs: GcsOutputs,
}

/// Pairs ATTITUDE_QUATERNION and LOCAL_POSITION_NED of the same autopilot sample.
#[derive(Debug, Default)]
struct Pairing {
    att: Option<ATTITUDE_QUATERNION_DATA>,
    pos: Option<LOCAL_POSITION_NED_DATA>,
}

impl Pairing {
    fn take(&mut self) -> Option<(ATTITUDE_QUATERNION_DATA, LOCAL_POSITION_NED_DATA)> {
        match (&self.att, &self.pos) {
            (Some(a), Some(p)) if a.time_boot_ms == p.time_boot_ms => {
                Some((self.att.take()?, self.pos.take()?))
            }
            _ => None,
        }
    }
}

/// The autopilot's clock may run ahead of ours by this much between two states before it
/// counts as a leap \[ms\].
const CLOCK_LEAP_MS: u64 = 1_000;

/// When the periodic jobs are due next \[ns\]; set by the first update.
#[derive(Debug, Clone, Copy)]
struct Due {
    command: u64,
    heartbeat: u64,
    timesync: u64,
    health: u64,
}

/// The bridge's decisions.
#[derive(Debug)]
pub struct BridgeNode {
    m: MavlinkParams,
    frame: WallFrame,
    limits: ActuatorLimits,
    /// The controller's model inertia [kg m^2], for the rate set-points.
    inertia: [f64; 3],
    hold_law: Controller,
    command_period_ns: u64,
    health_period_ns: u64,
    due: Option<Due>,
    ls: LinkSample,
    health: HealthSample,
    pairing: Pairing,
    /// Autopilot time_boot_ms of each published state seq (by seq % SEQ_RING).
    seq_ring: [u32; SEQ_RING],
    state_seq: u64,
    newest_state: Option<WallState>,
    newest_cmd: Option<CommandSample>,
    last_heartbeat_ns: Option<u64>,
    command_stale: bool,
    heartbeat_on: bool,
    timesync_ts1: i64,
    frames_dropped: u64,
    /// When the newest state sample was published \[ns\].
    state_published_ns: u64,
    /// The publish time of the controller command the last slot sent (0: none).
    sent_publish_ns: u64,
    /// The command rate's budget: time earned for sending, at most one and a half slots; a
    /// new command may take it half a slot below zero \[ns\].
    credit_ns: i64,
    credit_at_ns: u64,
    /// The autopilot time of the newest state pair \[ms\] and when it came \[ns\].
    last_boot: Option<(u64, u64)>,
    /// Added to the autopilot's time so that the state's time stays continuous across its
    /// reboots \[ms\].
    clock_offset_ms: i64,
    /// One "state refused" line a second under a flood.
    refused_log: RateLimit,
    /// What a state must respect to be published ([`plausible::check`]).
    state_limits: StateLimits,
    /// The last state that passed the gate, with the count of complete pairs as its seq
    /// (so that a run of refused pairs widens the gate as time goes on).
    last_plausible: Option<StateSample>,
    pairs: u64,
    /// One "state implausible" line a second under a flood.
    implausible_log: RateLimit,
    /// PX4's offboard start-up.
    offboard: OffboardStart,
    /// When a controller command (not the bridge's hold) last went out \[ns\].
    setpoint_sent_ns: Option<u64>,
    /// One line a second of the autopilot's STATUSTEXT.
    statustext_log: RateLimit,
    /// When the next "running unsigned" warning is due (unsigned links only).
    next_unsigned_warning_ns: Option<u64>,
    unsigned_warnings: u64,
    /// What the ground stations are told (`None`: no `mavlink.gcs_links`).
    gcs: Option<GcsReporter>,
}

impl BridgeNode {
    /// The bridge of `scenario`: its `[mavlink]` table, its actuator limits and its hold law
    /// (the controller's failsafe hold, without the joint filter).
    pub fn new(scenario: &Scenario) -> Result<Self, BridgeError> {
        let m = mavlink_params(scenario)?.clone();
        let mut hold_params = scenario.controller.clone();
        hold_params.filter.mode = FilterMode::None;
        Ok(BridgeNode {
            frame: WallFrame::new(m.wall_azimuth_rad),
            limits: scenario.controller.limits,
            inertia: scenario.controller.model.inertia_kg_m2,
            hold_law: Controller::new(hold_params)?,
            command_period_ns: (1e9 / m.command_rate_hz) as u64,
            health_period_ns: scenario.realtime.health_period_ns,
            due: None,
            ls: LinkSample::default(),
            health: HealthSample {
                node: node_kind::BRIDGE,
                pid: std::process::id(),
                ..Default::default()
            },
            pairing: Pairing::default(),
            seq_ring: [0; SEQ_RING],
            state_seq: 0,
            newest_state: None,
            newest_cmd: None,
            last_heartbeat_ns: None,
            // No command yet: stale from the start (not an event; the first command ends it).
            command_stale: true,
            heartbeat_on: false,
            timesync_ts1: 0,
            frames_dropped: 0,
            state_published_ns: 0,
            sent_publish_ns: 0,
            credit_ns: 0,
            credit_at_ns: 0,
            last_boot: None,
            clock_offset_ms: 0,
            refused_log: RateLimit::per_second(),
            state_limits: StateLimits {
                // Our own receive time stamps the sample: it cannot be ahead of us.
                max_future_ns: 0,
                ..scenario.state_limits()
            },
            last_plausible: None,
            pairs: 0,
            implausible_log: RateLimit::per_second(),
            offboard: OffboardStart::new(m.reengage_offboard),
            setpoint_sent_ns: None,
            statustext_log: RateLimit::per_second(),
            // Due at the first update: the warning comes at start.
            next_unsigned_warning_ns: m.insecure_unsigned.then_some(0),
            unsigned_warnings: 0,
            gcs: (!m.gcs_links.is_empty()).then(GcsReporter::new),
            m,
        })
    }

    /// The link figures the node keeps (the ports add the link's own counters).
    pub fn link_sample(&self) -> LinkSample {
        self.ls
    }

    /// The newest health sample's figures (`ticks` counts every update).
    pub fn health_sample(&self) -> HealthSample {
        self.health
    }

    /// Frames dropped because an update's inbox was full.
    pub fn frames_dropped(&self) -> u64 {
        self.frames_dropped
    }

    /// What PX4's offboard start-up sent and heard.
    pub fn offboard_counters(&self) -> OffboardCounters {
        self.offboard.counters()
    }

    /// How many times it warned that the link runs unsigned.
    pub fn unsigned_warnings(&self) -> u64 {
        self.unsigned_warnings
    }

    /// An unsigned link is said at start and once a minute: anyone who reaches it can send
    /// the bridge states and the autopilot commands.
    fn warn_if_unsigned(&mut self, now: u64) {
        let Some(due) = self.next_unsigned_warning_ns else {
            return;
        };
        if now >= due {
            self.next_unsigned_warning_ns = Some(now.saturating_add(UNSIGNED_WARNING_PERIOD_NS));
            self.unsigned_warnings += 1;
            tracing::warn!(
                link = %self.m.bridge_link,
                "MAVLink link UNSIGNED (mavlink.insecure_unsigned = true): anyone who can reach \
                 it can spoof the autopilot's state and command the drone; sign it \
                 (mavlink.signing_key_file, `gecko keygen`)"
            );
        }
    }

    /// Takes the arrived commands: keeps the newest valid one.
    fn take_commands(&mut self, inputs: &mut Inbox<Received<CommandSample>, COMMANDS_PER_UPDATE>) {
        for r in inputs.as_slice() {
            let c = r.payload;
            let finite = c.thrust_n.is_finite() && c.torque_nm.iter().all(|t| t.is_finite());
            // Ordered by publish time: a restarted controller starts its seq at 1 again.
            if !finite
                || self
                    .newest_cmd
                    .is_some_and(|n| c.publish_ns <= n.publish_ns)
            {
                self.health.rejected += 1;
                continue;
            }
            self.newest_cmd = Some(c);
        }
        self.health.rejected += inputs.dropped;
        inputs.dropped = 0;
        inputs.clear();
    }

    /// The controller's newest command, if it is younger than `command_timeout_ms`.
    fn fresh_command(&self, now: u64) -> Option<CommandSample> {
        self.newest_cmd
            .filter(|c| now.saturating_sub(c.publish_ns) <= self.m.command_timeout_ns)
    }

    fn is_autopilot(&self, f: &Frame) -> bool {
        f.header.system_id == u32::from(self.m.system_id)
            && f.header.component_id == self.m.autopilot_component_id
    }

    /// The watchdog on the autopilot's HEARTBEAT.
    fn watch_heartbeat(&mut self, now: u64) {
        if self.ls.link == link_state::UP
            && self
                .last_heartbeat_ns
                .is_some_and(|t| now.saturating_sub(t) > self.m.heartbeat_timeout_ns)
        {
            self.ls.link = link_state::LOST;
            self.ls.link_lost_events += 1;
            tracing::error!(
                timeout_ms = self.m.heartbeat_timeout_ns / 1_000_000,
                "no autopilot heartbeat: link lost; state withheld so the controller fails safe"
            );
        }
    }

    fn on_frame(&mut self, f: &Frame, now: u64, out: &mut BridgeOutputs) {
        match &f.message {
            MavMessage::TIMESYNC(t) if t.tc1 == 0 => {
                // A request: answer it with our clock.
                out.timesync_answers.push(TimesyncAnswer {
                    request_ts1: t.ts1,
                    now_ns: now as i64,
                    target_system: f.header.system_id as u8,
                    target_component: f.header.component_id,
                });
            }
            MavMessage::TIMESYNC(t) if t.ts1 == self.timesync_ts1 => {
                if let Some((rtt, offset)) = messages::timesync_result(t, now as i64) {
                    self.ls.timesync_rtt_ns = rtt;
                    self.ls.timesync_offset_ns = offset;
                }
            }
            _ if !self.is_autopilot(f) => {}
            MavMessage::HEARTBEAT(h) => {
                self.offboard.on_heartbeat(h);
                if self.ls.link != link_state::UP {
                    tracing::info!(
                        system = self.m.system_id,
                        component = self.m.autopilot_component_id,
                        "autopilot heartbeat: link up"
                    );
                }
                self.ls.link = link_state::UP;
                self.last_heartbeat_ns = Some(now);
            }
            MavMessage::ATTITUDE_QUATERNION(a) => {
                self.pairing.att = Some(a.clone());
                self.publish_state(now, out);
            }
            MavMessage::LOCAL_POSITION_NED(p) => {
                self.pairing.pos = Some(p.clone());
                self.publish_state(now, out);
            }
            MavMessage::COMMAND_ACK(a) => self.offboard.on_ack(a, now),
            MavMessage::STATUSTEXT(t) => {
                if let Some(more) = self.statustext_log.allow(now) {
                    tracing::warn!(
                        severity = ?t.severity,
                        more_since_last_line = more,
                        "autopilot says: {}",
                        t.text.to_str().unwrap_or("(not UTF-8)")
                    );
                }
            }
            _ => {}
        }
    }

    /// A complete pair becomes the newest state, and a state sample while the link is up.
    fn publish_state(&mut self, now: u64, out: &mut BridgeOutputs) {
        let Some((att, pos)) = self.pairing.take() else {
            return;
        };
        let Some(x) = messages::wall_state(&self.frame, &att, &pos) else {
            self.ls.rejected += 1;
            if let Some(more) = self.refused_log.allow(now) {
                tracing::warn!(
                    time_boot_ms = att.time_boot_ms,
                    more_since_last_line = more,
                    total = self.ls.rejected,
                    "state messages refused: not finite or not a rotation"
                );
            }
            return;
        };
        let boot_ms = u64::from(att.time_boot_ms);
        if let Some((last_ms, last_ns)) = self.last_boot {
            // The autopilot's clock should advance as ours does; one that goes back or leaps
            // ahead by more than a second is a reboot (or a clock that cannot be trusted): a
            // link event, held until its next heartbeat. The state's time goes on from where
            // it was, so the controller's trajectory clock does not restart mid-flight.
            let elapsed_ms = now.saturating_sub(last_ns) / 1_000_000;
            if boot_ms < last_ms || boot_ms > last_ms + elapsed_ms + CLOCK_LEAP_MS {
                let continued = last_ms as i64 + self.clock_offset_ms + elapsed_ms as i64;
                self.clock_offset_ms = continued - boot_ms as i64;
                self.ls.autopilot_clock_jumps += 1;
                if self.ls.link == link_state::UP {
                    self.ls.link = link_state::LOST;
                    self.ls.link_lost_events += 1;
                }
                tracing::error!(
                    from_ms = last_ms,
                    to_ms = boot_ms,
                    "autopilot clock went back or leapt (a reboot?): state withheld until its next heartbeat"
                );
            }
        }
        self.last_boot = Some((boot_ms, now));
        self.pairs += 1;
        let sim_time_s = (boot_ms as i64 + self.clock_offset_ms) as f64 * 1e-3;
        let candidate = StateSample::new(self.pairs, now, sim_time_s, &x);
        // The innovation gate: a state that could not follow the last believed one is not
        // published (the controller's state goes stale and its failsafe holds).
        if let Err(why) = plausible::check(
            &candidate,
            self.last_plausible.as_ref(),
            &self.state_limits,
            now,
        ) {
            self.ls.implausible_by[why as usize] += 1;
            if let Some(more) = self.implausible_log.allow(now) {
                tracing::warn!(
                    time_boot_ms = att.time_boot_ms,
                    why = why.name(),
                    more_since_last_line = more,
                    total = self.ls.implausible_by.iter().sum::<u64>(),
                    "autopilot state refused: it could not follow the last believed one"
                );
            }
            return;
        }
        self.last_plausible = Some(candidate);
        self.newest_state = Some(x);
        if self.ls.link != link_state::UP {
            // Link lost (or not up yet): the controller must not act on this state.
            return;
        }
        self.state_seq += 1;
        self.seq_ring[(self.state_seq % SEQ_RING as u64) as usize] = att.time_boot_ms;
        out.states.push(StateSample {
            seq: self.state_seq,
            ..candidate
        });
        self.ls.states_published += 1;
        self.state_published_ns = now;
    }

    /// The autopilot time \[us\] of the state a command answers (0 if it is too old to know).
    fn answered_time_usec(&self, c: &CommandSample) -> u64 {
        if c.state_seq == 0 || self.state_seq.saturating_sub(c.state_seq) >= SEQ_RING as u64 {
            return 0;
        }
        u64::from(self.seq_ring[(c.state_seq % SEQ_RING as u64) as usize]) * 1000
    }

    /// One command slot: the controller's newest command, or the bridge's hold.
    fn command_slot(&mut self, now: u64) -> Option<ActuatorCommand> {
        let fresh = self.fresh_command(now);
        if fresh.is_none() != self.command_stale {
            self.command_stale = fresh.is_none();
            if self.command_stale {
                self.ls.command_stale_events += 1;
                self.ls.command_stale_since_ns = now;
                tracing::warn!("controller command stale or missing: the bridge sends its hold");
            } else {
                tracing::info!("fresh controller command: forwarding again");
            }
        }
        let (thrust, torque, time_usec) = match fresh {
            Some(c) => (c.thrust_n, c.torque_nm, self.answered_time_usec(&c)),
            None => {
                // Hold from the newest state; before any state there is nothing to hold
                // from, and the autopilot's own offboard-loss failsafe holds.
                let x = self.newest_state?;
                let h = self.hold_law.hold_command(&x);
                self.ls.hold_sent += 1;
                (h.thrust_n, h.torque_nm, 0)
            }
        };
        let Some(n) = messages::normalise(thrust, torque, &self.limits) else {
            self.ls.rejected += 1;
            return None;
        };
        self.ls.clamped += u64::from(n.clamped);
        let rates = match self.m.output {
            OutputMode::ActuatorControlTarget => None,
            OutputMode::AttitudeTargetRates => {
                // From the newest measured rate (a command comes only after a state).
                let x = self.newest_state?;
                let omega = gecko_control::model::body_rate(x.beta_dot, x.gamma, x.gamma_dot);
                let sp = crate::rates::rate_setpoint_per_axis(
                    self.inertia,
                    omega.into(),
                    torque,
                    self.m.rate_horizon_s,
                );
                let Some(r) =
                    messages::rate_target(thrust, sp, &self.limits, self.m.rate_max_rad_s)
                else {
                    self.ls.rejected += 1;
                    return None;
                };
                self.ls.clamped += u64::from(r.clamped);
                Some(r)
            }
        };
        Some(ActuatorCommand {
            controls: n,
            rates,
            time_usec,
            target_system: self.m.system_id,
            target_component: self.m.autopilot_component_id,
            hold: fresh.is_none(),
        })
    }

    /// The link's jobs: the command slot, the heartbeat, the TIMESYNC request.
    ///
    /// A new controller command is sent the moment it arrives; without one, a slot comes two
    /// command periods after a new command and one after a repeat (the newest command again,
    /// or the hold). The rate
    /// stays within `command_rate_hz` (and its tolerance, [`RATE_TOLERANCE_INV`]) on
    /// average, in bursts of at most three frames.
    fn link_jobs(&mut self, now: u64, due: &mut Due, out: &mut BridgeOutputs) {
        let period = self.command_period_ns;
        let p = i64::try_from(period).unwrap_or(i64::MAX);
        let elapsed = i64::try_from(now.saturating_sub(self.credit_at_ns)).unwrap_or(i64::MAX);
        let refill = elapsed.saturating_add(elapsed / RATE_TOLERANCE_INV);
        self.credit_ns = self.credit_ns.saturating_add(refill).min(2 * p + p / 2);
        self.credit_at_ns = now;
        let new_command = self
            .newest_cmd
            .is_some_and(|c| c.publish_ns != self.sent_publish_ns);
        // Every frame costs a period of credit, which comes back at one period per period
        // and 1/RATE_TOLERANCE_INV more: over time no more than command_rate_hz plus that.
        // Two and a half periods are saved up at most, and a new command may borrow half a
        // period, so a burst is three frames. The controller answers each state, so its
        // commands come at the link's own rate, early or late by the jitter of the states;
        // a controller descheduled for a while answers two states at once at the end of it.
        // The saved-up credit lets both go at once, and the borrowing lets a command a few
        // microseconds early go. A repeat or a hold goes out only from a full budget: it
        // fills a gap in the controller's stream, and with less it would leave the late
        // commands that end the gap (and every one after them) waiting for the credit.
        let needed = if new_command { p / 2 } else { 2 * p + p / 2 };
        if (now >= due.command || new_command) && self.credit_ns >= needed {
            out.command = self.command_slot(now);
            self.sent_publish_ns = self.newest_cmd.map_or(0, |c| c.publish_ns);
            self.credit_ns -= p;
            // After a new command the next one is due about a period later: a repeat slot
            // at exactly a period would race it and spend its budget, so it waits two. A
            // repeat or a hold is followed by the next slot a period later.
            let sent_new = new_command && out.command.is_some_and(|c| !c.hold);
            due.command = now + if sent_new { 2 * period } else { period };
            if out.command.is_some_and(|c| !c.hold) {
                self.setpoint_sent_ns = Some(now);
            }
        }
        // The controller's set-points stream (not the bridge's hold) while the link is up:
        // PX4 may be asked for OFFBOARD.
        let streaming = self.ls.link == link_state::UP
            && self
                .setpoint_sent_ns
                .is_some_and(|t| now.saturating_sub(t) <= self.m.command_timeout_ns);
        out.offboard = self.offboard.poll(now, streaming);
        if now >= due.heartbeat {
            due.heartbeat = now + HEARTBEAT_PERIOD_NS;
            let alive = self.fresh_command(now).is_some();
            if alive != self.heartbeat_on {
                self.heartbeat_on = alive;
                if alive {
                    tracing::info!("controller alive: heartbeat on");
                } else {
                    tracing::warn!("controller silent: heartbeat off");
                }
            }
            out.heartbeat = alive;
        }
        if now >= due.timesync {
            due.timesync = now + TIMESYNC_PERIOD_NS;
            self.timesync_ts1 = now as i64;
            out.timesync_request = Some(TimesyncRequest {
                now_ns: now as i64,
                target_system: self.m.system_id,
                target_component: self.m.autopilot_component_id,
            });
        }
    }
}

impl Node for BridgeNode {
    type Inputs = BridgeInputs;
    type Outputs = BridgeOutputs;
    type Error = Infallible;

    /// Takes the commands and the frames, runs the watchdogs and, while the link is open,
    /// its periodic jobs; the link and health samples at their period. The first update
    /// starts the clocks: the heartbeat, TIMESYNC and health jobs are due at once, the first
    /// command slot one command period later.
    fn update(
        &mut self,
        tick: Tick,
        inputs: &mut BridgeInputs,
    ) -> Result<Step<BridgeOutputs>, Infallible> {
        let now = tick.now_ns;
        let mut due = self.due.unwrap_or(Due {
            command: now + self.command_period_ns,
            heartbeat: now,
            timesync: now,
            health: now,
        });
        self.health.ticks += 1;
        self.warn_if_unsigned(now);
        let mut out = BridgeOutputs::default();
        if let Some(g) = &mut self.gcs {
            g.observe(now, &inputs.commands, &mut out.gcs);
        }
        self.take_commands(&mut inputs.commands);
        self.watch_heartbeat(now);
        for a in inputs.frames.as_slice() {
            self.on_frame(&a.frame, a.at_ns, &mut out);
        }
        inputs.frames.clear();
        if inputs.frames.dropped > 0 {
            if self.frames_dropped == 0 {
                tracing::warn!(
                    dropped = inputs.frames.dropped,
                    "more frames in one read than one update takes: the rest dropped"
                );
            }
            self.frames_dropped += inputs.frames.dropped;
            inputs.frames.dropped = 0;
        }
        // An I/O error closed the link: the state is withheld as on a lost link until it is
        // reopened and the autopilot's heartbeat comes again.
        let link_failed = std::mem::take(&mut inputs.link_failed);
        if link_failed && self.ls.link == link_state::UP {
            self.ls.link = link_state::LOST;
            self.ls.link_lost_events += 1;
        }
        if inputs.link_open {
            self.link_jobs(now, &mut due, &mut out);
        }
        if now >= due.health {
            due.health = now + self.health_period_ns;
            self.ls.stamp_ns = now;
            self.ls.heartbeat_on = u8::from(self.heartbeat_on);
            out.link = Some(self.ls);
            let h = &mut self.health;
            h.stamp_ns = now;
            h.state = if self.ls.link == link_state::UP && !self.command_stale {
                run_state::RUNNING
            } else {
                run_state::FAILSAFE
            };
            h.stale_events = self.ls.command_stale_events + self.ls.link_lost_events;
            h.failsafe_ticks = self.ls.hold_sent;
            h.last_seq = self.state_seq;
            out.health = Some(*h);
        }
        if let Some(g) = &mut self.gcs {
            let view = GcsView {
                ls: self.ls,
                command_stale: self.command_stale,
                link_failed,
            };
            g.update(now, &view, &mut out.gcs);
        }
        self.due = Some(due);
        Ok(Step::Publish(out))
    }

    /// A command or a frame is acted on as soon as it arrives.
    fn triggered(&self, inputs: &BridgeInputs) -> bool {
        !inputs.commands.is_empty() || !inputs.frames.is_empty()
    }

    /// The command that answers the newest state is expected as soon as that state is out.
    fn expected_ns(&self, inputs: &BridgeInputs) -> Option<u64> {
        let k = self.state_seq;
        let answered = self.newest_cmd.is_some_and(|c| c.state_seq >= k)
            || inputs
                .commands
                .as_slice()
                .iter()
                .any(|r| r.payload.state_seq >= k);
        (k > 0 && !answered).then_some(self.state_published_ns)
    }

    /// The last health sample, STOPPING.
    fn finish(&mut self, _now_ns: u64) -> Option<BridgeOutputs> {
        self.health.state = run_state::STOPPING;
        Some(BridgeOutputs {
            health: Some(self.health),
            ..Default::default()
        })
    }
}

#[cfg(test)]
mod tests;
