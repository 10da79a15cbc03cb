//! The sim-autopilot's decisions with stepped time: no link, no topics, no sleeps.
//!
//! Update n runs at T0 + n ms (the hil-udp scenario's 1 kHz); once commands come, update n
//! steps k = n - 1 when they came from update 1. The harness plays the ports:
//! it hands the node the frames with their arrival times and reports each state pair as
//! sent at the update's time.

use super::*;
use crate::vehicle;
use gecko_mavlink::messages::Normalised;
use mavlink::dialects::common::{MavModeFlag, MavState, TIMESYNC_DATA};
use mavlink::MavHeader;
use mavlink::Message;

const MS: u64 = 1_000_000;
const T0: u64 = 1_000 * MS;

/// configs/hil-udp.toml, unsigned: the decisions here do not depend on signing (the codec's
/// tests cover it), and the key file is the user's, not the repo's.
fn scenario() -> Scenario {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../../configs/hil-udp.toml");
    let mut s = Scenario::from_file(path).unwrap_or_else(|e| panic!("{e}"));
    if let Some(m) = s.mavlink.as_mut() {
        m.signing_key_file = None;
        m.insecure_unsigned = true;
    }
    s
}

/// The node of the hil-udp scenario, changed by `edit`.
struct Harness {
    node: AutopilotNode,
    inputs: AutopilotInputs,
    scenario: Scenario,
    law: gecko_control::Controller,
}

impl Harness {
    fn new(edit: impl FnOnce(&mut Scenario)) -> Self {
        let mut scenario = scenario();
        edit(&mut scenario);
        let settings = Settings::from_scenario(&scenario).unwrap_or_else(|e| panic!("{e}"));
        let mut node = AutopilotNode::new(&scenario, &settings).unwrap_or_else(|e| panic!("{e}"));
        let first = node.start(T0);
        assert!(first
            .and_then(|o| o.rig_state)
            .is_some_and(|s| s.seq == 0 && s.stamp_ns == T0));
        let mut hold = scenario.controller.clone();
        hold.filter.mode = gecko_control::FilterMode::None;
        Harness {
            node,
            inputs: AutopilotInputs::default(),
            law: gecko_control::Controller::new(hold).unwrap_or_else(|e| panic!("{e}")),
            scenario,
        }
    }

    fn limits(&self) -> ActuatorLimits {
        self.scenario.controller.limits
    }

    /// What a controller would send now: the hold law at the rig's state, which keeps the
    /// drone on the wall however long the test runs.
    fn normalised(&self) -> Normalised {
        let c = self.law.hold_command(&self.node.rig.state().measure());
        messages::normalise(c.thrust_n, c.torque_nm, &self.limits()).unwrap_or_else(|| panic!())
    }

    /// A #139 from the bridge answering the state of `time_usec`.
    fn command(&self, time_usec: u64) -> Frame {
        self.frame(
            BRIDGE_COMPONENT_ID,
            messages::actuator_message(&self.normalised(), time_usec, 1, 1),
        )
    }

    fn frame(&self, component_id: u8, message: MavMessage) -> Frame {
        Frame {
            header: MavHeader {
                system_id: 1,
                component_id,
                sequence: 0,
            },
            signed: false,
            message,
        }
    }

    /// Update n at T0 + n ms with `frames` arrived at the given times.
    fn try_update(
        &mut self,
        n: u64,
        frames: &[(Frame, u64)],
    ) -> Result<Step<AutopilotOutputs>, AutopilotError> {
        for (f, at) in frames {
            self.inputs.push(f.clone(), *at);
        }
        let now = T0 + n * MS;
        let step = self.node.update(
            Tick {
                now_ns: now,
                lateness_ns: 0,
                triggered: false,
            },
            &mut self.inputs,
        )?;
        if let Step::Publish(o) | Step::Last(o) = &step {
            if let Some(s) = &o.state {
                self.inputs.state_sent = Some(StateSent {
                    step: s.step,
                    sent_ns: now,
                });
            }
        }
        Ok(step)
    }

    fn update(&mut self, n: u64, frames: &[(Frame, u64)]) -> AutopilotOutputs {
        match self.try_update(n, frames) {
            Ok(Step::Publish(o)) => o,
            other => panic!("update {n}: {other:?}"),
        }
    }

    /// Update n with a command answering the state of the node's current step (sent by
    /// the update before; step 0's time is 0, "unknown"), arrived half a period before.
    /// Before the scenario has started, the bridge's start-up follows it in the same
    /// update: OFFBOARD, then arm (so the rig steps from this update on).
    fn commanded(&mut self, n: u64) -> AutopilotOutputs {
        let c = self.command(self.node.rig.steps() * 1000);
        let at = T0 + n * MS - MS / 2;
        let mut frames = vec![(c, at)];
        if !self.node.vehicle.flying() {
            frames.extend(self.start_up().into_iter().map(|f| (f, at)));
        }
        self.update(n, &frames)
    }

    /// The bridge's start-up: MAV_CMD_DO_SET_MODE OFFBOARD, then arm.
    fn start_up(&self) -> [Frame; 2] {
        [
            self.frame(
                BRIDGE_COMPONENT_ID,
                messages::set_mode_command(Px4Mode::OFFBOARD, 1, 1),
            ),
            self.frame(BRIDGE_COMPONENT_ID, messages::arm_command(true, 1, 1)),
        ]
    }
}

fn truth(o: &AutopilotOutputs) -> TruthSample {
    o.truth.unwrap_or_else(|| panic!("no truth: {o:?}"))
}

fn heartbeat_critical(o: &AutopilotOutputs) -> Option<bool> {
    match &o.heartbeat {
        Some(MavMessage::HEARTBEAT(h)) => Some(h.system_status == MavState::MAV_STATE_CRITICAL),
        Some(other) => panic!("not a heartbeat: {other:?}"),
        None => None,
    }
}

#[test]
fn offboard_loss_holds_from_the_first_step_past_the_timeout_and_records_when() {
    let mut h = Harness::new(|_| {});
    // One command, arrived at T0 + 0.5 ms; none after it. The timeout is 100 ms.
    h.commanded(1);
    let mut first_hold = None;
    for n in 2..=150 {
        let t = truth(&h.update(n, &[]));
        if t.holding == 1 && first_hold.is_none() {
            first_hold = Some((n, t.seq, t.command_seq));
        }
    }
    // At T0 + 100 ms the command is 99.5 ms old: followed; at 101 ms, 100.5 ms: the hold,
    // on step 100 (update n steps k = n - 1).
    assert_eq!(first_hold, Some((101, 100, u64::MAX)));
    let r = h.node.report();
    assert_eq!(r.offboard_loss_events, 1);
    assert_eq!(r.offboard_loss_detect_ms, vec![100.5]);
    assert_eq!(r.hold_steps, 50);
    assert_eq!((r.steps, r.commands, r.commands_rejected), (150, 1, 0));
}

#[test]
fn after_offboard_loss_it_stays_in_hold_until_offboard_is_asked_again() {
    let mut h = Harness::new(|_| {});
    h.commanded(1);
    for n in 2..=120 {
        h.update(n, &[]);
    }
    assert_eq!(truth(&h.update(121, &[])).holding, 1);
    assert_eq!(h.node.vehicle.mode(), Px4Mode::HOLD);
    assert!(h.node.vehicle.failsafe() && h.node.vehicle.armed());
    // Set-points again: the failsafe ends, but PX4 stays in HOLD.
    let t = truth(&h.commanded(122));
    assert_eq!((t.holding, t.seq), (1, 121));
    assert!(!h.node.vehicle.failsafe());
    // Asked for OFFBOARD again (still armed): followed from that step on.
    let c = h.command(h.node.rig.steps() * 1000);
    let [mode, _] = h.start_up();
    let at = T0 + 123 * MS - MS / 2;
    let t = truth(&h.update(123, &[(c, at), (mode, at)]));
    assert_eq!((t.holding, t.seq, t.command_seq), (0, 122, 122));
    assert_eq!(t.command_received_ns, at);
    // The same command again on the next step: followed, its arrival not reported twice.
    let t = truth(&h.update(124, &[]));
    assert_eq!(
        (t.holding, t.command_seq, t.command_received_ns),
        (0, 122, 0)
    );
    let r = h.node.report();
    assert_eq!((r.offboard_loss_events, r.hold_steps), (1, 22));
    // Told on the link: the failsafe, then its end.
    assert_eq!(r.statustexts_sent, 3, "armed, failsafe, set-points again");
}

#[test]
fn a_command_answering_a_step_not_reached_is_another_runs_and_is_rejected() {
    let mut h = Harness::new(|_| {});
    // A restarted autopilot, waiting at step 0, gets the bridge's answer to step 30,000
    // of the run before: rejected, counted, and the scenario does not start on it.
    let other_run = h.command(30_000_000);
    let o = h.update(1, &[(other_run, T0 + MS / 2)]);
    assert!(o.truth.is_none());
    let r = h.node.report();
    assert_eq!((r.commands, r.commands_rejected, r.steps), (0, 1, 0));
    // An answer of unknown time (0) starts it; steps 0 to 4 follow it.
    let unknown = h.command(0);
    let [mode, arm] = h.start_up();
    let at = T0 + 2 * MS;
    assert_eq!(
        truth(&h.update(2, &[(unknown, at), (mode, at), (arm, at)])).command_seq,
        0
    );
    for n in 3..=6 {
        h.update(n, &[]);
    }
    // At step 5 its own states' answers are taken, also a step late, and so is an unknown
    // one; the newest is applied.
    let own = h.command(5_000);
    assert_eq!(truth(&h.update(7, &[(own, T0 + 7 * MS)])).command_seq, 5);
    let (late, unknown) = (h.command(5_000), h.command(0));
    let t = truth(&h.update(8, &[(late, T0 + 8 * MS), (unknown, T0 + 8 * MS)]));
    assert_eq!((t.seq, t.command_seq), (6, 0));
    let r = h.node.report();
    assert_eq!((r.commands, r.commands_rejected), (4, 1));
    // At step 7, an answer to step 8 is not its own.
    let ahead = h.command(8_000);
    assert_eq!(truth(&h.update(9, &[(ahead, T0 + 9 * MS)])).command_seq, 0);
    let r = h.node.report();
    assert_eq!((r.commands, r.commands_rejected), (4, 2));
}

#[test]
fn commands_not_for_this_autopilot_or_out_of_range_are_rejected() {
    let mut h = Harness::new(|_| {});
    let n = h.normalised();
    let other_target = h.frame(BRIDGE_COMPONENT_ID, messages::actuator_message(&n, 0, 2, 1));
    let not_the_bridge = h.frame(7, messages::actuator_message(&n, 0, 1, 1));
    let mut bad = n;
    bad.controls[3] = f32::NAN;
    let not_finite = h.frame(
        BRIDGE_COMPONENT_ID,
        messages::actuator_message(&bad, 0, 1, 1),
    );
    let broadcast = h.frame(BRIDGE_COMPONENT_ID, messages::actuator_message(&n, 0, 1, 0));
    let at = T0 + MS / 2;
    let o = h.update(
        1,
        &[(other_target, at), (not_the_bridge, at), (not_finite, at)],
    );
    assert!(o.truth.is_none());
    let [mode, arm] = h.start_up();
    assert!(truth(&h.update(2, &[(broadcast, at), (mode, at), (arm, at)])).holding == 0);
    let r = h.node.report();
    assert_eq!((r.commands, r.commands_rejected), (1, 3));
}

#[test]
fn a_timesync_request_is_answered_with_its_arrival_time_and_nothing_else_is() {
    let h = Harness::new(|_| {});
    let request = h.frame(
        BRIDGE_COMPONENT_ID,
        messages::timesync_request(42_000, 1, 1),
    );
    let answer = timesync_reply(&request, T0 + 7);
    assert_eq!(
        answer,
        Some(MavMessage::TIMESYNC(TIMESYNC_DATA {
            tc1: (T0 + 7) as i64,
            ts1: 42_000,
            target_system: 1,
            target_component: BRIDGE_COMPONENT_ID,
        }))
    );
    // An answer (tc1 set) is not a request, and a command is not TIMESYNC.
    let Some(MavMessage::TIMESYNC(a)) = answer else {
        panic!()
    };
    let an_answer = h.frame(BRIDGE_COMPONENT_ID, MavMessage::TIMESYNC(a));
    assert_eq!(timesync_reply(&an_answer, T0), None);
    assert_eq!(timesync_reply(&h.command(0), T0), None);
    // Handed to the node, TIMESYNC changes nothing and starts nothing.
    let mut h = h;
    let o = h.update(1, &[(an_answer, T0), (request, T0)]);
    assert!(o.truth.is_none());
    assert_eq!(
        h.node.report(),
        AutopilotReport {
            states_sent: 1,
            ..Default::default()
        }
    );
}

#[test]
fn heartbeats_go_out_at_1_hz_and_say_critical_under_the_hold() {
    let mut h = Harness::new(|_| {});
    let mut beats = Vec::new();
    // Waiting for offboard, then commands until update 1500, then the hold.
    for n in 1..=2500 {
        let o = if (500..=1500).contains(&n) {
            h.commanded(n)
        } else {
            h.update(n, &[])
        };
        if let Some(critical) = heartbeat_critical(&o) {
            beats.push((n, critical));
        }
    }
    assert_eq!(beats, vec![(1, false), (1001, false), (2001, true)]);
}

#[test]
fn state_messages_go_out_at_the_state_rate_with_the_steps_time() {
    let mut h = Harness::new(|s| {
        if let Some(m) = s.mavlink.as_mut() {
            m.state_rate_hz = 250.0;
        }
    });
    let mut sent = Vec::new();
    for n in 1..=20 {
        let o = h.commanded(n);
        if let Some(s) = o.state {
            let MavMessage::ATTITUDE_QUATERNION(a) = &s.attitude else {
                panic!("{s:?}")
            };
            let MavMessage::LOCAL_POSITION_NED(p) = &s.position else {
                panic!("{s:?}")
            };
            assert_eq!(
                (a.time_boot_ms, p.time_boot_ms),
                (s.step as u32, s.step as u32)
            );
            sent.push((n, s.step));
        }
    }
    // Every 4th period, the state of the step about to be taken (update n steps n - 1).
    assert_eq!(sent, vec![(4, 3), (8, 7), (12, 11), (16, 15), (20, 19)]);
    assert_eq!(h.node.report().states_sent, 5);
}

#[test]
fn the_first_command_answering_a_state_measures_the_round_trip() {
    let mut h = Harness::new(|_| {});
    // Update 1 sends the state of step 0 at T0 + 1 ms; its answer (time_usec 0 is
    // "unknown") measures nothing. Update 2 sends step 1's at T0 + 2 ms.
    h.commanded(1);
    h.update(2, &[]);
    // Step 1's answer 700 us later, then a second answer to it: one sample of 700 us.
    let first = h.command(1_000);
    let second = h.command(1_000);
    h.update(
        3,
        &[
            (first, T0 + 2 * MS + 700_000),
            (second, T0 + 2 * MS + 900_000),
        ],
    );
    let p = h.node.report().mavlink_state_to_command_us;
    assert_eq!(p.n, 1);
    assert!(
        (p.p50 - 700.0).abs() < 1.0 && (p.max - 700.0).abs() < 1.0,
        "{p:?}"
    );
}

#[test]
fn health_goes_out_at_its_period_once_the_scenario_runs() {
    let mut h = Harness::new(|_| {});
    let mut at = Vec::new();
    for n in 1..=250 {
        let o = if n < 10 {
            h.update(n, &[])
        } else {
            h.commanded(n)
        };
        if let Some(s) = o.health {
            assert_eq!(
                (s.node, s.state),
                (node_kind::SIM_AUTOPILOT, run_state::RUNNING)
            );
            assert_eq!((s.ticks, s.last_seq), (n - 9, n - 9));
            at.push(n);
        }
    }
    assert_eq!(at, vec![10, 110, 210]);
}

#[test]
fn the_run_ends_after_its_steps_with_the_last_state() {
    let mut h = Harness::new(|s| s.duration_s = 0.01);
    for n in 1..=10 {
        assert_eq!(truth(&h.commanded(n)).seq, n - 1);
    }
    // Update 11 sends the state after the last step and ends the run without stepping.
    match h.try_update(11, &[]) {
        Ok(Step::Last(o)) => {
            assert_eq!(o.state.map(|s| s.step), Some(10));
            assert!(o.truth.is_none() && o.rig_state.is_none());
        }
        other => panic!("{other:?}"),
    }
    let r = h.node.report();
    assert_eq!((r.steps, r.states_sent, r.hold_steps), (10, 11, 0));
    assert!(!r.detached);
}

#[test]
fn without_a_command_within_wait_for_offboard_it_gives_up() {
    let mut h = Harness::new(|_| {});
    // While it waits, the initial state is sent again and nothing is stepped.
    let o = h.update(1, &[]);
    assert_eq!(o.state.map(|s| s.step), Some(0));
    assert!(o.truth.is_none() && o.rig_state.is_none() && o.health.is_none());
    let last_ok = WAIT_FOR_OFFBOARD_NS / MS;
    assert!(h.try_update(last_ok, &[]).is_ok());
    match h.try_update(last_ok + 1, &[]) {
        Err(e @ AutopilotError::NoOffboard { waited_s: 30, .. }) => assert_eq!(
            e.to_string(),
            "not armed in OFFBOARD within 30 s on udpout:127.0.0.1:14540: it needs a stream of \
             valid SET_ACTUATOR_CONTROL_TARGET, MAV_CMD_DO_SET_MODE OFFBOARD and \
             MAV_CMD_COMPONENT_ARM_DISARM"
        ),
        other => panic!("{other:?}"),
    }
}

#[test]
fn a_command_for_a_state_older_than_the_stale_limit_is_late_and_the_hold_takes_over() {
    let mut h = Harness::new(|_| {});
    for n in 1..=20 {
        assert_eq!(truth(&h.commanded(n)).holding, 0);
    }
    // A command that answers the state sent 10 ms ago (a router that delayed it), arrived
    // just now: the state it acts on is older than stale_command_ms (5 ms).
    let old_step = h.node.rig.steps() - 10;
    let c = h.command(old_step * 1000);
    let t = truth(&h.update(21, &[(c, T0 + 21 * MS - MS / 2)]));
    assert_eq!(t.holding, 1);
    assert_eq!(truth(&h.update(22, &[])).holding, 1);
    assert_eq!(h.node.report().commands_late, 1, "counted once per command");
    // A fresh answer is followed again.
    assert_eq!(truth(&h.commanded(23)).holding, 0);
    assert_eq!(h.node.report().commands_late, 1);
}

/// A #82 from the bridge: body rates (roll, pitch, yaw) and normalised thrust.
fn rate_frame(h: &Harness, rates_frd: [f32; 3], thrust: f32, time_boot_ms: u32) -> Frame {
    let t = messages::RateTarget {
        rates_frd,
        thrust,
        clamped: false,
    };
    h.frame(
        BRIDGE_COMPONENT_ID,
        messages::attitude_target_message(&t, time_boot_ms, 1, 1),
    )
}

#[test]
fn a_body_rate_command_is_followed_by_the_rate_loop() {
    let mut h = Harness::new(|_| {});
    let m = h.scenario.mavlink.clone().unwrap_or_else(|| panic!());
    let hover = h.normalised().controls[3];
    // At rest, a roll rate of 0.1 rad/s: the rate loop's first torque is P e (+ one step of
    // I) about forward, which is gecko's b3; nothing about the other axes.
    let f = rate_frame(&h, [0.1, 0.0, 0.0], hover, 0);
    // With the bridge's start-up in the same update: OFFBOARD, then arm.
    let mut frames = vec![(f.clone(), T0 + MS / 2)];
    frames.extend(h.start_up().into_iter().map(|s| (s, T0 + MS / 2)));
    let t = truth(&h.update(1, &frames));
    let p = m.rate_loop.p[0] * 0.1;
    let i = m.rate_loop.i[0] * 0.1 * 1e-3;
    assert!(p + i < 1.0, "saturated: pick a smaller rate");
    let tau_max = h.limits().torque_max_nm[2];
    assert!(
        (t.torque_nm[2] - (p + i) * tau_max).abs() < 1e-3 * tau_max,
        "{t:?}"
    );
    assert!(
        t.torque_nm[0].abs() < 1e-9 && t.torque_nm[1].abs() < 1e-9,
        "{t:?}"
    );
    assert!((t.thrust_n - f64::from(hover) * h.limits().thrust_max_n).abs() < 1e-4);
    let r = h.node.report();
    assert_eq!(
        (r.commands, r.rate_commands, r.commands_rejected),
        (1, 1, 0)
    );
}

#[test]
fn body_rate_commands_that_do_not_ignore_the_attitude_or_are_out_of_range_are_refused() {
    let mut h = Harness::new(|_| {});
    let m = h.scenario.mavlink.clone().unwrap_or_else(|| panic!());
    let ok = rate_frame(&h, [0.1, 0.0, 0.0], 0.4, 0);
    let with_mask = |mask| {
        let mut f = ok.clone();
        if let MavMessage::SET_ATTITUDE_TARGET(t) = &mut f.message {
            t.type_mask = mask;
        }
        f
    };
    use mavlink::dialects::common::AttitudeTargetTypemask as M;
    let attitude_used = with_mask(M::empty());
    let yaw_ignored = with_mask(
        M::ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE
            | M::ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE,
    );
    let too_fast = rate_frame(&h, [0.0, (m.rate_max_rad_s * 1.01) as f32, 0.0], 0.4, 0);
    let not_finite = rate_frame(&h, [0.0, 0.0, f32::NAN], 0.4, 0);
    let thrust_high = rate_frame(&h, [0.0; 3], 1.2, 0);
    let at = T0 + MS / 2;
    let o = h.update(
        1,
        &[
            (attitude_used, at),
            (yaw_ignored, at),
            (too_fast, at),
            (not_finite, at),
            (thrust_high, at),
        ],
    );
    assert!(o.truth.is_none(), "a refused #82 started the run");
    let r = h.node.report();
    assert_eq!((r.commands, r.commands_rejected), (0, 5));
    h.update(2, &[(ok, T0 + 2 * MS)]);
    assert_eq!(h.node.report().commands, 1);
}

/// A COMMAND_LONG from a ground station (system 255, component 190).
fn gcs_command(command: MavCmd, params: [f32; 7]) -> Frame {
    Frame {
        header: MavHeader {
            system_id: 255,
            component_id: 190,
            sequence: 0,
        },
        signed: false,
        message: messages::command_long(command, params, 1, 1),
    }
}

fn with_gcs(s: &mut Scenario) {
    if let Some(m) = s.mavlink.as_mut() {
        m.autopilot_gcs_link = Some(gecko_config::mavlink::LinkAddress::UdpOut(
            "127.0.0.1:14550".into(),
        ));
    }
}

/// Update n with `frames` arrived on the ground-station stream at T0 + n ms.
fn from_gcs(h: &mut Harness, n: u64, frames: Vec<Frame>) -> AutopilotOutputs {
    for f in frames {
        h.inputs.push_from(f, T0 + n * MS, LinkId::Gcs);
    }
    h.update(n, &[])
}

fn acks(o: &AutopilotOutputs) -> Vec<(LinkId, MavCmd, MavResult, u8)> {
    o.messages
        .iter()
        .filter_map(|(l, m)| match m {
            MavMessage::COMMAND_ACK(a) => Some((*l, a.command, a.result, a.target_system)),
            _ => None,
        })
        .collect()
}

fn sent<'a>(o: &'a AutopilotOutputs, kind: &str) -> Vec<&'a MavMessage> {
    o.messages
        .iter()
        .map(|(_, m)| m)
        .filter(|m| m.message_name() == kind)
        .collect()
}

const NO_PARAMS: [f32; 7] = [0.0; 7];

#[test]
fn commands_are_answered_on_the_link_they_came_from_unknown_ones_unsupported() {
    let mut h = Harness::new(with_gcs);
    let frames = vec![
        gcs_command(MavCmd::MAV_CMD_NAV_TAKEOFF, NO_PARAMS),
        gcs_command(
            MavCmd::MAV_CMD_REQUEST_MESSAGE,
            [148.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
        ),
        gcs_command(
            MavCmd::MAV_CMD_REQUEST_MESSAGE,
            [9999.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
        ),
        // OFFBOARD before any set-point: PX4 refuses, for now.
        gcs_command(
            MavCmd::MAV_CMD_DO_SET_MODE,
            [1.0, 6.0, 0.0, 0.0, 0.0, 0.0, 0.0],
        ),
        gcs_command(
            MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
            [1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
        ),
    ];
    let o = from_gcs(&mut h, 1, frames);
    use MavResult::*;
    assert_eq!(
        acks(&o),
        vec![
            (
                LinkId::Gcs,
                MavCmd::MAV_CMD_NAV_TAKEOFF,
                MAV_RESULT_UNSUPPORTED,
                255
            ),
            (
                LinkId::Gcs,
                MavCmd::MAV_CMD_REQUEST_MESSAGE,
                MAV_RESULT_ACCEPTED,
                255
            ),
            (
                LinkId::Gcs,
                MavCmd::MAV_CMD_REQUEST_MESSAGE,
                MAV_RESULT_DENIED,
                255
            ),
            (
                LinkId::Gcs,
                MavCmd::MAV_CMD_DO_SET_MODE,
                MAV_RESULT_TEMPORARILY_REJECTED,
                255
            ),
            (
                LinkId::Gcs,
                MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
                MAV_RESULT_ACCEPTED,
                255
            ),
        ]
    );
    assert_eq!(sent(&o, "AUTOPILOT_VERSION").len(), 1);
    // The refusal and the arming are told on both links.
    let texts: Vec<_> = o
        .messages
        .iter()
        .filter(|(_, m)| m.message_name() == "STATUSTEXT")
        .map(|(l, _)| *l)
        .collect();
    assert_eq!(
        texts,
        vec![LinkId::Offboard, LinkId::Gcs, LinkId::Offboard, LinkId::Gcs]
    );
    // Armed in HOLD: nothing moves, and the heartbeat says armed.
    assert!(o.truth.is_none());
    let Some(MavMessage::HEARTBEAT(hb)) = &o.heartbeat else {
        panic!("{o:?}")
    };
    assert_eq!(
        (
            hb.custom_mode,
            hb.base_mode
                .contains(MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED)
        ),
        (Px4Mode::HOLD.custom_mode(), true)
    );
    let r = h.node.report();
    assert_eq!((r.command_longs, r.commands_refused), (5, 3));
    // A command for another system is not ours: no answer.
    let mut other = gcs_command(MavCmd::MAV_CMD_NAV_TAKEOFF, NO_PARAMS);
    if let MavMessage::COMMAND_LONG(c) = &mut other.message {
        c.target_system = 2;
    }
    assert!(acks(&from_gcs(&mut h, 2, vec![other])).is_empty());
}

#[test]
fn set_points_from_the_ground_station_are_refused_and_start_nothing() {
    let mut h = Harness::new(with_gcs);
    let c = h.command(0);
    let [mode, arm] = h.start_up();
    let o = from_gcs(&mut h, 1, vec![c, mode, arm]);
    assert!(o.truth.is_none());
    assert_eq!(
        acks(&o).iter().map(|a| a.2).collect::<Vec<_>>(),
        vec![
            MavResult::MAV_RESULT_TEMPORARILY_REJECTED,
            MavResult::MAV_RESULT_ACCEPTED
        ]
    );
    let r = h.node.report();
    assert_eq!((r.commands, r.commands_rejected), (0, 1));
}

#[test]
fn the_parameter_list_goes_out_over_updates_and_a_bad_set_changes_nothing() {
    let mut h = Harness::new(with_gcs);
    let list = Frame {
        message: MavMessage::PARAM_REQUEST_LIST(
            mavlink::dialects::common::PARAM_REQUEST_LIST_DATA {
                target_system: 1,
                target_component: 1,
            },
        ),
        ..gcs_command(MavCmd::MAV_CMD_NAV_TAKEOFF, NO_PARAMS)
    };
    let mut got = Vec::new();
    let mut o = from_gcs(&mut h, 1, vec![list]);
    // PARAMS_PER_UPDATE a period: the whole table (21) within these six updates.
    for n in 2..=7 {
        got.extend(sent(&o, "PARAM_VALUE").into_iter().cloned());
        o = h.update(n, &[]);
    }
    let names: Vec<(u16, u16, String)> = got
        .iter()
        .map(|m| match m {
            MavMessage::PARAM_VALUE(p) => (
                p.param_index,
                p.param_count,
                p.param_id.to_str().unwrap().to_string(),
            ),
            _ => unreachable!(),
        })
        .collect();
    let want: Vec<_> = SPECS
        .iter()
        .enumerate()
        .map(|(i, s)| (i as u16, params::COUNT as u16, s.name.to_string()))
        .collect();
    assert_eq!(names, want);
    let set = |name: &str, v: f32| Frame {
        message: MavMessage::PARAM_SET(mavlink::dialects::common::PARAM_SET_DATA {
            param_value: v,
            target_system: 1,
            target_component: 1,
            param_id: name.into(),
            param_type: MavParamType::MAV_PARAM_TYPE_REAL32,
        }),
        ..gcs_command(MavCmd::MAV_CMD_NAV_TAKEOFF, NO_PARAMS)
    };
    let value = |o: &AutopilotOutputs| match sent(o, "PARAM_VALUE").first() {
        Some(MavMessage::PARAM_VALUE(p)) => Some(p.param_value),
        _ => None,
    };
    let o = from_gcs(&mut h, 8, vec![set("COM_OF_LOSS_T", f32::NAN)]);
    assert_eq!(value(&o), Some(0.1), "the unchanged value");
    assert_eq!(sent(&o, "STATUSTEXT").len(), 2);
    let o = from_gcs(&mut h, 9, vec![set("COM_OF_LOSS_T", 0.05)]);
    assert_eq!(value(&o), Some(0.05));
    let o = from_gcs(&mut h, 10, vec![set("NO_SUCH_PARAM", 1.0)]);
    assert_eq!(value(&o), None);
    // A rate-loop gain set is the loop's from then on.
    let o = from_gcs(&mut h, 11, vec![set("MC_PITCHRATE_P", 0.25)]);
    assert_eq!(value(&o), Some(0.25));
    assert!((h.node.rate_loop.params().p[1] - 0.25).abs() < 1e-9);
    let r = h.node.report();
    assert_eq!((r.params_set, r.params_refused), (2, 2));
    // The new COM_OF_LOSS_T is the failsafe's: the set-point came at 11.5 ms; at update 62
    // it is 50.5 ms old, past 50 ms: HOLD.
    h.commanded(12);
    let mut first_hold = None;
    for n in 13..=83 {
        if truth(&h.update(n, &[])).holding == 1 && first_hold.is_none() {
            first_hold = Some(n);
        }
    }
    assert_eq!(first_hold, Some(62));
}

#[test]
fn the_ground_station_streams_go_out_at_their_rates_and_message_intervals_set_them() {
    let mut h = Harness::new(with_gcs);
    let count = |h: &mut Harness, from: u64, to: u64| {
        let mut by = std::collections::HashMap::<(LinkId, &'static str), usize>::new();
        for n in from..=to {
            let o = h.update(n, &[]);
            for (l, m) in o.messages.iter() {
                *by.entry((*l, m.message_name())).or_default() += 1;
            }
        }
        by
    };
    let by = count(&mut h, 1, 1000);
    assert_eq!(by.get(&(LinkId::Gcs, "ATTITUDE")), Some(&25));
    assert_eq!(by.get(&(LinkId::Gcs, "LOCAL_POSITION_NED")), Some(&10));
    assert_eq!(by.get(&(LinkId::Gcs, "SYS_STATUS")), Some(&1));
    assert_eq!(by.get(&(LinkId::Offboard, "SYS_STATUS")), Some(&1));
    assert_eq!(
        by.get(&(LinkId::Offboard, "ATTITUDE")),
        None,
        "off by default"
    );
    // 20 ms ATTITUDE interval (50 Hz) accepted; 10 ms (100 Hz) is beyond the stream's limit.
    let interval = |us: f32| {
        gcs_command(
            MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL,
            [30.0, us, 0.0, 0.0, 0.0, 0.0, 0.0],
        )
    };
    let fast = interval(10_000.0);
    let ok = interval(20_000.0);
    let o = from_gcs(&mut h, 1001, vec![fast, ok]);
    assert_eq!(
        acks(&o).iter().map(|a| a.2).collect::<Vec<_>>(),
        vec![MavResult::MAV_RESULT_DENIED, MavResult::MAV_RESULT_ACCEPTED]
    );
    let by = count(&mut h, 1002, 2001);
    assert_eq!(by.get(&(LinkId::Gcs, "ATTITUDE")), Some(&50));
    // -1: off.
    let off = interval(-1.0);
    from_gcs(&mut h, 2002, vec![off]);
    let by = count(&mut h, 2003, 3002);
    assert_eq!(by.get(&(LinkId::Gcs, "ATTITUDE")), None);
    assert_eq!(h.node.params.get(params::GCS_ATTITUDE_HZ), 0.0);
}

#[test]
fn disarming_on_the_wall_is_denied_unless_forced_and_then_the_motors_stop() {
    let mut h = Harness::new(|_| {});
    for n in 1..=5 {
        h.commanded(n);
    }
    let disarm = |h: &Harness, force: f32| {
        h.frame(
            BRIDGE_COMPONENT_ID,
            messages::command_long(
                MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
                [0.0, force, 0.0, 0.0, 0.0, 0.0, 0.0],
                1,
                1,
            ),
        )
    };
    let at = T0 + 6 * MS;
    let o = h.update(6, &[(disarm(&h, 0.0), at)]);
    assert_eq!(acks(&o)[0].2, MavResult::MAV_RESULT_DENIED);
    assert_eq!(acks(&o)[0].0, LinkId::Offboard);
    assert_eq!(truth(&o).holding, 0);
    let at = T0 + 7 * MS;
    let o = h.update(7, &[(disarm(&h, vehicle::FORCE_DISARM), at)]);
    assert_eq!(acks(&o)[0].2, MavResult::MAV_RESULT_ACCEPTED);
    let t = truth(&o);
    assert_eq!((t.thrust_n, t.torque_nm), (0.0, [0.0; 3]));
    assert!(!h.node.report().armed || !h.node.vehicle.armed());
}
