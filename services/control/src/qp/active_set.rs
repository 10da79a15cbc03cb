//! The joint QP's active-set fast path: a guessed working set, the small equality-constrained
//! KKT system it gives, and a check of the full QP's KKT conditions that decides whether the
//! answer is the QP's solution.
//!
//! The QP (see [`super`]) is strictly convex: its Hessian is diag(2 w_b, 2 w_g, 2 w_a, 2 rho ..)
//! with every weight positive, so its solution is unique and a point that satisfies the KKT
//! conditions is that solution. The slacks are eliminated: given u, each soft row i is in one
//! of three states,
//! * `Off`: r_i = g_i . u - b_i < 0, s_i = 0, its multiplier lambda_i = 0;
//! * `Edge`: r_i = 0, s_i = 0, 0 <= lambda_i <= rho1 (the `s_i >= 0` row takes rho1 - lambda_i);
//! * `Relaxed`: s_i = r_i > 0, lambda_i = 2 rho s_i + rho1 (stationarity in s_i),
//!
//! and each box row is active (a_r . u = b_r, mu_r >= 0) or not (mu_r = 0); the box rows come
//! in pairs (upper, lower) and a pair with both rows active (equal bounds) is one equality
//! whose multiplier's sign picks the row that carries it. For a working set
//! the inputs solve min_u sum_j w_j (u_j - u0_j)^2 + sum_{Relaxed} (rho r_i^2 + rho1 r_i) subject
//! to the `Edge` and active box rows as equalities: a 3-variable KKT system with at most three
//! equalities, solved on the stack. The answer is accepted only if the full QP's KKT conditions
//! hold at (u, s, lambda, mu) to [`PRIMAL_TOL`], [`DUAL_TOL`] and [`STATIONARITY_TOL`]; otherwise
//! the most violated condition changes the working set by one row, at most [`MAX_SOLVES`] times.

// The 3x3 linear algebra is written with explicit indices, as the formulas read.
#![allow(clippy::needless_range_loop)]

use super::{N_BOX_ROWS, N_INPUTS};

/// Working sets checked per tick before the tick goes to Clarabel (the trial solves of a
/// swap, [`ActiveSet::solve`], aside).
pub const MAX_SOLVES: u32 = 8;

/// A row's residual may exceed 0 by this, relative to the size of its terms
/// (1 + |b| + sum_j |g_j u_j|).
pub const PRIMAL_TOL: f64 = 1e-9;

/// A multiplier may leave its range by this, relative to the size of the cost's gradient
/// (1 + max_j |P_j u_j| + |q_j|).
pub const DUAL_TOL: f64 = 1e-12;

/// The stationarity residual per input may be this, relative to the sum of the magnitudes of
/// its terms.
pub const STATIONARITY_TOL: f64 = 1e-9;

/// Where a soft row stands in the working set.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SoftRow {
    /// Inactive: the barrier holds with room, no slack.
    Off,
    /// Active at zero slack: the barrier holds with equality.
    Edge,
    /// Relaxed: the slack takes up the row's shortfall.
    Relaxed,
}

/// Why the fast path left a tick to Clarabel.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FastPathFailure {
    /// The fast path is switched off ([`super::JointQp::set_fast_path`]).
    Disabled,
    /// [`MAX_SOLVES`] working sets were tried and none passed the KKT check.
    UpdateLimit,
    /// A fourth equality was needed: more than three rows active on three inputs.
    WorkingSetFull,
    /// The equality rows of the working set are (nearly) linearly dependent.
    Singular,
    /// A row of the working set's equalities is not met by the solve (round-off), or the
    /// stationarity residual is above tolerance.
    Inaccurate,
}

impl FastPathFailure {
    /// Every reason, in the order of [`FastPathFailure::index`].
    pub const ALL: [FastPathFailure; 5] = [
        FastPathFailure::Disabled,
        FastPathFailure::UpdateLimit,
        FastPathFailure::WorkingSetFull,
        FastPathFailure::Singular,
        FastPathFailure::Inaccurate,
    ];

    /// A short name for reports.
    pub fn name(self) -> &'static str {
        match self {
            FastPathFailure::Disabled => "disabled",
            FastPathFailure::UpdateLimit => "update limit",
            FastPathFailure::WorkingSetFull => "working set full",
            FastPathFailure::Singular => "singular",
            FastPathFailure::Inaccurate => "inaccurate",
        }
    }

    /// Position in [`FastPathFailure::ALL`].
    pub fn index(self) -> usize {
        match self {
            FastPathFailure::Disabled => 0,
            FastPathFailure::UpdateLimit => 1,
            FastPathFailure::WorkingSetFull => 2,
            FastPathFailure::Singular => 3,
            FastPathFailure::Inaccurate => 4,
        }
    }
}

/// The loaded QP as the fast path reads it (the same buffers Clarabel is given).
#[derive(Debug, Clone, Copy)]
pub struct QpData<'a> {
    /// A's input columns, column-major, `m` rows each (soft rows, box rows, `s >= 0` rows).
    pub a_inputs: &'a [f64],
    /// b, `m` entries.
    pub b: &'a [f64],
    /// The diagonal of P on the inputs: 2 w_b, 2 w_g, 2 w_a.
    pub p_inputs: [f64; N_INPUTS],
    /// q on the inputs.
    pub q_inputs: [f64; N_INPUTS],
    /// 2 rho: P on each slack.
    pub p_slack: f64,
    /// rho1: q on each slack.
    pub q_slack: f64,
    /// The number of soft rows.
    pub n_soft: usize,
}

impl QpData<'_> {
    fn m(&self) -> usize {
        2 * self.n_soft + N_BOX_ROWS
    }

    /// The input coefficients of row `r` (soft rows first, then the box rows).
    fn row(&self, r: usize) -> [f64; N_INPUTS] {
        let m = self.m();
        [
            self.a_inputs[r],
            self.a_inputs[m + r],
            self.a_inputs[2 * m + r],
        ]
    }

    /// Residual a . u - b of row `r` and the size of its terms.
    fn residual(&self, r: usize, u: &[f64; N_INPUTS]) -> (f64, f64) {
        let g = self.row(r);
        let dot = g[0] * u[0] + g[1] * u[1] + g[2] * u[2];
        let size = 1.0 + self.b[r].abs() + (g[0] * u[0]).abs() + (g[1] * u[1]).abs();
        (dot - self.b[r], size + (g[2] * u[2]).abs())
    }
}

/// The working set and the answer it gave.
#[derive(Debug, Clone)]
pub struct ActiveSet {
    soft: Vec<SoftRow>,
    boxed: [bool; N_BOX_ROWS],
}

/// The working set's solve: the inputs and the multipliers of its equality rows.
#[derive(Debug, Clone, Copy)]
struct Candidate {
    u: [f64; N_INPUTS],
    /// Rows (index into A) of the equalities, and their multipliers.
    eq_rows: [usize; N_INPUTS],
    nu: [f64; N_INPUTS],
    n_eq: usize,
}

/// One change of the working set that the KKT check asks for.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Change {
    /// Soft row to a new state.
    Soft(usize, SoftRow),
    /// Box row on or off.
    Box(usize, bool),
}

/// What the KKT check found.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Verdict {
    /// Every condition holds: the candidate is the QP's solution.
    Optimal,
    /// The most violated multiplier or row, and the change that addresses it.
    Change(Change),
    /// The solve itself is off (an equality row or stationarity).
    Inaccurate,
}

impl ActiveSet {
    /// An empty working set for `n_soft` soft rows (allocates once, here).
    pub fn new(n_soft: usize) -> Self {
        ActiveSet {
            soft: vec![SoftRow::Off; n_soft],
            boxed: [false; N_BOX_ROWS],
        }
    }

    /// Every row inactive: the working set of a tick whose nominal input is feasible.
    pub fn clear(&mut self) {
        self.soft.fill(SoftRow::Off);
        self.boxed = [false; N_BOX_ROWS];
    }

    /// The soft rows' states.
    pub fn soft(&self) -> &[SoftRow] {
        &self.soft
    }

    /// Which box rows are active (a_hi, a_lo, tau_gamma hi, lo, torque rows).
    pub fn boxed(&self) -> &[bool; N_BOX_ROWS] {
        &self.boxed
    }

    /// Sets the working set directly (tests, and the seed from a Clarabel answer).
    pub fn set(&mut self, soft: &[SoftRow], boxed: [bool; N_BOX_ROWS]) {
        for (s, v) in self.soft.iter_mut().zip(soft) {
            *s = *v;
        }
        self.boxed = boxed;
    }

    /// The working set that Clarabel's answer `u` (with slacks `s`) implies: rows within `tol`
    /// of holding with equality are active, slacks above `tol` are relaxed rows. More than
    /// three equalities are not a working set the fast path can use: then it is cleared.
    pub fn seed_from(&mut self, d: &QpData<'_>, u: &[f64; N_INPUTS], s: &[f64], tol: f64) {
        let mut n_eq = 0;
        for i in 0..d.n_soft {
            let (r, size) = d.residual(i, u);
            self.soft[i] = if s.get(i).copied().unwrap_or(0.0) > tol * size {
                SoftRow::Relaxed
            } else if r > -tol * size {
                n_eq += 1;
                SoftRow::Edge
            } else {
                SoftRow::Off
            };
        }
        for j in 0..N_BOX_ROWS {
            let (r, size) = d.residual(d.n_soft + j, u);
            self.boxed[j] = r > -tol * size;
            n_eq += usize::from(self.boxed[j]);
        }
        if n_eq > N_INPUTS {
            self.clear();
        }
    }

    /// Solves the QP from the current working set, changing it one row at a time until the
    /// KKT check passes. On success the working set is the solution's (the next tick's guess)
    /// and the answer is the inputs and the number of changes made.
    pub fn solve(&mut self, d: &QpData<'_>) -> Result<([f64; N_INPUTS], u32), FastPathFailure> {
        let mut solves = 0;
        // A guess that does not solve (its rows dependent) is dropped: from the empty set the
        // system is H alone, positive definite.
        let mut c = match self.solve_working_set(d) {
            Ok(c) => c,
            Err(_) => {
                self.clear();
                self.solve_working_set(d)?
            }
        };
        while solves < MAX_SOLVES {
            solves += 1;
            let change = match self.check(d, &c) {
                Verdict::Optimal => return Ok((c.u, solves - 1)),
                Verdict::Inaccurate => return Err(FastPathFailure::Inaccurate),
                Verdict::Change(change) => change,
            };
            let adds = self.apply(change);
            c = match self.solve_working_set(d) {
                Ok(next) => next,
                Err(e @ (FastPathFailure::WorkingSetFull | FastPathFailure::Singular)) if adds => {
                    // The new row is one too many, or parallel to one held: it replaces one of
                    // the held equalities (a degenerate vertex has more active rows than
                    // inputs; three of them carry the multipliers).
                    self.swap_in(d, change, c, e)?
                }
                Err(e) => return Err(e),
            };
        }
        Err(FastPathFailure::UpdateLimit)
    }

    /// After `added` made the working set full or singular: drops each equality of the
    /// previous solve `prev` in turn and keeps the first set that solves, preferring one that
    /// passes the KKT check. `why` is returned when none solves.
    fn swap_in(
        &mut self,
        d: &QpData<'_>,
        added: Change,
        prev: Candidate,
        why: FastPathFailure,
    ) -> Result<Candidate, FastPathFailure> {
        let mut fallback: Option<(Change, Candidate)> = None;
        for k in 0..prev.n_eq {
            let row = prev.eq_rows[k];
            let drop = if row < d.n_soft {
                Change::Soft(row, SoftRow::Off)
            } else {
                Change::Box(row - d.n_soft, false)
            };
            if drop == added {
                continue;
            }
            let undo = self.set_change(drop);
            if let Ok(c) = self.solve_working_set(d) {
                if self.check(d, &c) == Verdict::Optimal {
                    return Ok(c);
                }
                if fallback.is_none() {
                    fallback = Some((drop, c));
                }
            }
            self.set_change(undo);
        }
        match fallback {
            Some((drop, c)) => {
                self.set_change(drop);
                Ok(c)
            }
            None => Err(why),
        }
    }

    /// Applies `change` and returns the change that undoes it.
    fn set_change(&mut self, change: Change) -> Change {
        match change {
            Change::Soft(i, state) => Change::Soft(i, std::mem::replace(&mut self.soft[i], state)),
            Change::Box(j, on) => Change::Box(j, std::mem::replace(&mut self.boxed[j], on)),
        }
    }

    /// Whether the current working set, solved, passes the KKT check as it is (no changes).
    pub fn is_optimal(&self, d: &QpData<'_>) -> bool {
        self.solve_working_set(d)
            .is_ok_and(|c| self.check(d, &c) == Verdict::Optimal)
    }

    /// Applies `change`; returns whether it adds an equality to the working set.
    fn apply(&mut self, change: Change) -> bool {
        let adds = match change {
            Change::Soft(i, state) => state == SoftRow::Edge && self.soft[i] != SoftRow::Edge,
            // The second row of an active pair adds no equality (see solve_working_set).
            Change::Box(j, on) => on && !self.boxed[j] && !self.boxed[j ^ 1],
        };
        self.set_change(change);
        adds
    }

    /// The inputs that minimise the cost with the `Relaxed` rows' penalties, subject to the
    /// `Edge` and active box rows as equalities: H u + c + C' nu = 0, C u = d, by the Schur
    /// complement (H = L L' is 3x3 and positive definite, S = C H^-1 C' at most 3x3).
    fn solve_working_set(&self, d: &QpData<'_>) -> Result<Candidate, FastPathFailure> {
        let mut h = [[0.0; N_INPUTS]; N_INPUTS];
        let mut c = d.q_inputs;
        for j in 0..N_INPUTS {
            h[j][j] = d.p_inputs[j];
        }
        let mut cand = Candidate {
            u: [0.0; N_INPUTS],
            eq_rows: [0; N_INPUTS],
            nu: [0.0; N_INPUTS],
            n_eq: 0,
        };
        let mut rhs = [0.0; N_INPUTS];
        for (i, state) in self.soft.iter().enumerate() {
            match state {
                SoftRow::Off => {}
                SoftRow::Relaxed => {
                    // rho (g.u - b)^2 + rho1 (g.u - b): Hessian 2 rho g g', linear (rho1 - 2 rho b) g.
                    let g = d.row(i);
                    let lin = d.q_slack - d.p_slack * d.b[i];
                    for j in 0..N_INPUTS {
                        for k in 0..N_INPUTS {
                            h[j][k] += d.p_slack * g[j] * g[k];
                        }
                        c[j] += lin * g[j];
                    }
                }
                SoftRow::Edge => {
                    if cand.n_eq == N_INPUTS {
                        return Err(FastPathFailure::WorkingSetFull);
                    }
                    cand.eq_rows[cand.n_eq] = i;
                    rhs[cand.n_eq] = d.b[i];
                    cand.n_eq += 1;
                }
            }
        }
        for (j, on) in self.boxed.iter().enumerate() {
            // Both rows of a pair active means equal bounds: the upper row's equality is the
            // lower row's too, and its multiplier's sign says which of the two holds it.
            if *on && !(j % 2 == 1 && self.boxed[j - 1]) {
                if cand.n_eq == N_INPUTS {
                    return Err(FastPathFailure::WorkingSetFull);
                }
                cand.eq_rows[cand.n_eq] = d.n_soft + j;
                rhs[cand.n_eq] = d.b[d.n_soft + j];
                cand.n_eq += 1;
            }
        }
        let l = cholesky3(&h, N_INPUTS).ok_or(FastPathFailure::Singular)?;
        let ne = cand.n_eq;
        let mut rows = [[0.0; N_INPUTS]; N_INPUTS];
        for (k, row) in rows.iter_mut().enumerate().take(ne) {
            *row = d.row(cand.eq_rows[k]);
        }
        // Y = H^-1 C' (column k for equality k), S = C Y.
        let mut y = [[0.0; N_INPUTS]; N_INPUTS];
        for k in 0..ne {
            y[k] = chol_solve(&l, N_INPUTS, rows[k]);
        }
        let mut s = [[0.0; N_INPUTS]; N_INPUTS];
        for a in 0..ne {
            for b in 0..ne {
                s[a][b] = dot3(&rows[a], &y[b]);
            }
        }
        let ls = cholesky3(&s, ne).ok_or(FastPathFailure::Singular)?;
        let kkt = Kkt {
            l: &l,
            ls: &ls,
            y: &y,
            rows: &rows,
            ne,
        };
        let (mut u, mut nu) = kkt.solve([-c[0], -c[1], -c[2]], rhs);
        // One step of iterative refinement: the weights span 1e-1 .. 1e6, and the Schur
        // complement loses digits when the multipliers are large.
        let mut r1 = [-c[0], -c[1], -c[2]];
        for j in 0..N_INPUTS {
            for k in 0..N_INPUTS {
                r1[j] -= h[j][k] * u[k];
            }
            for k in 0..ne {
                r1[j] -= rows[k][j] * nu[k];
            }
        }
        let mut r2 = rhs;
        for k in 0..ne {
            r2[k] -= dot3(&rows[k], &u);
        }
        let (du, dnu) = kkt.solve(r1, r2);
        for j in 0..N_INPUTS {
            u[j] += du[j];
            nu[j] += dnu[j];
        }
        cand.u = u;
        cand.nu = nu;
        Ok(cand)
    }

    /// The full QP's KKT conditions at the candidate, with the slacks and multipliers the
    /// working set implies: primal feasibility of every row and of s >= 0, multipliers in
    /// range, complementarity (by construction, each active row is checked to hold with
    /// equality) and stationarity in the inputs (in the slacks it holds by construction).
    fn check(&self, d: &QpData<'_>, c: &Candidate) -> Verdict {
        let u = &c.u;
        let mut grad_size = 1.0_f64;
        let mut grad = [0.0; N_INPUTS];
        let mut grad_abs = [0.0; N_INPUTS];
        for j in 0..N_INPUTS {
            grad[j] = d.p_inputs[j] * u[j] + d.q_inputs[j];
            grad_abs[j] = (d.p_inputs[j] * u[j]).abs() + d.q_inputs[j].abs();
            grad_size = grad_size.max(1.0 + grad_abs[j]);
        }
        let dual_tol = DUAL_TOL * grad_size;
        // The worst dual violation (its size) and the worst primal one (distance to the row).
        let mut dual: Option<(f64, Change)> = None;
        let mut primal: Option<(f64, Change)> = None;
        let worse = |slot: &mut Option<(f64, Change)>, size: f64, change: Change| {
            if slot.is_none_or(|(s, _)| size > s) {
                *slot = Some((size, change));
            }
        };
        let multiplier = |row: usize| -> f64 {
            (0..c.n_eq)
                .find(|&k| c.eq_rows[k] == row)
                .map_or(0.0, |k| c.nu[k])
        };
        let add_term =
            |grad: &mut [f64; N_INPUTS], abs: &mut [f64; N_INPUTS], g: [f64; 3], l: f64| {
                for j in 0..N_INPUTS {
                    grad[j] += l * g[j];
                    abs[j] += (l * g[j]).abs();
                }
            };
        for (i, state) in self.soft.iter().enumerate() {
            let (r, size) = d.residual(i, u);
            let tol = PRIMAL_TOL * size;
            let g = d.row(i);
            let norm = dot3(&g, &g).sqrt();
            match state {
                SoftRow::Off => {
                    if r > tol {
                        // A row with no input coefficient can only be relaxed.
                        let to = if norm > 0.0 {
                            SoftRow::Edge
                        } else {
                            SoftRow::Relaxed
                        };
                        worse(
                            &mut primal,
                            r / norm.max(f64::MIN_POSITIVE),
                            Change::Soft(i, to),
                        );
                    }
                }
                SoftRow::Edge => {
                    if r.abs() > tol {
                        return Verdict::Inaccurate;
                    }
                    let lambda = multiplier(i);
                    add_term(&mut grad, &mut grad_abs, g, lambda);
                    if lambda < -dual_tol {
                        worse(&mut dual, -lambda, Change::Soft(i, SoftRow::Off));
                    } else if lambda > d.q_slack + dual_tol {
                        worse(
                            &mut dual,
                            lambda - d.q_slack,
                            Change::Soft(i, SoftRow::Relaxed),
                        );
                    }
                }
                SoftRow::Relaxed => {
                    // s = r >= 0, lambda = 2 rho s + rho1 (stationarity in s).
                    add_term(&mut grad, &mut grad_abs, g, d.p_slack * r + d.q_slack);
                    if r < -tol {
                        worse(
                            &mut primal,
                            -r / norm.max(f64::MIN_POSITIVE),
                            Change::Soft(i, SoftRow::Edge),
                        );
                    }
                }
            }
        }
        for (j, on) in self.boxed.iter().enumerate() {
            let row = d.n_soft + j;
            let (r, size) = d.residual(row, u);
            let tol = PRIMAL_TOL * size;
            if *on {
                if r.abs() > tol {
                    return Verdict::Inaccurate;
                }
                let mu = if j % 2 == 1 && self.boxed[j - 1] {
                    (-multiplier(row - 1)).max(0.0)
                } else if j % 2 == 0 && self.boxed[j + 1] {
                    multiplier(row).max(0.0)
                } else {
                    multiplier(row)
                };
                add_term(&mut grad, &mut grad_abs, d.row(row), mu);
                if mu < -dual_tol {
                    worse(&mut dual, -mu, Change::Box(j, false));
                }
            } else if r > tol {
                let g = d.row(row);
                let norm = dot3(&g, &g).sqrt().max(f64::MIN_POSITIVE);
                worse(&mut primal, r / norm, Change::Box(j, true));
            }
        }
        for j in 0..N_INPUTS {
            if grad[j].abs() > STATIONARITY_TOL * (1.0 + grad_abs[j]) {
                return Verdict::Inaccurate;
            }
        }
        // Multipliers first: a wrong sign means the set holds a row it should not.
        match dual.or(primal) {
            Some((_, change)) => Verdict::Change(change),
            None => Verdict::Optimal,
        }
    }
}

/// The factored KKT system [H C'; C 0] of a working set: H = L L', S = C H^-1 C' = Ls Ls',
/// Y = H^-1 C'.
struct Kkt<'a> {
    l: &'a [[f64; N_INPUTS]; N_INPUTS],
    ls: &'a [[f64; N_INPUTS]; N_INPUTS],
    y: &'a [[f64; N_INPUTS]; N_INPUTS],
    rows: &'a [[f64; N_INPUTS]; N_INPUTS],
    ne: usize,
}

impl Kkt<'_> {
    /// (u, nu) with H u + C' nu = r1, C u = r2: u0 = H^-1 r1, S nu = C u0 - r2, u = u0 - Y nu.
    fn solve(
        &self,
        r1: [f64; N_INPUTS],
        r2: [f64; N_INPUTS],
    ) -> ([f64; N_INPUTS], [f64; N_INPUTS]) {
        let u0 = chol_solve(self.l, N_INPUTS, r1);
        let mut t = [0.0; N_INPUTS];
        for k in 0..self.ne {
            t[k] = dot3(&self.rows[k], &u0) - r2[k];
        }
        let nu = chol_solve(self.ls, self.ne, t);
        let mut u = u0;
        for k in 0..self.ne {
            for j in 0..N_INPUTS {
                u[j] -= self.y[k][j] * nu[k];
            }
        }
        (u, nu)
    }
}

fn dot3(a: &[f64; N_INPUTS], b: &[f64; N_INPUTS]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

/// The Cholesky factor L (lower) of the leading n x n block of a symmetric matrix, or None
/// when a pivot is not positive relative to its diagonal entry (singular to round-off).
fn cholesky3(a: &[[f64; N_INPUTS]; N_INPUTS], n: usize) -> Option<[[f64; N_INPUTS]; N_INPUTS]> {
    let mut l = [[0.0; N_INPUTS]; N_INPUTS];
    for j in 0..n {
        let mut pivot = a[j][j];
        for k in 0..j {
            pivot -= l[j][k] * l[j][k];
        }
        // Not finite catches NaN too.
        if !pivot.is_finite() || pivot <= 1e-12 * a[j][j].abs() {
            return None;
        }
        l[j][j] = pivot.sqrt();
        for i in j + 1..n {
            let mut v = a[i][j];
            for k in 0..j {
                v -= l[i][k] * l[j][k];
            }
            l[i][j] = v / l[j][j];
        }
    }
    Some(l)
}

/// Solves L L' x = b on the leading n entries (the rest of x is 0).
fn chol_solve(l: &[[f64; N_INPUTS]; N_INPUTS], n: usize, b: [f64; N_INPUTS]) -> [f64; N_INPUTS] {
    let mut y = [0.0; N_INPUTS];
    for i in 0..n {
        let mut v = b[i];
        for k in 0..i {
            v -= l[i][k] * y[k];
        }
        y[i] = v / l[i][i];
    }
    let mut x = [0.0; N_INPUTS];
    for i in (0..n).rev() {
        let mut v = y[i];
        for k in i + 1..n {
            v -= l[k][i] * x[k];
        }
        x[i] = v / l[i][i];
    }
    x
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cholesky_solve_matches_a_hand_computed_system() {
        // A = [[4, 2, 0], [2, 3, 1], [0, 1, 2]], x = [1, -1, 2]: A x = [2, 1, 3].
        let a = [[4.0, 2.0, 0.0], [2.0, 3.0, 1.0], [0.0, 1.0, 2.0]];
        let l = cholesky3(&a, 3).expect("positive definite");
        let x = chol_solve(&l, 3, [2.0, 1.0, 3.0]);
        for (xi, want) in x.iter().zip([1.0, -1.0, 2.0]) {
            assert!((xi - want).abs() < 1e-14, "{x:?}");
        }
        // The leading 2x2 block alone: [[4, 2], [2, 3]] x = [2, 1] -> x = [0.5, 0].
        let l2 = cholesky3(&a, 2).expect("positive definite");
        let x2 = chol_solve(&l2, 2, [2.0, 1.0, 0.0]);
        assert!((x2[0] - 0.5).abs() < 1e-15 && x2[1].abs() < 1e-15 && x2[2] == 0.0);
    }

    #[test]
    fn cholesky_refuses_a_singular_matrix() {
        let a = [[1.0, 1.0, 0.0], [1.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
        assert!(cholesky3(&a, 3).is_none());
    }
}
