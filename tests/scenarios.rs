//! The paper's scenario and its variants, closed loop, with the figures taken from the
//! plant's truth.

use gecko_control::FilterMode;
use gecko_testkit::run;

#[test]
fn joint_filter_avoids_the_obstacle_never_slides_and_reaches_the_target() {
    let r = run("paper.toml", FilterMode::Joint);
    let s = &r.summary;
    assert!(!s.diverged && !s.detached, "{s:?}");
    assert!(s.min_h_obst >= -1e-6, "min_h_obst {}", s.min_h_obst);
    assert_eq!(s.slip_distance_m, 0.0, "slid");
    assert!(s.min_h_slip >= 0.0, "min_h_slip {}", s.min_h_slip);
    assert!(
        s.final_tracking_error_m < 0.02,
        "final error {}",
        s.final_tracking_error_m
    );
    assert!(
        s.filter_active_ticks > 0,
        "the filter never acted: the scenario did not test it"
    );
    // The joint QP must not have fallen back to the cascade to get there.
    assert!(r
        .trace
        .iter()
        .all(|t| t.cmd.status != gecko_control::FilterStatus::SolverFallback));
}

#[test]
fn paper_cascade_with_corrected_gains_avoids_up_to_its_constant_thrust_error_and_tracks() {
    let s = run("paper.toml", FilterMode::Paper).summary;
    assert!(!s.diverged && !s.detached, "{s:?}");
    assert!(s.min_h_obst >= -0.02, "min_h_obst {}", s.min_h_obst);
    assert_eq!(s.slip_distance_m, 0.0);
    assert!(
        s.final_tracking_error_m < 0.02,
        "final error {}",
        s.final_tracking_error_m
    );
    assert!(s.filter_active_ticks > 0);
}

#[test]
fn paper_as_printed_reports_its_failure_without_a_panic() {
    let s = run("paper-as-printed.toml", FilterMode::Paper).summary;
    assert!(
        s.diverged || s.min_h_obst < -1e-6,
        "the printed numbers should break: {s:?}"
    );
    assert_eq!(s.diverged, s.diverged_at_s.is_some());
    assert!(!gecko_sim::is_safe(&s));
}

#[test]
fn without_a_filter_the_drone_enters_the_obstacle() {
    let s = run("paper.toml", FilterMode::None).summary;
    assert!(s.min_h_obst < -0.01, "min_h_obst {}", s.min_h_obst);
    assert_eq!(s.filter_active_ticks, 0);
}

#[test]
fn the_slip_barrier_is_what_keeps_the_drone_from_sliding() {
    let on = run("slip-demo.toml", FilterMode::Joint).summary;
    assert_eq!(on.slip_distance_m, 0.0, "with the slip barrier: {on:?}");
    assert!(on.min_h_slip >= 0.0 && !on.detached && !on.diverged);
    let mut off = gecko_testkit::load("slip-demo.toml");
    off.controller.filter.slip_barrier = false;
    let off = gecko_sim::simulate(&off)
        .unwrap_or_else(|e| panic!("{e}"))
        .summary;
    assert!(
        off.slip_distance_m > 0.01,
        "without it the drone should slide: {off:?}"
    );
}

#[test]
fn without_obstacles_tracking_converges_below_a_centimetre() {
    let r = run("no-obstacle.toml", FilterMode::Joint);
    let late = r.trace.iter().filter(|t| t.t >= 15.0);
    let worst = late.map(|t| t.tracking_error()).fold(0.0, f64::max);
    assert!(worst < 0.01, "worst error after 15 s: {worst}");
    assert_eq!(r.summary.slip_distance_m, 0.0);
}

#[test]
fn the_simulation_is_deterministic() {
    let a = run("paper.toml", FilterMode::Joint);
    let b = run("paper.toml", FilterMode::Joint);
    assert_eq!(a.trace, b.trace);
}

/// A scenario flown by a pilot that flew part of another pass and restarted in place
/// ([`gecko_planner::Pilot::restart`]) gives the commands of a new pilot, tick for tick, with
/// the planner off (paper.toml) and on (switchback.toml, its plans in lockstep).
#[test]
fn a_restarted_pilot_flies_the_scenario_as_a_new_one() {
    use gecko_planner::{pilot::PlanWait, Pilot};
    use gecko_plant::Plant;
    for name in ["paper.toml", "switchback.toml"] {
        let s = gecko_testkit::load(name);
        let new_pilot = || {
            Pilot::new(
                s.controller.clone(),
                s.goal_time_s(),
                PlanWait::Deterministic,
            )
            .unwrap_or_else(|e| panic!("{e}"))
        };
        let fly = |pilot: &mut Pilot, ticks: u32| {
            let mut plant = Plant::new(s.plant, s.initial);
            (0..ticks)
                .map(|k| {
                    let cmd =
                        pilot.step(f64::from(k) * s.controller.dt_s, &plant.state().measure());
                    plant.step(cmd.thrust_n, cmd.torque_nm);
                    (cmd.thrust_n, cmd.torque_nm)
                })
                .collect::<Vec<_>>()
        };
        let fresh = fly(&mut new_pilot(), 15_000);
        let mut restarted = new_pilot();
        fly(&mut restarted, 7_000);
        restarted.restart();
        let again = fly(&mut restarted, 15_000);
        let first_difference = fresh.iter().zip(&again).position(|(a, b)| a != b);
        assert_eq!(
            first_difference, None,
            "{name}: the restarted pilot differs from tick"
        );
        if s.controller.planner.enabled {
            // The report starts again with the restart: this is the plan made after it.
            assert!(
                restarted.report().adopted >= 1,
                "{name}: no plan after the restart"
            );
        }
    }
}
