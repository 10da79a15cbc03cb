//! The hot path allocates nothing of ours: a counting global allocator around controller
//! ticks and plant steps, after start-up, around the bridge's updates and its framing
//! (decoding the autopilot's bytes, encoding what the node sends) over two seconds of
//! stepped time with every job and watchdog firing, and around the sim-autopilot's updates
//! (PX4's start-up, its failsafe, its ground-station streams).
//!
//! Clarabel's `solve()` allocates once per call (its timers, as of 0.11.1); its first solve
//! allocates more, and `JointQp::new` does that one at start-up (a warm-up). The joint QP
//! calls it only on ticks where the nominal input is not already safe and the active-set fast
//! path gave up; this test counts those ticks (from the solver's counts) and allows exactly
//! one allocation on each, none on the fast path's ticks and none of ours.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

use gecko_bridge::{BridgeInputs, BridgeNode, BridgeOutputs};
use gecko_control::filter::CullStats;
use gecko_control::WallState;
use gecko_control::{Controller, FilterMode};
use gecko_mavlink::codec::{Decoder, Encoder};
use gecko_mavlink::frames::WallFrame;
use gecko_mavlink::messages;
use gecko_msgs::CommandSample;
use gecko_plant::Plant;
use gecko_runtime::executor::{Node, Step, Tick};
use gecko_runtime::Received;

struct Counting;

thread_local! {
    /// Per thread, so that tests running in parallel do not count each other.
    static ALLOCATIONS: Cell<u64> = const { Cell::new(0) };
}

fn allocations() -> u64 {
    ALLOCATIONS.with(Cell::get)
}

fn counted() {
    // try_with: the slot may be gone while a thread is being torn down.
    let _ = ALLOCATIONS.try_with(|c| c.set(c.get() + 1));
}

// SAFETY: forwards to the system allocator and only counts.
#[allow(unsafe_code)]
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        counted();
        // SAFETY: same contract as the caller's.
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: same contract as the caller's.
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        counted();
        // SAFETY: same contract as the caller's.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

/// What [`count`] counted.
#[derive(Debug, Default, PartialEq, Eq)]
struct Counted {
    /// Allocations in controller ticks.
    in_ticks: u64,
    /// Ticks that called Clarabel.
    clarabel: u64,
    /// Ticks the active-set fast path answered.
    fast_path: u64,
    /// Allocations in plant steps.
    in_plant: u64,
}

/// Ticks that called Clarabel and ticks the fast path answered, so far.
fn solves_of(c: &Controller) -> (u64, u64) {
    c.filter()
        .joint_stats()
        .map_or((0, 0), |s| (s.clarabel(), s.fast_path))
}

/// Runs the paper's scenario by hand, counting allocations inside `step`s only.
fn count(mode: FilterMode, fast_path: bool) -> Counted {
    let mut s = gecko_sim::with_filter(gecko_testkit::load("paper.toml"), mode);
    s.controller.filter.joint_fast_path = fast_path;
    count_in(s).0
}

/// Like [`count`] for a given scenario; also returns the controller's culling counters.
fn count_in(s: gecko_config::Scenario) -> (Counted, Option<CullStats>) {
    let mut controller = Controller::new(s.controller.clone()).unwrap_or_else(|e| panic!("{e}"));
    let mut plant = Plant::new(s.plant, s.initial);
    let dt = s.controller.dt_s;
    let mut c = Counted::default();
    for k in 0..20_000u32 {
        let x = plant.state().measure();
        let (clarabel, fast) = solves_of(&controller);
        let before = allocations();
        let cmd = controller.step(f64::from(k) * dt, &x);
        let mid = allocations();
        let truth = plant.step(cmd.thrust_n, cmd.torque_nm);
        let after = allocations();
        let (clarabel_after, fast_after) = solves_of(&controller);
        let called = clarabel_after - clarabel;
        assert_eq!(called, u64::from(cmd.qp_iterations > 0), "tick {k}");
        // Exactly Clarabel's one per solve (its first, larger solve is done at start-up);
        // none on a fast-path tick.
        assert_eq!(
            mid - before,
            called,
            "tick {k}: allocations beyond Clarabel's own (fast path: {})",
            fast_after - fast
        );
        c.in_ticks += mid - before;
        c.clarabel += called;
        c.fast_path += fast_after - fast;
        c.in_plant += after - mid;
        assert!(!truth.detached);
    }
    (c, controller.cull_stats())
}

#[test]
fn paper_and_none_ticks_and_plant_steps_allocate_nothing() {
    for mode in [FilterMode::None, FilterMode::Paper] {
        assert_eq!(count(mode, true), Counted::default(), "{}", mode.name());
    }
}

#[test]
fn joint_fast_path_ticks_allocate_nothing_and_clarabel_ticks_only_its_one() {
    let c = count(FilterMode::Joint, true);
    assert!(
        c.fast_path > 1000,
        "the scenario should exercise the fast path ({c:?})"
    );
    assert_eq!(
        c.in_ticks, c.clarabel,
        "allocations in joint ticks beyond Clarabel's one per solve"
    );
    assert_eq!(c.in_plant, 0);
}

#[test]
fn joint_ticks_with_the_fast_path_off_allocate_only_clarabels_one_per_solve() {
    let c = count(FilterMode::Joint, false);
    assert!(
        c.clarabel > 1000,
        "the scenario should exercise the QP ({c:?})"
    );
    assert_eq!((c.fast_path, c.in_ticks, c.in_plant), (0, c.clarabel, 0));
}

#[test]
fn culled_joint_ticks_on_maps_of_many_obstacles_allocate_only_clarabels_one_per_solve() {
    // The facade: 1000 obstacles, the windows never within reach; the walled-in path:
    // obstacles within reach all the time, their number changing as the drone climbs.
    for s in [
        gecko_testkit::load("facade.toml"),
        gecko_testkit::walled_in(),
    ] {
        let n = s.controller.obstacles.len();
        assert!(s.controller.filter.joint_cull);
        let (c, stats) = count_in(s);
        let stats = stats.unwrap_or_else(|| panic!("{n} obstacles: not culling"));
        assert!(c.clarabel + c.fast_path > 1000, "{n} obstacles: {c:?}");
        assert_eq!(
            c.in_ticks, c.clarabel,
            "{n} obstacles: allocations beyond Clarabel's"
        );
        assert_eq!(c.in_plant, 0);
        assert_eq!(stats.full_fallbacks, 0, "{n} obstacles: {stats:?}");
        assert!(stats.max_rows < n, "{n} obstacles: {stats:?}");
        eprintln!("{n} obstacles: {stats:?}, {c:?}");
    }
}

#[test]
fn pilot_ticks_with_the_planner_and_its_restarts_allocate_only_clarabels_one_per_solve() {
    // The planner plans on its own thread (and may allocate there); the ticks that ask for a
    // plan, adopt it and follow it allocate nothing of ours, and neither does a restart (a
    // plant that started again), also one that comes while a plan is being made. The counter
    // is per thread.
    let s = gecko_testkit::load("switchback.toml");
    assert!(s.controller.planner.enabled);
    let mut pilot = gecko_planner::Pilot::new(
        s.controller.clone(),
        s.goal_time_s(),
        gecko_planner::pilot::PlanWait::Deterministic,
    )
    .unwrap_or_else(|e| panic!("{e}"));
    let dt = s.controller.dt_s;
    let (mut solves, mut fast_path) = (0, 0);
    // Three passes of the scenario, as a looping plant gives them: the pilot restarts before
    // the second, and again 5 ticks into the third (its first plan still in progress).
    for (pass, ticks) in [(0, 12_000u32), (1, 12_000), (2, 5), (3, 12_000)] {
        let mut plant = Plant::new(s.plant, s.initial);
        let before = allocations();
        if pass > 0 {
            pilot.restart();
        }
        assert_eq!(
            allocations() - before,
            0,
            "pass {pass}: the restart allocated"
        );
        for k in 0..ticks {
            let x = plant.state().measure();
            let (clarabel, fast) = solves_of(pilot.controller());
            let before = allocations();
            let cmd = pilot.step(f64::from(k) * dt, &x);
            let after = solves_of(pilot.controller());
            let solved = after.0 - clarabel;
            fast_path += after.1 - fast;
            assert_eq!(
                allocations() - before,
                solved,
                "pass {pass} tick {k}: allocations beyond Clarabel's own"
            );
            solves += solved;
            assert!(!plant.step(cmd.thrust_n, cmd.torque_nm).detached);
        }
        if ticks > 5 {
            assert!(
                pilot.report().adopted >= 1,
                "pass {pass}: the plan was adopted"
            );
        }
    }
    assert!(solves + fast_path > 0, "no joint QP solved");
}

// ---- the bridge

const MS: u64 = 1_000_000;
const POLL: u64 = 50_000;

/// Encodes every message `out` asks for, as the ports do before sending.
fn encode_all(encoder: &mut Encoder, out: &BridgeOutputs) -> usize {
    let mut bytes = 0;
    for a in out.timesync_answers.as_slice() {
        bytes += encoder.encode(&a.message()).len();
    }
    if let Some(c) = &out.command {
        bytes += encoder.encode(&c.message()).len();
    }
    if out.heartbeat {
        bytes += encoder.encode(&messages::bridge_heartbeat()).len();
    }
    if let Some(r) = &out.timesync_request {
        bytes += encoder.encode(&r.message()).len();
    }
    // To the ground station.
    if let Some(s) = out.gcs.heartbeat {
        bytes += encoder.encode(&messages::onboard_heartbeat(s)).len();
    }
    if let Some(s) = out.gcs.sys_status {
        bytes += encoder
            .encode(&messages::sys_status(0, 0, s.errors_count))
            .len();
    }
    for t in out.gcs.texts.as_slice() {
        bytes += encoder
            .encode(&messages::statustext_bytes(t.severity, t.text))
            .len();
    }
    for v in out.gcs.values.as_slice() {
        let m = messages::named_value_float(v.time_boot_ms, v.name, v.value);
        bytes += encoder.encode(&m).len();
    }
    for m in out.offboard.messages(1, 1) {
        bytes += encoder.encode(&m).len();
    }
    bytes
}

#[test]
fn updates_and_framing_allocate_nothing_after_start_up() {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../configs/hil-udp.toml");
    let mut scenario = gecko_config::Scenario::from_file(path).unwrap_or_else(|e| panic!("{e}"));
    // With a ground station: its reports and the forwarding allocate nothing either.
    if let Some(m) = scenario.mavlink.as_mut() {
        m.gcs_links = vec![gecko_config::LinkAddress::UdpOut("127.0.0.1:14550".into())];
    }
    let mut node = BridgeNode::new(&scenario).unwrap_or_else(|e| panic!("{e}"));
    let mut limiter = gecko_bridge::ForwardLimiter::new(10.0);
    let mut gcs = Encoder::new(1, 191, None, 0);
    let mut forwarded = 0;
    let mut inputs = BridgeInputs {
        link_open: true,
        ..Default::default()
    };
    let mut autopilot = Encoder::new(1, 1, None, 0);
    let mut decoder = Decoder::new(None);
    let mut bridge = Encoder::new(1, 191, None, 0);
    let frame = WallFrame::new(90f64.to_radians());
    let t0 = 1_000 * MS;
    let (mut counted, mut states, mut holds, mut bytes) = (0, 0, 0, 0);
    for k in 0..(2_000 * MS / POLL) {
        let now = t0 + k * POLL;
        // Outside the count: what the autopilot and the controller send this tick.
        let mut wire: Vec<Vec<u8>> = Vec::new();
        if k % (500 * MS / POLL) == 0 {
            // A PX4 in HOLD, disarmed: the bridge's offboard start-up asks it at 1 Hz.
            let hb = messages::px4_heartbeat(gecko_mavlink::px4::Px4Mode::HOLD, false, false);
            wire.push(autopilot.encode(&hb).to_vec());
            let request = messages::timesync_request(now as i64, 1, 191);
            wire.push(autopilot.encode(&request).to_vec());
        }
        if k % (MS / POLL) == 0 {
            let ms = (k * POLL / MS) as u32;
            let x = WallState {
                y: 0.001 * f64::from(ms),
                z: 0.5,
                gamma: 0.2,
                ..Default::default()
            };
            let (att, pos) = messages::state_messages(&frame, &x, ms);
            wire.push(autopilot.encode(&att).to_vec());
            wire.push(autopilot.encode(&pos).to_vec());
        }
        // The controller is silent from 1.0 s to 1.2 s: the bridge holds.
        let silent = (1_000 * MS..1_200 * MS).contains(&(k * POLL));
        if k % (MS / POLL) == 0 && !silent {
            inputs.commands.push(Received {
                payload: CommandSample {
                    publish_ns: now,
                    state_seq: states,
                    thrust_n: 9.0,
                    ..Default::default()
                },
                origin: 1,
                received_ns: now,
            });
        }
        let before = allocations();
        for datagram in &wire {
            decoder.push_datagram(datagram, &mut |f| {
                if limiter.allow_frame(&f, now) {
                    forwarded += gcs.encode_as(f.header, &f.message).len();
                }
                inputs.frames.push(f, now);
            });
        }
        let tick = Tick {
            now_ns: now,
            lateness_ns: 0,
            triggered: false,
        };
        let out = match node.update(tick, &mut inputs) {
            Ok(Step::Publish(out)) => out,
            Ok(_) => panic!("the bridge always publishes"),
            Err(e) => match e {},
        };
        bytes += encode_all(&mut bridge, &out);
        counted += allocations() - before;
        states += out.states.len() as u64;
        holds += u64::from(out.command.is_some_and(|c| c.hold));
    }
    assert_eq!(counted, 0, "allocations in the bridge's hot path");
    // Every job ran: states, holds, and bytes for the autopilot.
    assert_eq!(states, 2_000);
    // Slots at 1 ms; the command of 999 ms is stale from the slot of 1020 ms to 1199 ms.
    assert_eq!(holds, 180);
    assert!(bytes > 100_000, "{bytes} bytes sent");
    assert!(forwarded > 1_000, "{forwarded} bytes forwarded");
    assert_eq!(node.link_sample().command_stale_events, 1);
    assert_eq!(
        node.offboard_counters().mode_requests,
        2,
        "the start-up ran"
    );
}

/// The sim-autopilot's node over two seconds of stepped time, armed in OFFBOARD with its
/// ground-station streams on, a command every millisecond and a failsafe in the middle:
/// its updates allocate nothing (the frames are made outside the count, as the ports do).
#[test]
fn sim_autopilot_updates_allocate_nothing_in_flight() {
    use gecko_mavlink::codec::Frame;
    use gecko_sim_autopilot::{AutopilotInputs, AutopilotNode, LinkId, Settings};
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../configs/hil-udp.toml");
    let mut scenario = gecko_config::Scenario::from_file(path).unwrap_or_else(|e| panic!("{e}"));
    if let Some(m) = scenario.mavlink.as_mut() {
        m.signing_key_file = None;
        m.insecure_unsigned = true;
        m.autopilot_gcs_link = Some(gecko_config::mavlink::LinkAddress::UdpOut(
            "127.0.0.1:14550".into(),
        ));
    }
    let settings = Settings::from_scenario(&scenario).unwrap_or_else(|e| panic!("{e}"));
    let mut node = AutopilotNode::new(&scenario, &settings).unwrap_or_else(|e| panic!("{e}"));
    let t0 = 1_000 * MS;
    node.start(t0);
    let mut inputs = AutopilotInputs::default();
    let bridge = |message| Frame {
        header: mavlink::MavHeader {
            system_id: 1,
            component_id: 191,
            sequence: 0,
        },
        signed: false,
        message,
    };
    let law = {
        let mut p = scenario.controller.clone();
        p.filter.mode = FilterMode::None;
        Controller::new(p).unwrap_or_else(|e| panic!("{e}"))
    };
    let (mut counted, mut messages, mut steps) = (0, 0, 0);
    let mut x = scenario.initial.measure();
    for n in 1..=2_000u64 {
        let now = t0 + n * MS;
        // Outside the count: the bridge's command (silent from 1.0 s to 1.3 s: the
        // failsafe) and, at the start and after the failsafe, its start-up.
        if !(1_000..1_300).contains(&n) {
            let h = law.hold_command(&x);
            let c = messages::normalise(h.thrust_n, h.torque_nm, &scenario.controller.limits)
                .unwrap_or_else(|| panic!("not finite"));
            inputs.push(bridge(messages::actuator_message(&c, 0, 1, 1)), now);
        }
        if n == 1 || n == 1_400 {
            let mode = messages::set_mode_command(gecko_mavlink::px4::Px4Mode::OFFBOARD, 1, 1);
            inputs.push(bridge(mode), now);
            inputs.push(bridge(messages::arm_command(true, 1, 1)), now);
        }
        let before = allocations();
        let tick = Tick {
            now_ns: now,
            lateness_ns: 0,
            triggered: false,
        };
        let out = match node.update(tick, &mut inputs) {
            Ok(Step::Publish(out)) => out,
            other => panic!("update {n}: {other:?}"),
        };
        counted += allocations() - before;
        messages += out
            .messages
            .iter()
            .filter(|(l, _)| *l == LinkId::Gcs)
            .count();
        steps += u64::from(out.truth.is_some());
        if let Some(s) = out.rig_state {
            x = WallState {
                y: s.y,
                z: s.z,
                y_dot: s.y_dot,
                z_dot: s.z_dot,
                beta: s.beta,
                gamma: s.gamma,
                beta_dot: s.beta_dot,
                gamma_dot: s.gamma_dot,
            };
        }
    }
    let r = node.report();
    assert_eq!(r.offboard_loss_events, 1, "{r:?}");
    assert!(r.offboard, "back in OFFBOARD: {r:?}");
    assert_eq!(steps, 2_000);
    // About 2 s of ATTITUDE at 25 Hz, LOCAL_POSITION_NED at 10, SYS_STATUS at 1, and the
    // STATUSTEXTs and ACKs of the start-ups.
    assert!(
        (70..=90).contains(&messages),
        "{messages} messages to the ground station"
    );
    // (No tracing subscriber here: the log lines of the start-ups cost nothing.)
    assert_eq!(counted, 0, "allocations in the sim-autopilot's updates");
}

// ---- the controller and the loopback plant, as nodes

/// The controller node and the loopback plant node answering each other in lockstep for 5 s
/// of the paper's scenario (paper cascade: no Clarabel), counting allocations inside their
/// updates only (the inboxes are filled outside, as the ports do).
#[test]
fn controller_and_plant_node_updates_allocate_nothing() {
    use gecko_controller::{ControllerInputs, ControllerNode};
    use gecko_loopback::{LoopbackInputs, LoopbackNode, LoopbackParams};
    use gecko_runtime::executor::Clocking;

    let s = gecko_sim::with_filter(gecko_testkit::load("paper.toml"), FilterMode::Paper);
    let params = LoopbackParams {
        controller: s.controller.clone(),
        plant: s.plant,
        initial: s.initial,
        duration_s: 5.0,
        realtime: s.realtime,
    };
    let mut plant =
        LoopbackNode::new(&params, Clocking::Lockstep, false).unwrap_or_else(|e| panic!("{e}"));
    let mut controller =
        ControllerNode::new(&s, Clocking::Lockstep).unwrap_or_else(|e| panic!("{e}"));
    let (mut plant_in, mut controller_in) =
        (LoopbackInputs::default(), ControllerInputs::default());
    let mut now = 1_000_000_000u64;
    let mut state = plant.start(now).and_then(|o| o.state);
    let (mut counted_allocs, mut steps) = (0u64, 0u64);
    while let Some(st) = state.take() {
        now += 1_000_000;
        let tick = Tick {
            now_ns: now,
            lateness_ns: 0,
            triggered: false,
        };
        controller_in.push(Received {
            payload: st,
            origin: 1,
            received_ns: now,
        });
        let before = allocations();
        let out = controller.update(tick, &mut controller_in);
        counted_allocs += allocations() - before;
        let Ok(Step::Publish(out)) = out else {
            panic!("the controller did not answer state {}", st.seq);
        };
        let mut command = out.command.unwrap_or_else(|| panic!("no command"));
        command.publish_ns = now;
        plant_in.push(Received {
            payload: command,
            origin: 2,
            received_ns: now,
        });
        let before = allocations();
        let step = plant.update(tick, &mut plant_in);
        counted_allocs += allocations() - before;
        steps += 1;
        match step {
            Ok(Step::Publish(o)) => state = o.state,
            Ok(Step::Last(_)) => break,
            other => panic!("plant step {steps}: {other:?}"),
        }
    }
    assert!(steps >= 4999, "only {steps} steps");
    assert_eq!(
        counted_allocs, 0,
        "allocations in {steps} controller and plant updates"
    );
}
