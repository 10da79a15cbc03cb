//! The reference the tracking law follows when a planner is used: the target where the target
//! can be followed, and straight rest-to-rest legs where it cannot (around obstacles, inside
//! the grip cone, driving backwards downhill).
//!
//! A [`Reference`] is built off the tick (gecko-planner allocates its pieces) and only sampled
//! on it: [`Reference::sample`] is a binary search and a closed form, no allocation.

use nalgebra::Vector2;

use crate::trajectory::{TargetSample, Trajectory};

/// The planner's settings (`[planner]` in a config).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlannerParams {
    /// Plan a reference instead of tracking the target as it is.
    pub enabled: bool,
    /// Lattice cell \[m\].
    pub resolution_m: f64,
    /// Clearance kept beyond the filter's obstacle margin where there is room \[m\] (what the
    /// drone needs to turn and to absorb its tracking error).
    pub clearance_m: f64,
    /// The planner's cone is this fraction of the joint filter's heading bound.
    pub cone_fraction: f64,
    /// Cruise speed of the planned legs [m/s].
    pub speed_m_s: f64,
    /// Peak acceleration of the legs' ramps [m/s^2].
    pub accel_m_s2: f64,
    /// Extra length a reversal (forward up to backwards down, or back) costs the search \[m\].
    pub cusp_cost_m: f64,
    /// Rest at a reversal, while the heading turns \[s\].
    pub cusp_dwell_s: f64,
    /// At rest this long, away from the goal and the reference: a stall, re-plan \[s\].
    pub stall_s: f64,
    /// Held this far off the reference for `stall_s` also re-plans \[m\].
    pub off_reference_m: f64,
    /// Ticks from a re-plan request to its adoption (a fixed delay keeps lockstep runs
    /// deterministic; a plan that is not ready then is adopted when it is).
    pub adopt_after_ticks: u32,
    /// The wall's working area [y_min, y_max, z_min, z_max] \[m\] (`wall.area_m`): plans stay
    /// inside it by the filter's margin, since the controller refuses a state outside it.
    pub area_m: [f64; 4],
}

impl PlannerParams {
    /// The defaults of a `[planner]` table.
    pub const DEFAULT: PlannerParams = PlannerParams {
        enabled: true,
        resolution_m: 0.05,
        clearance_m: 0.1,
        cone_fraction: 0.85,
        speed_m_s: 0.3,
        accel_m_s2: 0.4,
        cusp_cost_m: 0.5,
        cusp_dwell_s: 0.5,
        stall_s: 1.0,
        off_reference_m: 0.3,
        adopt_after_ticks: 20,
        area_m: [-100.0, 100.0, -100.0, 100.0],
    };
}

impl Default for PlannerParams {
    fn default() -> Self {
        PlannerParams::DEFAULT
    }
}

/// A speed profile along a straight leg of length L: from v_in to the cruise speed v_c and
/// down to v_out, each change a minimum-jerk velocity ramp v = v0 + (v1 - v0) m(u),
/// m(u) = 10 u^3 - 15 u^4 + 6 u^5, u = t / T, over T = 1.875 |v1 - v0| / a_max (the ramp's peak
/// acceleration is 1.875 |v1 - v0| / T, and it covers T (v0 + v1) / 2, as the integral of m
/// over [0, 1] is 1/2).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LegProfile {
    /// L \[m\].
    pub length_m: f64,
    /// Speed at the start [m/s].
    pub v_in: f64,
    /// v_c [m/s].
    pub cruise_m_s: f64,
    /// Speed at the end [m/s].
    pub v_out: f64,
    /// The ramps' peak acceleration [m/s^2].
    pub accel_m_s2: f64,
}

/// Ramp time per unit of speed change times the peak acceleration (max m' = 1.875).
const RAMP: f64 = 1.875;

impl LegProfile {
    /// Rest to rest over `length_m`, cruise speed at most `speed`, ramps at most `accel`.
    pub fn new(length_m: f64, speed: f64, accel: f64) -> Self {
        LegProfile::between(length_m, 0.0, speed, 0.0, accel)
    }

    /// From `v_in` to `v_out` (both reachable from each other over the length: see
    /// [`LegProfile::reachable_speed`]), cruising at most `speed`.
    pub fn between(length_m: f64, v_in: f64, speed: f64, v_out: f64, accel: f64) -> Self {
        // Both ramps fit: RAMP ((v_c^2 - v_in^2) + (v_c^2 - v_out^2)) / (2 a) <= L.
        let top = ((2.0 * accel * length_m / RAMP + v_in * v_in + v_out * v_out) / 2.0).sqrt();
        let cruise = speed.min(top).max(v_in).max(v_out);
        LegProfile {
            length_m,
            v_in,
            cruise_m_s: cruise,
            v_out,
            accel_m_s2: accel,
        }
    }

    /// The highest speed reachable from `v0` over `length_m` with ramps at most `accel`.
    pub fn reachable_speed(v0: f64, length_m: f64, accel: f64) -> f64 {
        (v0 * v0 + 2.0 * accel * length_m / RAMP).sqrt()
    }

    fn phases(&self) -> (f64, f64, f64) {
        let (vc, a) = (self.cruise_m_s, self.accel_m_s2);
        let t1 = RAMP * (vc - self.v_in) / a;
        let t2 = RAMP * (vc - self.v_out) / a;
        let d = t1 * (self.v_in + vc) / 2.0 + t2 * (vc + self.v_out) / 2.0;
        let tc = if vc > 0.0 {
            (self.length_m - d).max(0.0) / vc
        } else {
            0.0
        };
        (t1, tc, t2)
    }

    /// Its duration \[s\].
    pub fn duration_s(&self) -> f64 {
        let (t1, tc, t2) = self.phases();
        t1 + tc + t2
    }

    /// Distance, speed, acceleration and jerk along the leg at `tau` \[s\] after its start.
    pub fn at(&self, tau: f64) -> [f64; 4] {
        let (t1, tc, t2) = self.phases();
        let (v0, vc, v1) = (self.v_in, self.cruise_m_s, self.v_out);
        let ramp = |u: f64| {
            let (u2, u3) = (u * u, u * u * u);
            let m_int = 2.5 * u2 * u2 - 3.0 * u2 * u3 + u3 * u3;
            let m = 10.0 * u3 - 15.0 * u2 * u2 + 6.0 * u2 * u3;
            let m1 = 30.0 * u2 - 60.0 * u3 + 30.0 * u2 * u2;
            let m2 = 60.0 * u - 180.0 * u2 + 120.0 * u3;
            (m_int, m, m1, m2)
        };
        if tau <= 0.0 {
            return [0.0, v0, 0.0, 0.0];
        }
        if tau < t1 {
            let (mi, m, m1, m2) = ramp(tau / t1);
            let dv = vc - v0;
            return [
                v0 * tau + dv * t1 * mi,
                v0 + dv * m,
                dv * m1 / t1,
                dv * m2 / (t1 * t1),
            ];
        }
        let d1 = t1 * (v0 + vc) / 2.0;
        if tau < t1 + tc {
            return [d1 + vc * (tau - t1), vc, 0.0, 0.0];
        }
        let tau3 = tau - t1 - tc;
        if tau3 < t2 {
            let (mi, m, m1, m2) = ramp(tau3 / t2);
            let dv = vc - v1;
            return [
                d1 + vc * tc + vc * tau3 - dv * t2 * mi,
                vc - dv * m,
                -dv * m1 / t2,
                -dv * m2 / (t2 * t2),
            ];
        }
        [self.length_m, v1, 0.0, 0.0]
    }
}

/// One stretch of a [`Reference`], from its `t0` to the next piece's.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Piece {
    /// The target itself (held at its end point after the goal time).
    Follow {
        /// Start \[s\], on the trajectory's clock.
        t0: f64,
    },
    /// A straight leg, rest to rest.
    Leg {
        /// Start \[s\].
        t0: f64,
        /// From [y, z] \[m\].
        from: [f64; 2],
        /// To [y, z] \[m\].
        to: [f64; 2],
        /// The speed profile.
        profile: LegProfile,
    },
    /// At rest.
    Hold {
        /// Start \[s\].
        t0: f64,
        /// Where [y, z] \[m\].
        at: [f64; 2],
    },
}

impl Piece {
    /// Its start time.
    pub fn t0(&self) -> f64 {
        match *self {
            Piece::Follow { t0 } | Piece::Leg { t0, .. } | Piece::Hold { t0, .. } => t0,
        }
    }
}

/// One sample of a reference: the point to track and which way the drone faces.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ReferenceSample {
    /// Position and derivatives, as a target.
    pub target: TargetSample,
    /// Drive backwards (nose up, moving down the wall); `None`: keep the last choice.
    pub reverse: Option<bool>,
    /// At rest between two legs: the direction [y, z] of the next one, to turn to in place
    /// before it starts (`None`: the heading follows the position error as usual).
    pub toward: Option<[f64; 2]>,
}

/// A planned reference: pieces in time order; before the first it is the first, after the
/// last it stays the last (a final `Follow` holds the target's end point from `goal_time_s`).
#[derive(Debug, Clone, PartialEq)]
pub struct Reference {
    pieces: Vec<Piece>,
    trajectory: Trajectory,
    goal_time_s: f64,
    forward_only: bool,
}

/// Below this speed [m/s] a followed target is at rest and does not choose a direction.
const AT_REST_M_S: f64 = 1e-3;

impl Reference {
    /// A reference from `pieces` (sorted by `t0`, at least one) over `trajectory`, whose end
    /// point at `goal_time_s` (trajectory clock) is the goal.
    pub fn new(pieces: Vec<Piece>, trajectory: Trajectory, goal_time_s: f64) -> Self {
        let pieces = if pieces.is_empty() {
            vec![Piece::Follow { t0: 0.0 }]
        } else {
            pieces
        };
        Reference {
            pieces,
            trajectory,
            goal_time_s,
            forward_only: false,
        }
    }

    /// The same reference, always facing the way it moves (the paper's heading law: no
    /// backwards driving asked for; what the controller does without a planner).
    pub fn forward_only(mut self) -> Self {
        self.forward_only = true;
        self
    }

    /// Whether this is a planner's reference, not the paper's target alone
    /// ([`Reference::forward_only`], what the controller follows without a planner).
    pub fn is_planned(&self) -> bool {
        !self.forward_only
    }

    /// The target as it is: one `Follow`.
    pub fn follow(trajectory: Trajectory, goal_time_s: f64) -> Self {
        Reference::new(vec![Piece::Follow { t0: 0.0 }], trajectory, goal_time_s)
    }

    /// The pieces.
    pub fn pieces(&self) -> &[Piece] {
        &self.pieces
    }

    /// The goal time (trajectory clock) \[s\].
    pub fn goal_time_s(&self) -> f64 {
        self.goal_time_s
    }

    /// The target, held at its end point after the goal time.
    pub fn target(&self, t: f64) -> TargetSample {
        if t >= self.goal_time_s {
            let end = self.trajectory.sample(self.goal_time_s);
            let zero = Vector2::zeros();
            TargetSample {
                p: end.p,
                v: zero,
                a: zero,
                j: zero,
            }
        } else {
            self.trajectory.sample(t)
        }
    }

    /// The reference at trajectory time `t` \[s\].
    pub fn sample(&self, t: f64) -> ReferenceSample {
        let mut s = self.sample_facing(t);
        if self.forward_only {
            s.reverse = Some(false);
        }
        s
    }

    fn sample_facing(&self, t: f64) -> ReferenceSample {
        let i = self.pieces.partition_point(|p| p.t0() <= t).max(1) - 1;
        let zero = Vector2::zeros();
        match self.pieces[i] {
            Piece::Follow { .. } => {
                let target = self.target(t);
                let reverse = (target.v.norm() > AT_REST_M_S).then_some(target.v.y < 0.0);
                ReferenceSample {
                    target,
                    reverse,
                    toward: None,
                }
            }
            Piece::Hold { at, .. } => ReferenceSample {
                target: TargetSample {
                    p: Vector2::from(at),
                    v: zero,
                    a: zero,
                    j: zero,
                },
                reverse: None,
                toward: None,
            },
            Piece::Leg {
                t0,
                from,
                to,
                profile,
            } => {
                let (from, to) = (Vector2::from(from), Vector2::from(to));
                let d = to - from;
                let u = if profile.length_m > 0.0 {
                    d / profile.length_m
                } else {
                    zero
                };
                let [s, v, a, j] = profile.at(t - t0);
                let target = TargetSample {
                    p: from + u * s,
                    v: u * v,
                    a: u * a,
                    j: u * j,
                };
                // Done, and another leg follows after a dwell: face that one.
                let next = match self.pieces.get(i + 1) {
                    Some(&Piece::Leg { from, to, .. }) if t - t0 >= profile.duration_s() => {
                        let d = Vector2::from(to) - Vector2::from(from);
                        (d.norm() > 0.0).then(|| d / d.norm())
                    }
                    _ => None,
                };
                match next {
                    Some(n) => ReferenceSample {
                        target,
                        reverse: Some(n.y < 0.0),
                        toward: Some([n.x, n.y]),
                    },
                    None => ReferenceSample {
                        target,
                        reverse: (d.norm() > 0.0).then_some(d.y < 0.0),
                        toward: None,
                    },
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn leg_profile_is_rest_to_rest_with_derivatives_that_match_finite_differences() {
        for (len, speed, accel) in [(2.0, 0.3, 0.4), (0.05, 0.3, 0.4), (0.6, 0.2, 1.0)] {
            let p = LegProfile::new(len, speed, accel);
            let total = p.duration_s();
            assert!(p.cruise_m_s <= speed + 1e-12);
            assert_eq!(p.at(0.0), [0.0; 4]);
            assert_eq!(p.at(-1.0), [0.0; 4]);
            let end = p.at(total);
            assert!((end[0] - len).abs() < 1e-12 && end[1] == 0.0);
            // Small: between the ramps the jerk's slope jumps (a = +-c (t - t1)^2 either
            // side), which a central difference of step h sees as an error of about 2 c h.
            let h = 1e-7;
            let mut peak_a: f64 = 0.0;
            for k in 1..200 {
                let t = total * f64::from(k) / 200.0;
                let (m, c, q) = (p.at(t - h), p.at(t), p.at(t + h));
                for i in 0..3 {
                    let fd = (q[i] - m[i]) / (2.0 * h);
                    assert!(
                        (fd - c[i + 1]).abs() < 1e-5,
                        "d/dt of {i} at {t}: {fd} vs {}",
                        c[i + 1]
                    );
                }
                peak_a = peak_a.max(c[2].abs());
            }
            assert!(peak_a <= accel * (1.0 + 1e-3), "peak a {peak_a}");
            // Distance is continuous at the phase boundaries.
            let (t1, tc, _) = p.phases();
            for t in [t1, t1 + tc] {
                assert!((p.at(t - 1e-9)[0] - p.at(t + 1e-9)[0]).abs() < 1e-6);
            }
        }
    }

    #[test]
    fn a_leg_between_speeds_keeps_its_length_and_end_speeds() {
        for (len, v_in, v_out) in [
            (1.0f64, 0.2f64, 0.1f64),
            (0.3, 0.0, 0.25),
            (2.0, 0.3, 0.0),
            (0.05, 0.1, 0.1),
        ] {
            let (speed, accel) = (0.3, 0.4);
            let v_out = v_out.min(LegProfile::reachable_speed(v_in, len, accel));
            let p = LegProfile::between(len, v_in, speed, v_out, accel);
            let total = p.duration_s();
            let end = p.at(total);
            assert!((end[0] - len).abs() < 1e-9, "{end:?}");
            assert!((end[1] - v_out).abs() < 1e-12 && (p.at(0.0)[1] - v_in).abs() < 1e-12);
            // The distance integrates the speed.
            let n = 20_000;
            let mut s = 0.0;
            for k in 0..n {
                s += p.at((f64::from(k) + 0.5) * total / f64::from(n))[1] * total / f64::from(n);
            }
            assert!((s - len).abs() < 1e-6, "{s} vs {len}");
            let h = 1e-6;
            for k in 1..100 {
                let t = total * f64::from(k) / 100.0;
                let (m, c, q) = (p.at(t - h), p.at(t), p.at(t + h));
                assert!(((q[1] - m[1]) / (2.0 * h) - c[2]).abs() < 1e-5);
                assert!(c[2].abs() <= accel * (1.0 + 1e-6));
            }
        }
    }

    #[test]
    fn a_reference_samples_its_pieces_and_holds_the_goal() {
        let tr = Trajectory::Line {
            start: [0.0, 0.0],
            velocity: [0.0, 0.1],
        };
        let profile = LegProfile::new(1.0, 0.3, 0.4);
        let r = Reference::new(
            vec![
                Piece::Leg {
                    t0: 0.0,
                    from: [0.0, 0.0],
                    to: [0.0, -1.0],
                    profile,
                },
                Piece::Hold {
                    t0: profile.duration_s(),
                    at: [0.0, -1.0],
                },
                Piece::Follow { t0: 20.0 },
            ],
            tr,
            30.0,
        );
        let mid = r.sample(profile.duration_s() / 2.0);
        assert_eq!(mid.reverse, Some(true));
        assert!(mid.target.v.y < 0.0);
        assert!((r.sample(10.0).target.p - Vector2::new(0.0, -1.0)).norm() < 1e-12);
        assert!((r.sample(25.0).target.p - Vector2::new(0.0, 2.5)).norm() < 1e-12);
        assert_eq!(r.sample(25.0).reverse, Some(false));
        // After the goal time the target is held at its end point.
        let end = r.sample(40.0);
        assert!((end.target.p - Vector2::new(0.0, 3.0)).norm() < 1e-12);
        assert_eq!(end.target.v, Vector2::zeros());
        // No leg follows the first: nothing to turn to.
        assert_eq!(r.sample(profile.duration_s() + 0.1).toward, None);
    }

    /// Between a leg's end and the next leg's start the reference is at rest and says which
    /// way the next leg goes (and whether it is driven backwards); on a leg it says nothing.
    #[test]
    fn a_dwell_between_legs_faces_the_next_leg() {
        let tr = Trajectory::Line {
            start: [0.0, 0.0],
            velocity: [0.0, 0.1],
        };
        let profile = LegProfile::new(1.0, 0.3, 0.4);
        let end = profile.duration_s();
        let r = Reference::new(
            vec![
                Piece::Leg {
                    t0: 0.0,
                    from: [0.0, 0.0],
                    to: [0.6, 0.8],
                    profile,
                },
                Piece::Leg {
                    t0: end + 0.5,
                    from: [0.6, 0.8],
                    to: [0.0, 0.0],
                    profile,
                },
                Piece::Hold {
                    t0: 2.0 * end + 0.5,
                    at: [0.0, 0.0],
                },
            ],
            tr,
            30.0,
        );
        let on_leg = r.sample(end / 2.0);
        assert_eq!((on_leg.toward, on_leg.reverse), (None, Some(false)));
        let dwell = r.sample(end + 0.25);
        assert_eq!(dwell.target.v, Vector2::zeros());
        assert!((dwell.target.p - Vector2::new(0.6, 0.8)).norm() < 1e-12);
        let u = dwell.toward.unwrap_or_default();
        assert!(
            (u[0] + 0.6).abs() < 1e-12 && (u[1] + 0.8).abs() < 1e-12,
            "{u:?}"
        );
        assert_eq!(dwell.reverse, Some(true));
        assert_eq!(r.sample(end + 0.6).toward, None);
    }
}
