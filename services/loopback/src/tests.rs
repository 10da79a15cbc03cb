//! The plant's decisions with stepped time: no ports, no sleeps.

use super::*;

const MS: u64 = 1_000_000;
const T0: u64 = 1_000 * MS;

fn params(duration_s: f64) -> LoopbackParams {
    let controller = ControllerParams::paper_corrected();
    LoopbackParams {
        controller,
        plant: PlantParams::paper(),
        initial: PlantState::default(),
        duration_s,
        realtime: RealtimeParams {
            stale_state_ns: 5 * MS,
            stale_command_ns: 5 * MS,
            deadline_miss_ns: MS / 2,
            compute_budget_ns: MS / 2,
            failsafe_after_misses: 3,
            health_period_ns: 100 * MS,
            sched_fifo_priority: 0,
            cpu: None,
            mlockall: false,
            state_triggered: true,
            spin_ns: 100_000,
            spin_late_ns: 400_000,
        },
    }
}

fn node(clocking: Clocking, duration_s: f64, looping: bool) -> LoopbackNode {
    match LoopbackNode::new(&params(duration_s), clocking, looping) {
        Ok(n) => n,
        Err(e) => panic!("{e}"),
    }
}

fn command(seq: u64, state_seq: u64, publish_ns: u64) -> Received<CommandSample> {
    Received {
        payload: CommandSample {
            seq,
            state_seq,
            state_stamp_ns: publish_ns,
            publish_ns,
            thrust_n: 9.2,
            ..Default::default()
        },
        origin: 1,
        received_ns: publish_ns,
    }
}

fn tick(now_ns: u64) -> Tick {
    Tick {
        now_ns,
        lateness_ns: 0,
        triggered: false,
    }
}

fn update(
    n: &mut LoopbackNode,
    now: u64,
    arrived: &[Received<CommandSample>],
) -> Step<LoopbackOutputs> {
    let mut inputs = LoopbackInputs::default();
    for a in arrived {
        inputs.push(*a);
    }
    match n.update(tick(now), &mut inputs) {
        Ok(s) => s,
        Err(e) => panic!("{e}"),
    }
}

fn truth(s: Step<LoopbackOutputs>) -> TruthSample {
    match s {
        Step::Publish(o) | Step::Last(o) => o.truth.unwrap_or_else(|| panic!("no truth")),
        Step::Wait => panic!("waited"),
    }
}

#[test]
fn a_command_older_than_stale_command_ms_makes_the_plant_hold_from_that_tick() {
    let mut n = node(Clocking::RealTime, 10.0, false);
    n.start(T0);
    // A command published at T0 + 1 ms; the plant steps every 1 ms.
    assert_eq!(
        truth(update(&mut n, T0 + MS, &[command(1, 0, T0 + MS)])).holding,
        0
    );
    let mut first_hold = None;
    for k in 2..20u64 {
        let t = truth(update(&mut n, T0 + k * MS, &[]));
        if t.holding == 1 && first_hold.is_none() {
            first_hold = Some(k);
        }
    }
    // Stale when older than 5 ms: at 7 ms (age 6 ms), not at 6 ms (age 5 ms).
    assert_eq!(first_hold, Some(7));
    assert_eq!(n.report().stale_events, 1);
    assert_eq!(n.report().hold_steps, 13);
    // A fresh command: it follows again at once.
    assert_eq!(
        truth(update(
            &mut n,
            T0 + 20 * MS,
            &[command(2, 19, T0 + 20 * MS)]
        ))
        .holding,
        0
    );
}

#[test]
fn without_any_command_the_plant_holds_from_its_first_step() {
    let mut n = node(Clocking::RealTime, 10.0, false);
    n.start(T0);
    let t = truth(update(&mut n, T0 + MS, &[]));
    assert_eq!((t.holding, t.command_seq), (1, u64::MAX));
}

#[test]
fn commands_from_before_this_pass_older_ones_and_non_finite_ones_are_refused() {
    let mut n = node(Clocking::RealTime, 10.0, false);
    n.start(T0);
    let mut nan = command(3, 0, T0 + 3 * MS);
    nan.payload.thrust_n = f64::NAN;
    let old_pass = command(4, 0, T0 - MS);
    let t = truth(update(
        &mut n,
        T0 + MS,
        &[
            command(2, 0, T0 + 2 * MS),
            command(1, 0, T0 + MS),
            nan,
            old_pass,
        ],
    ));
    assert_eq!(t.command_seq, 2);
    assert_eq!(n.report().rejected, 3);
}

#[test]
fn lockstep_steps_only_on_the_answer_and_offers_the_state_again_after_1_ms() {
    let mut n = node(Clocking::Lockstep, 10.0, false);
    n.start(T0);
    assert_eq!(update(&mut n, T0 + MS / 2, &[]), Step::Wait);
    match update(&mut n, T0 + MS + 1, &[]) {
        Step::Publish(o) => assert!(o.reoffer_state && o.truth.is_none()),
        other => panic!("{other:?}"),
    }
    // A command answering another state is not the answer.
    assert_eq!(
        update(&mut n, T0 + MS + 2, &[command(1, 5, T0 + MS + 2)]),
        Step::Wait
    );
    let t = truth(update(&mut n, T0 + MS + 3, &[command(2, 0, T0 + MS + 3)]));
    assert_eq!((t.seq, t.command_seq), (0, 2));
}

#[test]
fn lockstep_gives_up_after_10_s_without_an_answer() {
    let mut n = node(Clocking::Lockstep, 10.0, false);
    n.start(T0);
    let mut inputs = LoopbackInputs::default();
    assert!(n
        .update(tick(T0 + LOCKSTEP_ANSWER_TIMEOUT_NS), &mut inputs)
        .is_ok());
    match n.update(tick(T0 + LOCKSTEP_ANSWER_TIMEOUT_NS + 1), &mut inputs) {
        Err(LoopbackError::NoAnswer {
            seq: 0,
            waited_s: 10,
        }) => {}
        other => panic!("{other:?}"),
    }
}

#[test]
fn the_run_ends_after_its_duration_and_a_looping_plant_starts_again() {
    let mut n = node(Clocking::Lockstep, 0.003, false);
    n.start(T0);
    for k in 0..3u64 {
        let s = update(&mut n, T0 + k + 1, &[command(k + 1, k, T0 + k + 1)]);
        assert_eq!(matches!(s, Step::Last(_)), k == 2, "step {k}");
    }
    let mut l = node(Clocking::Lockstep, 0.003, true);
    l.start(T0);
    let mut times = Vec::new();
    for k in 0..7u64 {
        match update(&mut l, T0 + k + 1, &[command(k + 1, k, T0 + k + 1)]) {
            Step::Publish(o) => times.push(o.state.map(|s| s.sim_time_s).unwrap_or(-1.0)),
            other => panic!("{other:?}"),
        }
    }
    assert_eq!(l.report().loops, 2);
    assert!(times[2] == 0.0 && times[5] == 0.0, "{times:?}");
}

#[test]
fn health_is_published_at_its_period() {
    let mut n = node(Clocking::RealTime, 10.0, false);
    n.start(T0);
    let mut at = Vec::new();
    for k in 1..=250u64 {
        if let Step::Publish(o) = update(&mut n, T0 + k * MS, &[]) {
            if o.health.is_some() {
                at.push(k);
            }
        }
    }
    assert_eq!(at, vec![1, 101, 201]);
}

#[test]
fn in_real_time_the_command_for_the_last_state_is_awaited_from_the_moment_that_state_left() {
    let mut n = node(Clocking::RealTime, 10.0, false);
    n.start(T0);
    let none = LoopbackInputs::default();
    // The initial state (seq 0) left at T0: its command is awaited from then.
    assert_eq!(n.expected_ns(&none), Some(T0));
    // Once it is in the inbox, nothing more is awaited.
    let mut arrived = LoopbackInputs::default();
    arrived.push(command(1, 0, T0 + 20_000));
    assert_eq!(n.expected_ns(&arrived), None);
    // A step: state 1 left at T0 + 1 ms, answered by nothing yet.
    update(&mut n, T0 + MS, &[command(1, 0, T0 + 20_000)]);
    assert_eq!(n.expected_ns(&none), Some(T0 + MS));
    // A command for an older state does not end the wait.
    let mut old = LoopbackInputs::default();
    old.push(command(2, 0, T0 + MS + 10_000));
    assert_eq!(n.expected_ns(&old), Some(T0 + MS));
    // Lockstep waits in its own way: no spin.
    let mut l = node(Clocking::Lockstep, 10.0, false);
    l.start(T0);
    assert_eq!(l.expected_ns(&none), None);
}

#[test]
fn a_fresh_command_that_answers_an_old_state_is_late_and_the_plant_holds() {
    let mut n = node(Clocking::RealTime, 10.0, false);
    n.start(T0);
    // Published just now, but for a state stamped 6 ms ago (a router that delayed it).
    let mut late = command(1, 0, T0 + 6 * MS);
    late.payload.state_stamp_ns = T0;
    assert_eq!(truth(update(&mut n, T0 + 6 * MS, &[late])).holding, 1);
    assert_eq!(truth(update(&mut n, T0 + 7 * MS, &[])).holding, 1);
    assert_eq!(n.report().late_commands, 1, "counted once per command");
    // One for a state 1 ms old is followed.
    let mut ok = command(2, 6, T0 + 8 * MS);
    ok.payload.state_stamp_ns = T0 + 7 * MS;
    assert_eq!(truth(update(&mut n, T0 + 8 * MS, &[ok])).holding, 0);
    assert_eq!(n.report().late_commands, 1);
}
