//! The controller's body torque as a body-rate set-point, for an autopilot whose own rate
//! loop makes the torque (`mavlink.output = "attitude_target_rates"`, docs/rates.md).
//!
//! The rigid body's Euler equations give the angular acceleration the torque commands,
//! `omega' = J^-1 (tau - omega x J omega)` (gyroscopic term included); integrated from the
//! measured body rate over the horizon T with the torque held, it is the rate the drone should
//! have T later: the set-point. A rate loop with P gain `J / T` (torque per rad/s) turns it
//! back into the torque. Pure functions in gecko's body axes (b1, b2, b3): no I/O, no clock.

/// RK4 steps over one horizon (the body turns little in a few milliseconds; four steps keep
/// the integration error far below the f32 of the wire).
const STEPS: usize = 4;

fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

/// The free rigid body's angular acceleration [rad/s^2] under `torque` [N m] at body rate
/// `omega` [rad/s], for the diagonal inertia `inertia` [kg m^2].
pub fn angular_acceleration(inertia: [f64; 3], omega: [f64; 3], torque: [f64; 3]) -> [f64; 3] {
    let j_omega = [0, 1, 2].map(|i| inertia[i] * omega[i]);
    let gyro = cross(omega, j_omega);
    [0, 1, 2].map(|i| (torque[i] - gyro[i]) / inertia[i])
}

/// The body-rate set-point [rad/s] in body axes with a horizon per axis of the autopilot's
/// loop (roll, pitch, yaw: about forward = b3, right = b2, down = -b1) \[s\]: component b_i
/// of the rate the body reaches after its own axis's horizon.
pub fn rate_setpoint_per_axis(
    inertia: [f64; 3],
    omega: [f64; 3],
    torque: [f64; 3],
    horizon_frd_s: [f64; 3],
) -> [f64; 3] {
    // b1 is yaw (down = -b1), b2 pitch, b3 roll.
    let along = [horizon_frd_s[2], horizon_frd_s[1], horizon_frd_s[0]];
    let mut sp = [0.0; 3];
    for i in 0..3 {
        sp[i] = rate_setpoint(inertia, omega, torque, along[i])[i];
    }
    sp
}

/// The body-rate set-point [rad/s]: `omega` [rad/s] (the measured rate) carried forward by
/// `torque` [N m], held, over `horizon_s` \[s\].
pub fn rate_setpoint(
    inertia: [f64; 3],
    omega: [f64; 3],
    torque: [f64; 3],
    horizon_s: f64,
) -> [f64; 3] {
    let h = horizon_s / STEPS as f64;
    let f = |w: [f64; 3]| angular_acceleration(inertia, w, torque);
    let add = |w: [f64; 3], k: [f64; 3], s: f64| [0, 1, 2].map(|i| w[i] + s * k[i]);
    let mut w = omega;
    for _ in 0..STEPS {
        let k1 = f(w);
        let k2 = f(add(w, k1, h / 2.0));
        let k3 = f(add(w, k2, h / 2.0));
        let k4 = f(add(w, k3, h));
        w = [0, 1, 2].map(|i| w[i] + h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]));
    }
    w
}

#[cfg(test)]
mod tests {
    use super::*;
    use gecko_control::model::{body_rate, body_torque};
    use gecko_control::ModelParams;
    use gecko_plant::{Plant, PlantParams, PlantState};

    #[test]
    fn the_set_point_is_where_the_plant_gets_under_the_filters_torque() {
        // Independently: the plant's own equations (Lagrange, alpha held by the wheels),
        // integrated with its RK4 at 10 us, under torques of the form the filter sends
        // (body_torque of commanded beta'', gamma''), each held over the horizon as an
        // actuator would. The set-point must land on the plant's body rate after T.
        let model = ModelParams::PAPER;
        let horizon = 0.005;
        for &(gamma, bd, gd, tb, tg) in &[
            (0.3, 2.0, -1.5, 40.0, -60.0),
            (0.5, -3.0, 2.0, -25.0, 80.0),
            (0.1, 0.5, 0.2, 5.0, 3.0),
        ] {
            let s0 = PlantState {
                gamma,
                beta_dot: bd,
                gamma_dot: gd,
                speed: 0.3,
                ..Default::default()
            };
            let tau: [f64; 3] = body_torque(&model, gamma, bd, gd, tb, tg).into();
            let mut params = PlantParams::paper();
            params.dt_s = 1e-5;
            params.mu_static = 1e3; // grip: the rotation is what is checked
            let mut plant = Plant::new(params, s0);
            let f = model.mass_kg * model.gravity_m_s2;
            for _ in 0..(horizon / params.dt_s).round() as usize {
                plant.step(f, tau);
            }
            let s = plant.state();
            let truth: [f64; 3] = body_rate(s.beta_dot, s.gamma, s.gamma_dot).into();
            let omega0: [f64; 3] = body_rate(bd, gamma, gd).into();
            let sp = rate_setpoint(model.inertia_kg_m2, omega0, tau, horizon);
            let change: f64 = (0..3)
                .map(|i| (truth[i] - omega0[i]).powi(2))
                .sum::<f64>()
                .sqrt();
            let err: f64 = (0..3)
                .map(|i| (sp[i] - truth[i]).powi(2))
                .sum::<f64>()
                .sqrt();
            // The free body and the wheeled one part at second order in T: a few per cent
            // of the change at most.
            assert!(change > 0.02, "{change}");
            assert!(
                err < 0.05 * change,
                "set-point {sp:?}, plant {truth:?}, change {change}"
            );
            // Without the gyroscopic term the set-point misses by more.
            let no_gyro = [0, 1, 2].map(|i| omega0[i] + horizon * tau[i] / model.inertia_kg_m2[i]);
            let err_no_gyro: f64 = (0..3)
                .map(|i| (no_gyro[i] - truth[i]).powi(2))
                .sum::<f64>()
                .sqrt();
            assert!(err < err_no_gyro, "{err} {err_no_gyro}");
        }
    }

    #[test]
    fn each_axis_takes_its_own_horizon() {
        let j = ModelParams::PAPER.inertia_kg_m2;
        let (w, tau) = ([0.4, -0.3, 0.8], [0.02, -0.01, 0.03]);
        let sp = rate_setpoint_per_axis(j, w, tau, [0.004, 0.02, 0.1]);
        // Roll is about b3, pitch about b2, yaw about b1.
        assert_eq!(sp[2], rate_setpoint(j, w, tau, 0.004)[2]);
        assert_eq!(sp[1], rate_setpoint(j, w, tau, 0.02)[1]);
        assert_eq!(sp[0], rate_setpoint(j, w, tau, 0.1)[0]);
        assert_eq!(
            rate_setpoint_per_axis(j, w, tau, [0.006; 3]),
            rate_setpoint(j, w, tau, 0.006)
        );
    }

    #[test]
    fn no_torque_keeps_a_rate_about_a_principal_axis_and_the_torque_scales_the_step() {
        let j = ModelParams::PAPER.inertia_kg_m2;
        assert_eq!(
            rate_setpoint(j, [0.0, 1.5, 0.0], [0.0; 3], 0.01),
            [0.0, 1.5, 0.0]
        );
        let sp = rate_setpoint(j, [0.0; 3], [0.01, -0.02, 0.03], 0.004);
        for i in 0..3 {
            let expected = 0.004 * [0.01, -0.02, 0.03][i] / j[i];
            assert!((sp[i] - expected).abs() < 1e-6 * expected.abs().max(1.0));
        }
    }
}
