//! The culled joint filter (only the obstacles that can bind enter the QP) against the full one
//! (every obstacle's row, every tick), over whole simulated runs: the paper's scenario, the
//! facade (the paper's plus 999 far windows) and sweep scenarios.

use gecko_config::Scenario;
use std::sync::atomic::{AtomicUsize, Ordering};

use gecko_control::{Command, FilterMode, FilterStatus};
use gecko_planner::pilot::PlanWait;
use gecko_planner::Pilot;
use gecko_sim::{SimRun, TraceRow};
use gecko_sweep::classify;

/// Largest gap in any command (thrust [N], body torque [N m]) accepted between the culled and
/// the full filter on the same state. The two QPs have the same solution, and where every
/// obstacle is within reach they are the same problem (the same answer to the bit). Where one
/// is not, the culled QP has fewer rows and Clarabel stops at another point within its
/// tolerance: a duality gap of 1e-8 relative to a cost of order w_a (a - a0)^2 ~ 3e4 is 3e-4,
/// which leaves a within sqrt(3e-4 / w_a) = 1e-4 m/s^2 of the optimum (1e-4 N of thrust) and
/// tau_beta~ (weight 1) within 0.02 rad/s^2 (J1 x 0.02 = 2e-4 N m). Measured on these runs: at
/// most 8.3e-6 (the test's output; docs/joint-filter.md).
const COMMAND_TOL: f64 = 1e-4;

/// Comparisons cut short by a solver fallback on one form alone.
static CUT: AtomicUsize = AtomicUsize::new(0);

fn with_cull(mut s: Scenario, cull: bool) -> Scenario {
    s.controller.filter.joint_cull = cull;
    s
}

fn simulate(s: &Scenario) -> SimRun {
    gecko_sim::simulate(s).unwrap_or_else(|e| panic!("{}: {e}", s.name))
}

fn cmd_gap(x: &Command, y: &Command) -> f64 {
    let mut worst = (x.thrust_n - y.thrust_n).abs();
    for k in 0..3 {
        worst = worst.max((x.torque_nm[k] - y.torque_nm[k]).abs());
    }
    worst
}

/// The largest gap between two runs' commands, tick by tick, over their common length.
fn command_gap(a: &[TraceRow], b: &[TraceRow]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| cmd_gap(&x.cmd, &y.cmd))
        .fold(0.0, f64::max)
}

/// A whole run of `s` with the full filter, and a culled controller stepped beside it on the
/// same states (its own last thrust, its own planner if any): the largest command gap, tick by
/// tick; the statuses must agree on every tick. Then a whole run culled: its gap to the full
/// run (closed loop, so a difference can grow), and the two runs must end the same way.
fn compare(s: &Scenario) -> (f64, f64) {
    let full = simulate(&with_cull(s.clone(), false));
    let culled_params = with_cull(s.clone(), true);
    let mut shadow = Pilot::new(
        culled_params.controller.clone(),
        s.goal_time_s(),
        PlanWait::Deterministic,
    )
    .unwrap_or_else(|e| panic!("{e}"));
    let mut gap = 0.0f64;
    let mut cut = None;
    for row in &full.trace {
        let cmd = shadow.step(row.t, &row.state.measure());
        // Clarabel can stop without an accepted answer on one form of the QP and not on the
        // other (the tick falls back to the cascade): the solver failing, not two solutions.
        // The controllers' last thrusts differ from there on, so the comparison stops.
        let fallback = FilterStatus::SolverFallback;
        if (cmd.status == fallback) != (row.cmd.status == fallback) {
            cut = Some((row.t, row.cmd.status == fallback));
            break;
        }
        assert_eq!(cmd.status, row.cmd.status, "{} at t = {}", s.name, row.t);
        gap = gap.max(cmd_gap(&cmd, &row.cmd));
    }
    if let Some((t, full_failed)) = cut {
        let which = if full_failed { "full" } else { "culled" };
        eprintln!(
            "{}: Clarabel fell back on the {which} QP alone at t = {t}; compared up to there",
            s.name
        );
        CUT.fetch_add(1, Ordering::Relaxed);
    }
    let culled = simulate(&culled_params);
    let run_gap = command_gap(&culled.trace, &full.trace);
    eprintln!(
        "{}: {} obstacles, {} ticks: same state {gap:.3e}, whole runs {run_gap:.3e}",
        s.name,
        s.controller.obstacles.len(),
        full.trace.len(),
    );
    let (a, b) = (classify(&culled.summary), classify(&full.summary));
    // After a fallback on one form alone the runs are no longer the same problem's.
    if cut.is_none() {
        assert_eq!(a.class, b.class, "{}: the two runs end differently", s.name);
    }
    (gap, run_gap)
}

#[test]
fn the_culled_filter_gives_the_full_filters_commands_on_the_papers_scenario() {
    let s = gecko_testkit::load("paper.toml");
    assert_eq!(s.controller.filter.mode, FilterMode::Joint);
    // One obstacle, always within reach: the same problem every tick.
    assert_eq!(compare(&s), (0.0, 0.0));
}

#[test]
fn the_facade_runs_the_papers_trace_to_the_bit_and_the_full_filter_agrees_until_its_solver_fails() {
    let facade = gecko_testkit::load("facade.toml");
    assert_eq!(facade.controller.obstacles.len(), 1000);
    let paper = simulate(&gecko_testkit::load("paper.toml"));
    let culled = simulate(&facade);
    // The windows never come within the culling distance: the same rows, the same solver
    // size, the same commands to the bit.
    assert_eq!(paper.trace.len(), culled.trace.len());
    for (p, f) in paper.trace.iter().zip(&culled.trace) {
        assert_eq!(p.cmd, f.cmd, "t = {}", p.t);
        assert_eq!(p.state, f.state, "t = {}", p.t);
    }
    // The full QP (1006 rows) is where Clarabel stops without an accepted answer: at
    // t = 1.005 s, and the full run then leans on slack and misses the goal; the same-state
    // comparison runs up to there.
    let (gap, _) = compare(&facade);
    assert!(gap <= COMMAND_TOL, "{gap:e}");
}

#[test]
fn the_culled_filter_gives_the_full_filters_commands_on_20_sweep_scenarios() {
    let base = gecko_testkit::load("paper.toml");
    let ranges = gecko_sweep::Ranges::defaults().unwrap_or_else(|e| panic!("{e}"));
    let (mut worst, mut identical) = (0.0f64, 0);
    for seed in gecko_sweep::seeds(16, 20) {
        let (s, _) = gecko_sweep::scenario_for(&base, &ranges, seed, FilterMode::Joint);
        let (gap, run_gap) = compare(&s);
        worst = worst.max(gap);
        identical += usize::from(run_gap == 0.0);
    }
    eprintln!("20 sweep scenarios: largest gap on the same state {worst:.3e}; {identical} whole runs identical");
    assert!(worst <= COMMAND_TOL, "gap {worst:e}");
    // Most scenarios keep every obstacle within reach all the way.
    assert!(identical >= 15, "only {identical} of 20 runs identical");
    let cut = CUT.load(Ordering::Relaxed);
    assert!(cut <= 2, "{cut} comparisons cut short by a solver fallback");
}

#[test]
fn the_culled_filter_gives_the_full_filters_commands_between_walls_of_obstacles() {
    let (gap, _) = compare(&gecko_testkit::walled_in());
    assert!(gap <= COMMAND_TOL, "gap {gap:e}");
}
