//! `gecko sweep`: a randomised safety campaign. N scenarios are drawn from documented
//! [`ranges`] (obstacles, friction, desired pitch, target shape and speed, start heading and
//! pitch), each from its own seed, run with the in-process simulation
//! ([`gecko_sim::simulate`]) in parallel, classified from the plant's truth, and written as
//! `sweep.json` (counts, rates, the worst case of each failure with the command that reruns
//! it alone), `scenarios.csv` (a row per scenario) and `failures.png`.
//!
//! A scenario is a pure function of (base config, ranges, its seed): [`rng::scenario_seed`]
//! gives the seed of scenario `i` of a sweep, and `gecko sweep --only SEED` reruns one.

pub mod output;
pub mod plot;
pub mod ranges;
pub mod rng;
pub mod scenario;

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
    /// Safe; the goal lies inside an obstacle's safety margin, so it cannot be reached.
    Unreachable,
    /// Safe and reachable, but the final error is above the tolerance.
    NotTracked,
    /// Safe and tracked.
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
        Class::NotTracked,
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
            Class::NotTracked => "not_tracked",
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
    /// The goal is inside an obstacle's safety margin.
    pub unreachable: bool,
    /// Reachable and the final error is within the tolerance.
    pub tracked: bool,
    /// The run's figures.
    pub summary: Summary,
}

/// Classifies a finished run. `unreachable`: whether the scenario's goal can be reached at
/// all ([`goal_unreachable`]); `tolerance_m`: the final error that counts as tracked.
pub fn classify(summary: &Summary, unreachable: bool, tolerance_m: f64) -> Outcome {
    let obstacle_violation = summary.min_h_obst < -1e-6;
    let slide = summary.slip_distance_m > 0.0;
    let detached = summary.detached;
    let diverged = summary.diverged;
    let slack_used = summary.qp_slack_ticks > 0;
    let finished = !(detached || diverged);
    let tracked = finished && !unreachable && summary.final_tracking_error_m <= tolerance_m;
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
    } else if !tracked {
        Class::NotTracked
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
        tracked,
        summary: summary.clone(),
    }
}

/// Whether the scenario's goal (the target's final point) lies inside an obstacle grown by
/// the filter's obstacle margin (`filter.joint.obstacle_margin_m`): the filter keeps the
/// drone out of that band, so no safe run reaches the goal.
pub fn goal_unreachable(s: &Scenario) -> bool {
    scenario::clearance(&s.controller.obstacles, scenario::goal(s))
        < s.controller.filter.joint_margin_m
}

/// Simulates a scenario and classifies it, keeping the run (its trace) too. gecko_sim's
/// per-run error logs are silenced (a sweep expects failures; every one is in the outputs).
pub fn evaluate(
    s: &Scenario,
    tolerance_m: f64,
) -> Result<(Outcome, gecko_sim::SimRun), gecko_sim::SimError> {
    let run =
        tracing::dispatcher::with_default(&tracing::Dispatch::none(), || gecko_sim::simulate(s))?;
    Ok((
        classify(&run.summary, goal_unreachable(s), tolerance_m),
        run,
    ))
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
    let (outcome, run) = evaluate(&s, ranges.classify.goal_tolerance_m)
        .map_err(|source| SweepError::Sim { seed, source })?;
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
