//! gecko's simulated autopilot for HIL: a MAVLink peer that behaves like the drone's flight
//! controller, with the plant physics ([`gecko_plant::Plant`]) behind it.
//!
//! On the link (the config's `mavlink.autopilot_link`): it applies each valid
//! SET_ACTUATOR_CONTROL_TARGET (#139, group 0) from the bridge, streams ATTITUDE_QUATERNION
//! (#31) and LOCAL_POSITION_NED (#32) at `mavlink.state_rate_hz`, sends HEARTBEAT at 1 Hz,
//! answers TIMESYNC, and checks signatures when a key is configured.
//!
//! Offboard-loss failsafe, like PX4's COM_OF_LOSS_T: no valid command for
//! `mavlink.offboard_loss_timeout_ms` -> it applies the documented hold law
//! ([`gecko_control::Controller::hold_command`]) itself and reports MAV_STATE_CRITICAL in its
//! heartbeat until commands return.
//!
//! For the recorder (the rig's side, not MAVLink): the true state and the truth of every step
//! on `<prefix>/rig/state` and `<prefix>/rig/truth`, in the loopback plant's format, where
//! `TruthSample::command_seq` is the autopilot step whose state the applied command answered
//! (from the command's `time_usec`), `u64::MAX` under the hold, and `0` when unknown.
//!
//! It measures `mavlink_state_to_command`: from sending a state to receiving the first
//! command that answers it.

use std::path::Path;
use std::time::Duration;

use gecko_config::Scenario;
use gecko_mavlink::codec::{Decoder, Encoder, Frame, RxCounters};
use gecko_mavlink::frames::WallFrame;
use gecko_mavlink::messages;
use gecko_mavlink::transport::{Link, LinkError};
use gecko_mavlink::{SetupError, BRIDGE_COMPONENT_ID};
use gecko_msgs::{node_kind, run_state, HealthSample};
use gecko_plant::{Follow, Rig};
use gecko_runtime::{make_node, now_ns, publisher, topic, PortError};
use hdrhistogram::Histogram;
use mavlink::dialects::common::MavMessage;

/// Why the sim-autopilot stopped with an error.
#[derive(Debug, thiserror::Error)]
pub enum AutopilotError {
    /// The config cannot run in HIL.
    #[error("{0}")]
    Config(String),
    /// No [mavlink] table, or a bad key file.
    #[error(transparent)]
    Setup(#[from] SetupError),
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
    /// The report could not be written.
    #[error("cannot write the report {path}: {reason}")]
    Report {
        /// The file.
        path: String,
        /// Why.
        reason: String,
    },
}

/// Latency percentiles [us].
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize)]
pub struct Percentiles {
    /// Samples.
    pub n: u64,
    /// Median.
    pub p50: f64,
    /// 99th percentile.
    pub p99: f64,
    /// 99.9th percentile.
    pub p999: f64,
    /// Largest.
    pub max: f64,
}

impl Percentiles {
    fn of(h: &Histogram<u64>) -> Self {
        if h.is_empty() {
            return Percentiles::default();
        }
        let us = |v: u64| v as f64 / 1000.0;
        Percentiles {
            n: h.len(),
            p50: us(h.value_at_quantile(0.5)),
            p99: us(h.value_at_quantile(0.99)),
            p999: us(h.value_at_quantile(0.999)),
            max: us(h.max()),
        }
    }
}

/// What the sim-autopilot counted; written as JSON with `--report`.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize)]
pub struct AutopilotReport {
    /// Plant steps.
    pub steps: u64,
    /// Steps under the offboard-loss hold.
    pub hold_steps: u64,
    /// Transitions into the offboard-loss failsafe.
    pub offboard_loss_events: u64,
    /// When each failsafe began, and how long after the last valid command [ms].
    pub offboard_loss_detect_ms: Vec<f64>,
    /// Valid #139 received.
    pub commands: u64,
    /// #139 refused: out of range, not finite, other group or target, or answering a step
    /// this autopilot has not reached (another run's).
    pub commands_rejected: u64,
    /// State updates sent (pairs of #31 and #32).
    pub states_sent: u64,
    /// Frames that could not be sent (the link's buffer was full).
    pub send_dropped: u64,
    /// From a state's send to the receipt of the first command answering it.
    pub mavlink_state_to_command_us: Percentiles,
    /// The receive path's counters.
    pub frames_ok: u64,
    /// See [`RxCounters`].
    pub crc_errors: u64,
    /// See [`RxCounters`].
    pub unknown_ids: u64,
    /// See [`RxCounters`].
    pub seq_lost: u64,
    /// See [`RxCounters`].
    pub signature_failures: u64,
    /// See [`RxCounters`].
    pub truncated: u64,
    /// The drone left the wall.
    pub detached: bool,
    /// Stopped by SIGTERM/SIGINT before the scenario's end.
    pub interrupted: bool,
}

impl AutopilotReport {
    fn take_counters(&mut self, c: &RxCounters) {
        self.frames_ok = c.frames_ok;
        self.crc_errors = c.crc_errors + c.bad_flags + c.decode_errors;
        self.unknown_ids = c.unknown_ids;
        self.seq_lost = c.seq_lost;
        self.signature_failures = c.signature_failures;
        self.truncated = c.truncated;
    }

    /// Writes the report as JSON.
    pub fn write(&self, path: &Path) -> Result<(), AutopilotError> {
        let err = |reason: String| AutopilotError::Report {
            path: path.display().to_string(),
            reason,
        };
        let text = serde_json::to_string_pretty(self).map_err(|e| err(e.to_string()))?;
        std::fs::write(path, text + "\n").map_err(|e| err(e.to_string()))
    }
}

/// The newest valid command.
#[derive(Debug, Clone, Copy)]
struct Applied {
    thrust_n: f64,
    torque_nm: [f64; 3],
    /// The autopilot step whose state it answers (0: unknown).
    answers_step: u64,
    received_ns: u64,
    /// Tells one command from the next (the count of commands taken).
    id: u64,
}

/// How long the autopilot waits for the first offboard command before it gives up.
const WAIT_FOR_OFFBOARD_NS: u64 = 30_000_000_000;

/// The send times of recent states, by step, to measure the answers.
const SENT_RING: usize = 4096;

/// Runs the scenario for its duration (or until SIGTERM/SIGINT) and returns its report.
pub fn run(scenario: &Scenario, prefix: &str) -> Result<AutopilotReport, AutopilotError> {
    let m = gecko_mavlink::mavlink_params(scenario)?.clone();
    let autopilot_link = m.autopilot_link.clone().ok_or_else(|| {
        AutopilotError::Config(format!(
            "{}: [mavlink] has no autopilot_link: the sim-autopilot's end of the link",
            scenario.source.display()
        ))
    })?;
    let dt = scenario.controller.dt_s;
    let dt_ms = dt * 1e3;
    if (dt_ms - dt_ms.round()).abs() > 1e-9 || dt_ms.round() < 1.0 {
        return Err(AutopilotError::Config(format!(
            "{}: controller.rate_hz must give a whole number of milliseconds per step for \
             MAVLink's time_boot_ms (got {dt_ms} ms)",
            scenario.source.display()
        )));
    }
    let dt_ms = dt_ms.round() as u64;
    let key = m
        .signing_key_file
        .as_deref()
        .map(gecko_mavlink::load_key)
        .transpose()?;
    let signed = key.is_some();
    let state_every = ((1.0 / dt) / m.state_rate_hz).round().max(1.0) as u64;
    if let Some(baud) = autopilot_link.baud() {
        let rate = 1.0 / dt / state_every as f64;
        gecko_mavlink::codec::check_serial_budget(
            baud,
            rate,
            gecko_mavlink::codec::state_frames_bytes(signed),
            "ATTITUDE_QUATERNION + LOCAL_POSITION_NED",
        )
        .map_err(AutopilotError::Config)?;
    }
    let limits = scenario.controller.limits;
    let frame = WallFrame::new(m.wall_azimuth_rad);

    let mut link = Link::open(&autopilot_link)?;
    let rig_prefix = format!("{prefix}/rig");
    let node = make_node("gecko-sim-autopilot")?;
    let state_pub = publisher::<topic::State>(&node, &rig_prefix)?;
    let truth_pub = publisher::<topic::Truth>(&node, &rig_prefix)?;
    let health_pub = publisher::<topic::Health>(&node, prefix)?;
    let mut decoder = Decoder::new(key);
    let mut encoder = Encoder::new(
        m.system_id,
        m.autopilot_component_id,
        key,
        m.signing_link_id,
    );
    let steps = (scenario.duration_s / dt).round() as u64;
    let period_ns = (dt * 1e9).round() as u64;
    tracing::info!(
        link = %autopilot_link,
        signing = signed,
        state_rate_hz = 1.0 / dt / state_every as f64,
        steps,
        "sim-autopilot running"
    );

    let mut rig = Rig::new(&scenario.controller, scenario.plant, scenario.initial)?;
    let mut report = AutopilotReport::default();
    let mut latency = Histogram::<u64>::new_with_bounds(1, 60_000_000_000, 3)
        .map_err(|e| AutopilotError::Config(e.to_string()))?;
    let mut sent_ns = vec![(u64::MAX, 0u64); SENT_RING];
    let mut newest: Option<Applied> = None;
    let mut buf = vec![0u8; 4096];
    let mut health = HealthSample {
        node: node_kind::SIM_AUTOPILOT,
        pid: std::process::id(),
        ..Default::default()
    };
    let mut send = |link: &mut Link, msg: &MavMessage, report: &mut AutopilotReport| {
        link.send(encoder.encode(msg)).map(|s| {
            if s == gecko_mavlink::transport::Sent::Dropped {
                report.send_dropped += 1;
            }
        })
    };

    let publish_rig_state = |rig: &Rig| -> Result<(), AutopilotError> {
        let k = rig.steps();
        Ok(state_pub.publish(rig.state_sample(k as f64 * dt, now_ns()))?)
    };

    let start = now_ns();
    let mut deadline = start;
    let mut next_heartbeat = start;
    let mut next_health = start;
    let mut k = 0u64;
    let mut periods = 0u64;
    publish_rig_state(&rig)?;
    loop {
        // Between steps: take frames as they come, so that arrival times are exact.
        loop {
            if node.wait(Duration::ZERO).is_err() {
                report.interrupted = true;
                break;
            }
            while let Some(n) = link.recv(&mut buf)? {
                let now = now_ns();
                let mut answers: [Option<MavMessage>; 1] = [None];
                let mut follow = false;
                let mut handle = |f: Frame| {
                    follow = true;
                    on_frame(
                        f,
                        now,
                        &m,
                        &limits,
                        dt_ms,
                        &sent_ns,
                        k,
                        &mut newest,
                        &mut report,
                        &mut latency,
                        &mut answers,
                    )
                };
                if link.is_datagram() {
                    decoder.push_datagram(&buf[..n], &mut handle);
                } else {
                    decoder.push_stream(&buf[..n], &mut handle);
                }
                if follow {
                    link.follow_last_sender();
                }
                if let Some(a) = answers[0].take() {
                    send(&mut link, &a, &mut report)?;
                }
            }
            let now = now_ns();
            if now >= deadline {
                break;
            }
            gecko_runtime::rt::sleep_until_ns(deadline.min(now + 50_000));
        }
        if report.interrupted {
            break;
        }
        let now = now_ns();

        // The state of step k, to the bridge (at the state rate), then the step.
        periods += 1;
        if periods % state_every == 0 {
            let x = rig.state().measure();
            let (att, pos) = messages::state_messages(&frame, &x, (k * dt_ms) as u32);
            send(&mut link, &att, &mut report)?;
            send(&mut link, &pos, &mut report)?;
            sent_ns[(k % SENT_RING as u64) as usize] = (k, now_ns());
            report.states_sent += 1;
        }
        if k >= steps {
            break;
        }
        if newest.is_none() {
            // Before the first offboard command the scenario has not started (as before
            // arming into offboard mode): the state stays the initial one and is re-sent.
            if now.saturating_sub(start) > WAIT_FOR_OFFBOARD_NS {
                return Err(AutopilotError::Config(format!(
                    "no valid SET_ACTUATOR_CONTROL_TARGET within {} s on {}",
                    WAIT_FOR_OFFBOARD_NS / 1_000_000_000,
                    autopilot_link
                )));
            }
            if now >= next_heartbeat {
                next_heartbeat = now + 1_000_000_000;
                send(
                    &mut link,
                    &messages::autopilot_heartbeat(false),
                    &mut report,
                )?;
            }
            deadline += period_ns;
            continue;
        }
        let fresh =
            newest.filter(|c| now.saturating_sub(c.received_ns) <= m.offboard_loss_timeout_ns);
        let step = rig.step(fresh.map(|c| Follow {
            thrust_n: c.thrust_n,
            torque_nm: c.torque_nm,
            command_seq: c.answers_step,
            id: c.id,
            received_ns: c.received_ns,
        }));
        let holding = rig.holding();
        match step.hold_changed {
            Some(true) => {
                report.offboard_loss_events += 1;
                let since = newest.map_or(0, |c| now.saturating_sub(c.received_ns));
                report.offboard_loss_detect_ms.push(since as f64 / 1e6);
                tracing::warn!(
                    step = k,
                    since_last_command_ms = since as f64 / 1e6,
                    "offboard loss: the autopilot holds"
                );
            }
            Some(false) => tracing::info!(step = k, "offboard commands again"),
            None => {}
        }
        report.hold_steps = rig.hold_steps();
        truth_pub.publish(step.truth)?;
        k += 1;
        report.steps = k;
        if step.ended {
            report.detached = step.truth.detached != 0;
            tracing::error!(
                step = k,
                "the drone left the wall or the state is not finite"
            );
            break;
        }
        publish_rig_state(&rig)?;

        if now >= next_heartbeat {
            next_heartbeat = now + 1_000_000_000;
            send(
                &mut link,
                &messages::autopilot_heartbeat(holding),
                &mut report,
            )?;
        }
        if now >= next_health {
            next_health = now + scenario.realtime.health_period_ns;
            health.stamp_ns = now;
            health.state = if holding {
                run_state::FAILSAFE
            } else {
                run_state::RUNNING
            };
            health.ticks = k;
            health.stale_events = report.offboard_loss_events;
            health.failsafe_ticks = report.hold_steps;
            health.rejected = report.commands_rejected;
            health.last_seq = k;
            health_pub.publish(health)?;
        }
        deadline += period_ns;
        if now_ns() > deadline + period_ns {
            deadline = now_ns() + period_ns;
        }
    }
    report.take_counters(&decoder.counters);
    report.mavlink_state_to_command_us = Percentiles::of(&latency);
    tracing::info!(?report, "sim-autopilot stopped");
    Ok(report)
}

#[allow(clippy::too_many_arguments)]
fn on_frame(
    f: Frame,
    now: u64,
    m: &gecko_config::MavlinkParams,
    limits: &gecko_control::ActuatorLimits,
    dt_ms: u64,
    sent_ns: &[(u64, u64)],
    current_step: u64,
    newest: &mut Option<Applied>,
    report: &mut AutopilotReport,
    latency: &mut Histogram<u64>,
    answers: &mut [Option<MavMessage>; 1],
) {
    match &f.message {
        MavMessage::TIMESYNC(t) if t.tc1 == 0 => {
            answers[0] = Some(messages::timesync_answer(
                t,
                now as i64,
                f.header.system_id as u8,
                f.header.component_id,
            ));
        }
        MavMessage::SET_ACTUATOR_CONTROL_TARGET(c) => {
            let for_us = c.group_mlx == 0
                && c.target_system == m.system_id
                && (c.target_component == m.autopilot_component_id || c.target_component == 0)
                && f.header.component_id == BRIDGE_COMPONENT_ID;
            let Some((thrust_n, torque_nm)) = for_us
                .then(|| messages::denormalise(&c.controls, limits))
                .flatten()
            else {
                report.commands_rejected += 1;
                return;
            };
            let answers_step = c.time_usec / 1000 / dt_ms;
            if answers_step > current_step {
                // It answers a state this autopilot has not sent: another run's (the bridge
                // forwarding, for a moment, what the controller said to the autopilot before
                // a restart). Applied here, it would act on a state it was not computed for.
                report.commands_rejected += 1;
                return;
            }
            report.commands += 1;
            if c.time_usec > 0 {
                let (step, sent) = sent_ns[(answers_step % SENT_RING as u64) as usize];
                // Only the first command answering a state measures the round trip.
                let first = newest.is_none_or(|n| n.answers_step < answers_step);
                if step == answers_step && first {
                    latency.saturating_record(now.saturating_sub(sent).max(1));
                }
            }
            *newest = Some(Applied {
                thrust_n,
                torque_nm,
                answers_step: if c.time_usec > 0 { answers_step } else { 0 },
                received_ns: now,
                id: report.commands,
            });
        }
        _ => {}
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used, clippy::expect_used)]
    use super::*;

    /// The receive path's state, and one #139 from the bridge answering `time_usec`.
    struct Rx {
        scenario: Scenario,
        newest: Option<Applied>,
        report: AutopilotReport,
    }

    impl Rx {
        fn new() -> Self {
            let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../../configs/hil-udp.toml");
            Rx {
                scenario: Scenario::from_file(path).unwrap(),
                newest: None,
                report: AutopilotReport::default(),
            }
        }

        /// Offers a command answering `time_usec` while the autopilot is at `step`.
        fn offer(&mut self, time_usec: u64, step: u64) {
            let s = &self.scenario;
            let m = s.mavlink.as_ref().unwrap();
            let n = messages::normalise(9.0, [0.0, -0.5, 0.0], &s.controller.limits).unwrap();
            let frame = Frame {
                header: mavlink::MavHeader {
                    system_id: u32::from(m.system_id),
                    component_id: BRIDGE_COMPONENT_ID,
                    sequence: 0,
                },
                signed: false,
                message: messages::actuator_message(
                    &n,
                    time_usec,
                    m.system_id,
                    m.autopilot_component_id,
                ),
            };
            let sent = vec![(u64::MAX, 0u64); SENT_RING];
            let mut latency = Histogram::<u64>::new_with_bounds(1, 60_000_000_000, 3).unwrap();
            let dt_ms = (s.controller.dt_s * 1e3).round() as u64;
            on_frame(
                frame,
                1,
                m,
                &s.controller.limits,
                dt_ms,
                &sent,
                step,
                &mut self.newest,
                &mut self.report,
                &mut latency,
                &mut [None],
            );
        }
    }

    #[test]
    fn a_command_answering_a_step_not_reached_is_another_runs_and_is_rejected() {
        let mut rx = Rx::new();
        // A restarted autopilot, waiting at step 0, gets the bridge's answer to step 30,000
        // of the run before: rejected, counted, and the scenario does not start on it.
        rx.offer(30_000_000, 0);
        assert!(rx.newest.is_none());
        assert_eq!((rx.report.commands, rx.report.commands_rejected), (0, 1));
        // Its own states' answers are taken, also a step late, and so is an unknown one (0).
        rx.offer(5_000, 5);
        assert_eq!(rx.newest.map(|c| c.answers_step), Some(5));
        rx.offer(5_000, 6);
        rx.offer(0, 6);
        assert_eq!(rx.newest.map(|c| c.answers_step), Some(0));
        assert_eq!((rx.report.commands, rx.report.commands_rejected), (3, 1));
        rx.offer(7_000, 6);
        assert_eq!((rx.report.commands, rx.report.commands_rejected), (3, 2));
    }
}
