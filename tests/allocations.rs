//! The hot path allocates nothing of ours: a counting global allocator around controller
//! ticks and plant steps, after start-up.
//!
//! Clarabel's `solve()` allocates once per call (its timers, as of 0.11.1); its first solve
//! allocates more, and `JointQp::new` does that one at start-up (a warm-up). The joint QP
//! calls it only on ticks where the nominal input is not already safe; this test counts those
//! ticks and allows exactly that, none of ours.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

use gecko_control::{Controller, FilterMode};
use gecko_plant::Plant;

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

/// Runs the paper's scenario by hand, counting allocations inside `step`s only.
/// Returns (allocations in controller ticks, ticks that called Clarabel, allocations in plant steps).
fn count(mode: FilterMode) -> (u64, u64, u64) {
    let s = gecko_sim::with_filter(gecko_testkit::load("paper.toml"), mode);
    let mut controller = Controller::new(s.controller.clone()).unwrap_or_else(|e| panic!("{e}"));
    let mut plant = Plant::new(s.plant, s.initial);
    let dt = s.controller.dt_s;
    let (mut in_ticks, mut solves, mut in_plant) = (0, 0, 0);
    for k in 0..20_000u32 {
        let x = plant.state().measure();
        let before = allocations();
        let cmd = controller.step(f64::from(k) * dt, &x);
        let mid = allocations();
        let truth = plant.step(cmd.thrust_n, cmd.torque_nm);
        let after = allocations();
        in_ticks += mid - before;
        let solved = u64::from(cmd.qp_iterations > 0);
        // Exactly Clarabel's one per solve (its first, larger solve is done at start-up).
        assert_eq!(
            mid - before,
            solved,
            "tick {k}: allocations beyond Clarabel's own"
        );
        in_plant += after - mid;
        solves += solved;
        assert!(!truth.detached);
    }
    (in_ticks, solves, in_plant)
}

#[test]
fn paper_and_none_ticks_and_plant_steps_allocate_nothing() {
    for mode in [FilterMode::None, FilterMode::Paper] {
        let (ticks, solves, plant) = count(mode);
        assert_eq!((ticks, solves, plant), (0, 0, 0), "{}", mode.name());
    }
}

#[test]
fn joint_ticks_allocate_only_clarabels_one_per_solve() {
    let (ticks, solves, plant) = count(FilterMode::Joint);
    assert!(
        solves > 1000,
        "the scenario should exercise the QP ({solves} solves)"
    );
    assert_eq!(
        ticks, solves,
        "allocations in joint ticks beyond Clarabel's one per solve"
    );
    assert_eq!(plant, 0);
}

#[test]
fn pilot_ticks_with_the_planner_allocate_only_clarabels_one_per_solve() {
    // The planner plans on its own thread (and may allocate there); the ticks that ask for a
    // plan, adopt it and follow it allocate nothing of ours. The counter is per thread.
    let s = gecko_testkit::load("switchback.toml");
    assert!(s.controller.planner.enabled);
    let mut pilot = gecko_planner::Pilot::new(
        s.controller.clone(),
        s.goal_time_s(),
        gecko_planner::pilot::PlanWait::Deterministic,
    )
    .unwrap_or_else(|e| panic!("{e}"));
    let mut plant = Plant::new(s.plant, s.initial);
    let dt = s.controller.dt_s;
    let mut solves = 0;
    for k in 0..20_000u32 {
        let x = plant.state().measure();
        let before = allocations();
        let cmd = pilot.step(f64::from(k) * dt, &x);
        let solved = u64::from(cmd.qp_iterations > 0);
        assert_eq!(
            allocations() - before,
            solved,
            "tick {k}: allocations beyond Clarabel's own"
        );
        solves += solved;
        assert!(!plant.step(cmd.thrust_n, cmd.torque_nm).detached);
    }
    assert!(pilot.report().adopted >= 1, "the plan was adopted");
    assert!(solves > 0);
}
