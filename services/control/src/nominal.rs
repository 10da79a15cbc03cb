//! The paper's trajectory-tracking controller (section 3), before any safety filter.
//!
//! Data flow: target X_d -> translational controller w (10) -> velocity projection v3d (11)
//! -> velocity feedback a3 (3.5) -> acceleration along the heading V'; w also gives the heading
//! beta_d for the SO(2) roll controller (13)-(14) -> tau_beta~; the pitch PD (9) -> tau_gamma~.

use nalgebra::Vector2;

use crate::model::{heading, lateral, WallState};
use crate::trajectory::TargetSample;

/// Gains of the tracking controller (the paper's section 5 values in [`TrackingGains::PAPER`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrackingGains {
    /// k3 [1/s], velocity feedback (3.5).
    pub k3: f64,
    /// diag(K_p) [1/s], translational controller (10). The paper prints a 3x3; it acts on [y, z].
    pub kp: [f64; 2],
    /// k_R [1/s], heading error gain (13).
    pub k_r: f64,
    /// k_beta [1/s], heading-rate gain (13).
    pub k_beta: f64,
    /// k_p_gamma [1/s^2], pitch PD (9).
    pub kp_gamma: f64,
    /// k_d_gamma [1/s], pitch PD (9).
    pub kd_gamma: f64,
    /// gamma_d \[rad\], the pitch that presses the drone to the wall.
    pub gamma_d: f64,
}

impl TrackingGains {
    /// The paper's section 5: k3 = 10, K_p = 0.5 I, k_R = 4, k_beta = 2, k_p_gamma = k_d_gamma = 5,
    /// gamma_d = 15 deg.
    pub const PAPER: TrackingGains = TrackingGains {
        k3: 10.0,
        kp: [0.5, 0.5],
        k_r: 4.0,
        k_beta: 2.0,
        kp_gamma: 5.0,
        kd_gamma: 5.0,
        gamma_d: 15.0 * std::f64::consts::PI / 180.0,
    };
}

/// What the tracking controller asks for, and the intermediate values worth logging.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Nominal {
    /// tau_beta~ [rad/s^2] from the roll controller (13).
    pub tau_beta: f64,
    /// tau_gamma~ [rad/s^2] from the pitch PD (9).
    pub tau_gamma: f64,
    /// V' [m/s^2], the commanded acceleration along the heading (sets the thrust).
    pub accel: f64,
    /// beta_d \[rad\], the heading of w.
    pub beta_d: f64,
    /// v3d [m/s], the projected velocity (11).
    pub v3d: f64,
}

/// |w| below which the heading of w is undefined and the controller holds its heading [m/s].
const MIN_W: f64 = 1e-6;

/// The heading of a planar vector and its first two time derivatives.
///
/// beta_d = atan2(-w_y, w_z) puts the heading d(beta_d) along w. With phi the angle of w,
/// beta_d' = phi' = (w x w') / |w|^2 and beta_d'' = (w x w'') / |w|^2 - 2 (w x w')(w . w') / |w|^4.
pub fn heading_of(w: Vector2<f64>, w_dot: Vector2<f64>, w_ddot: Vector2<f64>) -> (f64, f64, f64) {
    let n2 = w.norm_squared();
    let cross1 = w.x * w_dot.y - w.y * w_dot.x;
    let cross2 = w.x * w_ddot.y - w.y * w_ddot.x;
    let beta_d = (-w.x).atan2(w.y);
    let rate = cross1 / n2;
    let accel = cross2 / n2 - 2.0 * cross1 * w.dot(&w_dot) / (n2 * n2);
    (beta_d, rate, accel)
}

/// Hold: stay where you are with the heading `beta_hold`, pitch to gamma_d.
/// Used for the start-up press (docs/model.md: press to the wall before moving or turning).
pub fn hold(gains: &TrackingGains, x: &WallState, beta_hold: f64) -> Nominal {
    let v = x.speed();
    let v3 = v * x.gamma.cos();
    let a3 = -gains.k3 * v3;
    Nominal {
        tau_beta: roll(gains, x, beta_hold, 0.0, 0.0),
        tau_gamma: pitch(gains, x),
        accel: accel_from_a3(x, v, a3),
        beta_d: beta_hold,
        v3d: 0.0,
    }
}

/// The pitch at which the wheels grip at rest at heading `beta` while braking at
/// `reserve_m_s2` along the heading, at most `max_pitch`.
///
/// At rest lambda1 = -m g sin b and lambda2 = f sin g with f cos g = m (a + g cos b), so
/// |lambda1| <= mu lambda2 at a = -reserve is g |sin b| <= mu (g cos b - reserve) tan g:
/// tan g = |sin b| / (mu (cos b - reserve / g)) (|tan b| / mu without reserve). Where no pitch
/// is enough (cos b <= reserve / g) it is `max_pitch`.
pub fn grip_pitch(beta: f64, mu: f64, reserve_m_s2: f64, gravity: f64, max_pitch: f64) -> f64 {
    let normal = mu * (beta.cos() - reserve_m_s2 / gravity);
    if normal <= 0.0 {
        return max_pitch;
    }
    (beta.sin().abs() / normal).atan().min(max_pitch)
}

/// The pitch law of the tracking controller towards `target` instead of gamma_d:
/// tau_gamma~ = -kp (gamma - target) - kd gamma'.
pub fn pitch_to(gains: &TrackingGains, x: &WallState, target: f64) -> f64 {
    -gains.kp_gamma * (x.gamma - target) - gains.kd_gamma * x.gamma_dot
}

/// The failsafe hold (gecko's, not the paper's): the drone brakes to a stop, V' = -k3 V (the
/// velocity feedback's gain of 3.5; at rest the thrust balances gravity along the heading,
/// f = m g cos b / cos g), damping on the heading rate (the heading is held where it is),
/// pitch to gamma_d or, if the current heading needs more to grip, to the pitch at which
/// |lambda1| <= mu lambda2 holds at rest at this heading ([`grip_pitch`] without reserve), at
/// most `max_pitch`. (Holding the speed instead, V' = 0, let a 1 s controller hang coast the
/// drone into the obstacle in HIL: tests/hil.rs.)
pub fn failsafe_hold(
    gains: &TrackingGains,
    x: &WallState,
    mu: f64,
    gravity: f64,
    max_pitch: f64,
) -> Nominal {
    let target = gains
        .gamma_d
        .max(grip_pitch(x.beta, mu, 0.0, gravity, max_pitch));
    Nominal {
        tau_beta: roll(gains, x, x.beta, 0.0, 0.0),
        tau_gamma: pitch_to(gains, x, target),
        accel: -gains.k3 * x.speed(),
        beta_d: x.beta,
        v3d: x.speed() * x.gamma.cos(),
    }
}

/// The tracking controller: (9), (10), (11), (13)-(14) and the velocity feedback of 3.5.
pub fn track(gains: &TrackingGains, x: &WallState, target: &TargetSample) -> Nominal {
    track_facing(gains, x, target, false, false, None)
}

/// [`track`], and with `reverse` the heading is that of -w (beta_d + pi): the nose stays up
/// while w points down the wall, and (11) v3d = w . d is then negative, so the drone drives
/// backwards (gecko's, not the paper's: downhill the joint filter keeps the nose up anyway,
/// and a reference that says so turns the drone the short way). beta_d's rates are those of w.
///
/// With `own_pitch` (gecko's, for a planned reference) the speed is asked at the drone's own
/// pitch instead of gamma_d: v3d = cos(gamma) w' . d with w' = -K_p X~ + X_d', so that the
/// speed along the heading is V_d = w' . d. (10)-(11) scale by cos(gamma_d), which is the
/// pitch only when the drone holds gamma_d; the joint filter pitches it to 45-60 deg to grip,
/// and the drone then runs cos(gamma_d) / cos(gamma) (up to 1.9x) faster than the reference
/// until its position error makes up the difference: it leads the reference by about 0.2 m
/// at 0.3 m/s and overshoots every stop by as much. The heading (the direction of w) is the
/// same either way.
///
/// With `toward` (a planned reference at rest between two legs: the next leg's direction)
/// the heading is held on that direction (or its opposite, `reverse`) instead of following
/// the position error, so that the drone turns in place and enters the next leg without the
/// sideways error a turn on the move puts in.
pub fn track_facing(
    gains: &TrackingGains,
    x: &WallState,
    target: &TargetSample,
    reverse: bool,
    own_pitch: bool,
    toward: Option<Vector2<f64>>,
) -> Nominal {
    let cg = x.gamma.cos();
    let cgd = gains.gamma_d.cos();
    let kp = Vector2::from(gains.kp);
    let p = x.position();
    let p_dot = x.velocity();
    let v = x.speed();
    let d = heading(x.beta);
    let l = lateral(x.beta);

    // (10) w = cos(gamma_d) (-K_p X~ + X_d'), and its derivatives along the measured motion.
    let w = cgd * (-kp.component_mul(&(p - target.p)) + target.v);
    let w_dot = cgd * (-kp.component_mul(&(p_dot - target.v)) + target.a);

    // (11) v3d = w . d(beta); d' = -beta' l.
    let (v3d, v3d_dot) = if own_pitch {
        // v3d = cos(gamma) (w / cos(gamma_d)) . d, and its rate with cos(gamma)' = -sin g g'.
        let sg = x.gamma.sin();
        let (u, u_dot) = (
            w.dot(&d) / cgd,
            (w_dot.dot(&d) - x.beta_dot * w.dot(&l)) / cgd,
        );
        (cg * u, cg * u_dot - sg * x.gamma_dot * u)
    } else {
        (w.dot(&d), w_dot.dot(&d) - x.beta_dot * w.dot(&l))
    };

    // 3.5: a3 = dv3/dt = -k3 (v3 - v3d) + v3d'; V' = (a3 + V sin g gamma') / cos g.
    let v3 = v * cg;
    let a3 = -gains.k3 * (v3 - v3d) + v3d_dot;
    let accel = accel_from_a3(x, v, a3);

    // The roll controller needs beta_d'' and so w'', with X'' = V' d - V beta' l (gripping).
    let p_ddot = accel * d - v * x.beta_dot * l;
    let w_ddot = cgd * (-kp.component_mul(&(p_ddot - target.a)) + target.j);

    let (beta_d, beta_d_dot, beta_d_ddot) = if let Some(u) = toward {
        let u = if reverse { -u } else { u };
        (
            heading_of(u, Vector2::zeros(), Vector2::zeros()).0,
            0.0,
            0.0,
        )
    } else if w.norm() > MIN_W {
        if reverse {
            heading_of(-w, -w_dot, -w_ddot)
        } else {
            heading_of(w, w_dot, w_ddot)
        }
    } else {
        (x.beta, 0.0, 0.0)
    };
    Nominal {
        tau_beta: roll(gains, x, beta_d, beta_d_dot, beta_d_ddot),
        tau_gamma: pitch(gains, x),
        accel,
        beta_d,
        v3d,
    }
}

/// V' from a3 = dv3/dt: v3 = V cos g, so V' = (a3 + V sin g gamma') / cos g.
fn accel_from_a3(x: &WallState, v: f64, a3: f64) -> f64 {
    let (sg, cg) = x.gamma.sin_cos();
    (a3 + v * sg * x.gamma_dot) / cg
}

/// (13)-(14): tau_beta~ = -k_beta (beta' - r) + r', r = beta_d' - k_R sk(R~)^vee,
/// with sk(R~)^vee = sin(beta - beta_d) for R~ = R_d^T R(beta) in SO(2).
fn roll(g: &TrackingGains, x: &WallState, beta_d: f64, beta_d_dot: f64, beta_d_ddot: f64) -> f64 {
    let e = x.beta - beta_d;
    let r = beta_d_dot - g.k_r * e.sin();
    let r_dot = beta_d_ddot - g.k_r * e.cos() * (x.beta_dot - beta_d_dot);
    -g.k_beta * (x.beta_dot - r) + r_dot
}

/// (9): tau_gamma~ = -k_p_gamma (gamma - gamma_d) - k_d_gamma (gamma' - gamma_d'), gamma_d' = 0.
fn pitch(g: &TrackingGains, x: &WallState) -> f64 {
    pitch_to(g, x, g.gamma_d)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn heading_of_derivatives_match_finite_differences() {
        // w(t) = [0.3 + 0.2 sin 1.3t, 0.5 + 0.1 t^2], any smooth curve away from 0.
        let w = |t: f64| Vector2::new(0.3 + 0.2 * (1.3 * t).sin(), 0.5 + 0.1 * t * t);
        let wd = |t: f64| Vector2::new(0.26 * (1.3 * t).cos(), 0.2 * t);
        let wdd = |t: f64| Vector2::new(-0.338 * (1.3 * t).sin(), 0.2);
        let h = 1e-5;
        for &t in &[0.0, 0.7, 2.1] {
            let (b, bd, bdd) = heading_of(w(t), wd(t), wdd(t));
            let (bm, bdm, _) = heading_of(w(t - h), wd(t - h), wdd(t - h));
            let (bp, bdp, _) = heading_of(w(t + h), wd(t + h), wdd(t + h));
            assert!(((bp - bm) / (2.0 * h) - bd).abs() < 1e-7);
            assert!(((bdp - bdm) / (2.0 * h) - bdd).abs() < 1e-6);
            // d(beta_d) points along w.
            let dir = heading(b);
            assert!((dir - w(t).normalize()).norm() < 1e-12);
        }
    }

    #[test]
    fn failsafe_hold_balances_gravity_damps_heading_and_pitches_to_grip() {
        let g = TrackingGains::PAPER;
        // At 30 deg heading, mu = 0.5 needs tan g = tan 30 / 0.5: 49.1 deg, more than gamma_d.
        let x = WallState {
            beta: 30f64.to_radians(),
            gamma: 20f64.to_radians(),
            beta_dot: 0.2,
            y_dot: -0.05,
            z_dot: 0.1,
            ..Default::default()
        };
        let h = failsafe_hold(&g, &x, 0.5, 9.81, 60f64.to_radians());
        // Brakes: V = d . p' = -sin(b) y' + cos(b) z' > 0 here, and V' = -k3 V.
        let v = -x.beta.sin() * x.y_dot + x.beta.cos() * x.z_dot;
        assert!(v > 0.0 && (h.accel + g.k3 * v).abs() < 1e-12, "{}", h.accel);
        assert!(h.tau_beta < 0.0, "damps a positive heading rate");
        let grip = (30f64.to_radians().tan() / 0.5).atan();
        assert!((h.tau_gamma - (-g.kp_gamma * (x.gamma - grip))).abs() < 1e-12);
        // Straight up: gamma_d.
        let up = WallState {
            gamma: 0.1,
            ..Default::default()
        };
        let h = failsafe_hold(&g, &up, 0.5, 9.81, 1.0);
        assert!((h.tau_gamma - (-g.kp_gamma * (0.1 - g.gamma_d))).abs() < 1e-12);
    }

    #[test]
    fn grip_pitch_is_where_the_grip_at_rest_while_braking_is_exactly_used() {
        // At that pitch, with the thrust that brakes at `reserve` from rest (the model's own
        // functions), |lambda1| = mu lambda2; a degree more pitch grips with room to spare.
        let m = crate::model::ModelParams::PAPER;
        let (mu, reserve) = (0.5, 1.0);
        for deg in [-40.0_f64, -10.0, 5.0, 25.0, 40.0] {
            let b = deg.to_radians();
            let g = grip_pitch(b, mu, reserve, m.gravity_m_s2, 1.5);
            let f = crate::model::thrust_for_accel(&m, b, g, -reserve);
            let l1 = crate::model::grip_force(&m, 0.0, b, 0.0).abs();
            let l2 = crate::model::normal_force(f, g);
            assert!(
                (l1 - mu * l2).abs() < 1e-9,
                "{deg} deg: {l1} vs {}",
                mu * l2
            );
            let g1 = g + 1f64.to_radians();
            let f1 = crate::model::thrust_for_accel(&m, b, g1, -reserve);
            assert!(mu * crate::model::normal_force(f1, g1) > l1 || deg.abs() < 1e-9);
        }
        // Without reserve it is atan(|tan b| / mu); capped; no pitch grips downhill.
        assert!((grip_pitch(0.3, mu, 0.0, 9.81, 1.5) - (0.3f64.tan() / mu).atan()).abs() < 1e-12);
        assert_eq!(grip_pitch(1.2, mu, 0.0, 9.81, 1.0), 1.0);
        assert_eq!(grip_pitch(2.0, mu, 0.0, 9.81, 1.0), 1.0);
    }

    #[test]
    fn roll_feedforward_is_the_derivative_of_the_reference_rate() {
        // r' in (13) must be the time derivative of r along beta(t), beta_d(t).
        let g = TrackingGains::PAPER;
        let (b0, bd0, bdd) = (0.2, 0.3, -0.5);
        let (d0, dd0, ddd) = (0.1, -0.2, 0.4);
        let r_at = |t: f64| {
            let beta = b0 + bd0 * t + 0.5 * bdd * t * t;
            let bdes = d0 + dd0 * t + 0.5 * ddd * t * t;
            (dd0 + ddd * t) - g.k_r * (beta - bdes).sin()
        };
        let h = 1e-6;
        let r_dot_fd = (r_at(h) - r_at(-h)) / (2.0 * h);
        let x = WallState {
            beta: b0,
            beta_dot: bd0,
            ..Default::default()
        };
        // tau = -k_beta (beta' - r) + r'  =>  r' = tau + k_beta (beta' - r).
        let tau = roll(&g, &x, d0, dd0, ddd);
        let r0 = r_at(0.0);
        assert!((tau + g.k_beta * (bd0 - r0) - r_dot_fd).abs() < 1e-6);
    }

    /// The own-pitch speed law: v3d' is the time derivative of v3d along any motion (position,
    /// heading and pitch all moving, the target moving too), and at zero error the speed it
    /// asks along the heading is the target's, whatever the pitch.
    #[test]
    fn own_pitch_v3d_rate_matches_finite_differences_and_asks_the_targets_speed() {
        let g = TrackingGains::PAPER;
        let state = |t: f64| {
            let (y, z) = (0.3 * t + 0.1 * t * t, 0.2 - 0.4 * t + 0.05 * t * t * t);
            WallState {
                y,
                z,
                y_dot: 0.3 + 0.2 * t,
                z_dot: -0.4 + 0.15 * t * t,
                beta: 0.4 + 0.7 * t,
                beta_dot: 0.7,
                gamma: 0.9 - 0.3 * t * t,
                gamma_dot: -0.6 * t,
            }
        };
        let target = |t: f64| TargetSample {
            p: Vector2::new(0.5 * t.sin(), 1.0 + 0.2 * t),
            v: Vector2::new(0.5 * t.cos(), 0.2),
            a: Vector2::new(-0.5 * t.sin(), 0.0),
            j: Vector2::new(-0.5 * t.cos(), 0.0),
        };
        let v3d = |t: f64| {
            let x = state(t);
            // a3 = -k3 (v3 - v3d) + v3d': the accel carries v3d'; v3d itself is returned.
            track_facing(&g, &x, &target(t), false, true, None).v3d
        };
        let h = 1e-6;
        for &t in &[0.0, 0.4, 1.1] {
            let x = state(t);
            let n = track_facing(&g, &x, &target(t), false, true, None);
            let (sg, cg) = x.gamma.sin_cos();
            // Recover v3d' from the accel: V' = (a3 + V sin g g') / cos g.
            let a3 = n.accel * cg - x.speed() * sg * x.gamma_dot;
            let v3d_dot = a3 + g.k3 * (x.speed() * cg - n.v3d);
            let fd = (v3d(t + h) - v3d(t - h)) / (2.0 * h);
            assert!((v3d_dot - fd).abs() < 1e-5, "t {t}: {v3d_dot} vs {fd}");
        }
        // On the target, moving along the heading at the target's speed: V_d = |X_d'|.
        let tv: Vector2<f64> = Vector2::new(0.1, 0.28);
        let beta = (-tv.x).atan2(tv.y);
        for gamma in [0.26, 0.8, 1.0] {
            let x = WallState {
                beta,
                gamma,
                ..Default::default()
            };
            let t = TargetSample {
                p: Vector2::zeros(),
                v: tv,
                a: Vector2::zeros(),
                j: Vector2::zeros(),
            };
            let n = track_facing(&g, &x, &t, false, true, None);
            assert!(
                (n.v3d / gamma.cos() - tv.norm()).abs() < 1e-12,
                "gamma {gamma}"
            );
        }
    }
}
