//! The joint ECBF-QP, solved by Clarabel.
//!
//! Decision x = [tau_beta~, tau_gamma~, a, s_obst, s_slip] (a = commanded V' [m/s^2], s the
//! slacks). Cost: w_b (tau_beta~ - tau_beta0)^2 + w_g (tau_gamma~ - tau_gamma0)^2 + w_a (a - a0)^2
//! + rho (s_obst^2 + s_slip^2) + rho1 (s_obst + s_slip). Constraints, all `A x <= b`:
//! one row per obstacle ECBF (relaxed by s_obst), four slip rows (the ECBF and the next-tick
//! condition, each side, relaxed by s_slip), the thrust box, the body-torque box per axis, and
//! s >= 0. The solver is built once with a dense constraint matrix (every entry listed, so no
//! coefficient is dropped as a structural zero) and only its data are updated per tick.

use clarabel::algebra::CscMatrix;
use clarabel::solver::{
    DefaultSettings, DefaultSettingsBuilder, DefaultSolver, IPSolver, SolverStatus, SupportedConeT,
};

use crate::barrier::Constraint;

/// Number of decision variables.
pub const N_VARS: usize = 5;
const S_OBST: usize = 3;
const S_SLIP: usize = 4;
/// Slip rows: ECBF and next-tick, both sides.
pub const N_SLIP_ROWS: usize = 4;
/// Thrust (2), torque (6), slacks (2).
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
    /// rho1, linear slack penalty (exact-penalty part: slack stays 0 while the QP is feasible).
    pub slack_linear: f64,
}

/// The per-tick data of the joint QP.
#[derive(Debug, Clone, Copy)]
pub struct JointProblem<'a> {
    /// Nominal (tau_beta~, tau_gamma~, a).
    pub nominal: (f64, f64, f64),
    /// One ECBF row per obstacle.
    pub obstacles: &'a [Constraint],
    /// The slip rows.
    pub slip: &'a [Constraint; N_SLIP_ROWS],
    /// Thrust as an affine function of a: f = f0 + fa a, and its bounds [N].
    pub thrust_affine: (f64, f64),
    /// Thrust bounds [min, max] [N].
    pub thrust_bounds: (f64, f64),
    /// Body torque tau^b = t0 + tb tau_beta~ + tg tau_gamma~ per axis.
    pub torque_affine: [[f64; 3]; 3],
    /// |tau^b_k| <= max [N m].
    pub torque_max: [f64; 3],
}

/// What the joint QP returned.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum JointOutcome {
    /// Accepted solution (tau_beta~, tau_gamma~, a) and the slacks (obstacle, slip).
    Solved {
        /// The filtered inputs.
        inputs: (f64, f64, f64),
        /// The slacks that were needed, 0 when every barrier holds.
        slack: (f64, f64),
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

/// A reusable joint QP for a fixed number of obstacles.
pub struct JointQp {
    solver: DefaultSolver<f64>,
    n_obst: usize,
    a_dense: Vec<f64>,
    b: Vec<f64>,
    q: Vec<f64>,
    weights: JointWeights,
    max_iter: u32,
}

impl std::fmt::Debug for JointQp {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("JointQp")
            .field("n_obst", &self.n_obst)
            .finish()
    }
}

impl JointQp {
    /// Clarabel settings for the hot path: quiet, no presolve (so data updates are allowed),
    /// no equilibration (Clarabel.rs issue 217: it stalled about 1 in 10,000 small instances),
    /// bounded by iterations rather than `time_limit` (issue 233: that clock grows on reuse).
    pub fn settings(max_iter: u32) -> Result<DefaultSettings<f64>, JointQpError> {
        DefaultSettingsBuilder::default()
            .verbose(false)
            .presolve_enable(false)
            .equilibrate_enable(false)
            .input_sparse_dropzeros(false)
            .max_iter(max_iter)
            .build()
            .map_err(|e| JointQpError::Setup(e.to_string()))
    }

    /// Builds the solver once for `n_obst` obstacles.
    pub fn new(n_obst: usize, weights: JointWeights, max_iter: u32) -> Result<Self, JointQpError> {
        let m = n_obst + N_SLIP_ROWS + N_BOX_ROWS;
        let p = CscMatrix::new(
            N_VARS,
            N_VARS,
            (0..=N_VARS).collect(),
            (0..N_VARS).collect(),
            vec![
                2.0 * weights.tau_beta,
                2.0 * weights.tau_gamma,
                2.0 * weights.accel,
                2.0 * weights.slack_quadratic,
                2.0 * weights.slack_quadratic,
            ],
        );
        // Dense A, column-major, every entry listed; start from a feasible dummy (all ones).
        let colptr = (0..=N_VARS).map(|j| j * m).collect();
        let rowval = (0..N_VARS).flat_map(|_| 0..m).collect();
        let a = CscMatrix::new(m, N_VARS, colptr, rowval, vec![1.0; m * N_VARS]);
        let q = vec![0.0; N_VARS];
        let b = vec![1.0; m];
        let cones = [SupportedConeT::NonnegativeConeT(m)];
        let solver = DefaultSolver::new(&p, &q, &a, &b, &cones, Self::settings(max_iter)?)
            .map_err(|e| JointQpError::Setup(e.to_string()))?;
        if !solver.is_data_update_allowed() {
            return Err(JointQpError::Setup("data updates not allowed".into()));
        }
        Ok(JointQp {
            solver,
            n_obst,
            a_dense: vec![0.0; m * N_VARS],
            b,
            q,
            weights,
            max_iter,
        })
    }

    /// The number of obstacle rows this solver was built for.
    pub fn n_obstacles(&self) -> usize {
        self.n_obst
    }

    /// The iteration bound.
    pub fn max_iter(&self) -> u32 {
        self.max_iter
    }

    fn rows(&self) -> usize {
        self.n_obst + N_SLIP_ROWS + N_BOX_ROWS
    }

    fn set_row(&mut self, row: usize, coeffs: [f64; N_VARS], rhs: f64) {
        let m = self.rows();
        for (j, c) in coeffs.iter().enumerate() {
            self.a_dense[j * m + row] = *c;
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
        self.q[S_OBST] = w.slack_linear;
        self.q[S_SLIP] = w.slack_linear;
        let mut row = 0;
        // k0 + k.x + s >= 0  <=>  -k.x - s <= k0.
        for i in 0..self.n_obst {
            let c = p.obstacles.get(i).copied().unwrap_or_default();
            self.set_row(row, [-c.k_tb, -c.k_tg, -c.k_a, -1.0, 0.0], c.k0);
            row += 1;
        }
        for c in p.slip.iter() {
            self.set_row(row, [-c.k_tb, -c.k_tg, -c.k_a, 0.0, -1.0], c.k0);
            row += 1;
        }
        let (f0, fa) = p.thrust_affine;
        let (fmin, fmax) = p.thrust_bounds;
        self.set_row(row, [0.0, 0.0, fa, 0.0, 0.0], fmax - f0);
        self.set_row(row + 1, [0.0, 0.0, -fa, 0.0, 0.0], f0 - fmin);
        row += 2;
        let [t0, tb, tg] = p.torque_affine;
        for k in 0..3 {
            self.set_row(row, [tb[k], tg[k], 0.0, 0.0, 0.0], p.torque_max[k] - t0[k]);
            self.set_row(
                row + 1,
                [-tb[k], -tg[k], 0.0, 0.0, 0.0],
                p.torque_max[k] + t0[k],
            );
            row += 2;
        }
        self.set_row(row, [0.0, 0.0, 0.0, -1.0, 0.0], 0.0);
        self.set_row(row + 1, [0.0, 0.0, 0.0, 0.0, -1.0], 0.0);
    }

    /// Solves one tick. Allocation: none of ours; Clarabel's `solve()` makes one (its timers).
    pub fn solve(&mut self, p: &JointProblem<'_>) -> JointOutcome {
        self.load(p);
        let updated = self
            .solver
            .update_q(&self.q)
            .and_then(|_| self.solver.update_A(&self.a_dense))
            .and_then(|_| self.solver.update_b(&self.b));
        if updated.is_err() {
            return JointOutcome::Rejected(SolverStatus::Unsolved);
        }
        self.solver.solve();
        let sol = &self.solver.solution;
        if !matches!(
            sol.status,
            SolverStatus::Solved | SolverStatus::AlmostSolved
        ) {
            return JointOutcome::Rejected(sol.status);
        }
        let x = &sol.x;
        if x.len() != N_VARS || !x.iter().all(|v| v.is_finite()) {
            return JointOutcome::Rejected(sol.status);
        }
        // Our own check: every row of A x <= b within tolerance.
        let m = self.rows();
        for i in 0..m {
            let mut lhs = 0.0;
            for (j, xj) in x.iter().enumerate() {
                lhs += self.a_dense[j * m + i] * xj;
            }
            if lhs > self.b[i] + ACCEPT_TOL * (1.0 + self.b[i].abs()) {
                return JointOutcome::Rejected(sol.status);
            }
        }
        JointOutcome::Solved {
            inputs: (x[0], x[1], x[2]),
            slack: (x[S_OBST].max(0.0), x[S_SLIP].max(0.0)),
        }
    }
}
