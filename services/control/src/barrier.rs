//! The barrier functions of the paper's section 4 and their ECBF conditions.
//!
//! Every condition is written as one linear constraint in the filter's decision variables
//! (tau_beta~, tau_gamma~, a), with a the commanded acceleration along the heading (it sets
//! the thrust through [`thrust_for_accel`]):
//!
//! ```text
//! k0 + k_tb tau_beta~ + k_tg tau_gamma~ + k_a a >= 0
//! ```
//!
//! The derivatives are taken along the gripping motion with the thrust held over the tick
//! (zero-order hold, as the plant applies it): V' = f cos g / m - g cos b = a and
//! V'' = -(f/m) sin g g' + g sin b b'. That is exactly where the paper's obstacle barrier, which
//! differentiates with V' left out, loses the thrust's effect on the speed.
//! Two products of decision variables appear (f tau_gamma~ and a tau_beta~ in h_slip''); they
//! are frozen at the nominal thrust and acceleration, as the paper freezes tau_beta~.

use nalgebra::Vector2;

use crate::model::{
    grip_force, heading, lateral, normal_force, thrust_for_accel, ModelParams, WallState,
};

/// A circular obstacle on the wall.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Obstacle {
    /// [y_c, z_c] \[m\].
    pub centre: [f64; 2],
    /// r \[m\].
    pub radius_m: f64,
}

impl Obstacle {
    /// h_obst = (y - y_c)^2 + (z - z_c)^2 - r^2 [m^2] (section 4.1).
    pub fn h(&self, y: f64, z: f64) -> f64 {
        let e = Vector2::new(y, z) - Vector2::from(self.centre);
        e.norm_squared() - self.radius_m * self.radius_m
    }
}

/// `k0 + k_tb tau_beta~ + k_tg tau_gamma~ + k_a a >= 0`.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Constraint {
    /// Constant part.
    pub k0: f64,
    /// Coefficient of tau_beta~.
    pub k_tb: f64,
    /// Coefficient of tau_gamma~.
    pub k_tg: f64,
    /// Coefficient of a.
    pub k_a: f64,
}

impl Constraint {
    /// The left-hand side at the given inputs (>= 0 means satisfied).
    pub fn eval(&self, tau_beta: f64, tau_gamma: f64, accel: f64) -> f64 {
        self.k0 + self.k_tb * tau_beta + self.k_tg * tau_gamma + self.k_a * accel
    }

    /// Builds the constraint from a function that is affine in its three arguments.
    fn from_affine(e: impl Fn(f64, f64, f64) -> f64) -> Constraint {
        let k0 = e(0.0, 0.0, 0.0);
        Constraint {
            k0,
            k_tb: e(1.0, 0.0, 0.0) - k0,
            k_tg: e(0.0, 1.0, 0.0) - k0,
            k_a: e(0.0, 0.0, 1.0) - k0,
        }
    }
}

/// h_obst and its first three time derivatives along the gripping motion.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ObstacleDerivatives {
    /// h [m^2].
    pub h: f64,
    /// h' [m^2/s].
    pub h1: f64,
    /// h'' [m^2/s^2].
    pub h2: f64,
    /// h''' [m^2/s^3].
    pub h3: f64,
}

/// h_obst, h', h'', h''' for heading acceleration `accel` = V', its rate `accel_dot` = V'' and
/// tau_beta~ = beta''.
///
/// With e = p - p_c, A = e . d, B = e . l (d' = -b' l, l' = b' d, e' = V d):
/// h' = 2 V A, h'' = 2 V' A + 2 V^2 - 2 V b' B,
/// h''' = 2 V'' A + 6 V V' - 4 V' b' B - 2 V b'^2 A - 2 V B tau_beta~.
/// The paper's printed g_x = 2((z_c - z) sin b + (y_c - y) cos b)(-cos b z' + sin b y') is
/// -(-2 V B), the coefficient of tau_beta~ in h''' written as f_x + g_x u <= 0.
pub fn obstacle_derivatives(
    x: &WallState,
    obstacle: &Obstacle,
    accel: f64,
    accel_dot: f64,
    tau_beta: f64,
) -> ObstacleDerivatives {
    let e = x.position() - Vector2::from(obstacle.centre);
    let (a_, b_) = (e.dot(&heading(x.beta)), e.dot(&lateral(x.beta)));
    let v = x.speed();
    let bd = x.beta_dot;
    ObstacleDerivatives {
        h: obstacle.h(x.y, x.z),
        h1: 2.0 * v * a_,
        h2: 2.0 * accel * a_ + 2.0 * v * v - 2.0 * v * bd * b_,
        h3: 2.0 * accel_dot * a_ + 6.0 * v * accel
            - 4.0 * accel * bd * b_
            - 2.0 * v * bd * bd * a_
            - 2.0 * v * b_ * tau_beta,
    }
}

/// V'' under a thrust held constant at the one that gives V' = `accel` now:
/// V'' = -(f/m) sin g g' + g sin b b' = -(a + g cos b) tan g g' + g sin b b'. Affine in a.
pub fn accel_rate_at_held_thrust(model: &ModelParams, x: &WallState, accel: f64) -> f64 {
    -(accel + model.gravity_m_s2 * x.beta.cos()) * x.gamma.tan() * x.gamma_dot
        + model.gravity_m_s2 * x.beta.sin() * x.beta_dot
}

/// How the obstacle ECBF treats the acceleration along the heading V' = a.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum AccelModel {
    /// V' = `accel` is given, V'' = the held-thrust drift + `rate`. The row is then in
    /// tau_beta~ alone (steering only). The paper's cascade: its nominal a, rate 0 (the paper
    /// treats the thrust as constant when it differentiates).
    Fixed {
        /// V' [m/s^2].
        accel: f64,
        /// Added to V'' [m/s^3].
        rate: f64,
    },
    /// a is a decision variable (the row is affine in (tau_beta~, a)). With
    /// `step_from` = Some((a_prev, dt)) the step from the last tick's a counts as the rate
    /// (a - a_prev) / dt in V'': a jump of a jumps h'' by 2 (e . d) da, and the condition must
    /// see it. The joint filter.
    Decision {
        /// The last tick's a [m/s^2] and the tick \[s\].
        step_from: Option<(f64, f64)>,
    },
}

/// The obstacle ECBF (section 4.1, the misprint read as
/// h''' + alpha3 h'' + alpha2 h' + alpha1 h >= 0), `alphas` = [alpha1, alpha2, alpha3], for a
/// thrust held over the tick. tau_gamma~ does not enter.
pub fn obstacle_constraint(
    model: &ModelParams,
    x: &WallState,
    obstacle: &Obstacle,
    alphas: [f64; 3],
    accel: AccelModel,
) -> Constraint {
    Constraint::from_affine(|tb, _tg, a| {
        let (a, extra_rate) = match accel {
            AccelModel::Fixed { accel, rate } => (accel, rate),
            AccelModel::Decision { step_from } => {
                (a, step_from.map_or(0.0, |(prev, dt)| (a - prev) / dt))
            }
        };
        let adot = accel_rate_at_held_thrust(model, x, a) + extra_rate;
        let d = obstacle_derivatives(x, obstacle, a, adot, tb);
        d.h3 + alphas[2] * d.h2 + alphas[1] * d.h1 + alphas[0] * d.h
    })
}

/// Values at which the products of decision variables in h_slip'' are frozen.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Frozen {
    /// V' [m/s^2] multiplying tau_beta~ in lambda1''.
    pub accel: f64,
    /// f \[N\] multiplying tau_gamma~ in lambda2''.
    pub thrust: f64,
}

/// h_slip for one side, its first and second derivatives, at inputs (tau_beta~, tau_gamma~, a).
///
/// `side` = +1 is the paper's h_slip1 = mu lambda2 - lambda1 (lambda1 >= 0), -1 is h_slip2 =
/// mu lambda2 + lambda1. With f = m (a + g cos b)/cos g held over the tick:
/// lambda2 = f sin g, lambda2' = f cos g g', lambda2'' = f (cos g tau_gamma~ - sin g g'^2);
/// lambda1 = m (V b' - g sin b), lambda1' = m (V' b' + V tau_beta~ - g cos b b'),
/// lambda1'' = m (V'' b' + 2 V' tau_beta~ + g sin b b'^2 - g cos b tau_beta~) (tau_beta~ held).
pub fn slip_derivatives(
    model: &ModelParams,
    x: &WallState,
    mu: f64,
    side: f64,
    inputs: (f64, f64, f64),
    frozen: &Frozen,
) -> (f64, f64, f64) {
    let (tb, tg, a) = inputs;
    let (m, g) = (model.mass_kg, model.gravity_m_s2);
    let (sb, cb) = x.beta.sin_cos();
    let (sg, cg) = x.gamma.sin_cos();
    let (v, bd, gd) = (x.speed(), x.beta_dot, x.gamma_dot);
    let f = thrust_for_accel(model, x.beta, x.gamma, a);
    let l2 = normal_force(f, x.gamma);
    let l2_1 = f * cg * gd;
    let l2_2 = -f * sg * gd * gd + frozen.thrust * cg * tg;
    let adot = accel_rate_at_held_thrust(model, x, a);
    let l1 = grip_force(model, v, x.beta, bd);
    let l1_1 = m * (a * bd + v * tb - g * cb * bd);
    let l1_2 = m * (adot * bd + 2.0 * frozen.accel * tb + g * sb * bd * bd - g * cb * tb);
    (
        mu * l2 - side * l1,
        mu * l2_1 - side * l1_1,
        mu * l2_2 - side * l1_2,
    )
}

/// The slip ECBF (section 4.2, read as h'' + alpha4 h' + alpha5 h >= 0) for one side,
/// `alphas` = [alpha4, alpha5].
pub fn slip_constraint(
    model: &ModelParams,
    x: &WallState,
    mu: f64,
    side: f64,
    alphas: [f64; 2],
    frozen: &Frozen,
) -> Constraint {
    Constraint::from_affine(|tb, tg, a| {
        let (h, h1, h2) = slip_derivatives(model, x, mu, side, (tb, tg, a), frozen);
        h2 + alphas[0] * h1 + alphas[1] * h
    })
}

/// The grip condition one tick ahead, to first order: h_slip + dt h_slip' >= 0 for one side.
/// The ECBF keeps the barrier positive in continuous time; this keeps the sampled plant,
/// which holds the command for `dt`, inside it. Affine in (tau_beta~, a).
pub fn slip_next_tick_constraint(
    model: &ModelParams,
    x: &WallState,
    mu: f64,
    side: f64,
    dt: f64,
    frozen: &Frozen,
) -> Constraint {
    Constraint::from_affine(|tb, tg, a| {
        let (h, h1, _) = slip_derivatives(model, x, mu, side, (tb, tg, a), frozen);
        h + dt * h1
    })
}

/// Keeps the pitch inside (0, gamma_max): the second-order ECBFs of h = gamma_max - gamma and
/// h = gamma with a double pole at -`rate`: h'' + 2 rate h' + rate^2 h >= 0. Pressing harder
/// is how the drone grips at steep headings, but f = m (a + g cos b) / cos g grows without
/// bound towards 90 deg, and below 0 the drone leaves the wall. Returns (upper, lower).
pub fn pitch_range_constraints(
    x: &WallState,
    gamma_max: f64,
    rate: f64,
) -> (Constraint, Constraint) {
    let (upper, lower) = interval_ecbf(x.gamma, x.gamma_dot, 0.0, gamma_max, rate);
    (
        Constraint {
            k0: upper,
            k_tg: -1.0,
            ..Constraint::default()
        },
        Constraint {
            k0: lower,
            k_tg: 1.0,
            ..Constraint::default()
        },
    )
}

/// The constant parts of the second-order ECBFs that keep an angle `q` (rate `q_dot`) inside
/// [lo, hi] with a double pole at -`rate`, h'' + 2 rate h' + rate^2 h >= 0 for h = hi - q
/// (its row is k0 - q'' >= 0) and h = q - lo (k0 + q'' >= 0). Returns (upper k0, lower k0).
fn interval_ecbf(q: f64, q_dot: f64, lo: f64, hi: f64, rate: f64) -> (f64, f64) {
    let (k1, k0) = (2.0 * rate, rate * rate);
    (-k1 * q_dot + k0 * (hi - q), k1 * q_dot + k0 * (q - lo))
}

/// Keeps the heading inside [-beta_max, beta_max]: the second-order ECBFs of
/// h = beta_max - beta and h = beta_max + beta with a double pole at -`rate`,
/// h'' + 2 rate h' + rate^2 h >= 0, in tau_beta~ alone. Returns (upper, lower).
///
/// At rest the wheels grip only while g |sin b| <= mu (a + g cos b) tan g, and braking (a < 0)
/// lowers the right side: past some heading the drone can neither stand nor brake at any pitch
/// it may take, and heading downhill (cos b < 0) thrust >= 0 cannot brake it at all.
pub fn heading_range_constraints(
    x: &WallState,
    beta_max: f64,
    rate: f64,
) -> (Constraint, Constraint) {
    let (upper, lower) = interval_ecbf(x.beta, x.beta_dot, -beta_max, beta_max, rate);
    (
        Constraint {
            k0: upper,
            k_tb: -1.0,
            ..Constraint::default()
        },
        Constraint {
            k0: lower,
            k_tb: 1.0,
            ..Constraint::default()
        },
    )
}

/// Keeps the speed along the heading within `v_max` both ways, |V| <= v_max: the first-order
/// CBFs of h+ = v_max - V and h- = v_max + V, h' + rate h >= 0, are bounds on a = V':
/// -rate (v_max + V) <= a <= rate (v_max - V), returned as (lower, upper). Without the upper
/// bound the joint filter can meet the slip barrier by speeding up into a turn (m V beta'
/// cancels the downhill pull), which feeds on itself; the lower bound is the same limit
/// driving backwards (down the wall, where the heading range keeps the nose up).
pub fn speed_limit_accel_bounds(x: &WallState, v_max: f64, rate: f64) -> (f64, f64) {
    let v = x.speed();
    (-rate * (v_max + v), rate * (v_max - v))
}

/// h_slip = mu lambda2 - |lambda1| \[N\] at thrust `thrust` (the paper's h_slip1/h_slip2 switch).
pub fn h_slip(model: &ModelParams, x: &WallState, mu: f64, thrust: f64) -> f64 {
    mu * normal_force(thrust, x.gamma) - grip_force(model, x.speed(), x.beta, x.beta_dot).abs()
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// The gripping motion in the variables [y, z, beta, gamma, V, beta', gamma'] with the thrust
    /// and the virtual torques held: an independent statement of the model for the checks.
    fn flow(m: &ModelParams, s: &[f64; 7], f: f64, tb: f64, tg: f64) -> [f64; 7] {
        let [_, _, b, g, v, bd, gd] = *s;
        [
            -b.sin() * v,
            b.cos() * v,
            bd,
            gd,
            f * g.cos() / m.mass_kg - m.gravity_m_s2 * b.cos(),
            tb,
            tg,
        ]
    }

    fn rk4(m: &ModelParams, s: [f64; 7], f: f64, tb: f64, tg: f64, h: f64) -> [f64; 7] {
        let add = |a: &[f64; 7], k: &[f64; 7], c: f64| {
            let mut o = *a;
            for i in 0..7 {
                o[i] += c * k[i];
            }
            o
        };
        let k1 = flow(m, &s, f, tb, tg);
        let k2 = flow(m, &add(&s, &k1, h / 2.0), f, tb, tg);
        let k3 = flow(m, &add(&s, &k2, h / 2.0), f, tb, tg);
        let k4 = flow(m, &add(&s, &k3, h), f, tb, tg);
        let mut o = s;
        for i in 0..7 {
            o[i] += h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]);
        }
        o
    }

    fn state(s: &[f64; 7]) -> WallState {
        let [y, z, b, g, v, bd, gd] = *s;
        WallState {
            y,
            z,
            y_dot: -b.sin() * v,
            z_dot: b.cos() * v,
            beta: b,
            gamma: g,
            beta_dot: bd,
            gamma_dot: gd,
        }
    }

    /// Deterministic pseudo-random numbers in [lo, hi) (no dependency for a test helper);
    /// the crate's other tests use it too.
    pub(crate) struct Lcg(pub(crate) u64);
    impl Lcg {
        pub(crate) fn next(&mut self, lo: f64, hi: f64) -> f64 {
            self.0 = self
                .0
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            lo + (hi - lo) * ((self.0 >> 11) as f64 / (1u64 << 53) as f64)
        }
    }

    fn random_state(r: &mut Lcg) -> [f64; 7] {
        [
            r.next(-1.0, 1.0),
            r.next(-0.5, 2.0),
            r.next(-0.8, 0.8),
            r.next(0.05, 0.9),
            r.next(-0.5, 0.8),
            r.next(-1.0, 1.0),
            r.next(-1.0, 1.0),
        ]
    }

    const H: f64 = 1e-4;

    #[test]
    fn the_speed_limit_bounds_hold_both_barriers_at_their_rate_along_the_motion() {
        // At the thrust for each bound, the model's own motion (rk4 of the independent flow)
        // must give h' = -rate h for that bound's barrier: h+ = v_max - V at the upper bound,
        // h- = v_max + V at the lower one.
        let m = ModelParams::PAPER;
        let (v_max, rate) = (0.35, 2.0);
        let mut r = Lcg(11);
        for _ in 0..200 {
            let s = random_state(&mut r);
            let x = state(&s);
            let (lo, hi) = speed_limit_accel_bounds(&x, v_max, rate);
            assert!(lo <= hi);
            // h = v_max + sign V: sign -1 is h+ (at the upper bound), +1 is h- (the lower).
            for (a, sign) in [(hi, -1.0), (lo, 1.0)] {
                let h = |v: f64| v_max + sign * v;
                let f = thrust_for_accel(&m, x.beta, x.gamma, a);
                let (sm, sp) = (rk4(&m, s, f, 0.0, 0.0, -H), rk4(&m, s, f, 0.0, 0.0, H));
                let fd = (h(sp[4]) - h(sm[4])) / (2.0 * H);
                let want = -rate * h(s[4]);
                assert!((fd - want).abs() < 1e-6, "h' {fd} against -rate h {want}");
            }
        }
    }

    #[test]
    fn obstacle_derivatives_match_finite_differences_along_the_motion() {
        let m = ModelParams::PAPER;
        let obs = Obstacle {
            centre: [-0.2, 1.0],
            radius_m: 0.5,
        };
        let mut r = Lcg(7);
        for _ in 0..200 {
            let s = random_state(&mut r);
            let (f, tb, tg) = (r.next(5.0, 15.0), r.next(-3.0, 3.0), r.next(-3.0, 3.0));
            let deriv = |s: &[f64; 7]| {
                let x = state(s);
                let a = crate::model::accel_for_thrust(&m, x.beta, x.gamma, f);
                obstacle_derivatives(&x, &obs, a, accel_rate_at_held_thrust(&m, &x, a), tb)
            };
            let (sm, sp) = (rk4(&m, s, f, tb, tg, -H), rk4(&m, s, f, tb, tg, H));
            let (dm, d0, dp) = (deriv(&sm), deriv(&s), deriv(&sp));
            let fd = |a: f64, b: f64| (b - a) / (2.0 * H);
            assert!((fd(dm.h, dp.h) - d0.h1).abs() < 1e-6, "h'");
            assert!((fd(dm.h1, dp.h1) - d0.h2).abs() < 1e-6, "h''");
            assert!(
                (fd(dm.h2, dp.h2) - d0.h3).abs() < 1e-5 * (1.0 + d0.h3.abs()),
                "h'''"
            );
        }
    }

    #[test]
    fn paper_g_x_is_the_tau_beta_coefficient() {
        let m = ModelParams::PAPER;
        let obs = Obstacle {
            centre: [-0.2, 1.0],
            radius_m: 0.5,
        };
        let mut r = Lcg(11);
        for _ in 0..100 {
            let x = state(&random_state(&mut r));
            let c = obstacle_constraint(
                &m,
                &x,
                &obs,
                [1.0, 3.0, 3.0],
                AccelModel::Decision { step_from: None },
            );
            let (yc, zc) = (obs.centre[0], obs.centre[1]);
            let (sb, cb) = x.beta.sin_cos();
            let g_x = 2.0 * ((zc - x.z) * sb + (yc - x.y) * cb) * (-cb * x.z_dot + sb * x.y_dot);
            // f_x + g_x u <= 0 is the negation of k0 + k_tb u >= 0.
            assert!((c.k_tb + g_x).abs() < 1e-9);
        }
    }

    #[test]
    fn slip_derivatives_match_finite_differences_along_the_motion() {
        let m = ModelParams::PAPER;
        let mut r = Lcg(3);
        for _ in 0..200 {
            let s = random_state(&mut r);
            let (f, tb, tg) = (r.next(5.0, 15.0), r.next(-3.0, 3.0), r.next(-3.0, 3.0));
            let mu = r.next(0.2, 1.0);
            for side in [1.0, -1.0] {
                let derivs = |s: &[f64; 7]| {
                    let x = state(s);
                    let a = crate::model::accel_for_thrust(&m, x.beta, x.gamma, f);
                    // With the frozen values equal to the held ones the formulas are exact.
                    slip_derivatives(
                        &m,
                        &x,
                        mu,
                        side,
                        (tb, tg, a),
                        &Frozen {
                            accel: a,
                            thrust: f,
                        },
                    )
                };
                let (sm, sp) = (rk4(&m, s, f, tb, tg, -H), rk4(&m, s, f, tb, tg, H));
                let (dm, d0, dp) = (derivs(&sm), derivs(&s), derivs(&sp));
                let fd = |a: f64, b: f64| (b - a) / (2.0 * H);
                assert!(
                    (fd(dm.0, dp.0) - d0.1).abs() < 1e-5 * (1.0 + d0.1.abs()),
                    "h_slip'"
                );
                assert!(
                    (fd(dm.1, dp.1) - d0.2).abs() < 1e-5 * (1.0 + d0.2.abs()),
                    "h_slip''"
                );
            }
        }
    }

    #[test]
    fn paper_slip_g_x_is_the_tau_gamma_coefficient() {
        // The paper: g_x = -mu cos(gamma) f for both h_slip1 and h_slip2.
        let m = ModelParams::PAPER;
        let mut r = Lcg(5);
        for _ in 0..100 {
            let x = state(&random_state(&mut r));
            let f = r.next(5.0, 15.0);
            let frozen = Frozen {
                accel: 0.0,
                thrust: f,
            };
            for side in [1.0, -1.0] {
                let c = slip_constraint(&m, &x, 0.5, side, [20.0, 10.0], &frozen);
                assert!((c.k_tg - 0.5 * x.gamma.cos() * f).abs() < 1e-9);
            }
        }
    }

    #[test]
    fn range_barriers_are_their_ecbfs_by_finite_differences() {
        // Along the motion with tau_beta~ and tau_gamma~ held, h'' + 2 r h' + r^2 h of
        // h = limit -+ angle, by central differences of h, equals each row at those inputs.
        let m = ModelParams::PAPER;
        let mut r = Lcg(11);
        let (limit, rate, dt) = (0.9, 5.0, 1e-4);
        for _ in 0..200 {
            let s0 = random_state(&mut r);
            let (f, tb, tg) = (r.next(5.0, 15.0), r.next(-3.0, 3.0), r.next(-3.0, 3.0));
            let (sp, sm) = (rk4(&m, s0, f, tb, tg, dt), rk4(&m, s0, f, tb, tg, -dt));
            let x = state(&s0);
            // Each row with its h: the heading in [-limit, limit], the pitch in [0, limit].
            let (b_hi, b_lo) = heading_range_constraints(&x, limit, rate);
            let (g_hi, g_lo) = pitch_range_constraints(&x, limit, rate);
            type Barrier<'a> = &'a dyn Fn(&[f64; 7]) -> f64;
            let cases: [(Constraint, Barrier); 4] = [
                (b_hi, &|s| limit - s[2]),
                (b_lo, &|s| limit + s[2]),
                (g_hi, &|s| limit - s[3]),
                (g_lo, &|s| s[3]),
            ];
            for (row, h) in cases {
                let (h0, h1) = (h(&s0), (h(&sp) - h(&sm)) / (2.0 * dt));
                let h2 = (h(&sp) - 2.0 * h0 + h(&sm)) / (dt * dt);
                let ecbf = h2 + 2.0 * rate * h1 + rate * rate * h0;
                let v = row.eval(tb, tg, 0.0);
                assert!(
                    (v - ecbf).abs() < 1e-4 * (1.0 + v.abs()),
                    "{row:?}: {v} vs {ecbf}"
                );
            }
        }
    }

    #[test]
    fn constraints_are_affine_in_the_inputs() {
        let m = ModelParams::PAPER;
        let obs = Obstacle {
            centre: [0.1, 0.8],
            radius_m: 0.3,
        };
        let mut r = Lcg(9);
        for _ in 0..50 {
            let x = state(&random_state(&mut r));
            let frozen = Frozen {
                accel: r.next(-1.0, 1.0),
                thrust: r.next(5.0, 15.0),
            };
            let (tb, tg, a) = (r.next(-5.0, 5.0), r.next(-5.0, 5.0), r.next(-3.0, 3.0));
            let c = obstacle_constraint(
                &m,
                &x,
                &obs,
                [1.0, 3.0, 3.0],
                AccelModel::Decision { step_from: None },
            );
            let adot = accel_rate_at_held_thrust(&m, &x, a);
            let d = obstacle_derivatives(&x, &obs, a, adot, tb);
            let direct = d.h3 + 3.0 * d.h2 + 3.0 * d.h1 + d.h;
            assert!((c.eval(tb, tg, a) - direct).abs() < 1e-9 * (1.0 + direct.abs()));
            let c = slip_constraint(&m, &x, 0.5, 1.0, [20.0, 10.0], &frozen);
            let (h, h1, h2) = slip_derivatives(&m, &x, 0.5, 1.0, (tb, tg, a), &frozen);
            let direct = h2 + 20.0 * h1 + 10.0 * h;
            assert!((c.eval(tb, tg, a) - direct).abs() < 1e-9 * (1.0 + direct.abs()));
        }
    }
}
