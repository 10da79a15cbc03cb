//! The bridge process: `<prefix>/command` -> SET_ACTUATOR_CONTROL_TARGET to the autopilot,
//! the autopilot's state messages -> `<prefix>/state`, with its watchdogs.
//!
//! One thread polls every 50 us: the link (non-blocking), the command topic (newest sample),
//! and the clocks of its periodic jobs. Watchdogs:
//! * command stale (none for `mavlink.command_timeout_ms`): the bridge sends the hold law of
//!   [`gecko_control::Controller::hold_command`] from the newest state, counts and logs it;
//! * heartbeat: sent at 1 Hz only while the controller's commands are fresh, so a hung
//!   controller is not hidden behind a healthy bridge;
//! * link lost (no autopilot HEARTBEAT for `mavlink.heartbeat_timeout_ms`): said on the
//!   health and link topics, and the bridge stops publishing state, so the controller's own
//!   stale-state watchdog puts it in its failsafe; state flows again with the next heartbeat.

use std::time::Duration;

use gecko_config::{MavlinkParams, Scenario};
use gecko_control::{Controller, FilterMode, WallState};
use gecko_mavlink::{load_key, mavlink_params, SetupError};
use gecko_msgs::{
    link_state, node_kind, run_state, CommandSample, HealthSample, LinkSample, StateSample,
};
use gecko_runtime::{make_node, now_ns, publisher, subscriber, topic, PortError};
use mavlink::dialects::common::{MavMessage, ATTITUDE_QUATERNION_DATA, LOCAL_POSITION_NED_DATA};

use gecko_mavlink::codec::{Decoder, Encoder, Frame};
use gecko_mavlink::frames::WallFrame;
use gecko_mavlink::messages;
use gecko_mavlink::transport::{Link, LinkError, Sent};
use gecko_mavlink::BRIDGE_COMPONENT_ID;

/// Why the bridge stopped with an error.
#[derive(Debug, thiserror::Error)]
pub enum BridgeError {
    /// No `[mavlink]` table, or an unusable signing key.
    #[error(transparent)]
    Setup(#[from] SetupError),
    /// The serial link cannot carry the configured rate.
    #[error("serial link {link}: {reason}")]
    Budget {
        /// The link.
        link: String,
        /// Why.
        reason: String,
    },
    /// The link could not be opened.
    #[error(transparent)]
    Link(#[from] LinkError),
    /// The link failed while running.
    #[error("link I/O: {0}")]
    Io(#[from] std::io::Error),
    /// A node, topic or port failed.
    #[error(transparent)]
    Port(#[from] PortError),
    /// The hold law could not be built.
    #[error(transparent)]
    Control(#[from] gecko_control::ControlError),
}

/// What the bridge counted.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct BridgeReport {
    /// The link topic's figures at the end.
    pub link: LinkSample,
}

/// Pairs ATTITUDE_QUATERNION and LOCAL_POSITION_NED of the same autopilot sample.
#[derive(Default)]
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

/// State seqs we published, and the autopilot time of each, to stamp the answering command.
const SEQ_RING: usize = 1024;

/// The bridge's state between polls.
struct Bridge<'a> {
    m: &'a MavlinkParams,
    frame: WallFrame,
    limits: gecko_control::ActuatorLimits,
    hold_law: Controller,
    encoder: Encoder,
    state_pub: &'a gecko_runtime::Publisher<topic::State>,
    ls: LinkSample,
    pairing: Pairing,
    /// Autopilot time_boot_ms of each published state seq (by seq % SEQ_RING).
    seq_ring: [u32; SEQ_RING],
    state_seq: u64,
    newest_state: Option<WallState>,
    newest_cmd: Option<CommandSample>,
    last_heartbeat_ns: Option<u64>,
    command_stale: bool,
    timesync_ts1: i64,
    send_dropped: u64,
    /// The first error met inside a decoder callback.
    error: Option<BridgeError>,
}

impl Bridge<'_> {
    fn send(&mut self, link: &mut Link, msg: &MavMessage) -> Result<Sent, BridgeError> {
        let sent = link.send(self.encoder.encode(msg))?;
        if sent == Sent::Dropped {
            self.send_dropped += 1;
        }
        Ok(sent)
    }

    fn is_autopilot(&self, f: &Frame) -> bool {
        f.header.system_id == u32::from(self.m.system_id)
            && f.header.component_id == self.m.autopilot_component_id
    }

    fn on_frame(&mut self, f: Frame, link: &mut Link, now: u64) -> Result<(), BridgeError> {
        match &f.message {
            MavMessage::TIMESYNC(t) if t.tc1 == 0 => {
                // A request: answer it with our clock.
                let answer = messages::timesync_answer(
                    t,
                    now as i64,
                    f.header.system_id as u8,
                    f.header.component_id,
                );
                self.send(link, &answer)?;
            }
            MavMessage::TIMESYNC(t) if t.ts1 == self.timesync_ts1 => {
                if let Some((rtt, offset)) = messages::timesync_result(t, now as i64) {
                    self.ls.timesync_rtt_ns = rtt;
                    self.ls.timesync_offset_ns = offset;
                }
            }
            _ if !self.is_autopilot(&f) => {}
            MavMessage::HEARTBEAT(_) => {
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
                self.publish_state(now)?;
            }
            MavMessage::LOCAL_POSITION_NED(p) => {
                self.pairing.pos = Some(p.clone());
                self.publish_state(now)?;
            }
            _ => {}
        }
        Ok(())
    }

    fn publish_state(&mut self, now: u64) -> Result<(), BridgeError> {
        let Some((att, pos)) = self.pairing.take() else {
            return Ok(());
        };
        let Some(x) = messages::wall_state(&self.frame, &att, &pos) else {
            self.ls.rejected += 1;
            tracing::warn!(
                time_boot_ms = att.time_boot_ms,
                "state messages refused: not finite or not a rotation"
            );
            return Ok(());
        };
        self.newest_state = Some(x);
        if self.ls.link != link_state::UP {
            // Link lost (or not up yet): the controller must not act on this state.
            return Ok(());
        }
        self.state_seq += 1;
        self.seq_ring[(self.state_seq % SEQ_RING as u64) as usize] = att.time_boot_ms;
        let sample = StateSample {
            seq: self.state_seq,
            stamp_ns: now,
            sim_time_s: f64::from(att.time_boot_ms) * 1e-3,
            y: x.y,
            z: x.z,
            y_dot: x.y_dot,
            z_dot: x.z_dot,
            beta: x.beta,
            gamma: x.gamma,
            beta_dot: x.beta_dot,
            gamma_dot: x.gamma_dot,
        };
        self.state_pub.publish(sample)?;
        self.ls.states_published += 1;
        Ok(())
    }

    /// The autopilot time [us] of the state a command answers (0 if it is too old to know).
    fn answered_time_usec(&self, c: &CommandSample) -> u64 {
        if c.state_seq == 0 || self.state_seq.saturating_sub(c.state_seq) >= SEQ_RING as u64 {
            return 0;
        }
        u64::from(self.seq_ring[(c.state_seq % SEQ_RING as u64) as usize]) * 1000
    }

    /// One command slot: the controller's newest command, or the bridge's hold.
    fn send_command(&mut self, link: &mut Link, now: u64) -> Result<(), BridgeError> {
        let fresh = self
            .newest_cmd
            .filter(|c| now.saturating_sub(c.publish_ns) <= self.m.command_timeout_ns);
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
                let Some(x) = self.newest_state else {
                    return Ok(());
                };
                let h = self.hold_law.hold_command(&x);
                self.ls.hold_sent += 1;
                (h.thrust_n, h.torque_nm, 0)
            }
        };
        let Some(n) = messages::normalise(thrust, torque, &self.limits) else {
            self.ls.rejected += 1;
            return Ok(());
        };
        self.ls.clamped += u64::from(n.clamped);
        let msg = messages::actuator_message(
            &n,
            time_usec,
            self.m.system_id,
            self.m.autopilot_component_id,
        );
        if self.send(link, &msg)? == Sent::Ok {
            self.ls.commands_sent += 1;
        }
        Ok(())
    }
}

/// Checks what the bridge checks before it opens anything: the `[mavlink]` table, the
/// signing key file, and that a serial link can carry the command rate. Returns the key.
pub fn preflight(scenario: &Scenario) -> Result<Option<[u8; 32]>, BridgeError> {
    let m = mavlink_params(scenario)?;
    let key = m.signing_key_file.as_deref().map(load_key).transpose()?;
    if let Some(baud) = m.bridge_link.baud() {
        let bytes = gecko_mavlink::codec::actuator_frame_bytes(key.is_some());
        gecko_mavlink::codec::check_serial_budget(
            baud,
            m.command_rate_hz,
            bytes,
            "SET_ACTUATOR_CONTROL_TARGET",
        )
        .map_err(|reason| BridgeError::Budget {
            link: m.bridge_link.to_string(),
            reason,
        })?;
    }
    Ok(key)
}

/// Runs the bridge until SIGTERM/SIGINT.
pub fn run(scenario: &Scenario, prefix: &str) -> Result<BridgeReport, BridgeError> {
    let key = preflight(scenario)?;
    let m = mavlink_params(scenario)?.clone();
    let mut hold_params = scenario.controller.clone();
    hold_params.filter.mode = FilterMode::None;
    let hold_law = Controller::new(hold_params)?;

    let mut link = Some(Link::open(&m.bridge_link)?);
    let mut next_reopen = 0u64;
    let node = make_node("gecko-bridge")?;
    let command_sub = subscriber::<topic::Command>(&node, prefix, 1)?;
    let state_pub = publisher::<topic::State>(&node, prefix)?;
    let health_pub = publisher::<topic::Health>(&node, prefix)?;
    let link_pub = publisher::<topic::Link>(&node, prefix)?;
    let rt = scenario.realtime;
    let got = gecko_runtime::rt::apply(rt.sched_fifo_priority, rt.cpu, rt.mlockall);
    tracing::info!(
        prefix,
        link = %m.bridge_link,
        signing = key.is_some(),
        command_rate_hz = m.command_rate_hz,
        policy = got.policy,
        "bridge running"
    );
    let mut notifier = gecko_runtime::notify::Notifier::from_env();
    notifier.ready();

    let mut decoder = Decoder::new(key);
    let mut b = Bridge {
        m: &m,
        frame: WallFrame::new(m.wall_azimuth_rad),
        limits: scenario.controller.limits,
        hold_law,
        encoder: Encoder::new(m.system_id, BRIDGE_COMPONENT_ID, key, m.signing_link_id),
        state_pub: &state_pub,
        ls: LinkSample::default(),
        pairing: Pairing::default(),
        seq_ring: [0; SEQ_RING],
        state_seq: 0,
        newest_state: None,
        newest_cmd: None,
        last_heartbeat_ns: None,
        // No command yet: stale from the start (not an event; the first command ends it).
        command_stale: true,
        timesync_ts1: 0,
        send_dropped: 0,
        error: None,
    };
    let mut health = HealthSample {
        node: node_kind::BRIDGE,
        pid: std::process::id(),
        ..Default::default()
    };
    let mut buf = vec![0u8; 4096];
    let command_period = (1e9 / m.command_rate_hz) as u64;
    let start = now_ns();
    let mut next_send = start + command_period;
    let mut next_heartbeat = start;
    let mut next_timesync = start;
    let mut next_health = start;
    let mut heartbeat_on = false;

    loop {
        if node.wait(Duration::ZERO).is_err() {
            break;
        }
        let now = now_ns();
        notifier.watchdog(now);
        health.ticks += 1;

        // The controller: its newest command.
        while let Some(sample) = command_sub.receive()? {
            let c = sample.payload;
            let finite = c.thrust_n.is_finite() && c.torque_nm.iter().all(|t| t.is_finite());
            // Ordered by publish time: a restarted controller starts its seq at 1 again.
            if !finite || b.newest_cmd.is_some_and(|n| c.publish_ns <= n.publish_ns) {
                health.rejected += 1;
                continue;
            }
            b.newest_cmd = Some(c);
        }

        // Watchdog: the autopilot's heartbeat.
        if b.ls.link == link_state::UP
            && b.last_heartbeat_ns
                .is_some_and(|t| now.saturating_sub(t) > m.heartbeat_timeout_ns)
        {
            b.ls.link = link_state::LOST;
            b.ls.link_lost_events += 1;
            tracing::error!(
                timeout_ms = m.heartbeat_timeout_ns / 1_000_000,
                "no autopilot heartbeat: link lost; state withheld so the controller fails safe"
            );
        }

        // The link: every frame that is there, then the periodic sends. An I/O error (a
        // serial adapter unplugged, the pty's far end gone) drops the link; it is reopened
        // every second, and meanwhile the state is withheld like on a lost link.
        if link.is_none() && now >= next_reopen {
            match Link::open(&m.bridge_link) {
                Ok(l) => {
                    tracing::info!(link = %m.bridge_link, "link reopened");
                    link = Some(l);
                }
                Err(e) => {
                    tracing::debug!("cannot reopen the link yet: {e}");
                    next_reopen = now + 1_000_000_000;
                }
            }
        }
        if let Some(link_ref) = link.as_mut() {
            let mut io = || -> Result<(), BridgeError> {
                let link = &mut *link_ref;
                // The link: every frame that is there.
                while let Some(n) = link.recv(&mut buf)? {
                    let datagram = link.is_datagram();
                    let mut handle = |f: Frame| {
                        link.follow_last_sender();
                        if let Err(e) = b.on_frame(f, link, now) {
                            b.error.get_or_insert(e);
                        }
                    };
                    if datagram {
                        decoder.push_datagram(&buf[..n], &mut handle);
                    } else {
                        decoder.push_stream(&buf[..n], &mut handle);
                    }
                    if let Some(e) = b.error.take() {
                        return Err(e);
                    }
                }

                // Periodic jobs.
                if now >= next_send {
                    b.send_command(link, now)?;
                    next_send += command_period;
                    if now > next_send + command_period {
                        next_send = now + command_period;
                    }
                }
                if now >= next_heartbeat {
                    next_heartbeat = now + 1_000_000_000;
                    let alive = b
                        .newest_cmd
                        .is_some_and(|c| now.saturating_sub(c.publish_ns) <= m.command_timeout_ns);
                    if alive != heartbeat_on {
                        heartbeat_on = alive;
                        if alive {
                            tracing::info!("controller alive: heartbeat on");
                        } else {
                            tracing::warn!("controller silent: heartbeat off");
                        }
                    }
                    if alive {
                        b.send(link, &messages::bridge_heartbeat())?;
                    }
                }
                if now >= next_timesync {
                    next_timesync = now + 500_000_000;
                    b.timesync_ts1 = now as i64;
                    let req = messages::timesync_request(
                        now as i64,
                        m.system_id,
                        m.autopilot_component_id,
                    );
                    b.send(link, &req)?;
                }
                Ok(())
            };
            match io() {
                Ok(()) => {}
                Err(BridgeError::Io(e)) => {
                    tracing::error!(link = %m.bridge_link, "link I/O error: {e}; reopening every second");
                    link = None;
                    next_reopen = now + 1_000_000_000;
                    if b.ls.link == link_state::UP {
                        b.ls.link = link_state::LOST;
                        b.ls.link_lost_events += 1;
                    }
                }
                Err(e) => return Err(e),
            }
        }

        if now >= next_health {
            next_health = now + rt.health_period_ns;
            let c = decoder.counters;
            b.ls.stamp_ns = now;
            b.ls.frames_ok = c.frames_ok;
            b.ls.crc_errors = c.crc_errors + c.truncated + c.bad_flags + c.decode_errors;
            b.ls.unknown_ids = c.unknown_ids;
            b.ls.seq_lost = c.seq_lost;
            b.ls.signature_failures = c.signature_failures;
            b.ls.heartbeat_on = u8::from(heartbeat_on);
            link_pub.publish(b.ls)?;
            health.stamp_ns = now;
            health.state = if b.ls.link == link_state::UP && !b.command_stale {
                run_state::RUNNING
            } else {
                run_state::FAILSAFE
            };
            health.stale_events = b.ls.command_stale_events + b.ls.link_lost_events;
            health.failsafe_ticks = b.ls.hold_sent;
            health.last_seq = b.state_seq;
            health_pub.publish(health)?;
        }
        gecko_runtime::rt::sleep_until_ns(now + 50_000);
    }
    notifier.stopping();
    health.state = run_state::STOPPING;
    // On the way out: the last health is best effort.
    let _ = health_pub.publish(health);
    tracing::info!(counters = ?decoder.counters, link = ?b.ls, dropped = b.send_dropped, "bridge stopped");
    Ok(BridgeReport { link: b.ls })
}
