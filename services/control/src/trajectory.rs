//! Target trajectories on the wall, with the derivatives the controller feeds forward.

use nalgebra::Vector2;

/// The most points a [`Trajectory::Waypoints`] target holds (a fixed array: the trajectory
/// stays `Copy` and sampling it never allocates).
pub const MAX_WAYPOINTS: usize = 8;

/// A target trajectory X_d(t) on the wall (t is the trajectory's own clock, starting at 0).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Trajectory {
    /// The paper's section 5: y_d = A sin(w t) until `switch_s`, then held at A sin(w switch_s);
    /// z_d = climb t. The paper: A = 0.2 m, w = 15 deg/s, switch at 6 s, climb 0.2 m/s.
    Paper {
        /// A \[m\].
        amplitude_m: f64,
        /// w [rad/s].
        omega_rad_s: f64,
        /// Time after which y_d is held \[s\].
        switch_s: f64,
        /// dz_d/dt [m/s].
        climb_m_s: f64,
    },
    /// A straight line from `start` at constant `velocity`.
    Line {
        /// X_d(0) \[m\].
        start: [f64; 2],
        /// X_d' [m/s].
        velocity: [f64; 2],
    },
    /// Through `points[..count]` in order, one straight segment each, at rest at every point:
    /// each segment follows the minimum-jerk profile s(u) = 10 u^3 - 15 u^4 + 6 u^5 over a
    /// duration that makes its peak speed `speed_m_s` (T = 15 L / (8 speed)); after the last
    /// point the target holds there. Position, velocity and acceleration are continuous.
    /// Build it with [`Trajectory::waypoints`].
    Waypoints {
        /// The points \[m\]; only the first `count` are used.
        points: [[f64; 2]; MAX_WAYPOINTS],
        /// How many points (2..=[`MAX_WAYPOINTS`]).
        count: usize,
        /// Peak speed on each segment [m/s].
        speed_m_s: f64,
    },
}

/// Why [`Trajectory::waypoints`] refused its points.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum WaypointsError {
    /// Fewer than 2 or more than [`MAX_WAYPOINTS`] points.
    #[error("needs 2 to {MAX_WAYPOINTS} points, got {0}")]
    Count(usize),
    /// A coordinate is not finite.
    #[error("point {0} is not finite")]
    NotFinite(usize),
    /// The speed is not a positive finite number.
    #[error("the speed must be > 0, got {0}")]
    Speed(f64),
}

/// X_d and its first three time derivatives at one instant.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TargetSample {
    /// X_d \[m\].
    pub p: Vector2<f64>,
    /// X_d' [m/s].
    pub v: Vector2<f64>,
    /// X_d'' [m/s^2].
    pub a: Vector2<f64>,
    /// X_d''' [m/s^3].
    pub j: Vector2<f64>,
}

impl Trajectory {
    /// A [`Trajectory::Waypoints`] target through `points` at peak speed `speed_m_s`.
    pub fn waypoints(points: &[[f64; 2]], speed_m_s: f64) -> Result<Self, WaypointsError> {
        if !(2..=MAX_WAYPOINTS).contains(&points.len()) {
            return Err(WaypointsError::Count(points.len()));
        }
        if let Some(i) = points
            .iter()
            .position(|p| !(p[0].is_finite() && p[1].is_finite()))
        {
            return Err(WaypointsError::NotFinite(i));
        }
        if !(speed_m_s.is_finite() && speed_m_s > 0.0) {
            return Err(WaypointsError::Speed(speed_m_s));
        }
        let mut fixed = [[0.0; 2]; MAX_WAYPOINTS];
        fixed[..points.len()].copy_from_slice(points);
        Ok(Trajectory::Waypoints {
            points: fixed,
            count: points.len(),
            speed_m_s,
        })
    }

    /// The target at trajectory time `t` \[s\]; times before 0 give the start point at rest.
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
            Trajectory::Waypoints {
                ref points,
                count,
                speed_m_s,
            } => waypoints_sample(&points[..count.min(MAX_WAYPOINTS)], speed_m_s, t),
        }
    }
}

/// The minimum-jerk segments of a waypoints target, sampled at `t`.
fn waypoints_sample(points: &[[f64; 2]], speed: f64, t: f64) -> TargetSample {
    let zero = Vector2::zeros();
    let mut t0 = 0.0;
    for w in points.windows(2) {
        let (from, to) = (Vector2::from(w[0]), Vector2::from(w[1]));
        let d = to - from;
        let duration = 15.0 * d.norm() / (8.0 * speed);
        if t < t0 + duration {
            let u = ((t - t0) / duration).max(0.0);
            let (u2, u3) = (u * u, u * u * u);
            let s = 10.0 * u3 - 15.0 * u2 * u2 + 6.0 * u3 * u2;
            let s1 = 30.0 * u2 - 60.0 * u3 + 30.0 * u2 * u2;
            let s2 = 60.0 * u - 180.0 * u2 + 120.0 * u3;
            let s3 = 60.0 - 360.0 * u + 360.0 * u2;
            return TargetSample {
                p: from + d * s,
                v: d * (s1 / duration),
                a: d * (s2 / duration.powi(2)),
                j: d * (s3 / duration.powi(3)),
            };
        }
        t0 += duration;
    }
    TargetSample {
        p: points.last().map_or(zero, |p| Vector2::from(*p)),
        v: zero,
        a: zero,
        j: zero,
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

    /// Central differences of p, v, a against v, a, j at `t`.
    fn check_derivatives(tr: &Trajectory, t: f64, tol: f64) {
        let h = 1e-5;
        let (m, p) = (tr.sample(t - h), tr.sample(t + h));
        let s = tr.sample(t);
        assert!(((p.p - m.p) / (2.0 * h) - s.v).norm() < tol, "v at {t}");
        assert!(((p.v - m.v) / (2.0 * h) - s.a).norm() < tol, "a at {t}");
        assert!(((p.a - m.a) / (2.0 * h) - s.j).norm() < tol, "j at {t}");
    }

    #[test]
    fn line_derivatives_match_finite_differences() {
        let tr = Trajectory::Line {
            start: [0.1, -0.2],
            velocity: [-0.12, 0.05],
        };
        for &t in &[0.5, 3.0, 17.2] {
            check_derivatives(&tr, t, 1e-8);
        }
        let s = tr.sample(10.0);
        assert!((s.p - Vector2::new(0.1 - 1.2, -0.2 + 0.5)).norm() < 1e-12);
    }

    #[test]
    fn waypoints_derivatives_match_finite_differences_and_pass_every_point_at_rest() {
        let pts = [[0.0, 0.0], [0.4, 0.8], [0.4, 0.8], [-0.6, 1.2], [-0.1, 0.3]];
        let speed = 0.25;
        let tr = Trajectory::waypoints(&pts, speed).unwrap();
        // The segment boundaries, from T = 15 L / (8 speed).
        let mut t0 = 0.0;
        let mut boundaries = vec![0.0];
        for w in pts.windows(2) {
            let l = (w[1][0] - w[0][0]).hypot(w[1][1] - w[0][1]);
            t0 += 15.0 * l / (8.0 * speed);
            boundaries.push(t0);
        }
        for (k, &tb) in boundaries.iter().enumerate() {
            let s = tr.sample(tb);
            let expect = Vector2::from(pts[k]);
            assert!((s.p - expect).norm() < 1e-9, "point {k} at {tb}: {:?}", s.p);
            assert!(s.v.norm() < 1e-9, "at rest at point {k}");
            assert!(s.a.norm() < 1e-9, "no acceleration at point {k}");
        }
        // Inside each segment, away from the boundaries (the jerk jumps there).
        for w in boundaries.windows(2) {
            if w[1] - w[0] < 1e-3 {
                continue;
            }
            for frac in [0.13, 0.5, 0.77] {
                check_derivatives(&tr, w[0] + frac * (w[1] - w[0]), 1e-6);
            }
            // The peak speed is reached mid-segment.
            let mid = tr.sample(0.5 * (w[0] + w[1]));
            assert!((mid.v.norm() - speed).abs() < 1e-9, "peak {}", mid.v.norm());
        }
        // Held at the last point afterwards.
        let end = tr.sample(boundaries[boundaries.len() - 1] + 5.0);
        assert!((end.p - Vector2::from(pts[4])).norm() < 1e-12 && end.v.norm() == 0.0);
    }

    #[test]
    fn waypoints_refuses_bad_input() {
        assert_eq!(
            Trajectory::waypoints(&[[0.0, 0.0]], 0.2),
            Err(WaypointsError::Count(1))
        );
        assert_eq!(
            Trajectory::waypoints(&[[0.0; 2]; MAX_WAYPOINTS + 1], 0.2),
            Err(WaypointsError::Count(MAX_WAYPOINTS + 1))
        );
        assert_eq!(
            Trajectory::waypoints(&[[0.0, 0.0], [f64::NAN, 1.0]], 0.2),
            Err(WaypointsError::NotFinite(1))
        );
        assert_eq!(
            Trajectory::waypoints(&[[0.0, 0.0], [1.0, 1.0]], 0.0),
            Err(WaypointsError::Speed(0.0))
        );
    }
}
