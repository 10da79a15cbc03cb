//! Target trajectories on the wall, with the derivatives the controller feeds forward.

use nalgebra::Vector2;

/// A target trajectory X_d(t) on the wall (t is the trajectory's own clock, starting at 0).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Trajectory {
    /// The paper's section 5: y_d = A sin(w t) until `switch_s`, then held at A sin(w switch_s);
    /// z_d = climb t. The paper: A = 0.2 m, w = 15 deg/s, switch at 6 s, climb 0.2 m/s.
    Paper {
        /// A [m].
        amplitude_m: f64,
        /// w [rad/s].
        omega_rad_s: f64,
        /// Time after which y_d is held [s].
        switch_s: f64,
        /// dz_d/dt [m/s].
        climb_m_s: f64,
    },
    /// A straight line from `start` at constant `velocity`.
    Line {
        /// X_d(0) [m].
        start: [f64; 2],
        /// X_d' [m/s].
        velocity: [f64; 2],
    },
}

/// X_d and its first three time derivatives at one instant.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TargetSample {
    /// X_d [m].
    pub p: Vector2<f64>,
    /// X_d' [m/s].
    pub v: Vector2<f64>,
    /// X_d'' [m/s^2].
    pub a: Vector2<f64>,
    /// X_d''' [m/s^3].
    pub j: Vector2<f64>,
}

impl Trajectory {
    /// The target at trajectory time `t` [s]; times before 0 give the start point at rest.
    pub fn sample(&self, t: f64) -> TargetSample {
        let zero = Vector2::zeros();
        match *self {
            Trajectory::Paper {
                amplitude_m: a,
                omega_rad_s: w,
                switch_s,
                climb_m_s,
            } => {
                let t = t.max(0.0);
                let ts = t.min(switch_s);
                let moving = if t < switch_s { 1.0 } else { 0.0 };
                let (s, c) = (w * ts).sin_cos();
                TargetSample {
                    p: Vector2::new(a * s, climb_m_s * t),
                    v: Vector2::new(moving * a * w * c, climb_m_s),
                    a: Vector2::new(-moving * a * w * w * s, 0.0),
                    j: Vector2::new(-moving * a * w * w * w * c, 0.0),
                }
            }
            Trajectory::Line { start, velocity } => {
                let t = t.max(0.0);
                let v = Vector2::from(velocity);
                TargetSample {
                    p: Vector2::from(start) + v * t,
                    v,
                    a: zero,
                    j: zero,
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paper_trajectory_derivatives_match_finite_differences() {
        let tr = Trajectory::Paper {
            amplitude_m: 0.2,
            omega_rad_s: 15f64.to_radians(),
            switch_s: 6.0,
            climb_m_s: 0.2,
        };
        let h = 1e-5;
        for &t in &[0.3, 2.0, 4.7, 5.9, 7.0] {
            let (m, p) = (tr.sample(t - h), tr.sample(t + h));
            let s = tr.sample(t);
            assert!(((p.p - m.p) / (2.0 * h) - s.v).norm() < 1e-8, "v at {t}");
            assert!(((p.v - m.v) / (2.0 * h) - s.a).norm() < 1e-8, "a at {t}");
            assert!(((p.a - m.a) / (2.0 * h) - s.j).norm() < 1e-8, "j at {t}");
        }
        // The printed target reaches 0.2 m exactly at the switch, so holding is continuous.
        assert!((tr.sample(6.0).p.x - 0.2).abs() < 1e-12);
    }
}
