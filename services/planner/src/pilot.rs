//! The controller with a planner beside it: the plan is made on a worker thread and handed
//! in between ticks; stalls are detected on the tick (time injected) and ask for a new plan.
//! A restart ([`Pilot::restart`]) starts the law again in place: the worker stays, and the
//! plans asked for before it are discarded by their generation, so no tick waits for one.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{self, Receiver, SyncSender, TryRecvError};
use std::sync::Arc;
use std::thread::JoinHandle;

use gecko_control::{
    Command, ControlError, Controller, ControllerCounters, ControllerParams, Reference, WallState,
};

use crate::{plan, Fallback, Plan, Start, Unreachable};

/// How a pilot waits for a plan it asked for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PlanWait {
    /// The plan is adopted exactly `adopt_after_ticks` ticks after the request; the tick
    /// waits for it if it is not ready (in-process simulation and lockstep, where ticks are
    /// simulated time: the run stays deterministic).
    Deterministic,
    /// Adopted on the first tick from `adopt_after_ticks` on at which it is ready; a tick
    /// never waits (real time).
    Never,
}

/// What the planner said about the goal (the first plan, from the start of the run) and
/// what the pilot did since.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct PilotReport {
    /// A plan was made (the planner is on).
    pub planned: bool,
    /// The first plan's verdict: `None` reachable.
    pub unreachable: Option<Unreachable>,
    /// For an unreachable goal, where the first plan takes the drone and holds it.
    pub fallback: Option<Fallback>,
    /// The first plan follows the target at its own time after the join.
    pub on_time: bool,
    /// The first plan's legs and reversals.
    pub legs: usize,
    /// See `legs`.
    pub cusps: usize,
    /// Re-plans asked for (stalls and drifts off the reference).
    pub replans: u64,
    /// Plans adopted (the first included).
    pub adopted: u64,
    /// Plans adopted later than `adopt_after_ticks` (real time only).
    pub late: u64,
}

enum Job {
    /// A plan from this start, for the pilot's generation (restarts) it was asked in.
    Plan(Start, u64),
    /// What a tick replaced, dropped on the worker (its deallocations off the tick).
    Drop(Option<Reference>, Vec<[f64; 2]>),
}

/// How the worker plans: [`plan`], or a stand-in in the tests.
type Planner = fn(&ControllerParams, Start, f64) -> Plan;

struct Worker {
    jobs: SyncSender<Job>,
    /// Plans with the generation they were asked in.
    plans: Receiver<(u64, Plan)>,
    /// The pilot's generation, one more at each restart (the pilot is its only writer): a
    /// job of an older one is skipped unplanned, a plan of an older one discarded.
    generation: Arc<AtomicU64>,
    handle: Option<JoinHandle<()>>,
}

impl Worker {
    fn spawn(
        params: ControllerParams,
        goal_time_s: f64,
        planner: Planner,
    ) -> std::io::Result<Worker> {
        let (jobs, job_rx) = mpsc::sync_channel::<Job>(4);
        let (plan_tx, plans) = mpsc::sync_channel::<(u64, Plan)>(2);
        let generation = Arc::new(AtomicU64::new(0));
        let current = Arc::clone(&generation);
        let handle = std::thread::Builder::new()
            .name("gecko-planner".into())
            .spawn(move || {
                for job in job_rx {
                    match job {
                        Job::Plan(_, g) if g < current.load(Ordering::Acquire) => {}
                        Job::Plan(start, g) => {
                            let p = planner(&params, start, goal_time_s);
                            if plan_tx.send((g, p)).is_err() {
                                break;
                            }
                        }
                        Job::Drop(r, path) => drop((r, path)),
                    }
                }
            })?;
        Ok(Worker {
            jobs,
            plans,
            generation,
            handle: Some(handle),
        })
    }

    /// Hands what a tick replaced to the worker, to be freed there (here if its queue is full).
    fn discard(&self, reference: Option<Reference>, path: Vec<[f64; 2]>) {
        let _ = self.jobs.try_send(Job::Drop(reference, path));
    }
}

impl Drop for Worker {
    fn drop(&mut self) {
        // Closing the job channel ends the thread after the plan it may be making. Only a
        // pilot that is dropped waits for it, never a tick (a restart keeps the worker).
        let (closed, _) = mpsc::sync_channel(0);
        self.jobs = closed;
        if let Some(h) = self.handle.take() {
            let _ = h.join();
        }
    }
}

/// Why a pilot could not be built.
#[derive(Debug, thiserror::Error)]
pub enum PilotError {
    /// The controller.
    #[error(transparent)]
    Control(#[from] ControlError),
    /// The planner's thread could not start.
    #[error("cannot start the planner thread: {0}")]
    Thread(#[from] std::io::Error),
}

/// Speed below which the drone counts as at rest [m/s].
const AT_REST_M_S: f64 = 0.02;
/// Near the goal or the reference within this, the drone is where it should be \[m\].
const NEAR_M: f64 = 0.05;

/// The controller, following the planner's reference when `[planner] enabled`.
pub struct Pilot {
    controller: Controller,
    worker: Option<Worker>,
    wait: PlanWait,
    goal_time_s: f64,
    goal: [f64; 2],
    tick: u64,
    /// The tick at which the plan asked for is due.
    due: Option<u64>,
    rest_s: f64,
    off_s: f64,
    last_request_t: f64,
    report: PilotReport,
}

impl std::fmt::Debug for Pilot {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Pilot")
            .field("planner", &self.worker.is_some())
            .field("report", &self.report)
            .finish_non_exhaustive()
    }
}

impl Pilot {
    /// The controller for `params`; the goal is the target at `goal_time_s` (trajectory
    /// clock). With the planner on, a worker thread plans; the first plan is asked for on the
    /// first tick (during the start-up press) from where the drone is.
    pub fn new(
        params: ControllerParams,
        goal_time_s: f64,
        wait: PlanWait,
    ) -> Result<Pilot, PilotError> {
        Pilot::with_planner(params, goal_time_s, wait, plan)
    }

    fn with_planner(
        params: ControllerParams,
        goal_time_s: f64,
        wait: PlanWait,
        planner: Planner,
    ) -> Result<Pilot, PilotError> {
        let on = params.planner.enabled;
        let goal_p = Reference::follow(params.trajectory, goal_time_s)
            .target(goal_time_s)
            .p;
        let worker = if on {
            Some(Worker::spawn(params.clone(), goal_time_s, planner)?)
        } else {
            None
        };
        let mut controller = Controller::new(params)?;
        if !on {
            // The target as it is, held at the goal after the goal time (a run may go on
            // past it until the goal is reached).
            let follow =
                Reference::follow(controller.params().trajectory, goal_time_s).forward_only();
            controller.set_reference(Some(follow));
        }
        Ok(Pilot {
            controller,
            worker,
            wait,
            goal_time_s,
            goal: [goal_p.x, goal_p.y],
            tick: 0,
            due: None,
            rest_s: 0.0,
            off_s: 0.0,
            last_request_t: f64::NEG_INFINITY,
            report: PilotReport {
                planned: on,
                on_time: true,
                ..PilotReport::default()
            },
        })
    }

    /// Starts again from the first tick, as a new pilot would (a plant that restarted, time
    /// that went back), without waiting for anything and allocating nothing of ours: the
    /// controller restarts in place, the plan being made is left to finish on the worker and
    /// discarded with every older one, and the first tick asks for a new plan. The report
    /// starts again; the controller's counters go on.
    pub fn restart(&mut self) {
        self.controller.restart();
        self.tick = 0;
        self.due = None;
        self.rest_s = 0.0;
        self.off_s = 0.0;
        self.last_request_t = f64::NEG_INFINITY;
        self.report = PilotReport {
            planned: self.report.planned,
            on_time: true,
            ..PilotReport::default()
        };
        if let Some(w) = &self.worker {
            w.generation.fetch_add(1, Ordering::Release);
            // The raw target until the new plan is adopted, as at the start.
            let old = self.controller.set_reference(None);
            w.discard(old, Vec::new());
        }
    }

    /// The controller.
    pub fn controller(&self) -> &Controller {
        &self.controller
    }

    /// The controller's counters.
    pub fn counters(&self) -> ControllerCounters {
        self.controller.counters()
    }

    /// What the planner said and the pilot did.
    pub fn report(&self) -> PilotReport {
        self.report
    }

    /// The goal [y, z].
    pub fn goal(&self) -> [f64; 2] {
        self.goal
    }

    /// The goal time (trajectory clock) \[s\].
    pub fn goal_time_s(&self) -> f64 {
        self.goal_time_s
    }

    /// The failsafe hold ([`Controller::hold_command`]).
    pub fn hold_command(&self, x: &WallState) -> Command {
        self.controller.hold_command(x)
    }

    /// One tick at run time `t` \[s\] from the measured state.
    pub fn step(&mut self, t: f64, x: &WallState) -> Command {
        self.tick += 1;
        let dt = self.controller.params().dt_s;
        if self.worker.is_some() {
            if self.tick == 1 {
                self.request(t, x);
            }
            self.adopt();
        }
        let cmd = self.controller.step(t, x);
        if self.worker.is_some() && !cmd.pressing && self.due.is_none() {
            let p = [x.y, x.z];
            let dist = |q: [f64; 2]| (p[0] - q[0]).hypot(p[1] - q[1]);
            let off = dist(cmd.reference);
            let stalled = x.speed().abs() < AT_REST_M_S && dist(self.goal) > NEAR_M && off > NEAR_M;
            self.rest_s = if stalled { self.rest_s + dt } else { 0.0 };
            let params = &self.controller.params().planner;
            self.off_s = if off > params.off_reference_m {
                self.off_s + dt
            } else {
                0.0
            };
            let stall = params.stall_s;
            if (self.rest_s >= stall || self.off_s >= stall)
                && t - self.last_request_t >= 2.0 * stall
            {
                tracing::info!(
                    t_s = t,
                    rest_s = self.rest_s,
                    off_m = off,
                    "stalled or off the reference: re-plan"
                );
                self.report.replans += 1;
                self.request(t, x);
                self.rest_s = 0.0;
                self.off_s = 0.0;
            }
        }
        cmd
    }

    fn request(&mut self, t: f64, x: &WallState) {
        let Some(w) = &self.worker else { return };
        let start = Start {
            position: [x.y, x.z],
            t: (t - self.controller.params().startup_press_s).max(0.0),
        };
        let generation = w.generation.load(Ordering::Acquire);
        if w.jobs.try_send(Job::Plan(start, generation)).is_ok() {
            self.due =
                Some(self.tick + u64::from(self.controller.params().planner.adopt_after_ticks));
            self.last_request_t = t;
        }
    }

    fn adopt(&mut self) {
        let (Some(due), Some(w)) = (self.due, &self.worker) else {
            return;
        };
        if self.tick < due {
            return;
        }
        let got = loop {
            let received = match self.wait {
                // Polled, not a blocking recv: a blocking receive registers this thread with
                // the channel, which allocates; the tick allocates nothing of ours.
                PlanWait::Deterministic => match w.plans.try_recv() {
                    Err(TryRecvError::Empty) => {
                        std::thread::yield_now();
                        continue;
                    }
                    other => other,
                },
                PlanWait::Never => match w.plans.try_recv() {
                    Err(TryRecvError::Empty) => return,
                    other => other,
                },
            };
            match received {
                // A plan asked for before a restart: freed on the worker, and on to the next.
                Ok((g, stale)) if g != w.generation.load(Ordering::Acquire) => {
                    w.discard(Some(stale.reference), stale.path)
                }
                Ok((_, p)) => break Some(p),
                Err(_) => break None,
            }
        };
        self.due = None;
        let Some(plan) = got else {
            tracing::error!("the planner thread is gone: following the target");
            self.worker = None;
            return;
        };
        if self.tick > due {
            self.report.late += 1;
        }
        if self.report.adopted == 0 {
            self.report.unreachable = plan.unreachable;
            self.report.fallback = plan.fallback;
            self.report.on_time = plan.on_time;
            self.report.legs = plan.legs;
            self.report.cusps = plan.cusps;
        }
        self.report.adopted += 1;
        let mut plan = plan;
        let path = std::mem::take(&mut plan.path);
        let old = self.controller.set_reference(Some(plan.reference));
        if let Some(w) = &self.worker {
            w.discard(old, path);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn params() -> ControllerParams {
        let mut p = ControllerParams::paper_corrected();
        p.planner.enabled = true;
        p
    }

    /// Steps the pilot from `t0` for `ticks` ticks with the state `x`; returns the tick
    /// (counted from `t0`) of the first re-plan, if any.
    fn first_replan(pilot: &mut Pilot, t0: f64, ticks: u32, x: &WallState) -> Option<u32> {
        let dt = pilot.controller().params().dt_s;
        let before = pilot.report().replans;
        for k in 0..ticks {
            pilot.step(t0 + f64::from(k) * dt, x);
            if pilot.report().replans > before {
                return Some(k);
            }
        }
        None
    }

    #[test]
    fn the_first_plan_is_adopted_after_the_fixed_delay_during_the_press() {
        let mut pilot =
            Pilot::new(params(), 19.0, PlanWait::Deterministic).unwrap_or_else(|e| panic!("{e}"));
        let x = WallState::default();
        let delay = pilot.controller().params().planner.adopt_after_ticks;
        for k in 0..delay {
            pilot.step(f64::from(k) * 1e-3, &x);
            assert_eq!(pilot.report().adopted, 0, "tick {k}");
        }
        pilot.step(f64::from(delay) * 1e-3, &x);
        assert_eq!(pilot.report().adopted, 1);
        assert!(pilot.report().unreachable.is_none() && pilot.report().legs >= 1);
        assert!(pilot.controller().reference().is_some());
    }

    #[test]
    fn a_drone_at_rest_off_its_reference_re_plans_after_stall_s_and_not_before() {
        let mut pilot =
            Pilot::new(params(), 19.0, PlanWait::Deterministic).unwrap_or_else(|e| panic!("{e}"));
        let stall_ticks = (pilot.controller().params().planner.stall_s / 1e-3).round() as u32;
        // Pressed and planned, at rest at the start (on the reference: no stall).
        let at_start = WallState {
            gamma: 0.3,
            ..WallState::default()
        };
        assert_eq!(first_replan(&mut pilot, 0.0, 1000, &at_start), None);
        // Stuck 0.6 m to the side of where the reference goes, at rest: the filter holds it.
        let stuck = WallState {
            y: 0.6,
            z: 0.6,
            gamma: 0.3,
            ..WallState::default()
        };
        let k = first_replan(&mut pilot, 1.0, 3 * stall_ticks, &stuck);
        let k = k.unwrap_or_else(|| panic!("no re-plan in {} ticks", 3 * stall_ticks));
        assert!(
            (stall_ticks - 1..=stall_ticks + 1).contains(&k),
            "re-planned at tick {k}, stall is {stall_ticks}"
        );
        // The new plan starts where the drone is.
        let delay = pilot.controller().params().planner.adopt_after_ticks;
        let t = 1.0 + f64::from(k + 1) * 1e-3;
        for j in 0..=delay {
            pilot.step(t + f64::from(j) * 1e-3, &stuck);
        }
        assert_eq!(pilot.report().adopted, 2);
        let r = pilot
            .controller()
            .reference()
            .unwrap_or_else(|| panic!("no reference"));
        let here = r.sample(t + f64::from(delay) * 1e-3 - 1.0).target.p;
        assert!(
            (here.x - 0.6).abs() < 0.06 && (here.y - 0.6).abs() < 0.06,
            "new reference starts at {here:?}"
        );
        // A moving drone does not stall.
        let moving = WallState {
            y: 0.6,
            z: 0.6,
            z_dot: 0.2,
            gamma: 0.3,
            ..WallState::default()
        };
        let rest = first_replan(&mut pilot, 10.0, 3 * stall_ticks / 2, &moving);
        assert!(rest.is_none() || rest >= Some(stall_ticks - 1), "{rest:?}");
    }

    #[test]
    fn without_the_planner_the_target_is_held_at_the_goal_after_the_goal_time() {
        let mut p = params();
        p.planner.enabled = false;
        let mut pilot =
            Pilot::new(p, 5.0, PlanWait::Deterministic).unwrap_or_else(|e| panic!("{e}"));
        let x = WallState {
            gamma: 0.3,
            ..WallState::default()
        };
        let a = pilot.step(1.0 + 5.0, &x).reference;
        let b = pilot.step(1.0 + 9.0, &x).reference;
        assert_eq!(a, b);
        assert_eq!(pilot.report().adopted, 0);
    }

    /// Set while the gated planner is inside a plan; it plans only once `OPEN` is set.
    static STARTED: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);
    static OPEN: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);

    /// [`plan`], held at its start until the test opens the gate: a plan as slow as the
    /// test wants.
    fn gated_plan(params: &ControllerParams, start: Start, goal_time_s: f64) -> Plan {
        STARTED.store(true, Ordering::SeqCst);
        while !OPEN.load(Ordering::SeqCst) {
            std::thread::sleep(std::time::Duration::from_millis(1));
        }
        plan(params, start, goal_time_s)
    }

    #[test]
    fn a_restart_waits_for_no_plan_and_the_plans_asked_before_it_are_discarded() {
        let mut pilot = Pilot::with_planner(params(), 19.0, PlanWait::Never, gated_plan)
            .unwrap_or_else(|e| panic!("{e}"));
        let start = WallState {
            gamma: 0.3,
            ..WallState::default()
        };
        pilot.step(0.0, &start);
        let t0 = std::time::Instant::now();
        while !STARTED.load(Ordering::SeqCst) {
            assert!(t0.elapsed().as_secs() < 30, "the planner never started");
            std::thread::sleep(std::time::Duration::from_millis(1));
        }
        // The worker is inside the first plan and stays there until the gate opens: if a
        // restart or a tick waited for it, the ticks below would never end.
        let moved = WallState {
            y: 0.6,
            z: 0.6,
            gamma: 0.3,
            ..WallState::default()
        };
        let (done_tx, done_rx) = mpsc::channel();
        let ticking = std::thread::spawn(move || {
            pilot.restart();
            for k in 0..500 {
                pilot.step(f64::from(k) * 1e-3, &moved);
            }
            let _ = done_tx.send(());
            pilot
        });
        let finished = done_rx.recv_timeout(std::time::Duration::from_secs(30));
        OPEN.store(true, Ordering::SeqCst);
        assert!(finished.is_ok(), "a tick waited for the plan in progress");
        let mut pilot = ticking
            .join()
            .unwrap_or_else(|_| panic!("the ticking thread"));
        assert_eq!(
            pilot.report().adopted,
            0,
            "nothing adopted while the planner was busy"
        );
        // The plan asked for before the restart comes back first and is discarded; the one
        // asked for after it, from where the drone is now, is adopted.
        let mut k = 500;
        while pilot.report().adopted == 0 {
            assert!(k < 600_000, "the new plan never came");
            pilot.step(f64::from(k) * 1e-3, &moved);
            k += 1;
            std::thread::yield_now();
        }
        assert_eq!(pilot.report().adopted, 1);
        let r = pilot
            .controller()
            .reference()
            .unwrap_or_else(|| panic!("no reference"));
        let t_req = -pilot.controller().params().startup_press_s;
        let first = r.sample(t_req.max(0.0)).target.p;
        assert!(
            (first.x - 0.6).abs() < 0.06 && (first.y - 0.6).abs() < 0.06,
            "the adopted plan starts at {first:?}, not where the drone was after the restart"
        );
    }

    #[test]
    fn a_restart_in_lockstep_adopts_the_new_plan_after_the_fixed_delay() {
        let mut pilot =
            Pilot::new(params(), 19.0, PlanWait::Deterministic).unwrap_or_else(|e| panic!("{e}"));
        let x = WallState {
            gamma: 0.3,
            ..WallState::default()
        };
        let delay = pilot.controller().params().planner.adopt_after_ticks;
        // A plan asked for and not yet adopted when the restart comes.
        for k in 0..delay / 2 {
            pilot.step(f64::from(k) * 1e-3, &x);
        }
        pilot.restart();
        assert!(
            pilot.controller().reference().is_none(),
            "the raw target until a plan"
        );
        for k in 0..delay {
            pilot.step(f64::from(k) * 1e-3, &x);
            assert_eq!(pilot.report().adopted, 0, "tick {k}");
        }
        pilot.step(f64::from(delay) * 1e-3, &x);
        assert_eq!(pilot.report().adopted, 1);
        assert_eq!(pilot.report().late, 0);
    }
}
