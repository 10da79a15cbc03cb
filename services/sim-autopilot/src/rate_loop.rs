//! The sim-autopilot's body-rate loop for SET_ATTITUDE_TARGET (#82), like PX4's multicopter
//! rate controller: per axis (roll, pitch, yaw about forward, right, down), in normalised
//! torque (-1..1 of the actuator limit),
//! `u = P e + I + D (-d omega / dt) + FF omega_sp`, with `e = omega_sp - omega`:
//! * I integrates `i_factor I e dt`, where PX4's `i_factor = max(0, 1 - (e / 400 deg/s)^2)`
//!   lowers it for large errors, and is held within `i_limit`; it does not integrate further
//!   while the output is saturated in the error's direction (anti-windup);
//! * D acts on the measured rate, not the error (a set-point step kicks nothing);
//! * the output is clamped to -1..1, then scaled by `limits.torque_max_nm`.
//!
//! It runs at its own rate (`mavlink.rate_loop_hz`) on the time it is given and holds its
//! torque between runs, as the autopilot's loop holds its output between gyro samples.

use gecko_config::RateLoopParams;

/// PX4's rate error at which the integrator stops (MulticopterRateControl's i_factor).
const I_FACTOR_RATE: f64 = 400.0 * std::f64::consts::PI / 180.0;

/// The loop's state: integrators, the last measured rate, the held output.
#[derive(Debug, Clone)]
pub struct RateLoop {
    params: RateLoopParams,
    torque_max: [f64; 3],
    period_ns: u64,
    integral: [f64; 3],
    last_rate: Option<[f64; 3]>,
    output: [f64; 3],
    saturated: [i8; 3],
    next_ns: Option<u64>,
}

impl RateLoop {
    /// A loop with `params`, scaling its output by `torque_max` [N m] (roll, pitch, yaw;
    /// positive).
    pub fn new(params: RateLoopParams, torque_max: [f64; 3]) -> Self {
        RateLoop {
            params,
            torque_max,
            period_ns: (1e9 / params.rate_hz).round() as u64,
            integral: [0.0; 3],
            last_rate: None,
            output: [0.0; 3],
            saturated: [0; 3],
            next_ns: None,
        }
    }

    /// Its gains and rate now.
    pub fn params(&self) -> &RateLoopParams {
        &self.params
    }

    /// New gains (a PARAM_SET), kept from the next update on; its rate stays.
    pub fn set_params(&mut self, params: RateLoopParams) {
        self.params = RateLoopParams {
            rate_hz: self.params.rate_hz,
            ..params
        };
    }

    /// Forgets the integrators, the last rate and the held output (as PX4 does when the rate
    /// loop is not in control); the next update runs at once.
    pub fn reset(&mut self) {
        self.integral = [0.0; 3];
        self.last_rate = None;
        self.output = [0.0; 3];
        self.saturated = [0; 3];
        self.next_ns = None;
    }

    /// The integrators now (normalised torque).
    pub fn integral(&self) -> [f64; 3] {
        self.integral
    }

    /// The torque [N m] (roll, pitch, yaw) at `now_ns` for the set-point `setpoint` and the
    /// measured rate `rate` [rad/s]: a new one when a period has passed since the last run,
    /// else the held one.
    pub fn update(&mut self, now_ns: u64, setpoint: [f64; 3], rate: [f64; 3]) -> [f64; 3] {
        if self.next_ns.is_some_and(|t| now_ns < t) {
            return self.torque();
        }
        self.next_ns = Some(now_ns + self.period_ns);
        let dt = self.period_ns as f64 * 1e-9;
        let p = &self.params;
        for i in 0..3 {
            let e = setpoint[i] - rate[i];
            let accel = self.last_rate.map_or(0.0, |last| (rate[i] - last[i]) / dt);
            // Anti-windup: no integration further into a saturated output.
            let winding = (self.saturated[i] > 0 && e > 0.0) || (self.saturated[i] < 0 && e < 0.0);
            if !winding {
                let i_factor = (1.0 - (e / I_FACTOR_RATE).powi(2)).max(0.0);
                let next = self.integral[i] + i_factor * p.i[i] * e * dt;
                if next.is_finite() {
                    self.integral[i] = next.clamp(-p.i_limit[i], p.i_limit[i]);
                }
            }
            let u = p.p[i] * e + self.integral[i] - p.d[i] * accel + p.ff[i] * setpoint[i];
            self.saturated[i] = if u > 1.0 {
                1
            } else if u < -1.0 {
                -1
            } else {
                0
            };
            self.output[i] = if u.is_finite() {
                u.clamp(-1.0, 1.0)
            } else {
                0.0
            };
        }
        self.last_rate = Some(rate);
        self.torque()
    }

    fn torque(&self) -> [f64; 3] {
        [0, 1, 2].map(|i| self.output[i] * self.torque_max[i])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;
    /// Roll, pitch, yaw inertia of the paper's drone about forward, right, down.
    const J: [f64; 3] = [0.01130, 0.00285, 0.00933];
    const TAU_MAX: [f64; 3] = [0.5, 0.5, 0.5];

    fn params(p: [f64; 3], i: [f64; 3], d: [f64; 3]) -> RateLoopParams {
        RateLoopParams {
            rate_hz: 1000.0,
            p,
            i,
            d,
            ff: [0.0; 3],
            i_limit: [0.3; 3],
        }
    }

    /// P matched to a 5 ms horizon: J / (T tau_max).
    fn matched() -> [f64; 3] {
        [0, 1, 2].map(|i| J[i] / (0.005 * TAU_MAX[i]))
    }

    /// Runs the loop on a free body J omega' = tau (one axis each, 0.1 ms Euler steps under
    /// the held torque) for `ms` milliseconds towards `setpoint`; returns the rates each ms.
    fn run(
        l: &mut RateLoop,
        setpoint: [f64; 3],
        ms: u64,
        torque_on: impl Fn(u64) -> f64,
    ) -> Vec<[f64; 3]> {
        let mut w = [0.0; 3];
        let mut out = Vec::new();
        for k in 0..ms * 10 {
            let now = k * MS / 10;
            let tau = l.update(now, setpoint, w);
            for i in 0..3 {
                w[i] += 1e-4 * (tau[i] + torque_on(now)) / J[i];
            }
            if k % 10 == 9 {
                out.push(w);
            }
        }
        out
    }

    #[test]
    fn a_step_settles_on_the_set_point_without_overshoot() {
        let mut l = RateLoop::new(params(matched(), [0.2, 0.2, 0.1], [0.0; 3]), TAU_MAX);
        let sp = [0.5, -0.3, 0.2];
        let w = run(&mut l, sp, 100, |_| 0.0);
        for i in 0..3 {
            // About a 5 ms time constant: most of the way after 10 ms, there after 50.
            assert!(w[9][i] / sp[i] > 0.7, "{:?}", w[9]);
            assert!((w[49][i] - sp[i]).abs() < 0.02 * sp[i].abs(), "{:?}", w[49]);
            assert!(w.iter().all(|r| r[i] / sp[i] < 1.05), "overshoot on {i}");
        }
    }

    #[test]
    fn the_integrator_removes_a_steady_disturbance_that_p_alone_leaves() {
        // A constant disturbance torque of 0.02 N m: P alone leaves the rate at 0.02 / (P tau_max).
        let p = matched();
        let d = |_: u64| 0.02;
        let mut only_p = RateLoop::new(params(p, [0.0; 3], [0.0; 3]), TAU_MAX);
        let w = run(&mut only_p, [0.0; 3], 1000, d);
        let left = 0.02 / (p[1] * TAU_MAX[1]);
        assert!(
            (w[999][1] - left).abs() < 0.1 * left.abs(),
            "{:?} {left}",
            w[999]
        );
        let mut pi = RateLoop::new(params(p, [5.0; 3], [0.0; 3]), TAU_MAX);
        let w = run(&mut pi, [0.0; 3], 1000, d);
        assert!(w[999][1].abs() < 0.1 * left.abs(), "{:?}", w[999]);
    }

    /// The mean angular acceleration delivered over 20 ms when the bridge asks for `alpha`
    /// with the set-point omega(k - 1) + horizon alpha (its newest state is one 1 ms step
    /// old when the loop acts), the loop's P matched to 5 ms, the plant at 1 kHz under the
    /// held torque; pitch axis.
    fn delivered(horizon_s: f64, alpha: f64) -> f64 {
        let p = matched();
        let mut l = RateLoop::new(params(p, [0.0; 3], [0.0; 3]), TAU_MAX);
        let (mut w, mut measured) = (0.0, 0.0);
        for k in 0..20u64 {
            let sp = measured + horizon_s * alpha;
            measured = w;
            let tau = l.update(k * MS, [0.0, sp, 0.0], [0.0, w, 0.0]);
            w += 1e-3 * tau[1] / J[1];
        }
        w / 0.02
    }

    #[test]
    fn the_horizon_must_cover_the_loops_time_constant_and_the_age_of_the_measured_rate() {
        // The drone's pitch acceleration under a commanded 20 rad/s^2: with the horizon at
        // the loop's own 5 ms, one step of measurement age costs a sixth of it (5 / 6); 6 ms
        // (5 + 1) delivers it.
        let alpha = 20.0;
        let short = delivered(0.005, alpha) / alpha;
        let matched = delivered(0.006, alpha) / alpha;
        assert!((short - 5.0 / 6.0).abs() < 0.03, "{short}");
        assert!((matched - 1.0).abs() < 0.05, "{matched}");
    }

    #[test]
    fn the_output_saturates_at_the_torque_limit() {
        let mut l = RateLoop::new(params(matched(), [0.0; 3], [0.0; 3]), TAU_MAX);
        let tau = l.update(0, [100.0, -100.0, 0.0], [0.0; 3]);
        assert_eq!(tau, [0.5, -0.5, 0.0]);
    }

    #[test]
    fn anti_windup_holds_the_integrator_while_saturated_and_within_its_limit() {
        let mut l = RateLoop::new(params([0.5; 3], [50.0; 3], [0.0; 3]), TAU_MAX);
        // Saturated from the first run (u = 0.5 * 3 > 1): after it, the integrator must not
        // grow.
        l.update(0, [3.0, 0.0, 0.0], [0.0; 3]);
        let first = l.integral()[0];
        assert!(first > 0.0 && first < 0.3);
        for k in 1..500 {
            l.update(k * MS, [3.0, 0.0, 0.0], [0.0; 3]);
        }
        assert_eq!(l.integral()[0], first, "wound up while saturated");
        // Unsaturated but with a long error: the integrator stops at its limit.
        let mut l = RateLoop::new(params([0.1; 3], [50.0; 3], [0.0; 3]), TAU_MAX);
        for k in 0..500 {
            l.update(k * MS, [1.0, 0.0, 0.0], [0.0; 3]);
        }
        assert!((l.integral()[0] - 0.3).abs() < 1e-12, "{:?}", l.integral());
        // And it comes off the limit as soon as the error turns.
        l.update(500 * MS, [0.0, 0.0, 0.0], [1.0, 0.0, 0.0]);
        assert!(l.integral()[0] < 0.3);
    }

    #[test]
    fn d_acts_on_the_measurement_and_the_loop_holds_between_its_runs() {
        let mut l = RateLoop::new(params([0.0; 3], [0.0; 3], [0.001; 3]), TAU_MAX);
        // A set-point step alone gives no D kick.
        assert_eq!(l.update(0, [1.0; 3], [0.0; 3]), [0.0; 3]);
        // Half a period later: the held output, whatever the rate did.
        assert_eq!(l.update(MS / 2, [1.0; 3], [0.5; 3]), [0.0; 3]);
        // A period later: D against the rate's rise (0.5 rad/s in 1 ms).
        let tau = l.update(MS, [1.0; 3], [0.5; 3]);
        for t in tau {
            assert!((t + 0.001 * 500.0 * 0.5).abs() < 1e-9, "{tau:?}");
        }
        l.reset();
        assert_eq!(l.integral(), [0.0; 3]);
    }
}
