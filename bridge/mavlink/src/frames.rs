//! Frames: gecko's wall frame and body axes against MAVLink's local NED and body FRD.
//!
//! gecko (docs/model.md): the wall is the plane x = 0 with normal e1, e2 runs along the wall,
//! e3 points up; R = Rx(beta) Ry(gamma) maps body to wall; body axis b3 is the thrust and
//! driving direction, b1 the wall normal at zero angles, b2 the axle.
//!
//! MAVLink: positions and velocities in local NED; attitude as the rotation from body FRD
//! to NED; body rates in FRD.
//!
//! The maps, with psi the azimuth of e2 (clockwise from north, `mavlink.wall_azimuth_deg`):
//! * wall to NED: e1 = (-sin psi, cos psi, 0), e2 = (cos psi, sin psi, 0), e3 = (0, 0, -1);
//!   the wall's origin is the local origin (height z = -down);
//! * FRD to gecko body: forward = b3, right = b2, down = -b1 (right-handed: b3 x b2 = -b1);
//!   so MAVLink's roll rate is the rate about b3, pitch about b2, yaw about -b1;
//! * body rate omega = beta' (cos g, 0, sin g) + gamma' (0, 1, 0)
//!   ([`gecko_control::model::body_rate`], derived from R; the paper's Psi in (2) gives -sin g,
//!   which the finite-difference test below refutes), so beta' = omega1 cos g + omega3 sin g and
//!   gamma' = omega2.

use gecko_control::WallState;
use nalgebra::{Matrix3, Rotation3, UnitQuaternion, Vector3};

/// The fixed rotations between the two conventions, for one wall azimuth.
#[derive(Debug, Clone, Copy)]
pub struct WallFrame {
    /// Columns: e1, e2, e3 of the wall in NED.
    wall_in_ned: Matrix3<f64>,
}

/// FRD axes in gecko's body axes (columns: forward, right, down).
fn frd_in_body() -> Matrix3<f64> {
    Matrix3::new(
        0.0, 0.0, -1.0, //
        0.0, 1.0, 0.0, //
        1.0, 0.0, 0.0,
    )
}

/// gecko's wall-frame attitude.
fn rx_ry(beta: f64, gamma: f64) -> Matrix3<f64> {
    *(Rotation3::from_axis_angle(&Vector3::x_axis(), beta)
        * Rotation3::from_axis_angle(&Vector3::y_axis(), gamma))
    .matrix()
}

/// What the autopilot reports, in MAVLink's frames (f64 before the wire's f32).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NedState {
    /// Position in local NED \[m\].
    pub position: [f64; 3],
    /// Velocity in local NED [m/s].
    pub velocity: [f64; 3],
    /// Rotation from body FRD to NED, (w, x, y, z) as in ATTITUDE_QUATERNION q1..q4.
    pub q: [f64; 4],
    /// Body rates in FRD (rollspeed, pitchspeed, yawspeed) [rad/s].
    pub rates: [f64; 3],
}

impl WallFrame {
    /// The wall with its e2 axis at `azimuth_rad` clockwise from north.
    pub fn new(azimuth_rad: f64) -> Self {
        let (s, c) = azimuth_rad.sin_cos();
        WallFrame {
            wall_in_ned: Matrix3::new(
                -s, c, 0.0, //
                c, s, 0.0, //
                0.0, 0.0, -1.0,
            ),
        }
    }

    /// A wall state in MAVLink's frames.
    pub fn to_ned(&self, x: &WallState) -> NedState {
        let a = self.wall_in_ned;
        let p = a * Vector3::new(0.0, x.y, x.z);
        let v = a * Vector3::new(0.0, x.y_dot, x.z_dot);
        let r_ned_frd = a * rx_ry(x.beta, x.gamma) * frd_in_body();
        let q = UnitQuaternion::from_matrix(&r_ned_frd);
        let omega_body = gecko_control::model::body_rate(x.beta_dot, x.gamma, x.gamma_dot);
        let omega_frd = frd_in_body().transpose() * omega_body;
        NedState {
            position: [p.x, p.y, p.z],
            velocity: [v.x, v.y, v.z],
            q: [q.w, q.i, q.j, q.k],
            rates: [omega_frd.x, omega_frd.y, omega_frd.z],
        }
    }

    /// The wall state of a MAVLink report. The normal components (distance from the wall,
    /// speed into it, the alpha angle) are what the wheels hold at zero and are dropped.
    pub fn to_wall(&self, n: &NedState) -> WallState {
        let a = self.wall_in_ned;
        let p = a.transpose() * Vector3::from(n.position);
        let v = a.transpose() * Vector3::from(n.velocity);
        let q = UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
            n.q[0], n.q[1], n.q[2], n.q[3],
        ));
        let r = a.transpose() * q.to_rotation_matrix().matrix() * frd_in_body().transpose();
        // Rx(b) Ry(g) = [[cg, 0, sg], [sb sg, cb, -sb cg], [-cb sg, sb, cb cg]].
        let gamma = r[(0, 2)].atan2(r[(0, 0)]);
        let beta = r[(2, 1)].atan2(r[(1, 1)]);
        let omega_body = frd_in_body() * Vector3::from(n.rates);
        let (sg, cg) = gamma.sin_cos();
        WallState {
            y: p.y,
            z: p.z,
            y_dot: v.y,
            z_dot: v.z,
            beta,
            gamma,
            beta_dot: omega_body.x * cg + omega_body.z * sg,
            gamma_dot: omega_body.y,
        }
    }
}

/// gecko's body torque (about b1, b2, b3) as MAVLink's roll, pitch, yaw torque (about
/// forward, right, down).
pub fn torque_to_frd(tau: [f64; 3]) -> [f64; 3] {
    [tau[2], tau[1], -tau[0]]
}

/// The inverse of [`torque_to_frd`].
pub fn torque_from_frd(t: [f64; 3]) -> [f64; 3] {
    [-t[2], t[1], t[0]]
}

/// A body rate (about b1, b2, b3) as MAVLink's roll, pitch, yaw rate (about forward, right,
/// down): the same axis map as [`torque_to_frd`].
pub fn rates_to_frd(omega: [f64; 3]) -> [f64; 3] {
    torque_to_frd(omega)
}

/// The inverse of [`rates_to_frd`].
pub fn rates_from_frd(w: [f64; 3]) -> [f64; 3] {
    torque_from_frd(w)
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn state(v: [f64; 8]) -> WallState {
        WallState {
            y: v[0],
            z: v[1],
            y_dot: v[2],
            z_dot: v[3],
            beta: v[4],
            gamma: v[5],
            beta_dot: v[6],
            gamma_dot: v[7],
        }
    }

    #[test]
    fn at_zero_angles_forward_is_up_and_down_is_into_the_wall() {
        let f = WallFrame::new(90f64.to_radians()); // e2 points east
        let n = f.to_ned(&state([1.0, 2.0, 0.1, 0.2, 0.0, 0.0, 0.0, 0.0]));
        assert!((n.position[1] - 1.0).abs() < 1e-12); // y along east
        assert!((n.position[2] + 2.0).abs() < 1e-12); // z up is -down
        assert!((n.velocity[2] + 0.2).abs() < 1e-12);
        let q = UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
            n.q[0], n.q[1], n.q[2], n.q[3],
        ));
        // The body's forward axis points up (-D), its down axis along -e1 (into the wall).
        let fwd = q * Vector3::x();
        let down = q * Vector3::z();
        assert!((fwd - Vector3::new(0.0, 0.0, -1.0)).norm() < 1e-12, "{fwd}");
        let e1 = Vector3::new(-1.0, 0.0, 0.0); // e1 at azimuth 90: (-sin, cos, 0)
        assert!((down + e1).norm() < 1e-12, "{down}");
    }

    #[test]
    fn body_rates_match_the_finite_difference_of_the_attitude() {
        // omega_frd from to_ned must equal the body rate of the quaternion's derivative:
        // R^T dR/dt = [omega]x.
        let f = WallFrame::new(0.7);
        let x = state([0.0, 0.0, 0.0, 0.0, 0.4, 0.3, 0.9, -0.6]);
        let h = 1e-6;
        let r = |s: &WallState| {
            let n = f.to_ned(s);
            UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
                n.q[0], n.q[1], n.q[2], n.q[3],
            ))
            .to_rotation_matrix()
            .into_inner()
        };
        let mut xp = x;
        xp.beta += h * x.beta_dot;
        xp.gamma += h * x.gamma_dot;
        let mut xm = x;
        xm.beta -= h * x.beta_dot;
        xm.gamma -= h * x.gamma_dot;
        let dr = (r(&xp) - r(&xm)) / (2.0 * h);
        let w = r(&x).transpose() * dr;
        let omega = [w[(2, 1)], w[(0, 2)], w[(1, 0)]];
        let n = f.to_ned(&x);
        for i in 0..3 {
            assert!(
                (omega[i] - n.rates[i]).abs() < 1e-6,
                "{omega:?} {:?}",
                n.rates
            );
        }
    }

    #[test]
    fn torque_map_is_the_axis_map() {
        // A torque about gecko's b3 is a roll torque about forward, etc.; the map is the
        // transpose of the axis map, and its own inverse's inverse.
        let t = [0.3, -0.2, 0.1];
        let frd = torque_to_frd(t);
        let v = frd_in_body().transpose() * Vector3::from(t);
        for i in 0..3 {
            assert!((frd[i] - v[i]).abs() < 1e-15);
        }
        assert_eq!(torque_from_frd(frd), t);
    }

    proptest! {
        #[test]
        fn wall_to_ned_and_back_is_the_identity(
            az in -3.1f64..3.1,
            y in -5.0f64..5.0, z in -5.0f64..5.0,
            yd in -1.0f64..1.0, zd in -1.0f64..1.0,
            beta in -3.1f64..3.1, gamma in -1.5f64..1.5,
            bd in -3.0f64..3.0, gd in -3.0f64..3.0,
        ) {
            let f = WallFrame::new(az);
            let x = state([y, z, yd, zd, beta, gamma, bd, gd]);
            let back = f.to_wall(&f.to_ned(&x));
            let a = [x.y, x.z, x.y_dot, x.z_dot, x.beta, x.gamma, x.beta_dot, x.gamma_dot];
            let b = [back.y, back.z, back.y_dot, back.z_dot, back.beta, back.gamma, back.beta_dot, back.gamma_dot];
            for i in 0..8 {
                prop_assert!((a[i] - b[i]).abs() < 1e-9, "{i}: {a:?} {b:?}");
            }
        }
    }
}
