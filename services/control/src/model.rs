//! The wall-drone model as the controller sees it (docs/model.md).
//!
//! Frames: the wall is the plane x = 0; on it, `y` points sideways and `z` up, gravity is
//! `-g e3`. `beta` is the heading on the wall (the paper's roll), `gamma` the pitch away from
//! the wall, and `R = Rx(beta) Ry(gamma)` (the paper's (1), with alpha held at 0 by the wheels).
//! While the wheels grip, the drone is a unicycle on the wall: `p' = V d(beta)` with the
//! heading `d = [-sin b, cos b]` and the lateral axis `l = [cos b, sin b]` (the paper's A^T).

use nalgebra::{Vector2, Vector3};

/// Physical parameters of the drone (the paper's section 5).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ModelParams {
    /// m \[kg\].
    pub mass_kg: f64,
    /// diag(J) [kg m^2], body axes x, y, z.
    pub inertia_kg_m2: [f64; 3],
    /// g [m/s^2].
    pub gravity_m_s2: f64,
}

impl ModelParams {
    /// The paper's section 5: m = 0.938 kg, J = diag(0.00933, 0.00285, 0.01130), g = 9.81.
    pub const PAPER: ModelParams = ModelParams {
        mass_kg: 0.938,
        inertia_kg_m2: [0.00933, 0.00285, 0.01130],
        gravity_m_s2: 9.81,
    };

    /// J as a vector of its diagonal.
    pub fn inertia(&self) -> Vector3<f64> {
        Vector3::from(self.inertia_kg_m2)
    }
}

/// The state the controller measures: position and velocity on the wall, attitude and rates.
/// This is what a state sample carries; the speed along the heading is derived from it.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct WallState {
    /// y \[m\], sideways on the wall.
    pub y: f64,
    /// z \[m\], up the wall.
    pub z: f64,
    /// dy/dt [m/s].
    pub y_dot: f64,
    /// dz/dt [m/s].
    pub z_dot: f64,
    /// beta \[rad\], heading on the wall (0 = straight up, positive turns towards -y).
    pub beta: f64,
    /// gamma \[rad\], pitch away from the wall.
    pub gamma: f64,
    /// d beta / dt [rad/s].
    pub beta_dot: f64,
    /// d gamma / dt [rad/s].
    pub gamma_dot: f64,
}

impl WallState {
    /// Position p = [y, z] \[m\].
    pub fn position(&self) -> Vector2<f64> {
        Vector2::new(self.y, self.z)
    }

    /// Velocity p' [m/s].
    pub fn velocity(&self) -> Vector2<f64> {
        Vector2::new(self.y_dot, self.z_dot)
    }

    /// V [m/s]: the speed along the heading, `d . p'` (equals v3^b / cos(gamma) while gripping).
    pub fn speed(&self) -> f64 {
        heading(self.beta).dot(&self.velocity())
    }

    /// True when every field is a finite number.
    pub fn is_finite(&self) -> bool {
        [
            self.y,
            self.z,
            self.y_dot,
            self.z_dot,
            self.beta,
            self.gamma,
            self.beta_dot,
            self.gamma_dot,
        ]
        .iter()
        .all(|v| v.is_finite())
    }
}

/// Heading direction d(beta) = [-sin b, cos b] = E^T R2(beta) E E^T e3 (the paper's (11)).
pub fn heading(beta: f64) -> Vector2<f64> {
    Vector2::new(-beta.sin(), beta.cos())
}

/// Lateral axis l(beta) = [cos b, sin b] (the paper's A^T = [0, r22, r32] restricted to the wall).
pub fn lateral(beta: f64) -> Vector2<f64> {
    Vector2::new(beta.cos(), beta.sin())
}

/// Thrust f \[N\] that gives the acceleration `accel` [m/s^2] along the heading while gripping.
///
/// From the heading balance m V' = f cos(gamma) - m g cos(beta): f = m (a + g cos b) / cos g.
/// With v3 = V cos g this is the v3 form of docs/model.md
/// f = m [a3 / cos^2 g + v3 sin g g' / cos^3 g + g cos b / cos g], a3 = dv3/dt.
/// The paper's printed f1, f2, f3 are wrong in their gamma-dot terms.
pub fn thrust_for_accel(model: &ModelParams, beta: f64, gamma: f64, accel: f64) -> f64 {
    model.mass_kg * (accel + model.gravity_m_s2 * beta.cos()) / gamma.cos()
}

/// The inverse of [`thrust_for_accel`]: V' = f cos(g) / m - g cos(b).
pub fn accel_for_thrust(model: &ModelParams, beta: f64, gamma: f64, thrust: f64) -> f64 {
    thrust * gamma.cos() / model.mass_kg - model.gravity_m_s2 * beta.cos()
}

/// Grip force lambda1 \[N\] the wheels must supply sideways while gripping:
/// lambda1 = m V beta' - m g sin(beta) (the lateral row of the paper's (3)).
pub fn grip_force(model: &ModelParams, speed: f64, beta: f64, beta_dot: f64) -> f64 {
    model.mass_kg * (speed * beta_dot - model.gravity_m_s2 * beta.sin())
}

/// Wall normal force lambda2 = f sin(gamma) \[N\] (the x row of the paper's (3)).
pub fn normal_force(thrust: f64, gamma: f64) -> f64 {
    thrust * gamma.sin()
}

/// Body angular velocity for alpha = 0: omega = beta' [cos g, 0, sin g] + gamma' [0, 1, 0].
///
/// Derived from R = Rx(beta) Ry(gamma): omega = Ry(gamma)^T beta' e1 + gamma' e2. The paper's
/// Psi in (2) has the opposite sign on three entries; this one is derived from R.
pub fn body_rate(beta_dot: f64, gamma: f64, gamma_dot: f64) -> Vector3<f64> {
    Vector3::new(beta_dot * gamma.cos(), gamma_dot, beta_dot * gamma.sin())
}

/// Feedback linearisation (the paper's section 3.2): the body torque tau^b [N m] that makes
/// beta'' = `tau_beta` and gamma'' = `tau_gamma` (the virtual inputs tau~) with alpha held at 0.
///
/// tau^b = J omega' + omega x J omega, with omega' the derivative of [`body_rate`] at the
/// commanded accelerations. This is the torque of the free rigid body that moves exactly so;
/// the wheels then carry no torque about the alpha axis (lambda3 = 0).
pub fn body_torque(
    model: &ModelParams,
    gamma: f64,
    beta_dot: f64,
    gamma_dot: f64,
    tau_beta: f64,
    tau_gamma: f64,
) -> Vector3<f64> {
    let (sg, cg) = gamma.sin_cos();
    let j = model.inertia();
    let omega = body_rate(beta_dot, gamma, gamma_dot);
    let omega_dot = Vector3::new(
        tau_beta * cg - beta_dot * gamma_dot * sg,
        tau_gamma,
        tau_beta * sg + beta_dot * gamma_dot * cg,
    );
    j.component_mul(&omega_dot) + omega.cross(&j.component_mul(&omega))
}

/// The affine form of [`body_torque`] in (tau_beta, tau_gamma): tau^b = t0 + tb tau_beta + tg tau_gamma.
/// Used to write the actuator limits as linear constraints of the joint QP.
pub fn body_torque_affine(
    model: &ModelParams,
    gamma: f64,
    beta_dot: f64,
    gamma_dot: f64,
) -> [Vector3<f64>; 3] {
    let t0 = body_torque(model, gamma, beta_dot, gamma_dot, 0.0, 0.0);
    let (sg, cg) = gamma.sin_cos();
    let j = model.inertia();
    let tb = j.component_mul(&Vector3::new(cg, 0.0, sg));
    let tg = j.component_mul(&Vector3::new(0.0, 1.0, 0.0));
    [t0, tb, tg]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn thrust_and_accel_are_inverse() {
        let m = ModelParams::PAPER;
        for &(b, g, a) in &[(0.1, 0.3, 0.5), (-0.4, 0.7, -2.0), (0.0, 0.0, 0.0)] {
            let f = thrust_for_accel(&m, b, g, a);
            assert!((accel_for_thrust(&m, b, g, f) - a).abs() < 1e-12);
        }
    }

    #[test]
    fn thrust_matches_the_design_form_in_v3() {
        // f = m [a3 / c^2 + v3 s g' / c^3 + g cos b / c], with v3 = V c and a3 = V' c - V s g'.
        let m = ModelParams::PAPER;
        let (b, g, gd, v, vdot) = (0.2_f64, 0.4_f64, 0.3_f64, 0.25_f64, 0.7_f64);
        let (s, c) = g.sin_cos();
        let v3 = v * c;
        let a3 = vdot * c - v * s * gd;
        let f_design =
            m.mass_kg * (a3 / (c * c) + v3 * s * gd / (c * c * c) + m.gravity_m_s2 * b.cos() / c);
        assert!((thrust_for_accel(&m, b, g, vdot) - f_design).abs() < 1e-12);
    }

    #[test]
    fn body_rate_matches_rotation_matrix_derivative() {
        // omega^ = R^T R' with R = Rx(beta) Ry(gamma), by central differences.
        let rot = |b: f64, g: f64| {
            nalgebra::Rotation3::from_axis_angle(&Vector3::x_axis(), b)
                * nalgebra::Rotation3::from_axis_angle(&Vector3::y_axis(), g)
        };
        let (b, g, bd, gd) = (0.3, 0.5, 0.7, -0.4);
        let h = 1e-6;
        let r = rot(b, g);
        let rp = rot(b + bd * h, g + gd * h).matrix() - rot(b - bd * h, g - gd * h).matrix();
        let w = r.matrix().transpose() * rp / (2.0 * h);
        let omega_fd = Vector3::new(w[(2, 1)], w[(0, 2)], w[(1, 0)]);
        assert!((omega_fd - body_rate(bd, g, gd)).norm() < 1e-8);
    }

    #[test]
    fn body_torque_affine_matches_direct() {
        let m = ModelParams::PAPER;
        let [t0, tb, tg] = body_torque_affine(&m, 0.4, 0.3, -0.2);
        let direct = body_torque(&m, 0.4, 0.3, -0.2, 1.7, -2.3);
        assert!((t0 + tb * 1.7 + tg * -2.3 - direct).norm() < 1e-12);
    }
}
