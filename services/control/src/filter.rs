//! The safety filters: `none`, the paper's cascade of one-variable ECBF-QPs, and the joint QP.

use crate::barrier::{
    heading_range_constraints, obstacle_constraint, pitch_range_constraints, slip_constraint,
    slip_next_tick_constraint, speed_limit_accel_bounds, AccelModel, Constraint, Frozen, Obstacle,
};
use crate::cull::{self, Bounds, Interval, ObstacleGrid};
use crate::model::{
    accel_for_thrust, body_torque_affine, grip_force, thrust_for_accel, ModelParams, WallState,
};
use crate::qp::{JointOutcome, JointProblem, JointQp, JointStats, JointWeights, ACCEPT_TOL};

/// Which safety filter runs after the tracking controller.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FilterMode {
    /// The nominal controller alone.
    None,
    /// The paper's cascade: obstacle ECBF on tau_beta~, then slip ECBF on tau_gamma~ (closed form).
    Paper,
    /// One QP over (tau_beta~, tau_gamma~, a) with every barrier and the actuator box (Clarabel).
    Joint,
}

impl FilterMode {
    /// The config / CLI name.
    pub fn name(self) -> &'static str {
        match self {
            FilterMode::None => "none",
            FilterMode::Paper => "paper",
            FilterMode::Joint => "joint",
        }
    }

    /// Parses a config / CLI name.
    pub fn from_name(s: &str) -> Option<FilterMode> {
        match s {
            "none" => Some(FilterMode::None),
            "paper" => Some(FilterMode::Paper),
            "joint" => Some(FilterMode::Joint),
            _ => None,
        }
    }
}

/// What the filter did this tick.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
#[repr(u8)]
pub enum FilterStatus {
    /// The nominal input passed unchanged.
    #[default]
    Nominal = 0,
    /// The filter changed the input and every barrier condition holds.
    Active = 1,
    /// Joint: the barrier conditions could not all hold; the penalised slack was used.
    SlackUsed = 2,
    /// Paper: a violated condition had g_x = 0 (no input can fix it); the degenerate answer was used.
    Degenerate = 3,
    /// Paper: the one-variable constraints contradict each other.
    Infeasible = 4,
    /// Joint: Clarabel's answer was not accepted; the paper cascade was used instead.
    SolverFallback = 5,
}

impl FilterStatus {
    /// Every status, in the order of their wire values.
    pub const ALL: [FilterStatus; 6] = [
        FilterStatus::Nominal,
        FilterStatus::Active,
        FilterStatus::SlackUsed,
        FilterStatus::Degenerate,
        FilterStatus::Infeasible,
        FilterStatus::SolverFallback,
    ];

    /// Its name in traces, logs and ground-station texts.
    pub fn name(self) -> &'static str {
        match self {
            FilterStatus::Nominal => "nominal",
            FilterStatus::Active => "active",
            FilterStatus::SlackUsed => "slack",
            FilterStatus::Degenerate => "degenerate",
            FilterStatus::Infeasible => "infeasible",
            FilterStatus::SolverFallback => "solver_fallback",
        }
    }

    /// Whether the barrier conditions could not all be kept as asked: slack used, a
    /// degenerate or infeasible cascade, or the solver's fallback.
    pub fn is_trouble(self) -> bool {
        self as u8 >= FilterStatus::SlackUsed as u8
    }
}

/// A byte that is no [`FilterStatus`] (from the wire).
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("filter status {0} is not one of 0..=5")]
pub struct UnknownFilterStatus(pub u8);

impl TryFrom<u8> for FilterStatus {
    type Error = UnknownFilterStatus;
    fn try_from(v: u8) -> Result<Self, Self::Error> {
        FilterStatus::ALL
            .get(usize::from(v))
            .copied()
            .ok_or(UnknownFilterStatus(v))
    }
}

/// Safety-filter parameters.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FilterParams {
    /// The mode.
    pub mode: FilterMode,
    /// [alpha1, alpha2, alpha3]: h''' + alpha3 h'' + alpha2 h' + alpha1 h >= 0.
    pub obstacle_alphas: [f64; 3],
    /// [alpha4, alpha5]: h'' + alpha4 h' + alpha5 h >= 0.
    pub slip_alphas: [f64; 2],
    /// The static friction coefficient the controller assumes.
    pub mu: f64,
    /// Whether the slip barrier runs (off only to show what it prevents).
    pub slip_barrier: bool,
    /// Paper: on a violated obstacle condition with g_x = 0, brake along the heading
    /// (the hold's acceleration) instead of passing the nominal input on.
    pub brake_when_degenerate: bool,
    /// Joint: the obstacles' radius is enlarged by this margin in the controller \[m\].
    pub joint_margin_m: f64,
    /// Joint: grip margin, a fraction of mu: the joint filter keeps |lambda1| <= (1 - margin) mu lambda2,
    /// because at the edge of static friction any disturbance starts a slide.
    pub joint_grip_margin: f64,
    /// Joint: the speed along the heading is kept within this both ways, |V| <= max [m/s].
    pub max_speed_m_s: f64,
    /// Joint: |da/dt| of the commanded acceleration along the heading is kept below this
    /// [m/s^3], so the thrust moves continuously and the obstacle ECBF sees each step of it.
    pub max_jerk_m_s3: f64,
    /// Joint: the pitch is kept below this \[rad\].
    pub max_pitch: f64,
    /// Joint: |tan beta| is kept below this fraction of mu (1 - grip_margin) tan(max_pitch)
    /// ([`max_heading`]); the rest is left for braking.
    pub joint_heading_fraction: f64,
    /// Joint: the nominal pitch is at least the one that grips at rest while braking at this
    /// [m/s^2] ([`crate::nominal::grip_pitch`]).
    pub joint_braking_reserve_m_s2: f64,
    /// Joint: cost weights.
    pub joint_weights: JointWeights,
    /// Joint: Clarabel's iteration bound.
    pub joint_max_iter: u32,
    /// Joint: answer from the active-set fast path when its answer passes the KKT check
    /// ([`crate::qp::active_set`]); off, every solving tick goes to Clarabel.
    pub joint_fast_path: bool,
    /// Joint: only the obstacles that can bind this tick enter the QP ([`crate::cull`]: exact,
    /// the QP's solution is unchanged); false: every obstacle, every tick.
    pub joint_cull: bool,
}

/// Actuator limits, used as the joint QP's box and as a clamp in every mode.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ActuatorLimits {
    /// \[N\].
    pub thrust_min_n: f64,
    /// \[N\].
    pub thrust_max_n: f64,
    /// |tau^b_k| <= this [N m].
    pub torque_max_nm: [f64; 3],
}

/// The filter's input: nominal command and state.
#[derive(Debug, Clone, Copy)]
pub struct FilterInput<'a> {
    /// The measured state.
    pub state: &'a WallState,
    /// Nominal (tau_beta~, tau_gamma~, a).
    pub nominal: (f64, f64, f64),
    /// The braking acceleration of the hold: the paper cascade's degenerate case and the joint
    /// filter's solver fallback brake with it.
    pub brake_accel: f64,
    /// Tick length \[s\].
    pub dt: f64,
}

/// The filter's answer.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct FilterOutput {
    /// Filtered tau_beta~.
    pub tau_beta: f64,
    /// Filtered tau_gamma~.
    pub tau_gamma: f64,
    /// Filtered a [m/s^2].
    pub accel: f64,
    /// What happened.
    pub status: FilterStatus,
    /// The slack used (joint), 0 otherwise.
    pub slack: f64,
    /// Clarabel's iterations this tick (joint), 0 otherwise.
    pub iterations: u32,
}

/// Double pole [1/s] of the joint filter's pitch-range barrier.
const PITCH_RANGE_RATE: f64 = 5.0;

/// The joint filter's grip rows: slip ECBF and next-tick condition for each side.
const N_GRIP_ROWS: usize = 4;

/// The joint filter's heading-range rows: upper and lower.
const N_HEADING_ROWS: usize = 2;

/// Double pole [1/s] of the joint filter's heading-range barrier.
const HEADING_RANGE_RATE: f64 = 5.0;

/// Rate [1/s] of the joint filter's speed-limit barrier.
pub(crate) const SPEED_LIMIT_RATE: f64 = 2.0;

/// The joint QP's nominal a is kept within this of its bounds [m/s^2]: the cost's pull on a,
/// 2 w_a (a - a0), then stays at most 2 w_a (NOMINAL_ACCEL_REACH + jerk window), 6.2e4 with the
/// paper config's w_a = 3e4, well below the slack's exact penalty (1e6 per unit of a scaled
/// row, whose largest coefficient is 1).
const NOMINAL_ACCEL_REACH: f64 = 1.0;

/// Small coefficient below which a one-variable constraint has no grip on its input.
const DEGENERATE_EPS: f64 = 1e-9;

/// The joint filter's heading bound beta_max \[rad\]: tan(beta_max) = heading_fraction
/// mu (1 - grip_margin) tan(max_pitch), below 90 deg (e.g. 23.6 deg at mu = 0.35 and 48.2 deg
/// at mu = 0.9 with the paper config's 0.8, 10 % and 60 deg).
///
/// At mu (1 - grip_margin) tan(max_pitch) the drone could just stand at the highest pitch it
/// may take and could not brake; heading downhill it cannot brake at all. Below the bound, at
/// the highest pitch, the grip holds while braking at up to (1 - fraction) g cos(beta).
pub fn max_heading(p: &FilterParams) -> f64 {
    let mu = p.mu * (1.0 - p.joint_grip_margin);
    (p.joint_heading_fraction * mu * p.max_pitch.tan()).atan()
}

/// Result of [`project_1d`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Projection {
    /// argmin (u - u0)^2 over the constraints.
    pub u: f64,
    /// A violated constraint had a zero coefficient.
    pub degenerate: bool,
    /// The constraints' interval is empty.
    pub infeasible: bool,
}

/// argmin_u (u - u0)^2 s.t. c0_i + c1_i u >= 0, in closed form (the paper's one-variable QPs).
///
/// Each constraint is a half-line; their intersection is [lo, hi] and the answer is u0 clamped
/// to it. A constraint with c1 = 0 cannot be changed by u: if it is violated the problem is
/// degenerate and it is skipped. If lo > hi no u satisfies all: the midpoint is returned.
pub fn project_1d(u0: f64, constraints: impl IntoIterator<Item = (f64, f64)>) -> Projection {
    let (mut lo, mut hi) = (f64::NEG_INFINITY, f64::INFINITY);
    let mut degenerate = false;
    for (c0, c1) in constraints {
        if c1.abs() <= DEGENERATE_EPS {
            degenerate |= c0 < 0.0;
        } else if c1 > 0.0 {
            lo = lo.max(-c0 / c1);
        } else {
            hi = hi.min(-c0 / c1);
        }
    }
    if lo > hi {
        return Projection {
            u: 0.5 * (lo + hi),
            degenerate,
            infeasible: true,
        };
    }
    Projection {
        u: u0.max(lo).min(hi),
        degenerate,
        infeasible: false,
    }
}

/// Heading and pitch rates [rad/s] of the state envelope the joint filter's obstacle-row
/// capacity is sized for ([`capacity_radius`]). Only the capacity depends on it: a tick whose
/// state lies outside and finds more obstacles than the capacity solves the full QP (counted in
/// [`CullStats::full_fallbacks`]), never a truncated one.
pub const CAPACITY_RATE_RAD_S: f64 = 2.0;

/// Room [m/s^2] beyond the speed limit's bounds on a, 2 x [`SPEED_LIMIT_RATE`] x max_speed at
/// |V| <= max_speed, in the capacity's envelope: the jerk window can hold a outside those
/// bounds while it moves towards them.
pub const CAPACITY_ACCEL_ROOM_M_S2: f64 = 1.0;

/// What the culling did so far (plain counters, no allocation).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct CullStats {
    /// Joint ticks that culled.
    pub ticks: u64,
    /// Ticks that found more obstacles within their D than the capacity and solved the full QP.
    pub full_fallbacks: u64,
    /// The most obstacle rows a tick needed.
    pub max_rows: usize,
    /// The largest per-tick D [m] ([`cull::radius`]).
    pub max_radius_m: f64,
}

/// The joint filter's culled QPs: the grid, the capacity, and one solver per size.
#[derive(Debug)]
struct Culled {
    grid: ObstacleGrid,
    /// The largest inflated radius \[m\].
    radius_m: f64,
    /// The most obstacles any disk of radius [`capacity_radius`] can hold on the map.
    capacity: usize,
    /// Solvers with 0, 1, 2, 4, .. and min(`capacity`, obstacles) rows (ascending): a tick takes the
    /// smallest that holds its obstacles and pads the rest with always-satisfied rows, so the
    /// cost follows the obstacles near the drone, not the densest part of the map.
    rungs: Vec<(usize, JointQp)>,
    /// This tick's obstacles (indices, ascending); room for capacity + 1, never more.
    found: Vec<usize>,
    stats: CullStats,
}

/// The joint filter's D [m] for the capacity: [`cull::radius`] over the state envelope
/// |V| <= max_speed, |beta'|, |gamma'| <= [`CAPACITY_RATE_RAD_S`], pitch in [0, max_pitch],
/// any heading, |a| <= 2 [`SPEED_LIMIT_RATE`] max_speed + [`CAPACITY_ACCEL_ROOM_M_S2`], the step
/// of a at most max_jerk, and |tau_beta~| what the body-x torque limit allows there:
/// |t0_x + J1 cos(gamma) tau_beta~| <= tau_max_x with |t0_x| <= (J1 + |J3 - J2|) w^2 at
/// rates up to w ([`body_torque_affine`]). `radius_m` is the largest inflated radius.
pub fn capacity_radius(
    p: &FilterParams,
    model: &ModelParams,
    limits: &ActuatorLimits,
    radius_m: f64,
) -> f64 {
    let w = CAPACITY_RATE_RAD_S;
    let [j1, j2, j3] = model.inertia_kg_m2;
    let t0x = (j1 + (j3 - j2).abs()) * w * w;
    let tau_beta = (limits.torque_max_nm[0] + t0x) / (j1 * p.max_pitch.cos());
    let bounds = Bounds {
        speed: Interval::sym(p.max_speed_m_s),
        beta_dot: Interval::sym(w),
        gamma_dot: Interval::sym(w),
        tan_gamma: Interval::new(0.0, p.max_pitch.tan()),
        sin_beta: Interval::sym(1.0),
        cos_beta: Interval::sym(1.0),
        accel: Interval::sym(2.0 * SPEED_LIMIT_RATE * p.max_speed_m_s + CAPACITY_ACCEL_ROOM_M_S2),
        accel_step: Interval::sym(p.max_jerk_m_s3),
        tau_beta: Interval::sym(tau_beta),
    };
    cull::radius(&bounds, p.obstacle_alphas, radius_m, model.gravity_m_s2)
}

/// The tau_beta~ that the joint QP's hard rows admit, widened by the tolerance with which the
/// QP accepts a point (`ACCEPT_TOL (1 + |b|)` on each row `k . u <= b`): for each body axis
/// with a tau_beta~ coefficient, |t0 + tb tau_beta~ + tg tau_gamma~| <= max over the
/// tau_gamma~ range; `None` when the rows admit none (no input is in the box).
fn tau_beta_interval(
    torque_affine: [[f64; 3]; 3],
    torque_max: [f64; 3],
    tau_gamma_bounds: (f64, f64),
) -> Option<Interval> {
    let widen = |b: f64| b + ACCEPT_TOL * (1.0 + b.abs());
    let g = Interval::new(-widen(-tau_gamma_bounds.0), widen(tau_gamma_bounds.1));
    let [t0, tb, tg] = torque_affine;
    let (mut lo, mut hi) = (f64::NEG_INFINITY, f64::INFINITY);
    for k in 0..3 {
        if tb[k].abs() < 1e-12 {
            continue;
        }
        // -widen(max + t0) <= tb tau_beta~ + tg tau_gamma~ <= widen(max - t0).
        let (g_lo, g_hi) = if tg[k] >= 0.0 {
            (tg[k] * g.lo, tg[k] * g.hi)
        } else {
            (tg[k] * g.hi, tg[k] * g.lo)
        };
        let (u_lo, u_hi) = (
            -widen(torque_max[k] + t0[k]) - g_hi,
            widen(torque_max[k] - t0[k]) - g_lo,
        );
        let (a, b) = (u_lo / tb[k], u_hi / tb[k]);
        lo = lo.max(a.min(b));
        hi = hi.min(a.max(b));
    }
    (lo <= hi && lo.is_finite() && hi.is_finite()).then(|| Interval::new(lo, hi))
}

/// The safety filter with its solver, built once.
#[derive(Debug)]
pub struct SafetyFilter {
    params: FilterParams,
    model: ModelParams,
    limits: ActuatorLimits,
    obstacles: Vec<Obstacle>,
    inflated: Vec<Obstacle>,
    rows: Vec<Constraint>,
    /// The joint filter's heading bound \[rad\] ([`max_heading`]).
    max_heading: f64,
    /// The thrust chosen last tick \[N\]; the held thrust's V' at the current state is where a
    /// starts from this tick.
    last_thrust: Option<f64>,
    /// The QP with one row per obstacle: the joint filter without culling, and a culling
    /// tick's fallback when it finds more obstacles than the capacity (then built only if
    /// the map has more obstacles than the capacity).
    qp: Option<JointQp>,
    /// The last joint tick's problem (its soft rows are `rows`) and answer.
    last_joint: Option<(JointProblem<'static>, JointOutcome)>,
    /// How many soft rows the last joint tick's problem had, and which culled solver (if
    /// any) answered it.
    last_joint_rows: usize,
    last_rung: Option<usize>,
    /// The culled QPs (joint, `joint_cull`).
    culled: Option<Culled>,
}

/// Why the filter could not be built.
#[derive(Debug, thiserror::Error)]
pub enum FilterError {
    /// The joint QP could not be set up.
    #[error(transparent)]
    Qp(#[from] crate::qp::JointQpError),
}

/// The soft rows besides the obstacles': grip, then heading range.
const N_OTHER_ROWS: usize = N_GRIP_ROWS + N_HEADING_ROWS;

impl SafetyFilter {
    /// Builds the filter; for `joint` this sets up Clarabel once (with `joint_cull`: the
    /// obstacle grid and one solver per row count up to the capacity).
    pub fn new(
        params: FilterParams,
        model: ModelParams,
        limits: ActuatorLimits,
        obstacles: &[Obstacle],
    ) -> Result<Self, FilterError> {
        let inflated: Vec<Obstacle> = obstacles
            .iter()
            .map(|o| Obstacle {
                centre: o.centre,
                radius_m: o.radius_m + params.joint_margin_m,
            })
            .collect();
        let joint = params.mode == FilterMode::Joint;
        let culled = if joint && params.joint_cull {
            let radius_m = inflated.iter().map(|o| o.radius_m).fold(0.0, f64::max);
            let d = capacity_radius(&params, &model, &limits, radius_m);
            let grid = ObstacleGrid::new(&inflated, 0.25 * d);
            let capacity = grid.max_within(d);
            // The largest solver has all the obstacles' rows when the capacity allows: a tick
            // that finds every obstacle then solves the full QP's very problem.
            let top = capacity.min(inflated.len());
            let mut sizes = vec![0];
            let mut k = 1;
            while k < top {
                sizes.push(k);
                k *= 2;
            }
            if top > 0 {
                sizes.push(top);
            }
            let mut rungs = Vec::with_capacity(sizes.len());
            for n in sizes {
                let mut qp = JointQp::new(
                    n + N_OTHER_ROWS,
                    params.joint_weights,
                    params.joint_max_iter,
                )?;
                qp.set_fast_path(params.joint_fast_path);
                rungs.push((n, qp));
            }
            Some(Culled {
                grid,
                radius_m,
                capacity,
                rungs,
                found: Vec::with_capacity(capacity + 1),
                stats: CullStats::default(),
            })
        } else {
            None
        };
        // The full QP: one soft row per obstacle (its third-order ECBF), then the others.
        let n_rows = obstacles.len() + N_OTHER_ROWS;
        let needs_full = match &culled {
            Some(c) => obstacles.len() > c.capacity,
            None => joint,
        };
        let qp = if needs_full {
            let mut qp = JointQp::new(n_rows, params.joint_weights, params.joint_max_iter)?;
            qp.set_fast_path(params.joint_fast_path);
            Some(qp)
        } else {
            None
        };
        Ok(SafetyFilter {
            params,
            model,
            limits,
            obstacles: obstacles.to_vec(),
            inflated,
            rows: vec![Constraint::default(); n_rows],
            max_heading: max_heading(&params),
            last_thrust: None,
            qp,
            last_joint: None,
            last_joint_rows: 0,
            last_rung: None,
            culled,
        })
    }

    /// Forgets what the last tick left (the held thrust, the solvers' warm starts), so that
    /// the next tick is filtered as by a new filter; allocates nothing.
    pub fn restart(&mut self) {
        self.last_thrust = None;
        if let Some(qp) = &mut self.qp {
            qp.forget_warm_start();
        }
        if let Some(c) = &mut self.culled {
            for (_, qp) in &mut c.rungs {
                qp.forget_warm_start();
            }
        }
    }

    /// The nearest obstacle's h_obst at (y, z) [m^2] (true radii; +inf without obstacles): the
    /// least over every obstacle. With the grid (joint, `joint_cull`) it searches disks of
    /// doubling radius R until the least h found is at most R^2 - r_max^2, below which no
    /// centre farther than R can come, so the cost follows the obstacles near (y, z).
    pub fn nearest_h(&self, y: f64, z: f64) -> f64 {
        let all = || {
            self.obstacles
                .iter()
                .map(|o| o.h(y, z))
                .fold(f64::INFINITY, f64::min)
        };
        let Some(c) = self.culled.as_ref() else {
            return all();
        };
        let r_max = self
            .obstacles
            .iter()
            .map(|o| o.radius_m)
            .fold(0.0, f64::max);
        let mut radius = c.grid.cell_m();
        for _ in 0..64 {
            let mut best = f64::INFINITY;
            c.grid.for_each_within([y, z], radius, |i| {
                best = best.min(self.obstacles[i].h(y, z));
                true
            });
            if best <= radius * radius - r_max * r_max {
                return best;
            }
            radius *= 2.0;
        }
        all()
    }

    /// The culling's counters (joint with `joint_cull`), or `None`.
    pub fn cull_stats(&self) -> Option<CullStats> {
        self.culled.as_ref().map(|c| c.stats)
    }

    /// The obstacle-row capacity (joint with `joint_cull`), or `None`.
    pub fn cull_capacity(&self) -> Option<usize> {
        self.culled.as_ref().map(|c| c.capacity)
    }

    /// The parameters.
    pub fn params(&self) -> &FilterParams {
        &self.params
    }

    /// The obstacles (true radii).
    pub fn obstacles(&self) -> &[Obstacle] {
        &self.obstacles
    }

    /// Joint: how the QP's ticks were answered so far (fast path, Clarabel, and why), over
    /// every solver (the culled sizes and the full one).
    pub fn joint_stats(&self) -> Option<JointStats> {
        let culled = self
            .culled
            .iter()
            .flat_map(|c| c.rungs.iter().map(|(_, q)| q));
        let mut all = culled.chain(self.qp.iter()).map(JointQp::stats).peekable();
        all.peek()?;
        Some(all.fold(JointStats::default(), |mut sum, s| {
            sum.nominal += s.nominal;
            sum.fast_path += s.fast_path;
            sum.fast_path_changes += s.fast_path_changes;
            for (t, f) in sum.fallbacks.iter_mut().zip(s.fallbacks) {
                *t += f;
            }
            sum.clarabel_rejected += s.clarabel_rejected;
            sum
        }))
    }

    /// Joint: the solver that answered the last tick, to read its last path and working set.
    pub fn joint_qp(&self) -> Option<&JointQp> {
        match (self.last_rung, self.culled.as_ref()) {
            (Some(k), Some(c)) => c.rungs.get(k).map(|(_, q)| q),
            _ => self.qp.as_ref(),
        }
    }

    /// Joint: the last tick's QP and the answer it got (to re-solve it elsewhere, e.g. with
    /// Clarabel alone in the equality test).
    pub fn last_joint(&self) -> Option<(JointProblem<'_>, JointOutcome)> {
        self.last_joint.map(|(p, outcome)| {
            (
                JointProblem {
                    soft: &self.rows[..self.last_joint_rows],
                    ..p
                },
                outcome,
            )
        })
    }

    /// Filters one tick's nominal input. Allocates nothing (Clarabel's own solve() aside).
    pub fn filter(&mut self, input: &FilterInput<'_>) -> FilterOutput {
        let (tb0, tg0, a0) = input.nominal;
        let out = match self.params.mode {
            FilterMode::None => FilterOutput {
                tau_beta: tb0,
                tau_gamma: tg0,
                accel: a0,
                status: FilterStatus::Nominal,
                slack: 0.0,
                iterations: 0,
            },
            FilterMode::Paper => self.paper(input),
            FilterMode::Joint => self.joint(input),
        };
        self.last_thrust = Some(thrust_for_accel(
            &self.model,
            input.state.beta,
            input.state.gamma,
            out.accel,
        ));
        if out.status == FilterStatus::Nominal {
            let changed = (out.tau_beta - tb0).abs() > 1e-9
                || (out.tau_gamma - tg0).abs() > 1e-9
                || (out.accel - a0).abs() > 1e-9;
            if changed {
                return FilterOutput {
                    status: FilterStatus::Active,
                    ..out
                };
            }
        }
        out
    }

    /// The paper's cascade (section 4, Fig. 4): the obstacle QP on tau_beta~ with the thrust of
    /// the nominal input, then the slip QP on tau_gamma~ with tau_beta~ frozen at the obstacle
    /// QP's answer and h_slip1 or h_slip2 chosen by the sign of lambda1.
    pub fn paper(&self, input: &FilterInput<'_>) -> FilterOutput {
        let x = input.state;
        let (tb0, tg0, a0) = input.nominal;
        let alphas = self.params.obstacle_alphas;
        let model = self.model;
        let obst = project_1d(
            tb0,
            self.obstacles.iter().map(|o| {
                let c = obstacle_constraint(
                    &model,
                    x,
                    o,
                    alphas,
                    AccelModel::Fixed {
                        accel: a0,
                        rate: 0.0,
                    },
                );
                (c.k0, c.k_tb)
            }),
        );
        let mut accel = a0;
        let mut status = FilterStatus::Nominal;
        if obst.degenerate {
            status = FilterStatus::Degenerate;
            if self.params.brake_when_degenerate {
                accel = input.brake_accel;
            }
        }
        if obst.infeasible {
            status = FilterStatus::Infeasible;
        }
        let tau_beta = obst.u;
        let mut tau_gamma = tg0;
        if self.params.slip_barrier {
            let thrust = thrust_for_accel(&model, x.beta, x.gamma, accel);
            let side = if grip_force(&model, x.speed(), x.beta, x.beta_dot) >= 0.0 {
                1.0
            } else {
                -1.0
            };
            let frozen = Frozen { accel, thrust };
            let c = slip_constraint(
                &model,
                x,
                self.params.mu,
                side,
                self.params.slip_alphas,
                &frozen,
            );
            let slip = project_1d(tg0, [(c.k0 + c.k_tb * tau_beta + c.k_a * accel, c.k_tg)]);
            if slip.degenerate && status == FilterStatus::Nominal {
                status = FilterStatus::Degenerate;
            }
            tau_gamma = slip.u;
        }
        FilterOutput {
            tau_beta,
            tau_gamma,
            accel,
            status,
            slack: 0.0,
            iterations: 0,
        }
    }

    /// Culling (joint with `joint_cull`): finds the obstacles within this tick's D
    /// ([`cull::radius`] over the QP's hard box) in ascending index order and returns the
    /// smallest solver that holds them; `None` (the full QP) when not culling or when they
    /// are more than the capacity (counted).
    fn cull(
        &mut self,
        x: &WallState,
        step_from: Option<(f64, f64)>,
        accel_bounds: (f64, f64),
        tau_gamma_bounds: (f64, f64),
        torque_affine: [[f64; 3]; 3],
    ) -> Option<usize> {
        let c = self.culled.as_mut()?;
        c.stats.ticks += 1;
        c.found.clear();
        let widen = |b: f64| b + ACCEPT_TOL * (1.0 + b.abs());
        let accel = Interval::new(-widen(-accel_bounds.0), widen(accel_bounds.1));
        let accel_step = match step_from {
            Some((prev, dt)) => Interval::new((accel.lo - prev) / dt, (accel.hi - prev) / dt),
            None => Interval::point(0.0),
        };
        let d = match tau_beta_interval(torque_affine, self.limits.torque_max_nm, tau_gamma_bounds)
        {
            Some(tau_beta) => {
                let (sb, cb) = x.beta.sin_cos();
                let bounds = Bounds {
                    speed: Interval::point(x.speed()),
                    beta_dot: Interval::point(x.beta_dot),
                    gamma_dot: Interval::point(x.gamma_dot),
                    tan_gamma: Interval::point(x.gamma.tan()),
                    sin_beta: Interval::point(sb),
                    cos_beta: Interval::point(cb),
                    accel,
                    accel_step,
                    tau_beta,
                };
                cull::radius(
                    &bounds,
                    self.params.obstacle_alphas,
                    c.radius_m,
                    self.model.gravity_m_s2,
                )
            }
            None => f64::INFINITY,
        };
        c.stats.max_radius_m = c.stats.max_radius_m.max(d);
        let capacity = c.capacity;
        let found = &mut c.found;
        // An infinite D visits every cell; past the capacity the search stops.
        let mut overflow = false;
        c.grid.for_each_within([x.y, x.z], d, |i| {
            if found.len() == capacity {
                overflow = true;
                return false;
            }
            found.push(i);
            true
        });
        if overflow {
            c.stats.full_fallbacks += 1;
            c.found.clear();
            return None;
        }
        // Ascending index order, as in the full QP (the grid gives them cell by cell).
        c.found.sort_unstable();
        c.stats.max_rows = c.stats.max_rows.max(c.found.len());
        let n = c.found.len();
        c.rungs.iter().position(|(size, _)| *size >= n)
    }

    fn joint(&mut self, input: &FilterInput<'_>) -> FilterOutput {
        let x = input.state;
        let (tb0, tg0, a0) = input.nominal;
        let model = self.model;
        let p = self.params;
        // V' that last tick's thrust gives at this state: the jump of a this tick is from here.
        let a_held = self
            .last_thrust
            .map(|f| accel_for_thrust(&model, x.beta, x.gamma, f));
        // The thrust box in terms of a (f is increasing in a), intersected with the jerk limit
        // around the last tick's a; if the two do not meet, the thrust box wins.
        let a_lo = accel_for_thrust(&model, x.beta, x.gamma, self.limits.thrust_min_n);
        let a_hi = accel_for_thrust(&model, x.beta, x.gamma, self.limits.thrust_max_n);
        let (lo, hi) = match a_held {
            Some(prev) => {
                let step = p.max_jerk_m_s3 * input.dt;
                let (lo, hi) = (a_lo.max(prev - step), a_hi.min(prev + step));
                if lo <= hi {
                    (lo, hi)
                } else {
                    (a_lo, a_hi)
                }
            }
            None => (a_lo, a_hi),
        };
        // The speed limit (|V| <= max_speed) bounds a both ways; it gives way to the thrust
        // box and the jerk window (its lower bound is never above its upper one).
        let (v_lo, v_hi) = speed_limit_accel_bounds(x, p.max_speed_m_s, SPEED_LIMIT_RATE);
        let lo = lo.max(v_lo.min(hi));
        let accel_bounds = (lo, hi.min(v_hi).max(lo));
        // The pitch range bounds tau_gamma~ (upper: k0 - tau >= 0, lower: k0 + tau >= 0).
        let (pitch_hi, pitch_lo) = pitch_range_constraints(x, p.max_pitch, PITCH_RANGE_RATE);
        let (g_lo, g_hi) = (-pitch_lo.k0, pitch_hi.k0);
        let tau_gamma_bounds = if g_lo <= g_hi {
            (g_lo, g_hi)
        } else {
            (0.5 * (g_lo + g_hi), 0.5 * (g_lo + g_hi))
        };
        let [t0, tb, tg] = body_torque_affine(&model, x.gamma, x.beta_dot, x.gamma_dot);
        let torque_affine: [[f64; 3]; 3] = [t0.into(), tb.into(), tg.into()];
        // Soft rows: the obstacles' third-order ECBFs (steering and braking: a is a decision
        // variable), those that can bind when culling, padded to the solver's size; then the
        // grip rows and the heading range.
        let rung = self.cull(
            x,
            a_held.map(|a| (a, input.dt)),
            accel_bounds,
            tau_gamma_bounds,
            torque_affine,
        );
        let obstacle_rows = match rung {
            Some(k) => self.culled.as_ref().map_or(0, |c| c.rungs[k].0),
            None => self.inflated.len(),
        };
        let always = Constraint {
            k0: 1.0,
            ..Default::default()
        };
        let step_from = a_held.map(|a| (a, input.dt));
        for row in 0..obstacle_rows {
            let obstacle = match (rung, &self.culled) {
                (Some(_), Some(c)) => c.found.get(row).map(|&i| self.inflated[i]),
                _ => Some(self.inflated[row]),
            };
            self.rows[row] = match obstacle {
                Some(o) => obstacle_constraint(
                    &model,
                    x,
                    &o,
                    p.obstacle_alphas,
                    AccelModel::Decision { step_from },
                ),
                None => always,
            };
        }
        let mut row = obstacle_rows;
        // The products a tau_beta~ and f tau_gamma~ in h_slip'' are frozen at the nominal a
        // moved into this tick's bounds on a: a is kept within max_jerk dt of the last tick's,
        // so the nominal itself can be far from any a the QP may choose, and frozen there the
        // rows would give tau_beta~ the wrong effect on the grip and could make a feasible
        // slip row look infeasible.
        let a_frozen = a0.clamp(accel_bounds.0, accel_bounds.1);
        let mu = p.mu * (1.0 - p.joint_grip_margin);
        let frozen = Frozen {
            accel: a_frozen,
            thrust: thrust_for_accel(&model, x.beta, x.gamma, a_frozen),
        };
        let grip: [Constraint; N_GRIP_ROWS] = if p.slip_barrier {
            [
                slip_constraint(&model, x, mu, 1.0, p.slip_alphas, &frozen),
                slip_constraint(&model, x, mu, -1.0, p.slip_alphas, &frozen),
                slip_next_tick_constraint(&model, x, mu, 1.0, input.dt, &frozen),
                slip_next_tick_constraint(&model, x, mu, -1.0, input.dt, &frozen),
            ]
        } else {
            [always; N_GRIP_ROWS]
        };
        self.rows[row..row + N_GRIP_ROWS].copy_from_slice(&grip);
        row += N_GRIP_ROWS;
        let (beta_hi, beta_lo) = heading_range_constraints(x, self.max_heading, HEADING_RANGE_RATE);
        self.rows[row] = beta_hi;
        self.rows[row + 1] = beta_lo;
        row += N_HEADING_ROWS;
        // The QP projects the nominal with a moved to within NOMINAL_ACCEL_REACH of its bounds
        // and tau_gamma~ into its bounds, not the nominal itself: a target far ahead can ask
        // for an a far outside the jerk window around the last tick's, and the cost's pull
        // 2 w_a (a - a0) would then outweigh the slack's exact penalty, so that the QP prefers
        // a little violation each tick (a case: `gecko sweep --only 388827238194993751`). Not
        // into the bounds themselves: the pull is what makes steering cheaper than braking,
        // and without it the drone stops at the paper's obstacle instead of going round it.
        let a_pull = a0.clamp(
            accel_bounds.0 - NOMINAL_ACCEL_REACH,
            accel_bounds.1 + NOMINAL_ACCEL_REACH,
        );
        let problem = JointProblem {
            nominal: (
                tb0,
                tg0.clamp(tau_gamma_bounds.0, tau_gamma_bounds.1),
                a_pull,
            ),
            soft: &self.rows[..row],
            accel_bounds,
            tau_gamma_bounds,
            torque_affine,
            torque_max: self.limits.torque_max_nm,
        };
        let solver = match (rung, self.culled.as_mut()) {
            (Some(k), Some(c)) => Some(&mut c.rungs[k].1),
            _ => self.qp.as_mut(),
        };
        let Some(qp) = solver else {
            return FilterOutput {
                status: FilterStatus::SolverFallback,
                ..self.paper(input)
            };
        };
        let outcome = qp.solve(&problem);
        let iterations = qp.last_iterations();
        self.last_joint_rows = problem.soft.len();
        self.last_rung = rung;
        self.last_joint = Some((
            JointProblem {
                soft: &[],
                ..problem
            },
            outcome,
        ));
        match outcome {
            JointOutcome::Solved {
                inputs: (tau_beta, tau_gamma, accel),
                slack,
            } => {
                let s = slack.0;
                let status = if s > 1e-6 {
                    FilterStatus::SlackUsed
                } else {
                    FilterStatus::Nominal
                };
                FilterOutput {
                    tau_beta,
                    tau_gamma,
                    accel,
                    status,
                    slack: s,
                    iterations,
                }
            }
            JointOutcome::Rejected(_) => {
                // The paper cascade, braking: the hold's braking a moved into its bounds
                // (thrust, jerk and speed limits), then the cascade's obstacle QP on tau_beta~
                // and its slip QP on tau_gamma~ at that a, so that the slip QP sees the thrust
                // that is sent. Not the cascade at the nominal a: it knows no bound on a, and
                // at the nominal a it breaks barriers that braking keeps; at the nominal a
                // clamped into the bounds it still drives into the paper's obstacle with
                // `max_iter = 1` (tests/faults.rs). tau_gamma~ is moved into the pitch range:
                // the cascade's slip QP can ask for a pitch rate that tips the drone past where
                // the thrust holds it (a case: `gecko sweep --only 9385570717127186241`);
                // tau_beta~ is left to the actuator clamp every mode has.
                let fallback = self.paper(&FilterInput {
                    nominal: (
                        tb0,
                        tg0,
                        input.brake_accel.clamp(accel_bounds.0, accel_bounds.1),
                    ),
                    ..*input
                });
                let (tau_beta, tau_gamma, accel) = (
                    fallback.tau_beta,
                    fallback
                        .tau_gamma
                        .clamp(tau_gamma_bounds.0, tau_gamma_bounds.1),
                    fallback.accel,
                );
                FilterOutput {
                    tau_beta,
                    tau_gamma,
                    accel,
                    status: FilterStatus::SolverFallback,
                    slack: 0.0,
                    iterations,
                }
            }
        }
    }
}

#[cfg(test)]
mod tests;
