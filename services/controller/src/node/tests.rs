//! The controller's decisions with stepped time: no ports, no sleeps.

use super::*;
use gecko_msgs::command_flags;

const LIMITS: StateLimits = StateLimits {
    max_speed_m_s: 5.0,
    max_rate_rad_s: 10.0,
    max_step_s: 0.005,
    max_future_ns: 1_000_000,
    area_m: [-10.0, 10.0, -5.0, 30.0],
};
const NOW: u64 = 10_000_000_000;

fn ok_state() -> StateSample {
    StateSample {
        seq: 5,
        sim_time_s: 2.0,
        gamma: 0.3,
        stamp_ns: NOW,
        ..Default::default()
    }
}

/// Checks `s` after a sample of seq `last` (1 ms and one seq before `ok_state`'s time).
fn check(s: StateSample, last: Option<u64>) -> Result<WallState, StateRejection> {
    let prev = last.map(|seq| StateSample {
        seq,
        sim_time_s: ok_state().sim_time_s - 0.001,
        ..ok_state()
    });
    validate_state(&s, prev.as_ref(), &LIMITS, NOW)
}

#[test]
fn bad_states_are_rejected() {
    assert!(check(ok_state(), Some(4)).is_ok());
    assert_eq!(
        check(
            StateSample {
                y: f64::NAN,
                ..ok_state()
            },
            None
        ),
        Err(StateRejection::NotFinite)
    );
    assert_eq!(
        check(
            StateSample {
                z_dot: f64::INFINITY,
                ..ok_state()
            },
            None
        ),
        Err(StateRejection::NotFinite)
    );
    assert_eq!(
        check(
            StateSample {
                sim_time_s: f64::NAN,
                ..ok_state()
            },
            None
        ),
        Err(StateRejection::NotFinite)
    );
    assert_eq!(
        check(
            StateSample {
                beta: 3.5,
                ..ok_state()
            },
            None
        ),
        Err(StateRejection::NotPhysical)
    );
    assert_eq!(
        check(
            StateSample {
                gamma: 1.6,
                ..ok_state()
            },
            None
        ),
        Err(StateRejection::NotPhysical)
    );
    assert_eq!(
        check(
            StateSample {
                y_dot: 4.0,
                z_dot: 4.0,
                ..ok_state()
            },
            None
        ),
        Err(StateRejection::NotPhysical)
    );
    assert_eq!(
        check(ok_state(), Some(5)),
        Err(StateRejection::SeqNotIncreasing)
    );
    assert_eq!(
        check(ok_state(), Some(9)),
        Err(StateRejection::SeqNotIncreasing)
    );
    assert_eq!(
        check(
            StateSample {
                stamp_ns: NOW + 2_000_000,
                ..ok_state()
            },
            None
        ),
        Err(StateRejection::StampedInTheFuture)
    );
    assert!(check(
        StateSample {
            stamp_ns: NOW + 500_000,
            ..ok_state()
        },
        None
    )
    .is_ok());
}

const MS: u64 = 1_000_000;
const T0: u64 = 1_000 * MS;

fn scenario() -> Scenario {
    match Scenario::from_file(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../../configs/paper.toml"
    )) {
        Ok(s) => s,
        Err(e) => panic!("{e}"),
    }
}

fn node(clocking: Clocking) -> (ControllerNode, RealtimeParams) {
    let s = scenario();
    match ControllerNode::new(&s, clocking) {
        Ok(n) => (n, s.realtime),
        Err(e) => panic!("{e}"),
    }
}

fn state(seq: u64, stamp_ns: u64, origin: u128) -> Received<StateSample> {
    Received {
        payload: StateSample {
            seq,
            stamp_ns,
            sim_time_s: seq as f64 * 1e-3,
            ..Default::default()
        },
        origin,
        received_ns: stamp_ns,
    }
}

fn tick(
    n: &mut ControllerNode,
    now_ns: u64,
    lateness_ns: u64,
    arrived: &[Received<StateSample>],
) -> Step<ControllerOutputs> {
    let mut inputs = ControllerInputs::default();
    for a in arrived {
        inputs.push(*a);
    }
    match n.update(
        Tick {
            now_ns,
            lateness_ns,
            triggered: false,
        },
        &mut inputs,
    ) {
        Ok(s) => s,
        Err(e) => panic!("{e}"),
    }
}

fn command(s: Step<ControllerOutputs>) -> CommandSample {
    match s {
        Step::Publish(o) | Step::Last(o) => o.command.unwrap_or_else(|| panic!("no command")),
        Step::Wait => panic!("waited"),
    }
}

fn failsafe(c: &CommandSample) -> bool {
    c.flags & command_flags::FAILSAFE != 0
}

#[test]
fn a_state_older_than_stale_state_ms_gives_the_failsafe_from_that_tick_and_fresh_state_ends_it() {
    let (mut n, rt) = node(Clocking::RealTime);
    assert!(!failsafe(&command(tick(&mut n, T0, 0, &[state(1, T0, 7)]))));
    // No new state: the tick whose age first exceeds stale_state_ns holds.
    let expected = rt.stale_state_ns / MS + 1;
    let mut first = None;
    for k in 1..=expected + 3 {
        let c = command(tick(&mut n, T0 + k * MS, 0, &[]));
        if failsafe(&c) && first.is_none() {
            first = Some(k);
        }
    }
    assert_eq!(first, Some(expected));
    assert_eq!(n.counters().stale_events, 1);
    assert_eq!(n.counters().failsafe_ticks, 4);
    let t = T0 + (expected + 4) * MS;
    assert!(!failsafe(&command(tick(&mut n, t, 0, &[state(2, t, 7)]))));
    assert_eq!(n.counters().stale_events, 1);
}

#[test]
fn n_consecutive_deadline_misses_give_the_failsafe_and_one_good_tick_ends_it() {
    let (mut n, rt) = node(Clocking::RealTime);
    let late = rt.deadline_miss_ns + 1;
    let mut flags = Vec::new();
    for k in 0..rt.failsafe_after_misses as u64 + 1 {
        let t = T0 + k * MS;
        flags.push(failsafe(&command(tick(
            &mut n,
            t,
            late,
            &[state(k + 1, t, 7)],
        ))));
    }
    let n_misses = rt.failsafe_after_misses as usize;
    assert!(flags[..n_misses - 1].iter().all(|f| !f), "{flags:?}");
    assert!(flags[n_misses - 1] && flags[n_misses], "{flags:?}");
    let t = T0 + 100 * MS;
    assert!(!failsafe(&command(tick(&mut n, t, 0, &[state(200, t, 7)]))));
    assert_eq!(n.counters().deadline_misses, n_misses as u64 + 1);
}

#[test]
fn a_state_that_could_not_follow_the_last_one_is_rejected() {
    let prev = ok_state();
    let next = |dt: f64, f: &dyn Fn(&mut StateSample)| {
        let mut s = StateSample {
            seq: prev.seq + 1,
            sim_time_s: prev.sim_time_s + dt,
            ..prev
        };
        f(&mut s);
        validate_state(&s, Some(&prev), &LIMITS, NOW)
    };
    assert!(next(0.001, &|_| {}).is_ok());
    // Time: back (not to 0), or further ahead than one seq allows (5 ms).
    assert_eq!(next(-0.001, &|_| {}), Err(StateRejection::TimeWentBack));
    assert!(next(-2.0, &|_| {}).is_ok(), "back to 0: a new pass");
    // A new pass whose first samples were missed (three seqs later, 2 ms into it); one that
    // could not have started since the last sample seen is refused.
    assert!(
        next(-1.998, &|s| s.seq += 2).is_ok(),
        "a new pass, seen late"
    );
    assert_eq!(next(-1.999, &|_| {}), Err(StateRejection::TimeWentBack));
    assert!(next(0.005, &|_| {}).is_ok());
    assert_eq!(next(0.0051, &|_| {}), Err(StateRejection::TimeJumped));
    assert_eq!(next(60.0, &|_| {}), Err(StateRejection::TimeJumped));
    // Two seqs later, twice the time.
    assert!(next(0.0099, &|s| s.seq += 1).is_ok());
    // After a gap on the receiver's clock (a link that came back), the time may advance by
    // that gap and one step more, whatever the seqs.
    let a_second_before = StateSample {
        stamp_ns: prev.stamp_ns - 1_000_000_000,
        ..prev
    };
    let after_gap = |dt: f64| {
        let s = StateSample {
            seq: prev.seq + 1,
            sim_time_s: prev.sim_time_s + dt,
            ..prev
        };
        validate_state(&s, Some(&a_second_before), &LIMITS, NOW)
    };
    assert!(after_gap(1.0049).is_ok());
    assert_eq!(after_gap(1.0051), Err(StateRejection::TimeJumped));
    // Position: 5 m/s for 1 ms is 5 mm, plus the 10 mm slack.
    assert!(next(0.001, &|s| s.y += 0.0149).is_ok());
    assert_eq!(
        next(0.001, &|s| s.y += 0.0151),
        Err(StateRejection::PositionJumped)
    );
    assert_eq!(
        next(0.001, &|s| s.z -= 0.5),
        Err(StateRejection::PositionJumped)
    );
    assert_eq!(
        next(0.001, &|s| s.y = 1e6),
        Err(StateRejection::OutsideArea)
    );
    // The area alone, without a previous state: its edges are inside.
    let at = |y: f64, z: f64| validate_state(&StateSample { y, z, ..prev }, None, &LIMITS, NOW);
    assert!(at(-10.0, 30.0).is_ok());
    assert_eq!(at(10.01, 0.0), Err(StateRejection::OutsideArea));
    assert_eq!(at(0.0, -5.01), Err(StateRejection::OutsideArea));
    // Heading: 10 rad/s for 1 ms, plus slack; across +-pi it is the short way round.
    assert!(next(0.001, &|s| s.beta += 0.0199).is_ok());
    assert_eq!(
        next(0.001, &|s| s.beta += 0.0201),
        Err(StateRejection::HeadingJumped)
    );
    let near_pi = StateSample {
        beta: std::f64::consts::PI - 0.0015,
        ..prev
    };
    let across = StateSample {
        seq: prev.seq + 1,
        sim_time_s: prev.sim_time_s + 0.001,
        beta: -std::f64::consts::PI + 0.0015,
        ..prev
    };
    assert!(validate_state(&across, Some(&near_pi), &LIMITS, NOW).is_ok());
}

#[test]
fn rejections_are_counted_by_reason_and_a_run_of_them_is_a_stale_state() {
    let (mut n, rt) = node(Clocking::RealTime);
    command(tick(&mut n, T0, 0, &[state(1, T0, 7)]));
    // A spoofer's states 0.5 m off, every millisecond: each refused, and the last good
    // state ages until the failsafe holds.
    let mut held = false;
    for k in 2..=(rt.stale_state_ns / MS + 3) {
        let mut off = state(k, T0 + k * MS, 7);
        off.payload.y += 0.5;
        held |= failsafe(&command(tick(&mut n, T0 + k * MS, 0, &[off])));
    }
    let c = n.counters();
    assert!(held, "a run of rejected states did not give the failsafe");
    assert_eq!(
        c.rejected_by[StateRejection::PositionJumped as usize],
        c.rejected
    );
    assert!(c.rejected >= rt.stale_state_ns / MS);
}

#[test]
fn a_new_publisher_or_time_going_back_restarts_the_law() {
    let (mut n, _) = node(Clocking::Lockstep);
    command(tick(&mut n, T0, 0, &[state(5, T0, 7)]));
    assert_eq!(n.counters().resets, 0);
    // A restarted plant: a new publisher, seq from 0 again.
    command(tick(&mut n, T0 + MS, 0, &[state(0, T0 + MS, 8)]));
    assert_eq!(n.counters().resets, 1);
    // The same publisher going back to time 0 (a looping plant's new pass).
    let mut back = state(10, T0 + 2 * MS, 8);
    back.payload.sim_time_s = 0.0;
    command(tick(&mut n, T0 + 2 * MS, 0, &[state(9, T0 + 2 * MS, 8)]));
    command(tick(&mut n, T0 + 3 * MS, 0, &[back]));
    assert_eq!(n.counters().resets, 2);
}

#[test]
fn lockstep_answers_each_state_once_and_waits_for_the_next() {
    let (mut n, _) = node(Clocking::Lockstep);
    assert_eq!(tick(&mut n, T0, 0, &[]), Step::Wait);
    let c = command(tick(&mut n, T0, 0, &[state(1, T0, 7)]));
    assert_eq!(c.state_seq, 1);
    assert_eq!(tick(&mut n, T0 + 1, 0, &[]), Step::Wait);
    // An old state in lockstep is never stale: no failsafe even 1 s later.
    assert!(!failsafe(&command(tick(
        &mut n,
        T0 + 1000 * MS,
        0,
        &[state(2, T0, 7)]
    ))));
    assert_eq!(n.counters().ticks, 2);
}

#[test]
fn bad_states_are_counted_and_the_newest_valid_one_is_used() {
    let (mut n, _) = node(Clocking::RealTime);
    let mut nan = state(3, T0, 7);
    nan.payload.y = f64::NAN;
    let future = state(4, T0 + 10 * MS, 7);
    let c = command(tick(
        &mut n,
        T0,
        0,
        &[state(2, T0, 7), nan, future, state(1, T0, 7)],
    ));
    assert_eq!(c.state_seq, 2);
    assert_eq!(n.counters().rejected, 3);
}

#[test]
fn health_goes_out_at_its_period_and_a_stopping_one_at_the_end() {
    let (mut n, rt) = node(Clocking::RealTime);
    let mut at = Vec::new();
    let period_ms = rt.health_period_ns / MS;
    for k in 0..(2 * period_ms + 5) {
        let t = T0 + k * MS;
        if let Step::Publish(o) = tick(&mut n, t, 0, &[state(k + 1, t, 7)]) {
            if o.health.is_some() {
                at.push(k);
            }
        }
    }
    assert_eq!(at, vec![0, period_ms, 2 * period_ms]);
    let last = n.finish(T0).and_then(|o| o.health).map(|h| h.state);
    assert_eq!(last, Some(run_state::STOPPING));
}

#[test]
fn compute_over_budget_is_counted() {
    let (mut n, rt) = node(Clocking::RealTime);
    n.computed(rt.compute_budget_ns + 1);
    n.computed(1);
    assert_eq!(n.counters().over_budget, 1);
    assert_eq!(n.counters().worst_compute_ns, rt.compute_budget_ns + 1);
}

#[test]
fn state_triggered_answers_each_state_once_and_its_watchdog_holds_once_the_state_is_stale() {
    use gecko_runtime::executor::Node;
    let (mut n, rt) = node(Clocking::Triggered);
    let mut inputs = ControllerInputs::default();
    assert!(!n.triggered(&inputs));
    inputs.push(state(1, T0, 7));
    assert!(n.triggered(&inputs), "a new state is answered at once");
    // Arrived at T0, answered 30 us later: the command says how long the state waited.
    let c = command(tick(&mut n, T0 + 30_000, 0, &[state(1, T0, 7)]));
    assert_eq!((c.state_seq, c.tick_lateness_ns), (1, 30_000));
    assert!(!failsafe(&c));
    // The next one is expected a period after it arrived.
    assert_eq!(n.expected_ns(&ControllerInputs::default()), Some(T0 + MS));
    // Watchdog updates without a new state: nothing to answer until the state is stale,
    // then the failsafe at every one.
    let mut answers = Vec::new();
    for k in 1..=rt.stale_state_ns / MS + 2 {
        match tick(&mut n, T0 + k * MS, 0, &[]) {
            Step::Wait => answers.push(None),
            s => answers.push(Some(failsafe(&command(s)))),
        }
    }
    let quiet = (rt.stale_state_ns / MS) as usize;
    assert!(answers[..quiet].iter().all(Option::is_none), "{answers:?}");
    assert!(
        answers[quiet..].iter().all(|a| *a == Some(true)),
        "{answers:?}"
    );
    assert_eq!(n.counters().stale_events, 1);
    // A fresh state ends it, answered once.
    let t = T0 + 10 * MS;
    assert!(!failsafe(&command(tick(&mut n, t, 0, &[state(2, t, 7)]))));
    assert!(matches!(tick(&mut n, t + 100_000, 0, &[]), Step::Wait));
}

#[test]
fn clocked_and_lockstep_controllers_expect_no_input_to_spin_for() {
    use gecko_runtime::executor::Node;
    for clocking in [Clocking::RealTime, Clocking::Lockstep] {
        let (mut n, _) = node(clocking);
        command(tick(&mut n, T0, 0, &[state(1, T0, 7)]));
        assert_eq!(n.expected_ns(&ControllerInputs::default()), None);
    }
}
