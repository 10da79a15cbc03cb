//! The bridge's decisions with stepped time: frames and commands fed in, no link, no ports,
//! no sleeps. configs/hil-udp.toml: command_timeout_ms 20, heartbeat_timeout_ms 1500,
//! command_rate_hz 1000, health_hz 10.

use super::*;
use mavlink::MavHeader;

const US: u64 = 1_000;
const MS: u64 = 1_000_000;
const T0: u64 = 1_000 * MS;
/// The executor's poll period.
const POLL: u64 = 50 * US;

fn scenario() -> Scenario {
    match Scenario::from_file(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../configs/hil-udp.toml"
    )) {
        Ok(s) => s,
        Err(e) => panic!("{e}"),
    }
}

fn node() -> BridgeNode {
    match BridgeNode::new(&scenario()) {
        Ok(n) => n,
        Err(e) => panic!("{e}"),
    }
}

fn from(system_id: u8, component_id: u8, message: MavMessage) -> Frame {
    Frame {
        header: MavHeader {
            system_id: system_id.into(),
            component_id,
            sequence: 0,
        },
        signed: false,
        message,
    }
}

/// A frame of the autopilot (system 1, component 1 in the config).
fn autopilot(message: MavMessage) -> Frame {
    from(1, 1, message)
}

fn heartbeat() -> Frame {
    autopilot(messages::autopilot_heartbeat(false))
}

fn wall_state(k: u32) -> WallState {
    WallState {
        y: 0.001 * f64::from(k),
        z: 0.5,
        y_dot: 0.01,
        z_dot: -0.02,
        beta: 0.3,
        gamma: 0.2,
        beta_dot: 0.05,
        gamma_dot: -0.01,
    }
}

/// The autopilot's #31 and #32 of its sample at `time_boot_ms`.
fn pair(time_boot_ms: u32) -> [Frame; 2] {
    pair_of(time_boot_ms, time_boot_ms)
}

/// The autopilot's #31 and #32 of the state of its `k`th millisecond, stamped `time_boot_ms`.
fn pair_of(time_boot_ms: u32, k: u32) -> [Frame; 2] {
    let frame = WallFrame::new(90f64.to_radians());
    let (att, pos) = messages::state_messages(&frame, &wall_state(k), time_boot_ms);
    [autopilot(att), autopilot(pos)]
}

fn command(publish_ns: u64, state_seq: u64) -> Received<CommandSample> {
    Received {
        payload: CommandSample {
            seq: publish_ns / MS,
            state_seq,
            publish_ns,
            thrust_n: 9.0,
            torque_nm: [0.01, -0.02, 0.03],
            ..Default::default()
        },
        origin: 7,
        received_ns: publish_ns,
    }
}

/// One update at `now` with the link open, these commands and these frames (read at `now`).
fn step(
    n: &mut BridgeNode,
    now: u64,
    commands: &[Received<CommandSample>],
    frames: &[Frame],
) -> BridgeOutputs {
    let mut inputs = BridgeInputs {
        link_open: true,
        ..Default::default()
    };
    update(n, now, commands, frames, &mut inputs)
}

fn update(
    n: &mut BridgeNode,
    now: u64,
    commands: &[Received<CommandSample>],
    frames: &[Frame],
    inputs: &mut BridgeInputs,
) -> BridgeOutputs {
    for c in commands {
        inputs.commands.push(*c);
    }
    for f in frames {
        inputs.frames.push(f.clone(), now);
    }
    let tick = Tick {
        now_ns: now,
        lateness_ns: 0,
        triggered: false,
    };
    match n.update(tick, inputs) {
        Ok(Step::Publish(out)) => out,
        Ok(other) => panic!("the bridge always publishes, got {other:?}"),
        Err(e) => match e {},
    }
}

/// Brings the link up at `T0` with one state (seq 1, autopilot time 0 ms).
fn link_up(n: &mut BridgeNode) -> BridgeOutputs {
    let [att, pos] = pair(0);
    let out = step(n, T0, &[], &[heartbeat(), att, pos]);
    assert_eq!(n.link_sample().link, link_state::UP);
    assert_eq!(out.states.len(), 1);
    out
}

#[test]
fn a_stale_command_gives_the_hold_from_the_first_slot_past_command_timeout_and_a_fresh_one_ends_it()
{
    let mut n = node();
    link_up(&mut n);
    // The controller answers state 1 (autopilot time 0) at T0 and then goes silent.
    let mut holds = Vec::new();
    let mut forwarded = Vec::new();
    for k in 1..=(40 * MS / POLL) {
        let now = T0 + k * POLL;
        let commands = match k {
            1 => vec![command(now, 1)],
            // Fresh again 30 ms after the first one.
            k if k == 30 * MS / POLL => vec![command(now, 1)],
            _ => vec![],
        };
        if let Some(c) = step(&mut n, now, &commands, &[]).command {
            if c.hold {
                holds.push((now - T0) / US);
                assert_eq!(c.time_usec, 0);
            } else {
                forwarded.push((now - T0) / US);
                assert_eq!(c.time_usec, 0, "state 1 is autopilot time 0");
            }
        }
    }
    // The command of T0 + 50 us goes out as it arrives, then again in a slot 2 ms later and
    // every 1 ms after; it is 20 ms old (fresh) at the slot of T0 + 20.05 ms and 21 ms old
    // (stale) at the one of T0 + 21.05 ms. The fresh one of T0 + 30 ms goes out as it
    // arrives, then at 32 ms and every 1 ms.
    let mut expected: Vec<u64> = vec![50];
    expected.extend((2..=20).map(|k| k * 1000 + 50));
    assert_eq!(forwarded[..20], expected[..]);
    assert_eq!(holds, (21..30).map(|k| k * 1000 + 50).collect::<Vec<_>>());
    let mut expected: Vec<u64> = vec![30_000];
    expected.extend((32..=40).map(|k| k * 1000));
    assert_eq!(forwarded[20..], expected[..]);
    let ls = n.link_sample();
    assert_eq!(ls.command_stale_events, 1);
    assert_eq!(ls.command_stale_since_ns, T0 + 21 * MS + 50 * US);
    assert_eq!(ls.hold_sent, 9);
    assert_eq!(ls.rejected, 0);
}

#[test]
fn the_hold_is_the_hold_law_from_the_newest_state() {
    let s = scenario();
    let mut n = node();
    link_up(&mut n);
    let [att, pos] = pair(40);
    step(&mut n, T0 + POLL, &[], &[att, pos]);
    let Some(c) = step(&mut n, T0 + MS, &[], &[]).command else {
        panic!("no command in the first slot");
    };
    assert!(c.hold);
    let mut params = s.controller.clone();
    params.filter.mode = FilterMode::None;
    let law = match Controller::new(params) {
        Ok(l) => l,
        Err(e) => panic!("{e}"),
    };
    let Some(MavMessage::ATTITUDE_QUATERNION(a)) = pair(40).first().map(|f| f.message.clone())
    else {
        panic!()
    };
    let Some(MavMessage::LOCAL_POSITION_NED(p)) = pair(40).last().map(|f| f.message.clone()) else {
        panic!()
    };
    let Some(x) = messages::wall_state(&WallFrame::new(90f64.to_radians()), &a, &p) else {
        panic!("not a state")
    };
    let h = law.hold_command(&x);
    let expected = messages::normalise(h.thrust_n, h.torque_nm, &s.controller.limits);
    assert_eq!(Some(c.controls), expected);
    assert_eq!((c.target_system, c.target_component), (1, 1));
}

#[test]
fn before_any_state_a_stale_command_sends_nothing_and_is_no_event() {
    let mut n = node();
    for k in 0..=(50 * MS / POLL) {
        let out = step(&mut n, T0 + k * POLL, &[], &[]);
        assert_eq!(out.command, None);
    }
    let ls = n.link_sample();
    assert_eq!((ls.hold_sent, ls.command_stale_events), (0, 0));
}

#[test]
fn a_forwarded_command_carries_the_autopilot_time_of_the_state_it_answers() {
    let mut n = node();
    link_up(&mut n);
    let [att, pos] = pair(4);
    step(&mut n, T0 + 4 * MS, &[], &[att, pos]); // state seq 2
    let out = step(&mut n, T0 + 5 * MS, &[command(T0 + 5 * MS, 2)], &[]);
    let Some(c) = out.command else {
        panic!("no command")
    };
    assert!(!c.hold);
    assert_eq!(c.time_usec, 4_000);
    let expected = messages::normalise(9.0, [0.01, -0.02, 0.03], &scenario().controller.limits);
    assert_eq!(Some(c.controls), expected);
    // A command for a state the bridge never published (or too old to know) carries 0.
    let out = step(&mut n, T0 + 6 * MS, &[command(T0 + 6 * MS, 0)], &[]);
    assert_eq!(out.command.map(|c| c.time_usec), Some(0));
}

#[test]
fn the_heartbeat_goes_out_at_1_hz_only_while_the_commands_are_fresh() {
    let mut n = node();
    let mut beats = Vec::new();
    let mut on = Vec::new();
    for k in 0..=5_000u64 {
        let now = T0 + k * MS;
        // Fresh commands every 1 ms, except from 2.5 s to 3.5 s.
        let silent = (2_500..3_500).contains(&k);
        let commands = if silent {
            vec![]
        } else {
            vec![command(now, 0)]
        };
        let out = step(&mut n, now, &commands, &[]);
        if out.heartbeat {
            beats.push(k);
        }
        if let Some(l) = out.link {
            on.push((k, l.heartbeat_on));
        }
    }
    // The job runs at 0, 1, 2, 3, 4 and 5 s; at 3 s the newest command is 501 ms old.
    assert_eq!(beats, vec![0, 1_000, 2_000, 4_000, 5_000]);
    let off: Vec<u64> = on
        .iter()
        .filter(|(_, h)| *h == 0)
        .map(|(k, _)| *k)
        .collect();
    assert_eq!(off, (30..40).map(|k| k * 100).collect::<Vec<_>>());
}

#[test]
fn the_link_is_lost_after_exactly_heartbeat_timeout_and_the_state_is_withheld_until_the_next_heartbeat(
) {
    let mut n = node();
    let mut published = Vec::new();
    let mut lost_at = None;
    for k in 0..=3_000u32 {
        let now = T0 + u64::from(k) * MS;
        let mut frames = Vec::new();
        // One heartbeat at T0, the next at T0 + 2.5 s; a state pair every 1 ms.
        if k == 0 || k == 2_500 {
            frames.push(heartbeat());
        }
        frames.extend(pair(k));
        let out = step(&mut n, now, &[command(now, 0)], &frames);
        for s in out.states.as_slice() {
            published.push(s.sim_time_s);
            assert_eq!(s.stamp_ns, now);
        }
        if lost_at.is_none() && n.link_sample().link == link_state::LOST {
            lost_at = Some(k);
        }
        if let (Some(h), Some(l)) = (out.health, out.link) {
            // The command of each update goes out in it (the first one too).
            let expected = if (1_501..2_500).contains(&k) {
                (run_state::FAILSAFE, link_state::LOST)
            } else {
                (run_state::RUNNING, link_state::UP)
            };
            assert_eq!((h.state, l.link), expected, "at {k} ms");
        }
    }
    // 1500 ms after the heartbeat is still in time; 1501 ms is not.
    assert_eq!(lost_at, Some(1_501));
    let ls = n.link_sample();
    assert_eq!(ls.link, link_state::UP);
    assert_eq!(ls.link_lost_events, 1);
    // States 0..=1500 ms, then none until the heartbeat at 2500 ms, which comes first in its
    // update: its own pair is published.
    assert_eq!(published.len(), 1_501 + 501);
    assert!((published[1_500] - 1.5).abs() < 1e-9);
    assert!((published[1_501] - 2.5).abs() < 1e-9);
    assert_eq!(ls.states_published, 1_501 + 501);
    assert_eq!(n.health_sample().last_seq, 1_501 + 501);
    assert_eq!(n.health_sample().stale_events, 1);
}

#[test]
fn frames_from_another_system_or_component_are_ignored_but_their_timesync_is_answered() {
    let mut n = node();
    let frame = WallFrame::new(90f64.to_radians());
    let (att, pos) = messages::state_messages(&frame, &wall_state(1), 1);
    let strangers = [(2, 1), (1, 2), (1, BRIDGE_COMPONENT)];
    for (k, (sys, comp)) in strangers.into_iter().enumerate() {
        let now = T0 + k as u64 * MS;
        let request = MavMessage::TIMESYNC(TIMESYNC_DATA {
            tc1: 0,
            ts1: 42,
            ..Default::default()
        });
        let frames = [
            from(sys, comp, messages::autopilot_heartbeat(false)),
            from(sys, comp, att.clone()),
            from(sys, comp, pos.clone()),
            from(sys, comp, request),
        ];
        let out = step(&mut n, now, &[], &frames);
        assert!(out.states.is_empty());
        assert_eq!(
            out.timesync_answers.as_slice(),
            &[TimesyncAnswer {
                request_ts1: 42,
                now_ns: now as i64,
                target_system: sys,
                target_component: comp,
            }]
        );
    }
    assert_eq!(n.link_sample().link, link_state::WAITING);
    // Nothing to hold from: their state was not taken either.
    assert_eq!(step(&mut n, T0 + 10 * MS, &[], &[]).command, None);
    // The autopilot's own frames count.
    let out = step(
        &mut n,
        T0 + 11 * MS,
        &[],
        &[heartbeat(), autopilot(att), autopilot(pos)],
    );
    assert_eq!(out.states.len(), 1);
    assert_eq!(n.link_sample().link, link_state::UP);
}

const BRIDGE_COMPONENT: u8 = gecko_mavlink::BRIDGE_COMPONENT_ID;

#[test]
fn a_state_pair_not_finite_or_not_a_rotation_is_rejected_and_counted_and_halves_of_two_samples_never_pair(
) {
    let mut n = node();
    link_up(&mut n);
    let frame = WallFrame::new(90f64.to_radians());
    let (att, pos) = messages::state_messages(&frame, &wall_state(5), 5);
    let (MavMessage::ATTITUDE_QUATERNION(a), MavMessage::LOCAL_POSITION_NED(p)) = (att, pos) else {
        panic!("wrong messages");
    };
    let mut not_rotation = a.clone();
    not_rotation.q1 = 2.0;
    let mut nan = p.clone();
    nan.vx = f32::NAN;
    let mut other_time = p.clone();
    other_time.time_boot_ms = 6;
    let frames = [
        autopilot(MavMessage::ATTITUDE_QUATERNION(not_rotation)),
        autopilot(MavMessage::LOCAL_POSITION_NED(p.clone())),
        autopilot(MavMessage::ATTITUDE_QUATERNION(a.clone())),
        autopilot(MavMessage::LOCAL_POSITION_NED(nan)),
        autopilot(MavMessage::ATTITUDE_QUATERNION(a.clone())),
        autopilot(MavMessage::LOCAL_POSITION_NED(other_time)),
    ];
    let out = step(&mut n, T0 + POLL, &[], &frames);
    assert!(out.states.is_empty());
    assert_eq!(n.link_sample().rejected, 2);
    // The kept #31 of time 5 pairs with its own #32.
    let out = step(
        &mut n,
        T0 + 2 * POLL,
        &[],
        &[autopilot(MavMessage::LOCAL_POSITION_NED(p))],
    );
    let s = out.states.as_slice();
    assert_eq!(s.len(), 1);
    assert_eq!(s[0].seq, 2);
    let x = wall_state(5);
    for (u, v) in [
        (x.y, s[0].y),
        (x.z, s[0].z),
        (x.y_dot, s[0].y_dot),
        (x.z_dot, s[0].z_dot),
        (x.beta, s[0].beta),
        (x.gamma, s[0].gamma),
        (x.beta_dot, s[0].beta_dot),
        (x.gamma_dot, s[0].gamma_dot),
    ] {
        assert!((u - v).abs() < 1e-6, "{u} {v}");
    }
    assert!((s[0].sim_time_s - 0.005).abs() < 1e-12);
    assert_eq!(s[0].stamp_ns, T0 + 2 * POLL);
    assert_eq!(n.link_sample().states_published, 2);
}

#[test]
fn commands_not_finite_or_not_newer_are_rejected_and_counted() {
    let mut n = node();
    link_up(&mut n);
    let good = command(T0 + 500 * US, 1);
    let mut nan = command(T0 + 600 * US, 1);
    nan.payload.thrust_n = f64::NAN;
    let mut inf = command(T0 + 700 * US, 1);
    inf.payload.torque_nm[2] = f64::INFINITY;
    let older = command(T0 + 400 * US, 1);
    let same = good;
    let out = step(&mut n, T0 + MS, &[good, nan, inf, older, same], &[]);
    assert_eq!(n.health_sample().rejected, 4);
    let Some(c) = out.command else {
        panic!("no command")
    };
    assert!(!c.hold);
    let expected = messages::normalise(9.0, [0.01, -0.02, 0.03], &scenario().controller.limits);
    assert_eq!(Some(c.controls), expected);
    // A restarted controller (seq from 1 again) is followed: it is ordered by publish time.
    let mut restarted = command(T0 + 1500 * US, 1);
    restarted.payload.seq = 1;
    restarted.payload.thrust_n = 4.0;
    let out = step(&mut n, T0 + 2 * MS, &[restarted], &[]);
    let expected = messages::normalise(4.0, [0.01, -0.02, 0.03], &scenario().controller.limits);
    assert_eq!(out.command.map(|c| c.controls), expected);
    assert_eq!(n.health_sample().rejected, 4);
}

#[test]
fn timesync_requests_go_out_every_500_ms_and_their_answers_give_round_trip_and_offset() {
    let mut n = node();
    let mut requests = Vec::new();
    for k in 0..=(1_000 * MS / POLL) {
        let now = T0 + k * POLL;
        let frames = if k == 4 {
            // Our request of T0 answered at their clock T0 + 5 ms, back at T0 + 200 us.
            vec![autopilot(MavMessage::TIMESYNC(TIMESYNC_DATA {
                tc1: (T0 + 5 * MS) as i64,
                ts1: T0 as i64,
                ..Default::default()
            }))]
        } else {
            vec![]
        };
        if let Some(r) = step(&mut n, now, &[], &frames).timesync_request {
            requests.push(r);
            assert_eq!(r.now_ns, now as i64);
            assert_eq!((r.target_system, r.target_component), (1, 1));
        }
    }
    let at: Vec<i64> = requests.iter().map(|r| r.now_ns - T0 as i64).collect();
    assert_eq!(at, vec![0, 500 * MS as i64, 1_000 * MS as i64]);
    let ls = n.link_sample();
    assert_eq!(ls.timesync_rtt_ns, 200 * US);
    // Their T0 + 5 ms at our T0 + 100 us.
    assert_eq!(ls.timesync_offset_ns, (5 * MS - 100 * US) as i64);
    // An answer to an older request is not ours any more.
    let stale = autopilot(MavMessage::TIMESYNC(TIMESYNC_DATA {
        tc1: 1,
        ts1: T0 as i64,
        ..Default::default()
    }));
    step(&mut n, T0 + 1_001 * MS, &[], &[stale]);
    assert_eq!(n.link_sample().timesync_rtt_ns, 200 * US);
}

#[test]
fn a_link_failure_loses_the_link_and_stops_the_link_jobs_until_it_is_open_again() {
    let mut n = node();
    link_up(&mut n);
    let mut inputs = BridgeInputs {
        link_open: false,
        link_failed: true,
        ..Default::default()
    };
    let out = update(
        &mut n,
        T0 + 2 * MS,
        &[command(T0 + 2 * MS, 1)],
        &[],
        &mut inputs,
    );
    assert!(!inputs.link_failed, "the update consumes the failure");
    assert_eq!(n.link_sample().link, link_state::LOST);
    assert_eq!(n.link_sample().link_lost_events, 1);
    assert_eq!(
        (out.command, out.heartbeat, out.timesync_request),
        (None, false, None)
    );
    // Closed for a second: no link jobs, but health at its period.
    let mut health = 0;
    for k in 3..1_000 {
        let out = update(
            &mut n,
            T0 + k * MS,
            &[command(T0 + k * MS, 1)],
            &[],
            &mut inputs,
        );
        assert_eq!((out.command, out.heartbeat), (None, false));
        health += usize::from(out.health.is_some());
    }
    assert_eq!(health, 9);
    // Reopened: the slot, the heartbeat and TIMESYNC are overdue and run at once; the state
    // stays withheld until the autopilot's heartbeat.
    inputs.link_open = true;
    let [att, pos] = pair(1_000);
    let out = update(
        &mut n,
        T0 + 1_000 * MS,
        &[command(T0 + 1_000 * MS, 1)],
        &[att, pos],
        &mut inputs,
    );
    assert!(out.command.is_some_and(|c| !c.hold));
    assert!(out.heartbeat);
    assert!(out.timesync_request.is_some());
    assert!(out.states.is_empty());
    let [att, pos] = pair(1_001);
    let out = update(
        &mut n,
        T0 + 1_001 * MS,
        &[],
        &[heartbeat(), att, pos],
        &mut inputs,
    );
    assert_eq!(out.states.len(), 1);
    assert_eq!(n.link_sample().link_lost_events, 1);
}

#[test]
fn link_and_health_go_out_at_their_period_and_a_stopping_health_at_the_end() {
    let mut n = node();
    link_up(&mut n);
    let mut at = Vec::new();
    for k in 1..=250u64 {
        let now = T0 + k * MS;
        let out = step(&mut n, now, &[command(now, 0)], &[]);
        assert_eq!(out.link.is_some(), out.health.is_some());
        if let Some(h) = out.health {
            at.push(k);
            assert_eq!(h.stamp_ns, now);
            assert_eq!(h.node, node_kind::BRIDGE);
            assert_eq!(h.state, run_state::RUNNING);
            assert_eq!(h.ticks, k + 1);
        }
    }
    // The first update (T0) sent the first pair.
    assert_eq!(at, vec![100, 200]);
    let last = n.finish(T0 + 251 * MS).and_then(|o| o.health);
    assert_eq!(
        last.map(|h| (h.state, h.ticks)),
        Some((run_state::STOPPING, 251))
    );
}

#[test]
fn one_update_publishes_every_state_of_a_full_inbox() {
    let mut n = node();
    link_up(&mut n);
    // A #31 kept from the update before, then a full inbox of pairs: its #32 first.
    let [att, pos] = pair(1);
    step(&mut n, T0 + POLL, &[], &[att]);
    let mut frames = vec![pos];
    for k in 2.. {
        if frames.len() + 2 > FRAMES_PER_UPDATE {
            break;
        }
        frames.extend(pair(k));
    }
    let mut inputs = BridgeInputs {
        link_open: true,
        ..Default::default()
    };
    let out = update(&mut n, T0 + 2 * POLL, &[], &frames, &mut inputs);
    assert_eq!(inputs.frames.dropped, 0);
    assert_eq!(out.states.len(), 1 + (FRAMES_PER_UPDATE - 1) / 2);
    assert_eq!(out.states.dropped, 0);
    assert!(out.states.len() <= STATES_PER_UPDATE);
}

#[test]
fn the_frame_inbox_keeps_its_room_and_counts_what_it_drops() {
    let mut b = FrameInbox::default();
    for k in 0..FRAMES_PER_UPDATE as u64 + 3 {
        b.push(heartbeat(), k);
    }
    assert_eq!((b.len(), b.room(), b.dropped), (FRAMES_PER_UPDATE, 0, 3));
    assert_eq!(b.as_slice()[0].at_ns, 0);
    b.clear();
    assert!(b.is_empty());
    assert_eq!(b.room(), FRAMES_PER_UPDATE);
}

#[test]
fn a_new_command_goes_out_as_it_arrives_within_the_command_rate_and_bursts_of_three() {
    let mut n = node();
    link_up(&mut n);
    // A controller that publishes every 250 us, four times the 1 kHz command rate, for 100 ms.
    let mut sent = Vec::new();
    for k in 1..=400u64 {
        let now = T0 + k * 250 * US;
        if let Some(c) = step(&mut n, now, &[command(now, 1)], &[]).command {
            assert!(!c.hold);
            sent.push(now);
        }
    }
    // Three at once (the burst), then one per millisecond: the rate (and its 2 %
    // tolerance), on average.
    assert_eq!(
        sent[..4],
        [T0 + 250 * US, T0 + 500 * US, T0 + 750 * US, T0 + 1_250 * US]
    );
    assert!(
        (100..=105).contains(&sent.len()),
        "{} frames in 100 ms",
        sent.len()
    );
    for w in sent.windows(2).skip(3) {
        assert!(w[1] - w[0] >= 750 * US, "{} us apart", (w[1] - w[0]) / US);
    }
    // At the rate, each command leaves in the update it arrives in, also when the states'
    // jitter brings one in a few hundred microseconds early after a late one.
    let mut m = node();
    link_up(&mut m);
    for k in 1..=100u64 {
        let jitter = [0, 20, 40, 300, 0, 150, 2][(k % 7) as usize];
        let now = T0 + k * MS + jitter * US;
        let c = step(&mut m, now, &[command(now, 1)], &[]).command;
        assert!(c.is_some_and(|c| !c.hold), "the command of {k} ms waited");
    }
}

/// A controller at exactly the command rate, descheduled now and then (every 97th state
/// answered 1.6 ms late and the next right after it; the repeat slot goes out in the gap),
/// through the executor's 50 us polls: how long each new command waited (none for one that
/// a newer replaced before it went out), and how many were replaced.
fn waits_at_the_rate(n: &mut BridgeNode, commands: u64) -> (Vec<u64>, usize) {
    let mut arrivals: Vec<u64> = (1..=commands)
        .map(|k| T0 + k * MS + [0, 20, 40, 5, 0, 30, 2][(k % 7) as usize] * US)
        .collect();
    for k in (97..commands).step_by(97) {
        let i = k as usize - 1;
        arrivals[i] = T0 + k * MS + 1_600 * US;
        arrivals[i + 1] = arrivals[i] + 10 * US;
    }
    let end = T0 + (commands + 3) * MS;
    let polls = (1..).map(|i| T0 + i * POLL).take_while(|&t| t < end);
    let mut times: Vec<(u64, Option<u64>)> = polls.map(|t| (t, None)).collect();
    times.extend(
        arrivals
            .iter()
            .enumerate()
            .map(|(i, &t)| (t, Some(i as u64 + 1))),
    );
    times.sort_unstable();
    let (mut waits, mut replaced, mut pending) = (Vec::new(), 0, None);
    for (now, k) in times {
        let arrived: Vec<_> = k.iter().map(|&k| command(now, k)).collect();
        if k.is_some() {
            replaced += usize::from(pending.is_some());
            pending = Some(now);
        }
        if step(n, now, &arrived, &[]).command.is_some_and(|c| !c.hold) {
            if let Some(t) = pending.take() {
                waits.push(now - t);
            }
        }
    }
    (waits, replaced)
}

#[test]
fn a_stream_at_the_command_rate_is_not_held_back_by_the_repeats_in_its_gaps() {
    let mut n = node();
    link_up(&mut n);
    let (mut waits, replaced) = waits_at_the_rate(&mut n, 5_000);
    assert_eq!(
        waits.len() + replaced,
        5_000,
        "every command went out or was replaced"
    );
    waits.sort_unstable();
    let q = |p: f64| waits[((waits.len() - 1) as f64 * p) as usize] / US;
    // Each goes out in the update it arrives in, but for one now and then that waits a
    // poll, and none is replaced unsent.
    assert!(
        q(0.99) == 0 && q(1.0) <= POLL / US && replaced == 0,
        "replaced {replaced}; waits p99 {} max {} us",
        q(0.99),
        q(1.0)
    );
}

#[test]
fn an_autopilot_reboot_is_a_link_event_and_the_states_time_goes_on_from_where_it_was() {
    let mut n = node();
    link_up(&mut n);
    // States at autopilot times 1..=100 ms, one per millisecond.
    for k in 1..=100u32 {
        let now = T0 + u64::from(k) * MS;
        step(&mut n, now, &[], &pair(k));
    }
    // It reboots: its clock starts again at 5 ms. The pair is withheld, the link is lost.
    let out = step(&mut n, T0 + 101 * MS, &[], &pair(5));
    assert!(out.states.is_empty());
    let ls = n.link_sample();
    assert_eq!((ls.link, ls.autopilot_clock_jumps), (link_state::LOST, 1));
    // Its next heartbeat brings the link up; the state's time continues at 101 ms + 1 ms,
    // not at the autopilot's 6 ms, so the controller's trajectory clock does not restart.
    // (The drone is where it was: the state goes on from the 100th millisecond's.)
    let out = step(
        &mut n,
        T0 + 102 * MS,
        &[],
        &[
            heartbeat(),
            pair_of(6, 102)[0].clone(),
            pair_of(6, 102)[1].clone(),
        ],
    );
    assert_eq!(out.states.len(), 1);
    assert!((out.states.as_slice()[0].sim_time_s - 0.102).abs() < 1e-9);
    // A leap ahead by a minute is one too.
    step(&mut n, T0 + 103 * MS, &[], &pair_of(60_007, 103));
    assert_eq!(n.link_sample().autopilot_clock_jumps, 2);
    // A normal advance is not.
    let out = step(
        &mut n,
        T0 + 104 * MS,
        &[],
        &[
            heartbeat(),
            pair_of(60_008, 104)[0].clone(),
            pair_of(60_008, 104)[1].clone(),
        ],
    );
    assert!((out.states.as_slice()[0].sim_time_s - 0.104).abs() < 1e-9);
    assert_eq!(n.link_sample().autopilot_clock_jumps, 2);
}

/// configs/hil-udp.toml with its key replaced by `insecure_unsigned = true`.
fn unsigned_node() -> BridgeNode {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../configs/hil-udp.toml");
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{e}"));
    let signed = "signing_key_file = \"hil.key\"";
    assert!(
        text.contains(signed),
        "hil-udp.toml no longer signs with hil.key"
    );
    let text = text.replace(signed, "insecure_unsigned = true");
    let s =
        Scenario::from_toml(&text, std::path::Path::new(path)).unwrap_or_else(|e| panic!("{e}"));
    BridgeNode::new(&s).unwrap_or_else(|e| panic!("{e}"))
}

#[test]
fn an_unsigned_bridge_warns_at_start_and_once_a_minute() {
    let mut n = unsigned_node();
    let mut inputs = BridgeInputs::default();
    let mut t = T0;
    // 150 s of updates, one every 10 ms.
    while t <= T0 + 150_000 * MS {
        let _ = n.update(
            Tick {
                now_ns: t,
                lateness_ns: 0,
                triggered: false,
            },
            &mut inputs,
        );
        if t == T0 {
            assert_eq!(n.unsigned_warnings(), 1, "no warning at start");
        }
        if t == T0 + UNSIGNED_WARNING_PERIOD_NS - 10 * MS {
            assert_eq!(n.unsigned_warnings(), 1, "warned again within the minute");
        }
        t += 10 * MS;
    }
    // At 0, 60 and 120 s.
    assert_eq!(n.unsigned_warnings(), 3);
}

#[test]
fn a_signed_bridge_never_warns_about_signing() {
    let mut n = node();
    let mut inputs = BridgeInputs::default();
    for k in 0..200 {
        let _ = n.update(
            Tick {
                now_ns: T0 + k * 1_000 * MS,
                lateness_ns: 0,
                triggered: false,
            },
            &mut inputs,
        );
    }
    assert_eq!(n.unsigned_warnings(), 0);
}

#[test]
fn a_state_that_could_not_follow_the_last_believed_one_is_not_published_and_is_counted() {
    let mut n = node();
    link_up(&mut n);
    let implausible = |n: &BridgeNode, why: plausible::StateRejection| {
        n.link_sample().implausible_by[why as usize]
    };
    // The drone 0.5 m along the wall 1 ms after it was at y = 0: refused, not published.
    let frame = WallFrame::new(90f64.to_radians());
    let mut far = wall_state(1);
    far.y += 0.5;
    let (att, pos) = messages::state_messages(&frame, &far, 1);
    let out = step(&mut n, T0 + MS, &[], &[autopilot(att), autopilot(pos)]);
    assert!(out.states.is_empty());
    assert_eq!(
        implausible(&n, plausible::StateRejection::PositionJumped),
        1
    );
    // Outside the wall's working area, whatever came before.
    let mut outside = wall_state(2);
    outside.z = 1e6;
    let (att, pos) = messages::state_messages(&frame, &outside, 2);
    let out = step(&mut n, T0 + 2 * MS, &[], &[autopilot(att), autopilot(pos)]);
    assert!(out.states.is_empty());
    assert_eq!(implausible(&n, plausible::StateRejection::OutsideArea), 1);
    // The true state goes on being published, against the last believed one.
    let out = step(&mut n, T0 + 3 * MS, &[], &pair(3));
    assert_eq!(out.states.len(), 1);
    assert_eq!(out.states.as_slice()[0].seq, 2, "refused pairs take no seq");
    // Its clock 0.5 s ahead of ours 1 ms later (under the 1 s leap of a reboot).
    let out = step(&mut n, T0 + 4 * MS, &[], &pair_of(500, 4));
    assert!(out.states.is_empty());
    assert_eq!(implausible(&n, plausible::StateRejection::TimeJumped), 1);
    // After 1.4 s of silence, its clock may have moved on by as much.
    let out = step(&mut n, T0 + 1_404 * MS, &[], &pair_of(1_404, 4));
    assert_eq!(out.states.len(), 1);
    assert_eq!(n.link_sample().implausible_by.iter().sum::<u64>(), 3);
    assert_eq!(n.link_sample().autopilot_clock_jumps, 0);
}

/// configs/hil-udp.toml with one ground-station link.
fn gcs_node() -> BridgeNode {
    let mut s = scenario();
    if let Some(m) = s.mavlink.as_mut() {
        m.gcs_links = vec![gecko_config::LinkAddress::UdpOut("127.0.0.1:14550".into())];
    }
    BridgeNode::new(&s).unwrap_or_else(|e| panic!("{e}"))
}

fn said(out: &BridgeOutputs) -> Vec<String> {
    let texts = out.gcs.texts.as_slice().iter();
    texts.map(|t| t.as_str().to_string()).collect()
}

#[test]
fn without_a_ground_station_link_the_node_says_nothing_to_one() {
    let mut n = node();
    let out = link_up(&mut n);
    assert!(out.gcs.heartbeat.is_none() && out.gcs.texts.is_empty());
}

#[test]
fn the_ground_station_hears_of_the_link_and_of_a_silent_controller_and_keeps_its_heartbeat() {
    let mut n = gcs_node();
    let out = link_up(&mut n);
    assert_eq!(said(&out), ["autopilot link up"]);
    assert_eq!(
        out.gcs.heartbeat,
        Some(mavlink::dialects::common::MavState::MAV_STATE_CRITICAL),
        "no controller yet"
    );
    let mut texts = Vec::new();
    let mut beats = Vec::new();
    // The controller answers at T0 + 1 ms with h_obst 0.03, then is silent for 2.5 s.
    for k in 1..=3000u64 {
        let now = T0 + k * MS;
        let commands = if k == 1 {
            let mut c = command(now, 1);
            c.payload.h_obst = 0.03;
            c.payload.h_slip = 1.25;
            vec![c]
        } else {
            vec![]
        };
        let out = step(&mut n, now, &commands, &[heartbeat()]);
        texts.extend(said(&out).into_iter().map(|t| (k, t)));
        if let Some(s) = out.gcs.heartbeat {
            // The ground station's heartbeat goes on while the autopilot's stops.
            beats.push((k, s, out.heartbeat));
        }
        if k == 200 {
            let v = out.gcs.values.as_slice();
            assert_eq!(v[0].name, "h_obst_min");
            assert!((v[0].value - 0.03).abs() < 1e-6);
            assert!(v.iter().any(|v| v.name == "h_slip_min" && v.value == 1.25));
        }
    }
    assert_eq!(
        texts,
        [
            (1, "controller commands forwarded".to_string()),
            (22, "controller stale, bridge holds".to_string()),
        ]
    );
    use mavlink::dialects::common::MavState;
    assert_eq!(
        beats,
        [
            (1000, MavState::MAV_STATE_CRITICAL, false),
            (2000, MavState::MAV_STATE_CRITICAL, false),
            (3000, MavState::MAV_STATE_CRITICAL, false),
        ]
    );
}

#[test]
fn in_rate_mode_a_command_becomes_a_body_rate_set_point_from_the_measured_rate() {
    let s = match Scenario::from_file(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../configs/hil-udp-rates.toml"
    )) {
        Ok(s) => s,
        Err(e) => panic!("{e}"),
    };
    let mut n = match BridgeNode::new(&s) {
        Ok(n) => n,
        Err(e) => panic!("{e}"),
    };
    link_up(&mut n);
    let [att, pos] = pair(4);
    step(&mut n, T0 + 4 * MS, &[], &[att, pos]); // state seq 2
    let out = step(&mut n, T0 + 5 * MS, &[command(T0 + 5 * MS, 2)], &[]);
    let Some(c) = out.command else {
        panic!("no command")
    };
    let Some(r) = c.rates else {
        panic!("no rate set-point in rate mode")
    };
    // The measured rate (the state at 4 ms) carried forward by the torque over the horizon.
    let x = wall_state(4);
    let omega = gecko_control::model::body_rate(x.beta_dot, x.gamma, x.gamma_dot);
    let m = s.mavlink.as_ref().map_or([0.0; 3], |m| m.rate_horizon_s);
    let sp = crate::rates::rate_setpoint_per_axis(
        s.controller.model.inertia_kg_m2,
        omega.into(),
        [0.01, -0.02, 0.03],
        m,
    );
    let frd = gecko_mavlink::frames::rates_to_frd(sp);
    for i in 0..3 {
        assert!(
            (f64::from(r.rates_frd[i]) - frd[i]).abs() < 1e-5,
            "{r:?} {frd:?}"
        );
    }
    assert!((f64::from(r.thrust) - 9.0 / s.controller.limits.thrust_max_n).abs() < 1e-6);
    let MavMessage::SET_ATTITUDE_TARGET(t) = c.message() else {
        panic!("not #82")
    };
    assert_eq!(t.time_boot_ms, 4);
    assert_eq!(t.type_mask, messages::RATES_TYPE_MASK);
    assert_eq!((t.target_system, t.target_component), (1, 1));
    // The default output is #139.
    let mut d = node();
    link_up(&mut d);
    let [att, pos] = pair(4);
    step(&mut d, T0 + 4 * MS, &[], &[att, pos]);
    let out = step(&mut d, T0 + 5 * MS, &[command(T0 + 5 * MS, 2)], &[]);
    assert!(matches!(
        out.command.map(|c| c.message()),
        Some(MavMessage::SET_ACTUATOR_CONTROL_TARGET(_))
    ));
}

#[test]
fn px4_start_up_asks_for_offboard_and_arm_once_the_controllers_commands_stream() {
    use gecko_mavlink::px4::Px4Mode;
    let mut n = node();
    let px4 = |mode, armed| autopilot(messages::px4_heartbeat(mode, armed, false));
    let [att, pos] = pair(0);
    step(&mut n, T0, &[], &[px4(Px4Mode::HOLD, false), att, pos]);
    let mut asked = Vec::new();
    // The controller answers every ms; the start-up waits 100 ms of that, then asks at 1 Hz
    // (no ACK ever comes) until the heartbeat says OFFBOARD and armed.
    for ms in 1..=2500u64 {
        let now = T0 + ms * MS;
        let hb = match ms {
            1500 => vec![px4(Px4Mode::OFFBOARD, true)],
            _ => vec![],
        };
        let out = step(&mut n, now, &[command(now - 10 * US, 1)], &hb);
        assert!(
            out.command.is_some_and(|c| !c.hold),
            "set-points stream regardless"
        );
        if out.offboard != Requests::default() {
            asked.push((ms, out.offboard));
        }
    }
    let both = Requests {
        set_mode: true,
        arm: true,
    };
    // Streaming from the first command slot (1 ms): asked at 101 ms and 1101 ms.
    assert_eq!(asked, vec![(101, both), (1101, both)]);
    let c = n.offboard_counters();
    assert_eq!((c.mode_requests, c.arm_requests, c.engaged), (2, 2, 1));
}
