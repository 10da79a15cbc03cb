//! The joint ECBF-QP, solved by Clarabel.
//!
//! Decision x = [tau_beta~, tau_gamma~, a, s_1 .. s_k]: the virtual torques, the commanded
//! acceleration along the heading a = V' [m/s^2] (it sets the thrust), and one slack per soft
//! row. Cost: w_b (tau_beta~ - tau_beta0)^2 + w_g (tau_gamma~ - tau_gamma0)^2 + w_a (a - a0)^2
//! + sum_i (rho s_i^2 + rho1 s_i). Constraints, all `A x <= b`:
//! * the soft rows, each `k0 + k . u + s_i >= 0` with its own slack (a shared slack would let
//!   one infeasible row relax all the others for free): the barrier conditions;
//! * hard bounds: on a (thrust limits, jerk limit, speed limit), on tau_gamma~ (the pitch
//!   range) and the body-torque box per axis;
//! * s_i >= 0.
//!
//! The solver is built once (see [`JointQp::new`] for the layout of A) and only its data are
//! updated per tick.

use clarabel::algebra::CscMatrix;
use clarabel::solver::{
    DefaultSettings, DefaultSettingsBuilder, DefaultSolver, IPSolver, SolverStatus, SupportedConeT,
};

use crate::barrier::Constraint;

/// Number of input variables (tau_beta~, tau_gamma~, a).
const N_INPUTS: usize = 3;
/// Acceleration (2), tau_gamma~ (2) and torque (6) rows.
const N_BOX_ROWS: usize = 10;

/// Tolerance of our own check of Clarabel's answer (constraint units).
pub const ACCEPT_TOL: f64 = 1e-6;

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
    /// Clarabel's status was not Solved/AlmostSolved, or its answer failed our own check.
    Rejected(SolverStatus),
}

/// Why the joint QP could not be built.
#[derive(Debug, thiserror::Error)]
pub enum JointQpError {
    /// Clarabel refused the problem or the settings.
    #[error("clarabel could not set up the joint QP: {0}")]
    Setup(String),
}

/// A reusable joint QP for a fixed number of soft rows.
pub struct JointQp {
    solver: DefaultSolver<f64>,
    n_soft: usize,
    /// A's nonzeros in CSC order: the input columns first (column-major, m each).
    a_nz: Vec<f64>,
    b: Vec<f64>,
    q: Vec<f64>,
    weights: JointWeights,
    max_iter: u32,
    iterations: u32,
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
        let solver = DefaultSolver::new(&p, &q, &a, &b, &cones, Self::settings(max_iter)?)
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
            weights,
            max_iter,
            iterations: 0,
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
        qp.solve(&warm_up);
        qp.iterations = 0;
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

    /// The largest excess of A x over b beyond the acceptance tolerance (<= 0: all rows hold),
    /// for inputs `u` and slacks `s` (None: all slacks 0).
    fn violation(&self, u: [f64; N_INPUTS], s: Option<&[f64]>) -> f64 {
        let (_, m) = self.dims();
        let slack = |i: usize| s.and_then(|s| s.get(i)).copied().unwrap_or(0.0);
        let mut worst = f64::NEG_INFINITY;
        for i in 0..m {
            let mut lhs = 0.0;
            for (j, uj) in u.iter().enumerate() {
                lhs += self.a_nz[j * m + i] * uj;
            }
            if i < self.n_soft {
                lhs -= slack(i);
            } else if i >= self.n_soft + N_BOX_ROWS {
                lhs -= slack(i - self.n_soft - N_BOX_ROWS);
            }
            worst = worst.max(lhs - self.b[i] - ACCEPT_TOL * (1.0 + self.b[i].abs()));
        }
        worst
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
        // k0 + k.u + s >= 0  <=>  -k.u - s <= k0.
        for i in 0..self.n_soft {
            let c = p.soft.get(i).copied().unwrap_or(Constraint {
                k0: 1.0,
                ..Constraint::default()
            });
            self.set_row(i, [-c.k_tb, -c.k_tg, -c.k_a], c.k0);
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
    /// answer (the QP is a projection) and Clarabel is not called. Allocation: none of ours;
    /// Clarabel's `solve()` makes one (its timer stack) when it runs; its first, larger solve
    /// is the warm-up in [`JointQp::new`] (tests/allocations.rs counts).
    pub fn solve(&mut self, p: &JointProblem<'_>) -> JointOutcome {
        self.load(p);
        self.iterations = 0;
        let (tb0, tg0, a0) = p.nominal;
        if self.violation([tb0, tg0, a0], None) <= 0.0 {
            return JointOutcome::Solved {
                inputs: p.nominal,
                slack: (0.0, None),
            };
        }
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
        if !matches!(
            sol.status,
            SolverStatus::Solved | SolverStatus::AlmostSolved
        ) {
            return JointOutcome::Rejected(sol.status);
        }
        let (n, _) = self.dims();
        let x = &sol.x;
        if x.len() != n || !x.iter().all(|v| v.is_finite()) {
            return JointOutcome::Rejected(sol.status);
        }
        // Our own check: every row of A x <= b within tolerance.
        let (inputs, slacks) = x.split_at(N_INPUTS);
        if self.violation([inputs[0], inputs[1], inputs[2]], Some(slacks)) > 0.0 {
            return JointOutcome::Rejected(sol.status);
        }
        let mut slack = (0.0, None);
        for i in 0..self.n_soft {
            let s = x[N_INPUTS + i];
            if s > 1e-6 && s > slack.0 {
                slack = (s, Some(i));
            }
        }
        JointOutcome::Solved {
            inputs: (x[0], x[1], x[2]),
            slack,
        }
    }
}
