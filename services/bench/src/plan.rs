//! `gecko bench plan`: one plan (gecko-planner) from the drone at rest at (0, 0) to the paper's
//! target at 19 s, over the paper's single obstacle, then over a facade of 100 and of 1000
//! obstacles (issue 13: one plan over 1000 obstacles in under 5 ms).
//!
//! The facade is the paper's scenario plus a grid of windows (one column of them across the
//! paper's path, so the plan has to detour) and random clutter, all from a fixed seed over a
//! 20 m x 30 m wall, none within [`KEEP_CLEAR_M`] of the start or of the goal. Each plan is
//! timed whole with CLOCK_MONOTONIC, N plans per row or as many as fit in the row's time
//! budget (a slow planner must not make the benchmark take hours); the rows also say how many
//! plans reached the goal and how many legs they have, so that the figure is a real plan's.

use std::time::Instant;

use gecko_control::{ControllerParams, Obstacle};
use gecko_planner::{Plan, Start};

use crate::{row, Report};

/// The goal is the target at this trajectory time \[s\].
pub const GOAL_TIME_S: f64 = 19.0;
/// The plans start here [y, z] \[m\], at trajectory time 0.
pub const START: [f64; 2] = [0.0, 0.0];
/// The facade's seed.
pub const SEED: u64 = 0x6765_636b_6f31_3300;
/// No obstacle's edge comes nearer the start or the goal than this \[m\].
pub const KEEP_CLEAR_M: f64 = 0.5;
/// The wall: y in [-10, 10], z in [-5, 25] \[m\].
pub const WALL: ([f64; 2], [f64; 2]) = ([-10.0, -5.0], [10.0, 25.0]);
/// Plans per row at most.
pub const MAX_PLANS: usize = 200;

/// Window grid: pitch [y, z] \[m\], the first window's centre, and its radius \[m\]. One column
/// is at y = 0.2, on the paper's path (which climbs at y = 0.2 after 6 s), with a window at
/// z = 2 between the paper obstacle and the goal.
const WINDOW_PITCH: [f64; 2] = [1.6, 2.0];
const WINDOW_FIRST: [f64; 2] = [-9.4, -4.0];
const WINDOW_RADIUS_M: f64 = 0.3;
/// Clutter radii \[m\].
const CLUTTER_RADIUS_M: (f64, f64) = (0.15, 0.4);

/// xorshift64* (Vigna): deterministic, no dependency.
struct XorShift(u64);

impl XorShift {
    fn next(&mut self) -> u64 {
        let mut x = self.0;
        x ^= x >> 12;
        x ^= x << 25;
        x ^= x >> 27;
        self.0 = x;
        x.wrapping_mul(0x2545_f491_4f6c_dd1d)
    }

    /// Uniform in [lo, hi).
    fn range(&mut self, lo: f64, hi: f64) -> f64 {
        let u = (self.next() >> 11) as f64 / (1u64 << 53) as f64;
        lo + u * (hi - lo)
    }
}

/// The paper's scenario with the planner on.
pub fn paper() -> ControllerParams {
    let mut p = ControllerParams::paper_corrected();
    p.planner.enabled = true;
    p
}

/// The goal of [`paper`]'s plans [y, z] \[m\].
pub fn goal(params: &ControllerParams) -> [f64; 2] {
    let s = params.trajectory.sample(GOAL_TIME_S);
    [s.p.x, s.p.y]
}

/// The paper's scenario with `count` obstacles in all (at least the paper's one): the
/// paper's, then the windows nearest the path first, then random clutter.
pub fn facade(count: usize) -> ControllerParams {
    let mut p = paper();
    let goal = goal(&p);
    let clear = |o: &Obstacle| {
        [START, goal]
            .iter()
            .all(|q| (o.centre[0] - q[0]).hypot(o.centre[1] - q[1]) - o.radius_m >= KEEP_CLEAR_M)
    };
    let (lo, hi) = WALL;
    let mut windows = Vec::new();
    for i in 0.. {
        let y = WINDOW_FIRST[0] + i as f64 * WINDOW_PITCH[0];
        if y > hi[0] {
            break;
        }
        for j in 0.. {
            let z = WINDOW_FIRST[1] + j as f64 * WINDOW_PITCH[1];
            if z > hi[1] {
                break;
            }
            let o = Obstacle {
                centre: [y, z],
                radius_m: WINDOW_RADIUS_M,
            };
            if clear(&o) {
                windows.push(o);
            }
        }
    }
    // Nearest the middle of the path first, so that every count has the ones in the way.
    let mid = [0.5 * (START[0] + goal[0]), 0.5 * (START[1] + goal[1])];
    let d = |o: &Obstacle| (o.centre[0] - mid[0]).hypot(o.centre[1] - mid[1]);
    windows.sort_by(|a, b| d(a).total_cmp(&d(b)));
    p.obstacles.extend(windows);
    p.obstacles.truncate(count.max(1));
    let mut rng = XorShift(SEED);
    while p.obstacles.len() < count {
        let o = Obstacle {
            centre: [rng.range(lo[0], hi[0]), rng.range(lo[1], hi[1])],
            radius_m: rng.range(CLUTTER_RADIUS_M.0, CLUTTER_RADIUS_M.1),
        };
        if clear(&o) {
            p.obstacles.push(o);
        }
    }
    p
}

/// Times `plans` plans of `params` from [`START`], or as many as fit in `budget_s` (at least
/// one); the row has the obstacles, how many plans reached the goal, and the last plan's legs,
/// cusps, length and whether it is on time as extras. Returns the row, the last plan and how
/// many plans reached the goal.
pub fn time(
    name: &str,
    params: &ControllerParams,
    plans: usize,
    budget_s: f64,
) -> (crate::Row, Plan, usize) {
    let start = Start {
        position: START,
        t: 0.0,
    };
    let mut samples = Vec::with_capacity(plans);
    let mut reachable = 0usize;
    let mut last = None;
    let began = Instant::now();
    for _ in 0..plans.max(1) {
        if last.is_some() && began.elapsed().as_secs_f64() >= budget_s {
            break;
        }
        let t0 = Instant::now();
        let plan = std::hint::black_box(gecko_planner::plan(
            std::hint::black_box(params),
            start,
            GOAL_TIME_S,
        ));
        samples.push(u64::try_from(t0.elapsed().as_nanos()).unwrap_or(u64::MAX));
        reachable += usize::from(plan.reachable());
        last = Some(plan);
    }
    let mut r = row(name, samples);
    let plan = last.unwrap_or_else(|| gecko_planner::plan(params, start, GOAL_TIME_S));
    r.extra = vec![
        ("obstacles".into(), params.obstacles.len() as f64),
        ("reachable".into(), reachable as f64),
        ("legs".into(), plan.legs as f64),
        ("cusps".into(), plan.cusps as f64),
        ("length [m]".into(), (plan.length_m * 100.0).round() / 100.0),
        ("on time".into(), f64::from(u8::from(plan.on_time))),
    ];
    (r, plan, reachable)
}

/// Runs the plan benchmark, `n` plans per row (at most [`MAX_PLANS`]), a row stopping early
/// once it has spent `budget_s` (at least one plan). Never fails: an unreachable goal shows
/// in the rows and the notes.
pub fn run(n: usize, budget_s: f64) -> Report {
    let plans = n.clamp(1, MAX_PLANS);
    let mut report = Report::new("plan");
    report
        .settings
        .push(("plans per row".into(), plans.to_string()));
    report
        .settings
        .push(("budget per row [s]".into(), budget_s.to_string()));
    report.settings.push(("seed".into(), format!("{SEED:#x}")));
    report
        .settings
        .push(("goal time [s]".into(), GOAL_TIME_S.to_string()));
    let cases = [
        ("plan, paper scenario (1 obstacle)", paper()),
        ("plan, 100 obstacles", facade(100)),
        ("plan, facade (1000 obstacles)", facade(1000)),
    ];
    let mut all_reachable = true;
    for (name, params) in &cases {
        let (r, plan, reachable) = time(name, params, plans, budget_s);
        if reachable < r.n as usize {
            all_reachable = false;
            report.notes.push(format!(
                "{name}: only {reachable} of {} plans reached the goal (last: {}).",
                r.n,
                plan.unreachable.map_or("reachable", |u| u.reason())
            ));
        }
        report.rows.push(r);
    }
    report.ratios_to("plan, paper scenario (1 obstacle)");
    let goal = goal(&cases[0].1);
    let (lo, hi) = WALL;
    report.notes.push(format!(
        "One plan = gecko_planner::plan from rest at ({}, {}) at t = 0 to the target at \
         {GOAL_TIME_S} s, ({:.2}, {:.2}); planner defaults (cell {} m). Facade: the paper \
         obstacle, a {} x {} m grid of r {WINDOW_RADIUS_M} m windows (one on the path at \
         z = 2) and clutter of r {} to {} m from xorshift64* seed {SEED:#x} over y in [{}, {}], \
         z in [{}, {}] m, no edge within {KEEP_CLEAR_M} m of the start or the goal. \
         Every plan reached the goal: {all_reachable}.",
        START[0],
        START[1],
        goal[0],
        goal[1],
        cases[0].1.planner.resolution_m,
        WINDOW_PITCH[0],
        WINDOW_PITCH[1],
        CLUTTER_RADIUS_M.0,
        CLUTTER_RADIUS_M.1,
        lo[0],
        hi[0],
        lo[1],
        hi[1],
    ));
    if let Some(f) = report.rows.last() {
        report.notes.push(format!(
            "Issue 13 target: one plan over 1000 obstacles under 5 ms; here p50 {:.1} ms, \
             p99 {:.1} ms ({}).",
            f.p50_us / 1e3,
            f.p99_us / 1e3,
            if f.p99_us < 5e3 { "met" } else { "not met" }
        ));
    }
    report
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_facade_is_deterministic_on_the_wall_and_clear_of_start_and_goal() {
        let f = facade(1000);
        assert_eq!(f.obstacles.len(), 1000);
        assert_eq!(f.obstacles[0], paper().obstacles[0]);
        assert_eq!(f.obstacles, facade(1000).obstacles);
        assert_eq!(facade(100).obstacles[..], f.obstacles[..100]);
        let goal = goal(&f);
        let (lo, hi) = WALL;
        for o in &f.obstacles[1..] {
            for k in 0..2 {
                assert!((lo[k]..=hi[k]).contains(&o.centre[k]), "{o:?}");
            }
            assert!((0.15..=0.4).contains(&o.radius_m), "{o:?}");
            for q in [START, goal] {
                let d = (o.centre[0] - q[0]).hypot(o.centre[1] - q[1]) - o.radius_m;
                assert!(d >= KEEP_CLEAR_M, "{o:?} near {q:?}");
            }
        }
        // A window sits on the paper's path between its obstacle and the goal.
        assert!(f.obstacles.iter().any(|o| o.centre[1] > 1.6
            && o.centre[1] < goal[1] - 0.5
            && (o.centre[0] - goal[0]).abs() < o.radius_m));
    }

    #[test]
    fn a_facade_plan_reaches_the_goal() {
        let (r, plan, reachable) = time("facade", &facade(1000), 1, 0.0);
        assert_eq!((r.n, reachable), (1, 1), "{:?}", plan.unreachable);
        assert!(plan.legs >= 1);
    }
}
