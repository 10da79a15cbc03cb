//! The joint ECBF-QP, solved by Clarabel.
//!
//! Decision x = [tau_beta~, tau_gamma~, a, s_1 .. s_k]: the virtual torques, the commanded
//! acceleration along the heading a = V' [m/s^2] (it sets the thrust), and one slack per soft
//! row. Cost: w_b (tau_beta~ - tau_beta0)^2 + w_g (tau_gamma~ - tau_gamma0)^2 + w_a (a - a0)^2
//! + sum_i (rho s_i^2 + rho1 s_i). Constraints, all `A x <= b`:
//! * the soft rows, each `k0 + k . u + s_i >= 0` with its own slack (a shared slack would let
//!   one infeasible row relax all the others for free): the barrier conditions. Each is divided
//!   by its largest input coefficient (when above 1) before it is handed to Clarabel: the
//!   obstacle rows carry the step of a over one tick, 2 (e . d) / dt, about 10^3 times the
//!   grip rows' coefficients, and unscaled they left Clarabel at `AlmostSolved` 10^-2 off its
//!   own rows or at `MaxIterations`;
//! * hard bounds: on a (thrust limits, jerk limit, speed limit), on tau_gamma~ (the pitch
//!   range) and the body-torque box per axis;
//! * s_i >= 0.
//!
//! The solver is built once (see [`JointQp::new`] for the layout of A) and only its data are
//! updated per tick.
//!
//! Clarabel is the solver of record. Before it is called, the [`active_set`] fast path
//! guesses the working set (the last tick's), solves the small KKT system it gives, and
//! returns that answer only when it satisfies the full QP's KKT conditions: the QP is strictly
//! convex, so that point is its unique solution. Otherwise the tick goes to Clarabel;
//! [`JointStats`] counts the ticks of each path and why the fast path gave up.

pub mod active_set;

use active_set::{ActiveSet, FastPathFailure, QpData};

use clarabel::algebra::CscMatrix;
use clarabel::solver::{
    DefaultSettings, DefaultSettingsBuilder, DefaultSolver, IPSolver, SolverStatus, SupportedConeT,
};

use crate::barrier::Constraint;

/// Number of input variables (tau_beta~, tau_gamma~, a).
pub(crate) const N_INPUTS: usize = 3;
/// Acceleration (2), tau_gamma~ (2) and torque (6) rows.
pub(crate) const N_BOX_ROWS: usize = 10;

/// A Clarabel answer's row within this (relative to the size of its terms) of equality, or
/// slack above it, seeds the fast path's working set for the next tick.
const SEED_TOL: f64 = 1e-6;

/// Tolerance of our own check of Clarabel's answer (constraint units).
pub const ACCEPT_TOL: f64 = 1e-6;

/// A soft row left short by more than this (in its scaled units) counts as relaxed.
pub const SLACK_TOL: f64 = 1e-6;

/// What a soft row is divided by before Clarabel sees it: its largest input coefficient, or 1
/// when that is smaller (rows are never scaled up).
pub fn soft_row_scale(c: &Constraint) -> f64 {
    let k = c.k_tb.abs().max(c.k_tg.abs()).max(c.k_a.abs());
    if k.is_finite() && k > 1.0 {
        k
    } else {
        1.0
    }
}

/// Weights of the joint QP's cost.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct JointWeights {
    /// w_b on (tau_beta~ - nominal)^2 [1/(rad/s^2)^2].
    pub tau_beta: f64,
    /// w_g on (tau_gamma~ - nominal)^2.
    pub tau_gamma: f64,
    /// w_a on (a - nominal)^2 [1/(m/s^2)^2].
    pub accel: f64,
    /// rho, quadratic slack penalty.
    pub slack_quadratic: f64,
    /// rho1, linear slack penalty (exact-penalty part: slack stays 0 while the QP is feasible
    /// and the constraint's multiplier is below rho1).
    pub slack_linear: f64,
}

/// The per-tick data of the joint QP.
#[derive(Debug, Clone, Copy)]
pub struct JointProblem<'a> {
    /// Nominal (tau_beta~, tau_gamma~, a).
    pub nominal: (f64, f64, f64),
    /// The soft rows, as many as the solver was built for.
    pub soft: &'a [Constraint],
    /// Bounds on a [m/s^2] (lo <= hi).
    pub accel_bounds: (f64, f64),
    /// Bounds on tau_gamma~ [rad/s^2] (lo <= hi).
    pub tau_gamma_bounds: (f64, f64),
    /// Body torque tau^b = t0 + tb tau_beta~ + tg tau_gamma~ per axis.
    pub torque_affine: [[f64; 3]; 3],
    /// |tau^b_k| <= max [N m].
    pub torque_max: [f64; 3],
}

/// What the joint QP returned.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum JointOutcome {
    /// Accepted solution.
    Solved {
        /// The filtered (tau_beta~, tau_gamma~, a).
        inputs: (f64, f64, f64),
        /// The largest slack and the soft row it relaxed (0 and None when every barrier holds).
        slack: (f64, Option<usize>),
    },
    /// Clarabel's status was not Solved/AlmostSolved, or its answer broke a hard
    /// row (the box on a, tau_gamma~ and the body torque) in our own check.
    Rejected(SolverStatus),
}

/// How one tick's joint QP was answered.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum SolvePath {
    /// No tick solved yet.
    #[default]
    None,
    /// The nominal input satisfies every row: it is the answer, nothing was solved.
    Nominal,
    /// The fast path's answer passed the KKT check after this many working-set changes.
    FastPath(u32),
    /// Clarabel answered (accepted or rejected), because the fast path gave up for this reason.
    Clarabel(FastPathFailure),
}

/// Counts of how the joint QP's ticks were answered, since the solver was built.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct JointStats {
    /// Ticks whose nominal input was feasible (no solve).
    pub nominal: u64,
    /// Ticks answered by the fast path (KKT check passed).
    pub fast_path: u64,
    /// Working-set changes over those ticks (0 each when the last tick's set was right).
    pub fast_path_changes: u64,
    /// Ticks that went to Clarabel, by [`FastPathFailure::index`].
    pub fallbacks: [u64; FastPathFailure::ALL.len()],
    /// Of the ticks that went to Clarabel, those whose answer was rejected.
    pub clarabel_rejected: u64,
}

impl JointStats {
    /// Ticks that went to Clarabel, for any reason.
    pub fn clarabel(&self) -> u64 {
        self.fallbacks.iter().sum()
    }

    /// Ticks that needed a solve (fast path or Clarabel).
    pub fn solved(&self) -> u64 {
        self.fast_path + self.clarabel()
    }

    /// One line for reports: hits, fallbacks and their reasons.
    pub fn describe(&self) -> String {
        let mut reasons = Vec::new();
        for reason in FastPathFailure::ALL {
            let n = self.fallbacks[reason.index()];
            if n > 0 {
                reasons.push(format!("{} {n}", reason.name()));
            }
        }
        format!(
            "{} ticks solved: fast path {} ({:.2} %, {} working-set changes), Clarabel {} ({}), \
             Clarabel rejected {}; nominal feasible {}",
            self.solved(),
            self.fast_path,
            100.0 * self.fast_path as f64 / self.solved().max(1) as f64,
            self.fast_path_changes,
            self.clarabel(),
            if reasons.is_empty() {
                "none".to_string()
            } else {
                reasons.join(", ")
            },
            self.clarabel_rejected,
            self.nominal,
        )
    }
}

/// Why the joint QP could not be built.
#[derive(Debug, thiserror::Error)]
pub enum JointQpError {
    /// Clarabel refused the problem or the settings.
    #[error("clarabel could not set up the joint QP: {0}")]
    Setup(String),
}

/// The fast path's view of the buffers handed to Clarabel: P and q from the weights and q.
fn qp_data<'a>(
    a_nz: &'a [f64],
    b: &'a [f64],
    q: &[f64],
    w: JointWeights,
    n_soft: usize,
) -> QpData<'a> {
    QpData {
        a_inputs: a_nz,
        b,
        p_inputs: [2.0 * w.tau_beta, 2.0 * w.tau_gamma, 2.0 * w.accel],
        q_inputs: [q[0], q[1], q[2]],
        p_slack: 2.0 * w.slack_quadratic,
        q_slack: w.slack_linear,
        n_soft,
    }
}

/// A reusable joint QP for a fixed number of soft rows.
pub struct JointQp {
    solver: DefaultSolver<f64>,
    n_soft: usize,
    /// A's nonzeros in CSC order: the input columns first (column-major, m each).
    a_nz: Vec<f64>,
    b: Vec<f64>,
    q: Vec<f64>,
    /// The factor each soft row was divided by this tick (>= 1).
    row_scale: Vec<f64>,
    weights: JointWeights,
    max_iter: u32,
    iterations: u32,
    active: ActiveSet,
    fast_path: bool,
    stats: JointStats,
    last_path: SolvePath,
}

impl std::fmt::Debug for JointQp {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("JointQp")
            .field("n_soft", &self.n_soft)
            .finish()
    }
}

impl JointQp {
    /// Clarabel settings for the hot path: quiet, no presolve (so data updates are allowed),
    /// no equilibration (Clarabel.rs issue 217: it stalled about 1 in 10,000 small instances),
    /// bounded by iterations rather than `time_limit` (issue 233: that clock grows on reuse),
    /// no iterative refinement (on the paper's scenario it changed no figure and doubled the
    /// time per solve).
    pub fn settings(max_iter: u32) -> Result<DefaultSettings<f64>, JointQpError> {
        DefaultSettingsBuilder::default()
            .verbose(false)
            .presolve_enable(false)
            .equilibrate_enable(false)
            .input_sparse_dropzeros(false)
            .max_iter(max_iter)
            .iterative_refinement_enable(false)
            .build()
            .map_err(|e| JointQpError::Setup(e.to_string()))
    }

    /// Builds the solver once for `n_soft` soft rows.
    ///
    /// A is stored column by column: the three input columns dense (every row listed, so no
    /// coefficient is dropped as a structural zero when it passes through 0), each slack column
    /// with its two fixed entries (-1 in its soft row and in its `s >= 0` row).
    pub fn new(n_soft: usize, weights: JointWeights, max_iter: u32) -> Result<Self, JointQpError> {
        Self::with_settings(n_soft, weights, Self::settings(max_iter)?)
    }

    /// Clarabel settings for a reference solve (tests and audits, not the hot path): the
    /// hot path's, with tolerances of 1e-12 instead of 1e-8, iterative refinement on and up to
    /// 200 iterations.
    pub fn reference_settings() -> Result<DefaultSettings<f64>, JointQpError> {
        DefaultSettingsBuilder::default()
            .verbose(false)
            .presolve_enable(false)
            .equilibrate_enable(false)
            .input_sparse_dropzeros(false)
            .max_iter(200)
            .tol_gap_abs(1e-14)
            .tol_gap_rel(1e-14)
            .tol_feas(1e-13)
            .tol_ktratio(1e-12)
            .iterative_refinement_enable(true)
            .build()
            .map_err(|e| JointQpError::Setup(e.to_string()))
    }

    /// [`JointQp::new`] with Clarabel settings of the caller's (data updates must stay allowed:
    /// presolve off).
    pub fn with_settings(
        n_soft: usize,
        weights: JointWeights,
        settings: DefaultSettings<f64>,
    ) -> Result<Self, JointQpError> {
        let max_iter = settings.max_iter;
        let n = N_INPUTS + n_soft;
        let m = n_soft + N_BOX_ROWS + n_soft;
        let mut p_diag = vec![
            2.0 * weights.tau_beta,
            2.0 * weights.tau_gamma,
            2.0 * weights.accel,
        ];
        p_diag.extend(std::iter::repeat_n(2.0 * weights.slack_quadratic, n_soft));
        let p = CscMatrix::new(n, n, (0..=n).collect(), (0..n).collect(), p_diag);
        let mut colptr = Vec::with_capacity(n + 1);
        let mut rowval = Vec::with_capacity(N_INPUTS * m + 2 * n_soft);
        let mut nzval = Vec::with_capacity(N_INPUTS * m + 2 * n_soft);
        for _ in 0..N_INPUTS {
            colptr.push(rowval.len());
            rowval.extend(0..m);
            nzval.extend(std::iter::repeat_n(1.0, m));
        }
        for i in 0..n_soft {
            colptr.push(rowval.len());
            rowval.extend([i, n_soft + N_BOX_ROWS + i]);
            nzval.extend([-1.0, -1.0]);
        }
        colptr.push(rowval.len());
        let a = CscMatrix::new(m, n, colptr, rowval, nzval.clone());
        let mut q = vec![0.0; n];
        for qi in q.iter_mut().skip(N_INPUTS) {
            *qi = weights.slack_linear;
        }
        let b = vec![1.0; m];
        let cones = [SupportedConeT::NonnegativeConeT(m)];
        let solver = DefaultSolver::new(&p, &q, &a, &b, &cones, settings)
            .map_err(|e| JointQpError::Setup(e.to_string()))?;
        if !solver.is_data_update_allowed() {
            return Err(JointQpError::Setup("data updates not allowed".into()));
        }
        let mut qp = JointQp {
            solver,
            n_soft,
            a_nz: nzval,
            b,
            q,
            row_scale: vec![1.0; n_soft],
            weights,
            max_iter,
            iterations: 0,
            active: ActiveSet::new(n_soft),
            fast_path: true,
            stats: JointStats::default(),
            last_path: SolvePath::None,
        };
        // The s_i >= 0 rows never change: input coefficients 0, b = 0, set once here.
        for i in 0..n_soft {
            qp.set_row(n_soft + N_BOX_ROWS + i, [0.0; N_INPUTS], 0.0);
        }
        // Warm-up at start-up, through the same path as a tick (data updates, then solve), on a
        // problem whose nominal breaks its soft rows: Clarabel's first solve allocates more than
        // the later ones, and that belongs here rather than in the first real tick.
        let soft = vec![
            Constraint {
                k0: -1.0,
                k_tb: 1.0,
                k_tg: 1.0,
                k_a: 1.0
            };
            n_soft
        ];
        let warm_up = JointProblem {
            nominal: (0.0, 0.0, 0.0),
            soft: &soft,
            accel_bounds: (-10.0, 10.0),
            tau_gamma_bounds: (-10.0, 10.0),
            torque_affine: [[0.0; 3], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]],
            torque_max: [10.0; 3],
        };
        // Clarabel's warm-up, not the fast path's: its first solve is the one that allocates.
        qp.fast_path = false;
        qp.solve(&warm_up);
        qp.fast_path = true;
        qp.iterations = 0;
        qp.stats = JointStats::default();
        qp.last_path = SolvePath::None;
        qp.active.clear();
        Ok(qp)
    }

    /// The number of soft rows this solver was built for.
    pub fn n_soft(&self) -> usize {
        self.n_soft
    }

    /// Clarabel's iteration count of the last tick (0 when the nominal was feasible).
    pub fn last_iterations(&self) -> u32 {
        self.iterations
    }

    /// The iteration bound.
    pub fn max_iter(&self) -> u32 {
        self.max_iter
    }

    /// Switches the active-set fast path on (the default) or off (every tick whose nominal
    /// is not feasible goes to Clarabel, counted as [`FastPathFailure::Disabled`]).
    pub fn set_fast_path(&mut self, on: bool) {
        self.fast_path = on;
        self.active.clear();
    }

    /// Forgets the last tick's active rows (the fast path's first guess), as a new solver
    /// would; the counts are kept.
    pub fn forget_warm_start(&mut self) {
        self.active.clear();
    }

    /// Whether the fast path is on.
    pub fn fast_path(&self) -> bool {
        self.fast_path
    }

    /// The counts since the solver was built.
    pub fn stats(&self) -> JointStats {
        self.stats
    }

    /// How the last tick was answered.
    pub fn last_path(&self) -> SolvePath {
        self.last_path
    }

    /// The fast path's working set (the last tick's answer's, or Clarabel's seed).
    pub fn active_set(&self) -> &ActiveSet {
        &self.active
    }

    /// The loaded problem as the fast path reads it.
    pub fn data(&self) -> QpData<'_> {
        qp_data(&self.a_nz, &self.b, &self.q, self.weights, self.n_soft)
    }

    /// The answer for inputs `u`: the largest slack the soft rows need there.
    fn answer(&self, u: [f64; N_INPUTS]) -> JointOutcome {
        let mut slack = (0.0, None);
        for i in 0..self.n_soft {
            let s = self.needed_slack(u, i);
            if s > SLACK_TOL * self.row_scale[i] && s > slack.0 {
                slack = (s, Some(i));
            }
        }
        JointOutcome::Solved {
            inputs: (u[0], u[1], u[2]),
            slack,
        }
    }

    /// The largest excess of A u over b beyond the acceptance tolerance over the rows in
    /// `rows` (<= 0: all of them hold), at zero slack.
    fn excess(&self, u: [f64; N_INPUTS], rows: std::ops::Range<usize>) -> f64 {
        let (_, m) = self.dims();
        let mut worst = f64::NEG_INFINITY;
        for i in rows {
            let mut lhs = 0.0;
            for (j, uj) in u.iter().enumerate() {
                lhs += self.a_nz[j * m + i] * uj;
            }
            worst = worst.max(lhs - self.b[i] - ACCEPT_TOL * (1.0 + self.b[i].abs()));
        }
        worst
    }

    /// Whether `u` satisfies every row (soft rows at zero slack).
    fn satisfies_all(&self, u: [f64; N_INPUTS]) -> bool {
        self.excess(u, 0..self.n_soft + N_BOX_ROWS) <= 0.0
    }

    /// Whether `u` satisfies the hard rows (the box on a, tau_gamma~ and the body torque).
    fn satisfies_hard(&self, u: [f64; N_INPUTS]) -> bool {
        self.excess(u, self.n_soft..self.n_soft + N_BOX_ROWS) <= 0.0
    }

    /// The slack soft row `i` needs at `u`, in the row's own (unscaled) units: how far
    /// `k0 + k . u >= 0` is from holding (0 when it holds).
    fn needed_slack(&self, u: [f64; N_INPUTS], i: usize) -> f64 {
        let (_, m) = self.dims();
        let mut lhs = 0.0;
        for (j, uj) in u.iter().enumerate() {
            lhs += self.a_nz[j * m + i] * uj;
        }
        (lhs - self.b[i]).max(0.0) * self.row_scale[i]
    }

    fn dims(&self) -> (usize, usize) {
        (N_INPUTS + self.n_soft, 2 * self.n_soft + N_BOX_ROWS)
    }

    /// Sets the input coefficients and the right-hand side of one row.
    fn set_row(&mut self, row: usize, coeffs: [f64; N_INPUTS], rhs: f64) {
        let (_, m) = self.dims();
        for (j, c) in coeffs.iter().enumerate() {
            self.a_nz[j * m + row] = *c;
        }
        self.b[row] = rhs;
    }

    /// Writes the problem into the solver's buffers (no allocation).
    fn load(&mut self, p: &JointProblem<'_>) {
        let w = self.weights;
        let (tb0, tg0, a0) = p.nominal;
        self.q[0] = -2.0 * w.tau_beta * tb0;
        self.q[1] = -2.0 * w.tau_gamma * tg0;
        self.q[2] = -2.0 * w.accel * a0;
        // k0 + k.u + s >= 0  <=>  -k.u - s <= k0, divided by the largest |k| when above 1.
        for i in 0..self.n_soft {
            let c = p.soft.get(i).copied().unwrap_or(Constraint {
                k0: 1.0,
                ..Constraint::default()
            });
            let scale = soft_row_scale(&c);
            self.row_scale[i] = scale;
            self.set_row(
                i,
                [-c.k_tb / scale, -c.k_tg / scale, -c.k_a / scale],
                c.k0 / scale,
            );
        }
        let row = self.n_soft;
        let (a_lo, a_hi) = p.accel_bounds;
        self.set_row(row, [0.0, 0.0, 1.0], a_hi);
        self.set_row(row + 1, [0.0, 0.0, -1.0], -a_lo);
        let (g_lo, g_hi) = p.tau_gamma_bounds;
        self.set_row(row + 2, [0.0, 1.0, 0.0], g_hi);
        self.set_row(row + 3, [0.0, -1.0, 0.0], -g_lo);
        let [t0, tb, tg] = p.torque_affine;
        for k in 0..3 {
            let r = row + 4 + 2 * k;
            self.set_row(r, [tb[k], tg[k], 0.0], p.torque_max[k] - t0[k]);
            self.set_row(r + 1, [-tb[k], -tg[k], 0.0], p.torque_max[k] + t0[k]);
        }
        // The s_i >= 0 rows have b = 0 and input coefficients 0, set once.
        for i in 0..self.n_soft {
            self.set_row(row + N_BOX_ROWS + i, [0.0; N_INPUTS], 0.0);
        }
    }

    /// Solves one tick. When the nominal input already satisfies every row it is the QP's
    /// answer (the QP is a projection) and nothing is solved. Otherwise the fast path answers
    /// if its answer passes the KKT check, and Clarabel if not. Allocation: none of ours;
    /// Clarabel's `solve()` makes one (its timer stack) when it runs; its first, larger solve
    /// is the warm-up in [`JointQp::new`] (tests/allocations.rs counts).
    pub fn solve(&mut self, p: &JointProblem<'_>) -> JointOutcome {
        self.load(p);
        self.iterations = 0;
        let (tb0, tg0, a0) = p.nominal;
        if self.satisfies_all([tb0, tg0, a0]) {
            self.stats.nominal += 1;
            self.last_path = SolvePath::Nominal;
            self.active.clear();
            return JointOutcome::Solved {
                inputs: p.nominal,
                slack: (0.0, None),
            };
        }
        let reason = if self.fast_path {
            let data = qp_data(&self.a_nz, &self.b, &self.q, self.weights, self.n_soft);
            match self.active.solve(&data) {
                Ok((u, changes)) if self.satisfies_hard(u) => {
                    self.stats.fast_path += 1;
                    self.stats.fast_path_changes += u64::from(changes);
                    self.last_path = SolvePath::FastPath(changes);
                    return self.answer(u);
                }
                // A KKT point breaks no hard row by more than PRIMAL_TOL; the check is kept so
                // that no answer skips the acceptance test Clarabel's answers pass.
                Ok(_) => FastPathFailure::Inaccurate,
                Err(reason) => reason,
            }
        } else {
            FastPathFailure::Disabled
        };
        self.stats.fallbacks[reason.index()] += 1;
        self.last_path = SolvePath::Clarabel(reason);
        let outcome = self.solve_clarabel();
        if matches!(outcome, JointOutcome::Rejected(_)) {
            self.stats.clarabel_rejected += 1;
        }
        outcome
    }

    /// Clarabel on the loaded problem, and our own check of its answer.
    fn solve_clarabel(&mut self) -> JointOutcome {
        self.active.clear();
        let updated = self
            .solver
            .update_q(&self.q)
            .and_then(|_| self.solver.update_A(&self.a_nz))
            .and_then(|_| self.solver.update_b(&self.b));
        if updated.is_err() {
            return JointOutcome::Rejected(SolverStatus::Unsolved);
        }
        self.solver.solve();
        let sol = &self.solver.solution;
        self.iterations = sol.iterations;
        let status = sol.status;
        if !matches!(status, SolverStatus::Solved | SolverStatus::AlmostSolved) {
            return JointOutcome::Rejected(status);
        }
        let (n, _) = self.dims();
        let x = &sol.x;
        if x.len() != n || !x.iter().all(|v| v.is_finite()) {
            return JointOutcome::Rejected(status);
        }
        // Our own check: every hard row within tolerance. The slack of each soft row is what the
        // inputs leave it (not Clarabel's s_i, which an `AlmostSolved` answer can leave a little
        // short): the answer is reported as relaxing exactly what it relaxes. An answer at
        // `MaxIterations` is not used: it is not a solution of the QP, and the documented
        // fallback (the paper cascade, braking: filter.rs) is what the fault matrix tests.
        let u = [x[0], x[1], x[2]];
        if !self.satisfies_hard(u) {
            return JointOutcome::Rejected(status);
        }
        if self.fast_path {
            // The next tick's guess: the rows Clarabel's answer holds with equality.
            let data = qp_data(&self.a_nz, &self.b, &self.q, self.weights, self.n_soft);
            let slacks = &self.solver.solution.x[N_INPUTS..];
            self.active.seed_from(&data, &u, slacks, SEED_TOL);
        }
        self.answer(u)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn c(k0: f64, k_tb: f64, k_tg: f64, k_a: f64) -> Constraint {
        Constraint {
            k0,
            k_tb,
            k_tg,
            k_a,
        }
    }

    /// The joint QP of sweep scenario 10458884226405059478 at t = 1.674 s as it was built before
    /// the grip rows were frozen at a reachable a: four obstacle rows whose coefficient on a is
    /// the one-tick step 2 (e . d) / dt (about 3000), and a slip row (index 4) that no input in
    /// the box satisfies. Unscaled, Clarabel returned `AlmostSolved` 4e-4 off its own rows and
    /// the tick fell back to the paper cascade.
    fn badly_scaled_infeasible() -> ([Constraint; 8], JointProblem<'static>) {
        let soft = [
            c(
                849.0685887221514,
                0.013825234580281176,
                0.0,
                -2935.7262034325886,
            ),
            c(
                1033.1437363103903,
                0.016064792392171512,
                0.0,
                -3558.7396329663397,
            ),
            c(
                -296.0584066410397,
                -0.021838897226871268,
                0.0,
                1051.3564271608952,
            ),
            c(
                446.9656643419119,
                -0.1101748041651831,
                0.0,
                -1554.9587583689877,
            ),
            c(
                -17.07259518274222,
                -0.014824296137078363,
                6.910871652810705,
                25.76578024696011,
            ),
            c(
                272.1660926862661,
                0.01482429613702152,
                6.91087165281067,
                0.8334503787714311,
            ),
            c(
                3.250575876803973,
                -0.00018397116398194413,
                0.0,
                0.5289660175346587,
            ),
            c(
                6.882870198105009,
                0.00018397116398194413,
                0.0,
                0.5276734962820138,
            ),
        ];
        let problem = JointProblem {
            nominal: (3.944363622042226, -5.331314033051447, 2.8417182761339657),
            soft: &[],
            accel_bounds: (0.26206344837171036, 0.3020634483717104),
            tau_gamma_bounds: (-26.469193007686272, -0.28925422777133214),
            torque_affine: [
                [
                    0.00031228543367529255,
                    -0.0004669459212467957,
                    -0.0018011662902424142,
                ],
                [0.0067654365199999004, 0.0, 0.00778134921601116],
                [0.0, 0.00285, 0.0],
            ],
            torque_max: [0.5, 0.5, 0.5],
        };
        (soft, problem)
    }

    fn weights() -> JointWeights {
        JointWeights {
            tau_beta: 1.0,
            tau_gamma: 0.1,
            accel: 3e4,
            slack_quadratic: 1e6,
            slack_linear: 1e6,
        }
    }

    #[test]
    fn a_badly_scaled_infeasible_tick_is_solved_and_its_slack_is_the_rows_shortfall() {
        let (soft, p) = badly_scaled_infeasible();
        let p = JointProblem { soft: &soft, ..p };
        let mut qp = JointQp::new(soft.len(), weights(), 50).expect("builds");
        let JointOutcome::Solved { inputs, slack } = qp.solve(&p) else {
            panic!("rejected: {:?}", qp.solve(&p));
        };
        let (tb, tg, a) = inputs;
        // Inside the box.
        assert!(
            a >= p.accel_bounds.0 - 1e-6 && a <= p.accel_bounds.1 + 1e-6,
            "a {a}"
        );
        assert!(tg <= p.tau_gamma_bounds.1 + 1e-6, "tau_gamma {tg}");
        // Row 4 is the one relaxed, by what the inputs leave it short.
        assert_eq!(slack.1, Some(4), "{slack:?}");
        let short = -soft[4].eval(tb, tg, a);
        assert!(
            (slack.0 - short).abs() < 1e-9 && short > 10.0,
            "{slack:?} {short}"
        );
    }

    /// A random joint problem: `n` soft rows of mixed scale (some obstacle-like, with a large
    /// coefficient on a), the box around a random nominal, a nominal that breaks some rows.
    fn random_problem(
        r: &mut crate::barrier::tests::Lcg,
        n: usize,
    ) -> (Vec<Constraint>, JointProblem<'static>) {
        let soft = (0..n)
            .map(|i| {
                let big = if i % 3 == 0 {
                    r.next(-3000.0, 3000.0)
                } else {
                    r.next(-2.0, 2.0)
                };
                c(r.next(-2.0, 6.0), r.next(-1.0, 1.0), r.next(-1.0, 1.0), big)
            })
            .collect();
        let a_mid = r.next(-2.0, 2.0);
        let g_hi = r.next(-1.0, 30.0);
        let problem = JointProblem {
            nominal: (r.next(-20.0, 20.0), r.next(-20.0, 20.0), r.next(-3.0, 3.0)),
            soft: &[],
            accel_bounds: (a_mid - r.next(0.0, 0.5), a_mid + r.next(0.0, 0.5)),
            tau_gamma_bounds: (g_hi - r.next(0.0, 40.0), g_hi),
            torque_affine: [
                [
                    r.next(-0.01, 0.01),
                    r.next(-0.01, 0.01),
                    r.next(-0.01, 0.01),
                ],
                [r.next(-0.01, 0.01), 0.0, r.next(-0.01, 0.01)],
                [0.0, 0.003, 0.0],
            ],
            torque_max: [0.5, 0.5, 0.5],
        };
        (soft, problem)
    }

    /// The QP's cost at `u` (each slack at what its row needs) and the worst excess of a hard row.
    fn cost(p: &JointProblem<'_>, u: (f64, f64, f64)) -> (f64, f64) {
        let w = weights();
        let (t0, g0, a0) = p.nominal;
        let mut f = w.tau_beta * (u.0 - t0).powi(2)
            + w.tau_gamma * (u.1 - g0).powi(2)
            + w.accel * (u.2 - a0).powi(2);
        for c in p.soft {
            let s = (-c.eval(u.0, u.1, u.2)).max(0.0) / soft_row_scale(c);
            f += w.slack_quadratic * s * s + w.slack_linear * s;
        }
        let mut worst = (u.2 - p.accel_bounds.1).max(p.accel_bounds.0 - u.2);
        worst = worst.max((u.1 - p.tau_gamma_bounds.1).max(p.tau_gamma_bounds.0 - u.1));
        let [t, tb, tg] = p.torque_affine;
        for k in 0..3 {
            worst = worst.max((t[k] + tb[k] * u.0 + tg[k] * u.1).abs() - p.torque_max[k]);
        }
        (f, worst)
    }

    fn solved(o: JointOutcome) -> ((f64, f64, f64), (f64, Option<usize>)) {
        match o {
            JointOutcome::Solved { inputs, slack } => (inputs, slack),
            JointOutcome::Rejected(s) => panic!("rejected: {s:?}"),
        }
    }

    #[test]
    fn the_fast_path_gives_clarabels_answer_on_random_problems() {
        let mut r = crate::barrier::tests::Lcg(7);
        let n = 7;
        let mut fast = JointQp::new(n, weights(), 50).expect("builds");
        let settings = JointQp::reference_settings().expect("settings");
        let mut clarabel = JointQp::with_settings(n, weights(), settings).expect("builds");
        clarabel.set_fast_path(false);
        let (mut compared, mut cheaper, mut worst) = (0, 0, 0.0_f64);
        for _ in 0..3000 {
            let (soft, p) = random_problem(&mut r, n);
            let p = JointProblem { soft: &soft, ..p };
            let (a, b) = (fast.solve(&p), clarabel.solve(&p));
            if matches!(a, JointOutcome::Rejected(_)) || matches!(b, JointOutcome::Rejected(_)) {
                continue;
            }
            if !matches!(fast.last_path(), SolvePath::FastPath(_)) {
                continue;
            }
            let (u, _) = solved(a);
            let (v, _) = solved(b);
            let d = (u.0 - v.0)
                .abs()
                .max((u.1 - v.1).abs())
                .max((u.2 - v.2).abs());
            compared += 1;
            if d > 1e-6 {
                // Clarabel stopped short (AlmostSolved): the fast path's answer must then be
                // feasible and cheaper.
                let (cu, hard_u) = cost(&p, u);
                let (cv, _) = cost(&p, v);
                assert!(
                    hard_u <= 1e-9 && cu < cv,
                    "{d:e}: {u:?} (cost {cu}) vs {v:?} (cost {cv})"
                );
                cheaper += 1;
            } else {
                worst = worst.max(d);
            }
        }
        let st = fast.stats();
        // Random problems, each cold (no last tick to start from), with up to seven rows broken
        // at once: the fast path answers about one in ten, Clarabel the others.
        assert!(
            compared > 250 && cheaper * 20 < compared,
            "{compared} compared, {cheaper} cheaper: {}",
            st.describe()
        );
        assert!(worst < 1e-6, "worst difference {worst:e}");
        assert_eq!(clarabel.stats().fast_path, 0);
        assert_eq!(
            clarabel.stats().fallbacks[FastPathFailure::Disabled.index()],
            clarabel.stats().solved()
        );
    }

    /// A problem with two obstacle-like rows broken by the nominal, solved by Clarabel, then
    /// its working set as the fast path finds it.
    fn two_active_rows() -> (Vec<Constraint>, JointProblem<'static>) {
        let soft = vec![
            c(-1.0, 1.0, 0.0, 0.2),
            c(-0.5, 0.0, 1.0, -0.1),
            c(5.0, 1.0, 1.0, 0.0),
        ];
        let problem = JointProblem {
            nominal: (0.0, 0.0, 0.0),
            soft: &[],
            accel_bounds: (-1.0, 1.0),
            tau_gamma_bounds: (-10.0, 10.0),
            torque_affine: [[0.0; 3], [0.001, 0.0, 0.0], [0.0, 0.001, 0.0]],
            torque_max: [0.5, 0.5, 0.5],
        };
        (soft, problem)
    }

    #[test]
    fn a_wrong_working_set_fails_the_kkt_check_and_is_corrected() {
        use active_set::SoftRow::{Edge, Off, Relaxed};
        let (soft, p) = two_active_rows();
        let p = JointProblem { soft: &soft, ..p };
        let mut clarabel = JointQp::new(3, weights(), 50).expect("builds");
        clarabel.set_fast_path(false);
        let (want, _) = solved(clarabel.solve(&p));
        let mut qp = JointQp::new(3, weights(), 50).expect("builds");
        let (got, _) = solved(qp.solve(&p));
        assert!(
            matches!(qp.last_path(), SolvePath::FastPath(_)),
            "{:?}",
            qp.last_path()
        );
        assert!(
            (got.0 - want.0).abs() < 1e-6
                && (got.1 - want.1).abs() < 1e-6
                && (got.2 - want.2).abs() < 1e-6
        );
        // Both broken rows hold with equality at the answer; the third has room.
        assert_eq!(qp.active_set().soft(), &[Edge, Edge, Off]);
        assert!(qp.active_set().is_optimal(&qp.data()));
        let right = *qp.active_set().boxed();
        // Wrong sets: a needed row left out (primal), a free row held (its multiplier is
        // negative), a row relaxed that need not be (its slack would be negative).
        for wrong in [
            [Edge, Off, Off],
            [Edge, Edge, Edge],
            [Relaxed, Edge, Off],
            [Off, Off, Off],
        ] {
            let mut set = qp.active_set().clone();
            set.set(&wrong, right);
            assert!(
                !set.is_optimal(&qp.data()),
                "{wrong:?} passed the KKT check"
            );
            // From the wrong set the updates find the right one and the same answer.
            let mut fixed = JointQp::new(3, weights(), 50).expect("builds");
            fixed.load(&p);
            fixed.active.set(&wrong, right);
            let data = qp_data(&fixed.a_nz, &fixed.b, &fixed.q, fixed.weights, fixed.n_soft);
            let (u, changes) = fixed
                .active
                .solve(&data)
                .unwrap_or_else(|e| panic!("{wrong:?}: {e:?}"));
            assert!(changes >= 1, "{wrong:?}");
            assert!(
                (u[0] - want.0).abs() < 1e-6
                    && (u[1] - want.1).abs() < 1e-6
                    && (u[2] - want.2).abs() < 1e-6,
                "{wrong:?}"
            );
            assert_eq!(fixed.active_set().soft(), &[Edge, Edge, Off], "{wrong:?}");
        }
    }

    #[test]
    fn a_relaxed_row_is_solved_by_the_fast_path_with_clarabels_slack() {
        // The badly scaled case: its slip row cannot hold in the box, so it is relaxed.
        let (soft, p) = badly_scaled_infeasible();
        let p = JointProblem { soft: &soft, ..p };
        let settings = JointQp::reference_settings().expect("settings");
        let mut clarabel = JointQp::with_settings(soft.len(), weights(), settings).expect("builds");
        clarabel.set_fast_path(false);
        let (want, want_slack) = solved(clarabel.solve(&p));
        let mut qp = JointQp::new(soft.len(), weights(), 50).expect("builds");
        let (got, slack) = solved(qp.solve(&p));
        // Cold, it may take Clarabel; warm (the same problem again), the fast path answers.
        let (again, slack_again) = solved(qp.solve(&p));
        assert!(
            matches!(qp.last_path(), SolvePath::FastPath(_)),
            "{:?}",
            qp.last_path()
        );
        // The first answer may be the hot path's Clarabel (1e-8): its own accuracy.
        assert!(
            (got.0 - want.0).abs() < 1e-4 && slack.1 == want_slack.1,
            "{got:?} {slack:?}"
        );
        let (u, s) = (again, slack_again);
        assert!(
            (u.0 - want.0).abs() < 1e-6
                && (u.1 - want.1).abs() < 1e-6
                && (u.2 - want.2).abs() < 1e-6,
            "{u:?} {want:?}"
        );
        assert_eq!(s.1, want_slack.1);
        assert!(
            (s.0 - want_slack.0).abs() < 1e-6 * (1.0 + want_slack.0),
            "{s:?} {want_slack:?}"
        );
        assert!(qp
            .active_set()
            .soft()
            .contains(&active_set::SoftRow::Relaxed));
    }

    #[test]
    fn every_tick_is_counted_once_by_its_path() {
        let mut r = crate::barrier::tests::Lcg(11);
        let mut qp = JointQp::new(5, weights(), 50).expect("builds");
        let mut by_path = [0u64; 3];
        for k in 0..400 {
            let (soft, p) = random_problem(&mut r, 5);
            // Every 4th tick the nominal is feasible: rows with room everywhere.
            let (soft, p) = if k % 4 == 0 {
                let a = p.accel_bounds;
                let g = p.tau_gamma_bounds;
                let inside = (0.0, 0.5 * (g.0 + g.1), 0.5 * (a.0 + a.1));
                (
                    vec![c(1.0, 0.0, 0.0, 0.0); 5],
                    JointProblem {
                        nominal: inside,
                        ..p
                    },
                )
            } else {
                (soft, p)
            };
            let p = JointProblem { soft: &soft, ..p };
            qp.solve(&p);
            match qp.last_path() {
                SolvePath::Nominal => by_path[0] += 1,
                SolvePath::FastPath(_) => by_path[1] += 1,
                SolvePath::Clarabel(_) => by_path[2] += 1,
                SolvePath::None => panic!("tick {k} not recorded"),
            }
        }
        let st = qp.stats();
        assert_eq!([st.nominal, st.fast_path, st.clarabel()], by_path);
        assert!(st.nominal >= 100);
        assert_eq!(st.nominal + st.solved(), 400);
    }
}
