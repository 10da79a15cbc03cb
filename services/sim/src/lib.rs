//! gecko's closed-loop simulation: the controller and the plant in one process, stepped in
//! lockstep, deterministic and faster than real time; and the run's outputs (`trace.csv`,
//! `summary.json`, PNG plots) that `gecko sim` and `gecko run` share.
//!
//! The safety figures of a run come from the plant's [`gecko_plant::Truth`], never from the
//! controller's belief.

pub mod plot;
pub mod trace;

use gecko_config::Scenario;
use gecko_control::{FilterMode, FilterStatus};
use gecko_planner::pilot::{PilotError, PlanWait};
use gecko_planner::Pilot;
use gecko_plant::Plant;

pub use trace::{goal_of, Safety, Summary, TraceRow, H_OBST_TOLERANCE};

/// Why a simulation could not run.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    /// The controller (or its planner) could not be built.
    #[error("cannot build the controller: {0}")]
    Control(#[from] PilotError),
}

/// A finished run.
#[derive(Debug, Clone)]
pub struct SimRun {
    /// One row per tick.
    pub trace: Vec<TraceRow>,
    /// The figures of the run.
    pub summary: Summary,
}

/// Runs the scenario to `sim.duration_s`, and on until the goal is reached or
/// `sim.goal_time_factor` times the duration has passed; or until the drone leaves the wall
/// or the run diverges.
pub fn simulate(scenario: &Scenario) -> Result<SimRun, SimError> {
    let (goal, goal_time_s) = goal_of(scenario);
    let mut controller = Pilot::new(
        scenario.controller.clone(),
        goal_time_s,
        PlanWait::Deterministic,
    )?;
    let mut plant = Plant::new(scenario.plant, scenario.initial);
    let dt = scenario.controller.dt_s;
    let ticks = (scenario.duration_s / dt).round() as usize;
    let max_ticks = (scenario.duration_s * scenario.goal_time_factor / dt).round() as usize;
    let mut trace = Vec::with_capacity(ticks);
    let mut stop = Stop::None;
    for k in 0..max_ticks {
        let t = k as f64 * dt;
        let state = *plant.state();
        let x = state.measure();
        // From the duration's last tick on, the run ends after the first tick that starts at
        // the goal (that tick is the trace's last row, from which the summary judges it), or,
        // for a goal the planner cannot reach, at the safe point it drives to instead (one
        // within the tolerance of the goal makes the goal reachable: the run ends there).
        let at_goal = k + 1 >= ticks && {
            let end = match controller.report().fallback {
                Some(f) if f.distance_m > scenario.goal_tolerance_m => f.point,
                _ => goal,
            };
            (x.y - end[0]).hypot(x.z - end[1]) <= scenario.goal_tolerance_m
        };
        let cmd = controller.step(t, &x);
        let truth = plant.step(cmd.thrust_n, cmd.torque_nm);
        let target = trace::target_at(scenario, t);
        trace.push(TraceRow::new(
            t,
            &state,
            &cmd,
            &truth,
            target,
            &scenario.controller,
        ));
        if truth.detached {
            stop = Stop::Detached(t);
            break;
        }
        if at_goal {
            break;
        }
        if let Some(reason) = divergence(scenario, plant.state(), truth.non_finite) {
            stop = Stop::Diverged(t + dt, reason);
            break;
        }
    }
    let counters = controller.counters();
    let mut summary = Summary::from_trace(
        &trace,
        scenario,
        scenario.controller.filter.mode,
        stop.diverged_at(),
        stop.detached(),
        counters.slack_used,
    );
    summary.replans = controller.report().replans;
    if let Stop::Diverged(t, reason) = stop {
        tracing::error!(t_s = t, reason, "run diverged");
    }
    if let Stop::Detached(t) = stop {
        tracing::error!(t_s = t, "the drone left the wall (lambda2 < 0)");
    }
    Ok(SimRun { trace, summary })
}

#[derive(Debug, Clone, Copy)]
enum Stop {
    None,
    Detached(f64),
    Diverged(f64, &'static str),
}

impl Stop {
    fn diverged_at(self) -> Option<f64> {
        match self {
            Stop::Diverged(t, _) => Some(t),
            _ => None,
        }
    }
    fn detached(self) -> bool {
        matches!(self, Stop::Detached(_))
    }
}

/// Why the state counts as diverged, if it does.
fn divergence(s: &Scenario, x: &gecko_plant::PlantState, non_finite: bool) -> Option<&'static str> {
    let lim = &s.divergence;
    if non_finite {
        Some("the state is not finite")
    } else if x.speed.abs().max(x.slide_speed.abs()) > lim.max_speed_m_s {
        Some("speed above sim.max_speed_m_s")
    } else if x.beta_dot.abs().max(x.gamma_dot.abs()) > lim.max_rate_rad_s {
        Some("angular rate above sim.max_rate_rad_s")
    } else if x.y.hypot(x.z) > lim.max_distance_m {
        Some("position beyond sim.max_distance_m")
    } else if x.gamma.abs() >= std::f64::consts::FRAC_PI_2 {
        Some("pitch reached 90 deg")
    } else {
        None
    }
}

/// A one-paragraph human summary of a run, loud when a barrier broke.
pub fn describe(s: &Summary) -> String {
    let mut out = format!(
        "{:.3} s ({} ticks), filter {}: min h_obst {:.4} m^2, min h_slip {:.4} N, slide {:.3e} m, \
         final tracking error {:.4} m (rms {:.4}), peak thrust {:.2} N, peak torque {:.4} N m, \
         filter active {} ticks, slack {} ticks",
        s.duration_s,
        s.ticks,
        s.filter,
        s.min_h_obst,
        s.min_h_slip,
        s.slip_distance_m,
        s.final_tracking_error_m,
        s.rms_tracking_error_m,
        s.peak_thrust_n,
        s.peak_torque_nm,
        s.filter_active_ticks,
        s.qp_slack_ticks,
    );
    out.push_str(&match (s.goal_reached, &s.unreachable_reason) {
        (true, _) => format!(
            "\ngoal reached at {:.2} s (planner {}, longest stall {:.2} s)",
            s.time_to_goal_s.unwrap_or(s.duration_s),
            if s.planner { "on" } else { "off" },
            s.longest_stall_s
        ),
        (false, Some(why)) => match (s.nearest_safe_point, s.nearest_safe_distance_m) {
            (Some(p), Some(d)) => format!(
                "\ngoal not reached: unreachable ({why}); the drone went to the nearest safe point ({:.3}, {:.3}) m, {d:.3} m from the goal",
                p[0], p[1]
            ),
            _ => format!("\ngoal not reached: unreachable ({why}); no safe point nearer the goal than the start"),
        },
        (false, None) => format!(
            "\nGOAL NOT REACHED although reachable: {:.3} m away at the end (planner {}, longest stall {:.2} s)",
            s.final_goal_distance_m,
            if s.planner { "on" } else { "off" },
            s.longest_stall_s
        ),
    });
    if !s.target_on_time && s.reachable {
        out.push_str("\nthe target cannot be tracked in time (it leaves the grip cone or the speed limit); the planner drives to its goal instead");
    }
    let safety = s.safety();
    let mut broken = Vec::new();
    if safety.obstacle_violation {
        broken.push(format!(
            "OBSTACLE BARRIER BROKEN (min h_obst = {:.4} m^2)",
            s.min_h_obst
        ));
    }
    if safety.slide {
        broken.push(format!(
            "THE DRONE SLID {:.3e} m SIDEWAYS",
            s.slip_distance_m
        ));
    }
    if safety.detached {
        broken.push("THE DRONE LEFT THE WALL".to_string());
    }
    if safety.diverged {
        broken.push(match s.diverged_at_s {
            Some(t) => format!("DIVERGED at t = {t:.3} s"),
            None => "DIVERGED".to_string(),
        });
    }
    if !broken.is_empty() {
        out.push_str("\n!!! ");
        out.push_str(&broken.join("; "));
    }
    out
}

/// Whether a run kept every barrier in the plant's truth ([`Summary::safety`]).
pub fn is_safe(s: &Summary) -> bool {
    s.safety().is_safe()
}

/// Counts a status as "filter active" for the trace.
pub fn filter_active(status: FilterStatus) -> bool {
    status != FilterStatus::Nominal
}

/// Overrides the scenario's `[planner] enabled` (the CLI's `--planner on|off`).
pub fn with_planner(mut s: Scenario, on: bool) -> Scenario {
    s.controller.planner.enabled = on;
    s
}

/// Overrides the scenario's filter mode (the CLI's `--filter`).
pub fn with_filter(mut s: Scenario, mode: FilterMode) -> Scenario {
    s.controller.filter.mode = mode;
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_run_is_safe_only_when_nothing_broke_in_the_plant() {
        let path = concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../../configs/no-obstacle.toml"
        );
        let mut scenario = Scenario::from_file(path).unwrap_or_else(|e| panic!("{e}"));
        scenario.duration_s = 2.0;
        let safe = simulate(&scenario)
            .unwrap_or_else(|e| panic!("{e}"))
            .summary;
        assert!(is_safe(&safe), "{}", describe(&safe));
        let broken = [
            Summary {
                min_h_obst: -2.0 * H_OBST_TOLERANCE,
                ..safe.clone()
            },
            Summary {
                slip_distance_m: 1e-9,
                ..safe.clone()
            },
            Summary {
                detached: true,
                ..safe.clone()
            },
            Summary {
                diverged: true,
                diverged_at_s: Some(1.0),
                ..safe.clone()
            },
        ];
        for (i, s) in broken.iter().enumerate() {
            assert!(!is_safe(s), "case {i}");
            assert!(describe(s).contains("!!!"), "case {i}: not said loudly");
        }
        let rounding = Summary {
            min_h_obst: -0.5 * H_OBST_TOLERANCE,
            ..safe
        };
        assert!(is_safe(&rounding), "within the tolerance");
    }
}
