//! `gecko sweep`: a randomised safety campaign. N scenarios are drawn from documented
//! [`ranges`] (obstacles, friction, desired pitch, target shape and speed, start heading and
//! pitch), each from its own seed, run with the in-process simulation
//! ([`gecko_sim::simulate`]) in parallel, classified from the plant's truth (safety) and the
//! planner's verdict and the run's end (the goal reachable, reached or stalled short of it),
//! and written as `sweep.json` (counts, rates, reached of reachable, the worst case of each
//! failure with the command that reruns it alone), `scenarios.csv` (a row per scenario) and
//! `failures.png`.
//!
//! A scenario is a pure function of (base config, ranges, its seed): [`rng::scenario_seed`]
//! gives the seed of scenario `i` of a sweep, and `gecko sweep --only SEED` reruns one.
//!
//! A campaign too large for one machine runs as N [`shard`]s (`gecko sweep --shard K/N`, each
//! running scenarios K, K+N, ...) whose outputs `gecko sweep merge` combines into those of the
//! unsharded run.

pub mod output;
pub mod plot;
pub mod ranges;
pub mod rng;
pub mod scenario;
pub mod shard;

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::mpsc;

use gecko_config::Scenario;
use gecko_control::FilterMode;
use gecko_sim::Summary;
use serde::Serialize;

pub use ranges::{Ranges, RangesError};
pub use scenario::{generate, Drawn};

/// Why a sweep could not run.
#[derive(Debug, thiserror::Error)]
pub enum SweepError {
    /// A scenario's controller could not be built.
    #[error("scenario seed {seed}: {source}")]
    Sim {
        /// The scenario's seed.
        seed: u64,
        /// The simulation's error.
        source: gecko_sim::SimError,
    },
    /// A worker thread panicked.
    #[error("a sweep worker thread panicked")]
    Worker,
    /// An output could not be written.
    #[error("cannot write {file}: {source}")]
    Write {
        /// The file.
        file: std::path::PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// The plot could not be drawn.
    #[error(transparent)]
    Plot(#[from] gecko_sim::plot::PlotError),
}

/// The primary class of an outcome: the first that applies, in this order.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Class {
    /// The run diverged (non-finite, too fast, pitch at 90 deg, ...).
    Diverged,
    /// The drone left the wall.
    Detached,
    /// h_obst < -1e-6 in the plant's truth.
    ObstacleViolation,
    /// The wheels slid (slide distance > 0 in the plant's truth).
    Slide,
    /// Safe, but the joint QP relaxed a barrier row (slack) on some tick.
    SlackUsed,
    /// Safe; the planner found no collision-free, grip-feasible path to the goal
    /// ([`Summary::reachable`]), so it cannot be reached.
    Unreachable,
    /// Safe and reachable, but at the end of the run the drone is not at the goal
    /// ([`Summary::goal_reached`]): it stalled or ran out of time.
    Stalled,
    /// Safe and the goal reached.
    Safe,
}

impl Class {
    /// Every class, in priority order.
    pub const ALL: [Class; 8] = [
        Class::Diverged,
        Class::Detached,
        Class::ObstacleViolation,
        Class::Slide,
        Class::SlackUsed,
        Class::Unreachable,
        Class::Stalled,
        Class::Safe,
    ];

    /// The name in the CSV and `sweep.json`.
    pub fn name(self) -> &'static str {
        match self {
            Class::Diverged => "diverged",
            Class::Detached => "detached",
            Class::ObstacleViolation => "obstacle_violation",
            Class::Slide => "slide",
            Class::SlackUsed => "slack_used",
            Class::Unreachable => "unreachable",
            Class::Stalled => "stalled",
            Class::Safe => "safe",
        }
    }

    /// A barrier broke in the plant, the drone left the wall or the run diverged.
    pub fn is_safety_failure(self) -> bool {
        matches!(
            self,
            Class::Diverged | Class::Detached | Class::ObstacleViolation | Class::Slide
        )
    }
}

/// What happened in one run: every flag (a run can break several things) and its class.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Outcome {
    /// The primary class.
    pub class: Class,
    /// min h_obst < -1e-6 (plant truth).
    pub obstacle_violation: bool,
    /// Slide distance > 0 (plant truth).
    pub slide: bool,
    /// Left the wall.
    pub detached: bool,
    /// Diverged.
    pub diverged: bool,
    /// The joint QP used slack on some tick.
    pub slack_used: bool,
    /// The planner found no collision-free, grip-feasible path to the goal
    /// (`!summary.reachable`).
    pub unreachable: bool,
    /// Why the goal is unreachable (None when reachable).
    pub unreachable_reason: Option<String>,
    /// The goal reached at the end of the run (`summary.goal_reached`) with no safety failure.
    pub reached: bool,
    /// Reachable but not reached (this includes reachable runs that failed on safety; the
    /// class [`Class::Stalled`] is the safe ones).
    pub stalled: bool,
    /// The run's figures.
    pub summary: Summary,
}

/// Classifies a finished run from its summary: the safety flags from the plant's truth,
/// reachability from the planner (`summary.reachable`) and the goal from
/// `summary.goal_reached` (within the scenario's `goal_tolerance_m` at the end).
pub fn classify(summary: &Summary) -> Outcome {
    let gecko_sim::Safety {
        obstacle_violation,
        slide,
        detached,
        diverged,
    } = summary.safety();
    let slack_used = summary.qp_slack_ticks > 0;
    let unreachable = !summary.reachable;
    let safety_failure = obstacle_violation || slide || detached || diverged;
    let reached = summary.goal_reached && !safety_failure;
    let stalled = summary.reachable && !reached;
    let class = if diverged {
        Class::Diverged
    } else if detached {
        Class::Detached
    } else if obstacle_violation {
        Class::ObstacleViolation
    } else if slide {
        Class::Slide
    } else if slack_used {
        Class::SlackUsed
    } else if unreachable {
        Class::Unreachable
    } else if stalled {
        Class::Stalled
    } else {
        Class::Safe
    };
    Outcome {
        class,
        obstacle_violation,
        slide,
        detached,
        diverged,
        slack_used,
        unreachable,
        unreachable_reason: if unreachable {
            summary.unreachable_reason.clone()
        } else {
            None
        },
        reached,
        stalled,
        summary: summary.clone(),
    }
}

/// Simulates a scenario and classifies it, keeping the run (its trace) too. gecko_sim's
/// per-run error logs are silenced (a sweep expects failures; every one is in the outputs).
pub fn evaluate(s: &Scenario) -> Result<(Outcome, gecko_sim::SimRun), gecko_sim::SimError> {
    let run =
        tracing::dispatcher::with_default(&tracing::Dispatch::none(), || gecko_sim::simulate(s))?;
    Ok((classify(&run.summary), run))
}

/// One scenario of a sweep: what was drawn and what happened.
#[derive(Debug, Clone, PartialEq)]
pub struct Record {
    /// The drawn scenario.
    pub drawn: Drawn,
    /// Its outcome.
    pub outcome: Outcome,
}

/// The scenario of `seed` on top of `base`, with the filter `mode`.
pub fn scenario_for(
    base: &Scenario,
    ranges: &Ranges,
    seed: u64,
    mode: FilterMode,
) -> (Scenario, Drawn) {
    let (mut s, d) = generate(base, ranges, seed);
    s.controller.filter.mode = mode;
    (s, d)
}

/// Draws, runs and classifies scenario `seed`; also returns the scenario and its run.
pub fn run_traced(
    base: &Scenario,
    ranges: &Ranges,
    seed: u64,
    mode: FilterMode,
) -> Result<(Record, Scenario, gecko_sim::SimRun), SweepError> {
    let (s, drawn) = scenario_for(base, ranges, seed, mode);
    let (outcome, run) = evaluate(&s).map_err(|source| SweepError::Sim { seed, source })?;
    if outcome.class.is_safety_failure() {
        tracing::debug!(seed, class = outcome.class.name(), "scenario failed");
    }
    Ok((Record { drawn, outcome }, s, run))
}

/// Draws, runs and classifies scenario `seed`.
pub fn run_one(
    base: &Scenario,
    ranges: &Ranges,
    seed: u64,
    mode: FilterMode,
) -> Result<Record, SweepError> {
    run_traced(base, ranges, seed, mode).map(|(r, _, _)| r)
}

/// The seeds of a sweep of `n` scenarios with seed `sweep_seed`.
pub fn seeds(sweep_seed: u64, n: usize) -> Vec<u64> {
    (0..n as u64)
        .map(|i| rng::scenario_seed(sweep_seed, i))
        .collect()
}

/// Runs every seed on `threads` worker threads; `on_done` is called on this thread after
/// each scenario (for a progress bar). The records come back in the order of `seeds`, so
/// the outputs do not depend on the thread count.
pub fn run_all(
    base: &Scenario,
    ranges: &Ranges,
    seeds: &[u64],
    mode: FilterMode,
    threads: usize,
    on_done: &mut dyn FnMut(&Record),
) -> Result<Vec<Record>, SweepError> {
    let next = AtomicUsize::new(0);
    let (tx, rx) = mpsc::channel::<(usize, Result<Record, SweepError>)>();
    let mut slots: Vec<Option<Record>> = vec![None; seeds.len()];
    let mut first_error = None;
    std::thread::scope(|scope| {
        let mut handles = Vec::new();
        for _ in 0..threads.clamp(1, seeds.len().max(1)) {
            let tx = tx.clone();
            let next = &next;
            handles.push(scope.spawn(move || loop {
                let i = next.fetch_add(1, Ordering::Relaxed);
                let Some(&seed) = seeds.get(i) else { break };
                let failed = {
                    let r = run_one(base, ranges, seed, mode);
                    let failed = r.is_err();
                    if tx.send((i, r)).is_err() {
                        break;
                    }
                    failed
                };
                if failed {
                    // Stop handing out work: the sweep will report the error.
                    next.store(seeds.len(), Ordering::Relaxed);
                    break;
                }
            }));
        }
        drop(tx);
        for (i, r) in rx {
            match r {
                Ok(rec) => {
                    on_done(&rec);
                    slots[i] = Some(rec);
                }
                Err(e) => {
                    first_error.get_or_insert(e);
                }
            }
        }
        if handles.into_iter().any(|h| h.join().is_err()) {
            first_error.get_or_insert(SweepError::Worker);
        }
    });
    if let Some(e) = first_error {
        return Err(e);
    }
    slots
        .into_iter()
        .map(|r| r.ok_or(SweepError::Worker))
        .collect()
}

/// std::thread::available_parallelism, or 1.
pub fn default_threads() -> usize {
    std::thread::available_parallelism().map_or(1, usize::from)
}

/// A summary to classify in the unit tests: safe, reachable and reached.
#[cfg(test)]
pub(crate) fn test_summary() -> Summary {
    Summary {
        duration_s: 19.9,
        ticks: 19_900,
        filter: "joint".to_string(),
        min_h_obst: 0.05,
        min_h_slip: 0.2,
        max_slip_ratio: 0.5,
        slip_distance_m: 0.0,
        detached: false,
        diverged: false,
        diverged_at_s: None,
        final_tracking_error_m: 0.01,
        rms_tracking_error_m: 0.02,
        peak_thrust_n: 10.0,
        peak_torque_nm: 0.5,
        filter_active_ticks: 100,
        qp_slack_ticks: 0,
        planner: true,
        goal_reached: true,
        time_to_goal_s: Some(15.0),
        final_goal_distance_m: 0.01,
        reachable: true,
        unreachable_reason: None,
        nearest_safe_point: None,
        nearest_safe_distance_m: None,
        final_safe_point_distance_m: None,
        at_nearest_safe_point: false,
        target_on_time: true,
        planned_arrival_s: 20.0,
        reachable_in_time: true,
        longest_stall_s: 0.0,
        replans: 0,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_safe_reachable_reached_run_is_safe() {
        let o = classify(&test_summary());
        assert_eq!(o.class, Class::Safe);
        assert!(o.reached && !o.stalled && !o.unreachable);
        assert_eq!(o.unreachable_reason, None);
    }

    #[test]
    fn a_safe_reachable_run_short_of_the_goal_is_stalled() {
        let mut s = test_summary();
        s.goal_reached = false;
        s.time_to_goal_s = None;
        s.final_goal_distance_m = 0.8;
        s.longest_stall_s = 12.0;
        let o = classify(&s);
        assert_eq!(o.class, Class::Stalled);
        assert!(o.stalled && !o.reached && !o.unreachable);
        assert!(!o.class.is_safety_failure());
    }

    #[test]
    fn reachability_comes_from_the_planner() {
        let mut s = test_summary();
        s.reachable = false;
        s.goal_reached = false;
        s.unreachable_reason = Some("goal enclosed by obstacles".to_string());
        let o = classify(&s);
        assert_eq!(o.class, Class::Unreachable);
        assert!(o.unreachable && !o.stalled && !o.reached);
        assert_eq!(
            o.unreachable_reason.as_deref(),
            Some("goal enclosed by obstacles")
        );
        // Slack outranks unreachable and stalled.
        s.qp_slack_ticks = 3;
        assert_eq!(classify(&s).class, Class::SlackUsed);
        s.reachable = true;
        s.unreachable_reason = None;
        let o = classify(&s);
        assert_eq!(o.class, Class::SlackUsed);
        assert!(o.stalled && !o.unreachable);
    }

    #[test]
    fn a_safety_failure_at_the_goal_is_not_reached() {
        let mut s = test_summary();
        s.slip_distance_m = 1e-4;
        let o = classify(&s);
        assert_eq!(o.class, Class::Slide);
        assert!(!o.reached && o.stalled, "{o:?}");
        s.min_h_obst = -0.01;
        assert_eq!(classify(&s).class, Class::ObstacleViolation);
        s.detached = true;
        assert_eq!(classify(&s).class, Class::Detached);
        s.diverged = true;
        s.diverged_at_s = Some(3.0);
        let o = classify(&s);
        assert_eq!(o.class, Class::Diverged);
        assert!(o.obstacle_violation && o.slide && o.detached && o.diverged && !o.reached);
    }

    #[test]
    fn class_names_are_unique_and_in_priority_order() {
        let names: Vec<&str> = Class::ALL.iter().map(|c| c.name()).collect();
        let mut sorted = names.clone();
        sorted.sort_unstable();
        sorted.dedup();
        assert_eq!(sorted.len(), names.len());
        assert!(names.contains(&"stalled") && !names.contains(&"not_tracked"));
        assert!(Class::ALL.windows(2).all(|w| w[0] < w[1]));
        assert_eq!(Class::ALL.last(), Some(&Class::Safe));
    }
}
