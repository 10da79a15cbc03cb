//! The per-tick trace of a run and the summary computed from it.

use std::io::Write;
use std::path::Path;

use serde::Serialize;

use gecko_config::Scenario;
use gecko_control::{Command, ControllerParams, FilterMode, FilterStatus};
use gecko_plant::{PlantState, Truth};

/// One tick: the plant's true state at its start, the command, the plant's truth.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TraceRow {
    /// t \[s\].
    pub t: f64,
    /// The true state at t.
    pub state: PlantState,
    /// y_d, z_d \[m\].
    pub target: [f64; 2],
    /// The command computed at t.
    pub cmd: Command,
    /// The plant's truth over [t, t + dt).
    pub truth: Truth,
    /// True h_obst of the nearest obstacle [m^2] (+inf without obstacles).
    pub h_obst: f64,
}

/// The target position at run time `t` (its clock starts after the start-up press; after
/// `duration_s` it is held at the goal).
pub fn target_at(scenario: &Scenario, t: f64) -> [f64; 2] {
    let p = &scenario.controller;
    let (_, goal_time) = goal_of(scenario);
    let s = p.trajectory.sample((t - p.startup_press_s).min(goal_time));
    [s.p.x, s.p.y]
}

/// The goal (the target at `sim.duration_s`) and its time on the trajectory's clock \[s\].
pub fn goal_of(scenario: &Scenario) -> ([f64; 2], f64) {
    let t = scenario.goal_time_s();
    let s = scenario.controller.trajectory.sample(t);
    ([s.p.x, s.p.y], t)
}

/// At rest below this speed [m/s] (stalls).
const AT_REST_M_S: f64 = 0.02;
/// Within this of its reference the drone is where it was told to be \[m\].
const ON_REFERENCE_M: f64 = 0.05;

impl TraceRow {
    /// Builds the row; h_obst is computed from the true position.
    pub fn new(
        t: f64,
        state: &PlantState,
        cmd: &Command,
        truth: &Truth,
        target: [f64; 2],
        p: &ControllerParams,
    ) -> Self {
        let h_obst = p
            .obstacles
            .iter()
            .map(|o| o.h(state.y, state.z))
            .fold(f64::INFINITY, f64::min);
        TraceRow {
            t,
            state: *state,
            target,
            cmd: *cmd,
            truth: *truth,
            h_obst,
        }
    }

    /// |p - p_d| \[m\].
    pub fn tracking_error(&self) -> f64 {
        (self.state.y - self.target[0]).hypot(self.state.z - self.target[1])
    }
}

/// The CSV header of [`write_csv`] (yr_m, zr_m: the point the tracking law followed, the
/// target or the planner's reference).
pub const CSV_HEADER: &str = "t_s,y_m,z_m,yd_m,zd_m,y_dot_m_s,z_dot_m_s,beta_rad,gamma_rad,beta_dot_rad_s,\
gamma_dot_rad_s,V_m_s,slide_speed_m_s,f_n,tau_beta_rad_s2,tau_gamma_rad_s2,tau_b1_nm,tau_b2_nm,tau_b3_nm,\
tau_beta_nominal_rad_s2,tau_gamma_nominal_rad_s2,h_obst_m2,h_slip_n,lambda1_n,lambda2_n,slipping,\
slide_distance_m,filter_active,filter_status,yr_m,zr_m";

/// Writes `trace.csv`: one row per tick, columns named in the header.
pub fn write_csv(path: &Path, rows: &[TraceRow]) -> std::io::Result<()> {
    let mut w = std::io::BufWriter::new(std::fs::File::create(path)?);
    writeln!(w, "{CSV_HEADER}")?;
    for r in rows {
        let x = r.state.measure();
        let c = &r.cmd;
        writeln!(
            w,
            "{:.4},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{}",
            r.t,
            x.y,
            x.z,
            r.target[0],
            r.target[1],
            x.y_dot,
            x.z_dot,
            x.beta,
            x.gamma,
            x.beta_dot,
            x.gamma_dot,
            r.state.speed,
            r.state.slide_speed,
            c.thrust_n,
            c.tau_beta,
            c.tau_gamma,
            c.torque_nm[0],
            c.torque_nm[1],
            c.torque_nm[2],
            c.nominal.0,
            c.nominal.1,
            r.h_obst,
            r.truth.h_slip,
            r.truth.lambda1,
            r.truth.lambda2,
            u8::from(r.truth.slipping),
            r.truth.slide_distance_m,
            u8::from(c.status != FilterStatus::Nominal),
            c.status.name(),
            c.reference[0],
            c.reference[1],
        )?;
    }
    w.flush()
}

/// `summary.json`: exactly these keys. Barrier figures are the plant's truth.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Summary {
    /// Simulated time covered \[s\].
    pub duration_s: f64,
    /// Ticks run.
    pub ticks: u64,
    /// The filter mode.
    pub filter: String,
    /// min over the run of the nearest obstacle's h_obst [m^2] (null without obstacles).
    pub min_h_obst: f64,
    /// min of mu lambda2 - |lambda1| \[N\].
    pub min_h_slip: f64,
    /// max of |lambda1| / (mu lambda2).
    pub max_slip_ratio: f64,
    /// Total sideways slide \[m\].
    pub slip_distance_m: f64,
    /// The drone left the wall.
    pub detached: bool,
    /// The run diverged.
    pub diverged: bool,
    /// When, or null.
    pub diverged_at_s: Option<f64>,
    /// |p - p_d| at the end \[m\].
    pub final_tracking_error_m: f64,
    /// RMS of |p - p_d| over the run \[m\].
    pub rms_tracking_error_m: f64,
    /// max f \[N\].
    pub peak_thrust_n: f64,
    /// max |tau^b_k| [N m].
    pub peak_torque_nm: f64,
    /// Ticks where the filter changed the nominal input.
    pub filter_active_ticks: u64,
    /// Ticks where the joint QP used its slack.
    pub qp_slack_ticks: u64,
    /// The planner made the reference (`[planner] enabled`).
    pub planner: bool,
    /// At the end of the run the drone is within `sim.goal_tolerance_m` of the goal (the
    /// target at `sim.duration_s`).
    pub goal_reached: bool,
    /// From when on the drone stayed within the tolerance of the goal \[s\] (null: not reached).
    pub time_to_goal_s: Option<f64>,
    /// Distance to the goal at the end \[m\].
    pub final_goal_distance_m: f64,
    /// The planner found a collision-free, grip-feasible path from the start to the goal, or
    /// to a safe point within `sim.goal_tolerance_m` of it.
    pub reachable: bool,
    /// Why not (null when reachable).
    pub unreachable_reason: Option<String>,
    /// Where the first plan takes the drone instead of a goal it cannot drive to: the point
    /// nearest the goal that it can reach and stay at, inside the working area and off every
    /// margin [y, z] \[m\] (null: the goal itself is reachable, or no such point was found).
    pub nearest_safe_point: Option<[f64; 2]>,
    /// That point's distance from the goal \[m\].
    pub nearest_safe_distance_m: Option<f64>,
    /// The drone's distance from that point at the end \[m\].
    pub final_safe_point_distance_m: Option<f64>,
    /// The drone ended as near the goal as that point is, within `sim.goal_tolerance_m` (at
    /// the point, or at another as near: a re-plan from elsewhere may choose one of equal
    /// distance).
    pub at_nearest_safe_point: bool,
    /// The planner's first plan follows the target at the target's own time after its
    /// detours (false: the target leaves the grip cone or the speed limit, or a detour cannot
    /// catch it up; the reference then drives to the goal as fast as it can).
    pub target_on_time: bool,
    /// When the first plan's reference is at the goal and stays, run time \[s\]: legs at the
    /// planner's speed with its corners and reversals (the drone cannot be faster than the
    /// plan by much).
    pub planned_arrival_s: f64,
    /// The planned arrival is within `sim.goal_time_factor` times the duration, the run's
    /// limit (false: reachable, but not in the time the run has).
    pub reachable_in_time: bool,
    /// Longest time at rest (below 2 cm/s), away from the goal and from the reference, after
    /// the start-up press \[s\].
    pub longest_stall_s: f64,
    /// Re-plans after stalls (in-process runs; 0 for the processes, whose controller logs them).
    pub replans: u64,
}

/// How far below 0 the plant's min h_obst may be and still count as kept \[m^2\] (rounding).
pub const H_OBST_TOLERANCE: f64 = 1e-6;

/// What broke in the plant's truth during a run: the one safety verdict of `gecko sim`,
/// `gecko run`, `gecko hil` and the sweep.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Safety {
    /// min h_obst < -[`H_OBST_TOLERANCE`].
    pub obstacle_violation: bool,
    /// The wheels slid (slide distance > 0).
    pub slide: bool,
    /// The drone left the wall.
    pub detached: bool,
    /// The run diverged.
    pub diverged: bool,
}

impl Safety {
    /// Every barrier kept, on the wall, not diverged.
    pub fn is_safe(self) -> bool {
        self == Safety::default()
    }
}

impl Summary {
    /// What broke in the plant's truth ([`Safety`]).
    pub fn safety(&self) -> Safety {
        Safety {
            obstacle_violation: self.min_h_obst < -H_OBST_TOLERANCE,
            slide: self.slip_distance_m > 0.0,
            detached: self.detached,
            diverged: self.diverged || self.diverged_at_s.is_some(),
        }
    }

    /// Computes the figures from the trace.
    pub fn from_trace(
        rows: &[TraceRow],
        scenario: &Scenario,
        mode: FilterMode,
        diverged_at_s: Option<f64>,
        detached: bool,
        qp_slack_ticks: u64,
    ) -> Summary {
        let mu = scenario.plant.mu_static;
        let (goal, goal_time) = goal_of(scenario);
        let first = gecko_planner::plan(
            &scenario.controller,
            gecko_planner::Start {
                position: [scenario.initial.y, scenario.initial.z],
                t: 0.0,
            },
            goal_time,
        );
        let to_goal = |r: &TraceRow| (r.state.y - goal[0]).hypot(r.state.z - goal[1]);
        let tol = scenario.goal_tolerance_m;
        // One notion of reachable: the goal, or a safe point within the tolerance of it.
        let reachable = first.reachable() || first.fallback.is_some_and(|f| f.distance_m <= tol);
        let final_goal_distance_m = rows.last().map_or(f64::INFINITY, to_goal);
        let final_safe_point_distance_m = first.fallback.and_then(|f| {
            let r = rows.last()?;
            Some((r.state.y - f.point[0]).hypot(r.state.z - f.point[1]))
        });
        let goal_reached =
            reachable && final_goal_distance_m <= tol && !detached && diverged_at_s.is_none();
        let time_to_goal_s = goal_reached.then(|| {
            rows.iter()
                .rposition(|r| to_goal(r) > tol)
                .map_or(0.0, |k| rows.get(k + 1).map_or(rows[k].t, |r| r.t))
        });
        let (mut longest_stall_s, mut stall) = (0.0f64, 0.0f64);
        for r in rows {
            let x = &r.state;
            let off = (x.y - r.cmd.reference[0]).hypot(x.z - r.cmd.reference[1]);
            if !r.cmd.pressing
                && x.speed.abs() < AT_REST_M_S
                && to_goal(r) > tol
                && off > ON_REFERENCE_M
            {
                stall += scenario.controller.dt_s;
                longest_stall_s = longest_stall_s.max(stall);
            } else {
                stall = 0.0;
            }
        }
        let mut s = Summary {
            duration_s: rows
                .last()
                .map(|r| r.t + scenario.controller.dt_s)
                .unwrap_or(0.0),
            ticks: rows.len() as u64,
            filter: mode.name().to_string(),
            min_h_obst: f64::INFINITY,
            min_h_slip: f64::INFINITY,
            max_slip_ratio: 0.0,
            slip_distance_m: rows.last().map(|r| r.truth.slide_distance_m).unwrap_or(0.0),
            detached,
            diverged: diverged_at_s.is_some(),
            diverged_at_s,
            final_tracking_error_m: rows.last().map(TraceRow::tracking_error).unwrap_or(0.0),
            rms_tracking_error_m: 0.0,
            peak_thrust_n: 0.0,
            peak_torque_nm: 0.0,
            filter_active_ticks: 0,
            qp_slack_ticks,
            planner: scenario.controller.planner.enabled,
            goal_reached,
            time_to_goal_s,
            final_goal_distance_m,
            reachable,
            unreachable_reason: first
                .unreachable
                .filter(|_| !reachable)
                .map(|u| u.reason().to_string()),
            nearest_safe_point: first.fallback.map(|f| f.point),
            nearest_safe_distance_m: first.fallback.map(|f| f.distance_m),
            final_safe_point_distance_m,
            at_nearest_safe_point: first
                .fallback
                .is_some_and(|f| final_goal_distance_m <= f.distance_m + tol),
            target_on_time: first.on_time,
            planned_arrival_s: first.arrival_s + scenario.controller.startup_press_s,
            reachable_in_time: reachable
                && first.arrival_s + scenario.controller.startup_press_s
                    <= scenario.duration_s * scenario.goal_time_factor,
            longest_stall_s,
            replans: 0,
        };
        let mut sq = 0.0;
        for r in rows {
            s.min_h_obst = s.min_h_obst.min(r.h_obst);
            s.min_h_slip = s.min_h_slip.min(r.truth.h_slip);
            let grip = r.truth.lambda1.abs();
            if grip > 0.0 {
                s.max_slip_ratio = s
                    .max_slip_ratio
                    .max(grip / (mu * r.truth.lambda2).max(1e-9));
            }
            sq += r.tracking_error().powi(2);
            s.peak_thrust_n = s.peak_thrust_n.max(r.cmd.thrust_n);
            for t in r.cmd.torque_nm {
                s.peak_torque_nm = s.peak_torque_nm.max(t.abs());
            }
            s.filter_active_ticks += u64::from(r.cmd.status != FilterStatus::Nominal);
        }
        if !rows.is_empty() {
            s.rms_tracking_error_m = (sq / rows.len() as f64).sqrt();
        }
        s
    }

    /// Writes `summary.json`. Without obstacles `min_h_obst` is +inf and is written as null.
    pub fn write_json(&self, path: &Path) -> std::io::Result<()> {
        let text = serde_json::to_string_pretty(self).map_err(std::io::Error::other)?;
        std::fs::write(path, text + "\n")
    }
}
