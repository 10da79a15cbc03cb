//! Which obstacles can bind the joint QP this tick: an exact distance bound and a uniform
//! grid over the wall, so that a tick's cost does not grow with the number of obstacles.
//!
//! # The bound (docs/joint-filter.md, "Only the obstacles that can bind")
//!
//! The joint filter's obstacle row is the ECBF of section 4.1, read as
//! h''' + alpha3 h'' + alpha2 h' + alpha1 h >= 0 (the paper's (17)-(19) with the misprint
//! fixed; [`crate::barrier::obstacle_constraint`]). With e = p - p_c, A = e . d, B = e . l,
//! rho = |e| (so A^2 + B^2 = rho^2) and h = rho^2 - r^2, the derivatives of
//! [`crate::barrier::obstacle_derivatives`] collect into
//!
//! ```text
//! row(tau_beta~, a) = alpha1 (rho^2 - r^2) + P A + Q B + S
//! P = 2 V'' + 2 alpha3 a + 2 alpha2 V - 2 V b'^2,
//!     V'' = -(a + g cos b) tan g g' + g sin b b' + delta,  delta = (a - a_prev) / dt
//! Q = -4 a b' - 2 V tau_beta~ - 2 alpha3 V b'
//! S = 6 V a + 2 alpha3 V^2
//! ```
//!
//! P, Q and S do not depend on the obstacle. By Cauchy-Schwarz P A + Q B >= -rho |(P, Q)|, so
//! over a box of inputs where |P| <= P^, |Q| <= Q^ and S >= S_:
//!
//! ```text
//! row >= alpha1 rho^2 - M1 rho - M0,   M1 = sqrt(P^^2 + Q^^2),   M0 = alpha1 r^2 - S_
//! ```
//!
//! which is > 0 for every rho > D = (M1 + sqrt(M1^2 + 4 alpha1 max(M0, 0))) / (2 alpha1)
//! (alpha1 > 0; r the largest inflated radius). The box is the QP's hard box: a within its
//! bounds (thrust, jerk window, speed limit), delta from those bounds and the last tick's a,
//! tau_beta~ within what the body-torque rows allow over the tau_gamma~ range, each widened by
//! the tolerance [`crate::qp::ACCEPT_TOL`] with which the QP accepts a point as inside it. An
//! obstacle beyond D therefore has a row that is positive at every point the QP can accept
//! (the nominal when it is taken as it is, or Clarabel's answer): the row is inactive at the
//! optimum, its multiplier and slack are zero, and dropping it leaves the QP's solution
//! unchanged. [`radius`] computes D by interval arithmetic over [`Bounds`], so the same code
//! gives the per-tick D (the state known, only the inputs in intervals) and the capacity's D
//! (the state in an envelope too).

use crate::barrier::Obstacle;

/// A closed interval [lo, hi] of reals.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Interval {
    /// Lower end.
    pub lo: f64,
    /// Upper end.
    pub hi: f64,
}

impl Interval {
    /// [lo, hi].
    pub fn new(lo: f64, hi: f64) -> Self {
        Interval { lo, hi }
    }

    /// The one point v.
    pub fn point(v: f64) -> Self {
        Interval { lo: v, hi: v }
    }

    /// [-m, m].
    pub fn sym(m: f64) -> Self {
        Interval { lo: -m, hi: m }
    }

    /// max |v| over the interval.
    pub fn abs_max(self) -> f64 {
        self.lo.abs().max(self.hi.abs())
    }

    fn add(self, o: Interval) -> Interval {
        Interval::new(self.lo + o.lo, self.hi + o.hi)
    }

    fn mul(self, o: Interval) -> Interval {
        let c = [
            self.lo * o.lo,
            self.lo * o.hi,
            self.hi * o.lo,
            self.hi * o.hi,
        ];
        Interval::new(
            c.iter().copied().fold(f64::INFINITY, f64::min),
            c.iter().copied().fold(f64::NEG_INFINITY, f64::max),
        )
    }

    fn scale(self, k: f64) -> Interval {
        if k >= 0.0 {
            Interval::new(k * self.lo, k * self.hi)
        } else {
            Interval::new(k * self.hi, k * self.lo)
        }
    }
}

/// Where the state and the inputs can be: the arguments of [`radius`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Bounds {
    /// V, the speed along the heading [m/s].
    pub speed: Interval,
    /// beta' [rad/s].
    pub beta_dot: Interval,
    /// gamma' [rad/s].
    pub gamma_dot: Interval,
    /// tan(gamma).
    pub tan_gamma: Interval,
    /// sin(beta).
    pub sin_beta: Interval,
    /// cos(beta).
    pub cos_beta: Interval,
    /// a = V', the decision variable [m/s^2].
    pub accel: Interval,
    /// delta = (a - a_prev) / dt, the step of a counted in V'' [m/s^3] (0 on the first tick).
    pub accel_step: Interval,
    /// tau_beta~, the decision variable [rad/s^2].
    pub tau_beta: Interval,
}

/// D [m]: every obstacle whose centre is farther than D from the drone has an obstacle row
/// that is > 0 over the whole of `b` (the derivation is in the module's doc). `alphas` =
/// [alpha1, alpha2, alpha3], `radius_m` the largest (inflated) radius, `gravity` g. Infinite
/// when alpha1 <= 0 or a bound is not finite. D can be smaller than `radius_m` (when S_ >
/// alpha1 r^2): the row is then positive even for some centres nearer than r.
pub fn radius(b: &Bounds, alphas: [f64; 3], radius_m: f64, gravity: f64) -> f64 {
    let [a1, a2, a3] = alphas;
    let (v, bd, gd, a) = (b.speed, b.beta_dot, b.gamma_dot, b.accel);
    // P = 2 delta + a (2 alpha3 - 2 tan g g') + 2 g sin b b' - 2 g cos b tan g g'
    //     + 2 alpha2 V - 2 V b'^2, with a written once so the interval is tight in a.
    let tg_gd = b.tan_gamma.mul(gd);
    let p = b
        .accel_step
        .scale(2.0)
        .add(a.mul(tg_gd.scale(-2.0).add(Interval::point(2.0 * a3))))
        .add(b.sin_beta.mul(bd).scale(2.0 * gravity))
        .add(b.cos_beta.mul(tg_gd).scale(-2.0 * gravity))
        .add(v.scale(2.0 * a2))
        .add(v.mul(bd.mul(bd)).scale(-2.0));
    // Q = -4 a b' - 2 V tau_beta~ - 2 alpha3 V b'.
    let q = a
        .mul(bd)
        .scale(-4.0)
        .add(v.mul(b.tau_beta).scale(-2.0))
        .add(v.mul(bd).scale(-2.0 * a3));
    // S = 6 V a + 2 alpha3 V^2.
    let s = v.mul(a).scale(6.0).add(v.mul(v).scale(2.0 * a3));
    let m1 = p.abs_max().hypot(q.abs_max());
    let m0 = (a1 * radius_m * radius_m - s.lo).max(0.0);
    let d = (m1 + (m1 * m1 + 4.0 * a1 * m0).sqrt()) / (2.0 * a1);
    if a1 > 0.0 && d.is_finite() {
        d
    } else {
        f64::INFINITY
    }
}

/// The grid never has more cells than this; a sparser map gets larger cells.
const MAX_CELLS: usize = 1 << 20;

/// A uniform grid over the obstacles' centres, built once: each cell lists the obstacles whose
/// centre lies in it, in ascending index order (compressed rows, no allocation per query).
#[derive(Debug, Clone)]
pub struct ObstacleGrid {
    origin: [f64; 2],
    cell_m: f64,
    dims: [usize; 2],
    /// Cell c holds `items[starts[c]..starts[c + 1]]`.
    starts: Vec<usize>,
    items: Vec<usize>,
    centres: Vec<[f64; 2]>,
}

impl ObstacleGrid {
    /// The grid of `obstacles` with cells of about `cell_m` (larger if the map would need more
    /// than [`MAX_CELLS`]). A non-finite or non-positive `cell_m` makes one cell.
    pub fn new(obstacles: &[Obstacle], cell_m: f64) -> Self {
        let centres: Vec<[f64; 2]> = obstacles.iter().map(|o| o.centre).collect();
        let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
        for c in &centres {
            for k in 0..2 {
                lo[k] = lo[k].min(c[k]);
                hi[k] = hi[k].max(c[k]);
            }
        }
        if centres.is_empty() {
            (lo, hi) = ([0.0; 2], [0.0; 2]);
        }
        let extent = (hi[0] - lo[0]).max(hi[1] - lo[1]);
        let mut cell = if cell_m.is_finite() && cell_m > 0.0 {
            cell_m
        } else {
            extent.max(1.0)
        };
        let count = |cell: f64, k: usize| ((hi[k] - lo[k]) / cell).floor() as usize + 1;
        while count(cell, 0).saturating_mul(count(cell, 1)) > MAX_CELLS {
            cell *= 2.0;
        }
        let dims = [count(cell, 0), count(cell, 1)];
        let mut grid = ObstacleGrid {
            origin: lo,
            cell_m: cell,
            dims,
            starts: vec![0; dims[0] * dims[1] + 1],
            items: vec![0; centres.len()],
            centres,
        };
        // Counting sort by cell: indices stay ascending within each cell.
        for c in &grid.centres {
            let i = grid.cell_of(*c);
            grid.starts[i + 1] += 1;
        }
        for i in 0..grid.starts.len() - 1 {
            grid.starts[i + 1] += grid.starts[i];
        }
        let mut next = grid.starts.clone();
        for (idx, c) in grid.centres.iter().enumerate() {
            let cell = grid.cell_of(*c);
            grid.items[next[cell]] = idx;
            next[cell] += 1;
        }
        grid
    }

    /// The cell size \[m\].
    pub fn cell_m(&self) -> f64 {
        self.cell_m
    }

    /// Number of obstacles.
    pub fn len(&self) -> usize {
        self.centres.len()
    }

    /// True without obstacles.
    pub fn is_empty(&self) -> bool {
        self.centres.is_empty()
    }

    fn axis(&self, v: f64, k: usize) -> usize {
        let i = ((v - self.origin[k]) / self.cell_m).floor();
        if i.is_nan() || i < 0.0 {
            0
        } else {
            (i as usize).min(self.dims[k] - 1)
        }
    }

    fn cell_of(&self, c: [f64; 2]) -> usize {
        self.axis(c[1], 1) * self.dims[0] + self.axis(c[0], 0)
    }

    /// Calls `f(index)` for every obstacle whose centre is within `radius` of `p` (|c - p| <=
    /// radius), cell by cell; stops early when `f` returns false. Visits only the cells that
    /// the disk's bounding square overlaps.
    pub fn for_each_within(&self, p: [f64; 2], radius: f64, mut f: impl FnMut(usize) -> bool) {
        if self.is_empty() || radius.is_nan() || radius < 0.0 {
            return;
        }
        let (x0, x1) = (self.axis(p[0] - radius, 0), self.axis(p[0] + radius, 0));
        let (y0, y1) = (self.axis(p[1] - radius, 1), self.axis(p[1] + radius, 1));
        let r2 = radius * radius;
        for cy in y0..=y1 {
            for cx in x0..=x1 {
                let cell = cy * self.dims[0] + cx;
                for &i in &self.items[self.starts[cell]..self.starts[cell + 1]] {
                    let c = self.centres[i];
                    let (dy, dz) = (c[0] - p[0], c[1] - p[1]);
                    if dy * dy + dz * dz <= r2 && !f(i) {
                        return;
                    }
                }
            }
        }
    }

    /// An upper bound on the number of centres any disk of radius `radius`, centred anywhere
    /// on the wall, can hold: for each cell, the centres within `radius` of the cell's
    /// rectangle (a disk centred in the cell holds no others). A disk centred off the grid
    /// holds no more than one centred at its nearest point of the grid (projection onto the
    /// grid's rectangle brings every centre no farther), which lies in some cell.
    pub fn max_within(&self, radius: f64) -> usize {
        if self.is_empty() {
            return 0;
        }
        if !radius.is_finite() {
            return self.len();
        }
        let reach = (radius / self.cell_m).ceil() as usize + 1;
        let mut best = 0;
        for cy in 0..self.dims[1] {
            for cx in 0..self.dims[0] {
                let lo = [
                    self.origin[0] + cx as f64 * self.cell_m,
                    self.origin[1] + cy as f64 * self.cell_m,
                ];
                let mut n = 0;
                for ny in cy.saturating_sub(reach)..=(cy + reach).min(self.dims[1] - 1) {
                    for nx in cx.saturating_sub(reach)..=(cx + reach).min(self.dims[0] - 1) {
                        let cell = ny * self.dims[0] + nx;
                        for &i in &self.items[self.starts[cell]..self.starts[cell + 1]] {
                            let c = self.centres[i];
                            let dy = (lo[0] - c[0]).max(c[0] - lo[0] - self.cell_m).max(0.0);
                            let dz = (lo[1] - c[1]).max(c[1] - lo[1] - self.cell_m).max(0.0);
                            n += usize::from(dy * dy + dz * dz <= radius * radius);
                        }
                    }
                }
                best = best.max(n);
            }
        }
        best
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::barrier::{obstacle_constraint, AccelModel};
    use crate::model::{ModelParams, WallState};
    use proptest::prelude::*;

    /// The obstacle row's minimum over the box tau_beta~ x a: the row is affine in both, so it
    /// is the least of its four corners (computed from the row itself, not from P, Q, S).
    fn row_min(c: &crate::barrier::Constraint, tb: Interval, a: Interval) -> f64 {
        let mut m = f64::INFINITY;
        for t in [tb.lo, tb.hi] {
            for x in [a.lo, a.hi] {
                m = m.min(c.eval(t, 0.0, x));
            }
        }
        m
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(4000))]

        /// For random states, boxes and obstacles beyond D, the row's minimum over the box of
        /// inputs is positive: the row cannot bind. Obstacles are placed at 1.0001 D to 3 D in
        /// every direction.
        #[test]
        fn an_obstacle_beyond_d_has_a_positive_row_over_the_whole_box(
            y in -3.0f64..3.0, z in -3.0f64..3.0, beta in -1.5f64..1.5, gamma in 0.0f64..1.2,
            v in -0.6f64..0.6, bd in -3.0f64..3.0, gd in -3.0f64..3.0,
            a_prev in -3.0f64..3.0, a_lo in -3.0f64..3.0, a_w in 0.0f64..0.2,
            tb_lo in -150.0f64..150.0, tb_w in 0.0f64..150.0,
            alpha1 in 0.1f64..20.0, alpha2 in 0.1f64..20.0, alpha3 in 0.1f64..20.0,
            r in 0.01f64..2.0, angle in 0.0f64..std::f64::consts::TAU, far in 1.0001f64..3.0,
            first_tick in proptest::bool::ANY,
        ) {
            let m = ModelParams::PAPER;
            let x = WallState {
                y, z,
                y_dot: -beta.sin() * v,
                z_dot: beta.cos() * v,
                beta, gamma, beta_dot: bd, gamma_dot: gd,
            };
            let dt = 1e-3;
            let a = Interval::new(a_lo, a_lo + a_w);
            let tb = Interval::new(tb_lo, tb_lo + tb_w);
            let step_from = (!first_tick).then_some((a_prev, dt));
            let accel_step = match step_from {
                Some((p, dt)) => Interval::new((a.lo - p) / dt, (a.hi - p) / dt),
                None => Interval::point(0.0),
            };
            let (sb, cb) = beta.sin_cos();
            let b = Bounds {
                speed: Interval::point(x.speed()),
                beta_dot: Interval::point(bd),
                gamma_dot: Interval::point(gd),
                tan_gamma: Interval::point(gamma.tan()),
                sin_beta: Interval::point(sb),
                cos_beta: Interval::point(cb),
                accel: a,
                accel_step,
                tau_beta: tb,
            };
            let alphas = [alpha1, alpha2, alpha3];
            let d = radius(&b, alphas, r, m.gravity_m_s2);
            // D may be below r: when S_ > alpha1 r^2 (fast and speeding up) the row is positive
            // even at some centres closer than r.
            prop_assert!(d.is_finite() && d >= 0.0, "D {d}");
            let rho = far * d;
            let o = Obstacle {
                centre: [y + rho * angle.cos(), z + rho * angle.sin()],
                radius_m: r,
            };
            let c = obstacle_constraint(&m, &x, &o, alphas, AccelModel::Decision { step_from });
            let min = row_min(&c, tb, a);
            prop_assert!(min > 0.0, "row min {min} at rho {rho} (D {d})");
        }
    }

    /// D is not loose by orders of magnitude: some obstacle a little inside D, in the worst
    /// direction, has a row that the box can make negative (so the bound is what binds, and a
    /// wrong sign in P or Q would show as a failure of the test above or this one).
    #[test]
    fn an_obstacle_well_inside_d_can_bind_somewhere_in_the_box() {
        let m = ModelParams::PAPER;
        let (beta, v) = (0.2f64, 0.3);
        let x = WallState {
            y_dot: -beta.sin() * v,
            z_dot: beta.cos() * v,
            beta,
            gamma: 0.4,
            beta_dot: 0.5,
            gamma_dot: 0.2,
            ..WallState::default()
        };
        let (a, tb) = (Interval::new(0.1, 0.14), Interval::sym(50.0));
        let (sb, cb) = beta.sin_cos();
        let b = Bounds {
            speed: Interval::point(v),
            beta_dot: Interval::point(0.5),
            gamma_dot: Interval::point(0.2),
            tan_gamma: Interval::point(0.4f64.tan()),
            sin_beta: Interval::point(sb),
            cos_beta: Interval::point(cb),
            accel: a,
            accel_step: Interval::new(-20.0, 20.0),
            tau_beta: tb,
        };
        let alphas = [8.0, 12.0, 6.0];
        let d = radius(&b, alphas, 0.52, m.gravity_m_s2);
        let mut worst = f64::INFINITY;
        for k in 0..360 {
            let ang = f64::from(k).to_radians();
            let rho = 0.5 * d;
            let o = Obstacle {
                centre: [rho * ang.cos(), rho * ang.sin()],
                radius_m: 0.52,
            };
            let c = obstacle_constraint(
                &m,
                &x,
                &o,
                alphas,
                AccelModel::Decision {
                    step_from: Some((0.12, 1e-3)),
                },
            );
            worst = worst.min(row_min(&c, tb, a));
        }
        assert!(worst < 0.0, "D {d}: every row at D/2 is positive ({worst})");
    }

    fn obstacles(points: &[[f64; 2]]) -> Vec<Obstacle> {
        points
            .iter()
            .map(|&centre| Obstacle {
                centre,
                radius_m: 0.1,
            })
            .collect()
    }

    #[test]
    fn the_grid_finds_exactly_the_centres_within_the_radius_in_any_cell_size() {
        let mut r = crate::barrier::tests::Lcg(3);
        let pts: Vec<[f64; 2]> = (0..400)
            .map(|_| [r.next(-20.0, 20.0), r.next(-5.0, 30.0)])
            .collect();
        let obs = obstacles(&pts);
        for cell in [0.3, 2.0, 7.0, 100.0, 0.0] {
            let grid = ObstacleGrid::new(&obs, cell);
            for _ in 0..200 {
                let p = [r.next(-40.0, 40.0), r.next(-20.0, 50.0)];
                let radius = r.next(0.0, 15.0);
                let mut got = Vec::new();
                grid.for_each_within(p, radius, |i| {
                    got.push(i);
                    true
                });
                got.sort_unstable();
                let want: Vec<usize> = (0..pts.len())
                    .filter(|&i| (pts[i][0] - p[0]).hypot(pts[i][1] - p[1]) <= radius)
                    .collect();
                assert_eq!(got, want, "cell {cell} p {p:?} radius {radius}");
            }
        }
    }

    #[test]
    fn the_capacity_bounds_every_disk_and_is_reached_on_a_regular_grid() {
        // A 10 x 10 lattice at 1 m: a disk of radius 1.0 holds at most 5 centres (a point
        // and its four neighbours), of radius 1.5 at most 9 (3 x 3).
        let pts: Vec<[f64; 2]> = (0..100)
            .map(|i| [f64::from(i % 10), f64::from(i / 10)])
            .collect();
        let obs = obstacles(&pts);
        let mut r = crate::barrier::tests::Lcg(5);
        for cell in [0.5, 1.0, 3.0] {
            let grid = ObstacleGrid::new(&obs, cell);
            for radius in [1.0, 1.5, 4.0] {
                let cap = grid.max_within(radius);
                let mut most = 0;
                for _ in 0..3000 {
                    let p = [r.next(-3.0, 12.0), r.next(-3.0, 12.0)];
                    let mut n = 0;
                    grid.for_each_within(p, radius, |_| {
                        n += 1;
                        true
                    });
                    most = most.max(n);
                }
                // Lattice points are disk centres too.
                for q in &pts {
                    let mut n = 0;
                    grid.for_each_within(*q, radius, |_| {
                        n += 1;
                        true
                    });
                    most = most.max(n);
                }
                assert!(most <= cap, "cell {cell} radius {radius}: {most} > {cap}");
                if radius == 1.0 {
                    assert!(most == 5, "cell {cell}: {most}");
                }
                // Not a wild bound: with cells finer than the lattice a disk of radius 1
                // centred in a cell reaches at most the 3 x 3 points around it.
                if cell == 0.5 && radius == 1.0 {
                    assert!(cap <= 9, "{cap}");
                }
            }
        }
        assert_eq!(ObstacleGrid::new(&[], 1.0).max_within(5.0), 0);
    }
}
