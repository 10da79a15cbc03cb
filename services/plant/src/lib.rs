//! gecko's plant: the wall drone's physics, which the controller does not get to assume.
//!
//! It integrates, from the thrust f and the body torque tau^b (held over each step, as an
//! actuator would), with fixed-step RK4:
//! * the rotation with the full inertia J, from Lagrange's equations for alpha held at 0 by the
//!   wheels: M(g) b'' + 2 (J3 - J1) sin g cos g g' b' = cos g tau1 + sin g tau3 and
//!   J2 g'' - (J3 - J1) sin g cos g b'^2 = tau2, with M(g) = J1 cos^2 g + J3 sin^2 g;
//! * the speed along the heading: m (V' + s b') = f cos g - m g cos b;
//! * the wall normal force lambda2 = f sin g (below 0 the drone leaves the wall: detached);
//! * lateral stick-slip: the wheels grip while |lambda1| <= mu lambda2, with
//!   lambda1 = m V b' - m g sin b the force they must supply; beyond it the drone slides
//!   sideways at speed s against kinetic friction mu_k lambda2.
//!
//! The plant's [`Truth`] (forces, slipping, slide distance, detachment) is what gecko's
//! safety figures are computed from, never the controller's belief.
//!
//! ```
//! use gecko_plant::{Plant, PlantParams, PlantState};
//! let mut plant = Plant::new(PlantParams::paper(), PlantState::default());
//! let truth = plant.step(0.938 * 9.81, [0.0; 3]);
//! assert!(!truth.slipping && !truth.detached);
//! ```

pub mod rig;

pub use rig::{Follow, Rig, RigStep};

use gecko_control::{ModelParams, WallState};

/// Physical parameters of the plant.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlantParams {
    /// Mass, inertia, gravity.
    pub model: ModelParams,
    /// Static friction coefficient mu (grip while |lambda1| <= mu lambda2).
    pub mu_static: f64,
    /// Kinetic friction coefficient mu_k while sliding.
    pub mu_kinetic: f64,
    /// Step \[s\].
    pub dt_s: f64,
    /// RK4 substeps per step.
    pub substeps: u32,
}

impl PlantParams {
    /// The paper's drone on a wall with mu = 0.5 (mu_k = 0.4 is gecko's choice; the paper has
    /// no kinetic coefficient), 1 ms steps, one substep.
    pub fn paper() -> Self {
        PlantParams {
            model: ModelParams::PAPER,
            mu_static: 0.5,
            mu_kinetic: 0.4,
            dt_s: 0.001,
            substeps: 1,
        }
    }
}

/// The plant's full state.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct PlantState {
    /// y \[m\].
    pub y: f64,
    /// z \[m\].
    pub z: f64,
    /// beta \[rad\].
    pub beta: f64,
    /// gamma \[rad\].
    pub gamma: f64,
    /// V [m/s], speed along the heading.
    pub speed: f64,
    /// s [m/s], sideways slide speed along l = [cos b, sin b] (0 while gripping).
    pub slide_speed: f64,
    /// beta' [rad/s].
    pub beta_dot: f64,
    /// gamma' [rad/s].
    pub gamma_dot: f64,
}

impl PlantState {
    /// What a perfect sensor reports: position, velocity on the wall, attitude and rates.
    pub fn measure(&self) -> WallState {
        let (sb, cb) = self.beta.sin_cos();
        WallState {
            y: self.y,
            z: self.z,
            y_dot: -sb * self.speed + cb * self.slide_speed,
            z_dot: cb * self.speed + sb * self.slide_speed,
            beta: self.beta,
            gamma: self.gamma,
            beta_dot: self.beta_dot,
            gamma_dot: self.gamma_dot,
        }
    }

    fn is_finite(&self) -> bool {
        [
            self.y,
            self.z,
            self.beta,
            self.gamma,
            self.speed,
            self.slide_speed,
            self.beta_dot,
            self.gamma_dot,
        ]
        .iter()
        .all(|v| v.is_finite())
    }
}

/// The plant's truth for one step, evaluated at the state where the step began, with the
/// command held over it.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Truth {
    /// lambda1 \[N\]: the sideways force the wheels must supply to grip.
    pub lambda1: f64,
    /// lambda2 \[N\]: the wall's normal force, f sin g.
    pub lambda2: f64,
    /// mu lambda2 - |lambda1| \[N\]: the true slip barrier.
    pub h_slip: f64,
    /// The wheels slid sideways during this step.
    pub slipping: bool,
    /// Total sideways slide so far \[m\].
    pub slide_distance_m: f64,
    /// lambda2 < 0: the drone left the wall. The run must stop.
    pub detached: bool,
    /// The state is no longer finite.
    pub non_finite: bool,
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Contact {
    Grip,
    /// Sliding, friction acting against the sign (+1 / -1).
    Slide(f64),
}

/// Accelerations of the plant for a given command, in its own equations.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Accelerations {
    /// beta'' [rad/s^2].
    pub beta: f64,
    /// gamma'' [rad/s^2].
    pub gamma: f64,
    /// V' [m/s^2].
    pub speed: f64,
    /// s' [m/s^2].
    pub slide: f64,
}

/// The loopback plant.
#[derive(Debug, Clone)]
pub struct Plant {
    params: PlantParams,
    state: PlantState,
    contact: Contact,
    slide_distance_m: f64,
    detached: bool,
}

impl Plant {
    /// A plant at `initial`, gripping.
    pub fn new(params: PlantParams, initial: PlantState) -> Self {
        Plant {
            params,
            state: initial,
            contact: Contact::Grip,
            slide_distance_m: 0.0,
            detached: false,
        }
    }

    /// The current state.
    pub fn state(&self) -> &PlantState {
        &self.state
    }

    /// The parameters.
    pub fn params(&self) -> &PlantParams {
        &self.params
    }

    /// The grip force lambda1 the wheels must supply at `s` (m V b' - m g sin b).
    pub fn grip_force(&self, s: &PlantState) -> f64 {
        let m = &self.params.model;
        m.mass_kg * (s.speed * s.beta_dot - m.gravity_m_s2 * s.beta.sin())
    }

    /// The accelerations at state `s` under thrust `f` and body torque `tau`, gripping.
    pub fn accelerations(&self, s: &PlantState, f: f64, tau: [f64; 3]) -> Accelerations {
        self.accel(s, f, tau, Contact::Grip)
    }

    fn accel(&self, s: &PlantState, f: f64, tau: [f64; 3], contact: Contact) -> Accelerations {
        let m = &self.params.model;
        let [j1, j2, j3] = m.inertia_kg_m2;
        let (sb, cb) = s.beta.sin_cos();
        let (sg, cg) = s.gamma.sin_cos();
        let m_beta = j1 * cg * cg + j3 * sg * sg;
        let beta = (cg * tau[0] + sg * tau[2]
            - 2.0 * (j3 - j1) * sg * cg * s.gamma_dot * s.beta_dot)
            / m_beta;
        let gamma = (tau[1] + (j3 - j1) * sg * cg * s.beta_dot * s.beta_dot) / j2;
        let speed = f * cg / m.mass_kg - m.gravity_m_s2 * cb - s.slide_speed * s.beta_dot;
        let slide = match contact {
            Contact::Grip => 0.0,
            Contact::Slide(sign) => {
                let lambda2 = (f * sg).max(0.0);
                s.speed * s.beta_dot
                    - m.gravity_m_s2 * sb
                    - self.params.mu_kinetic * lambda2 * sign / m.mass_kg
            }
        };
        Accelerations {
            beta,
            gamma,
            speed,
            slide,
        }
    }

    fn derivative(
        &self,
        s: &PlantState,
        f: f64,
        tau: [f64; 3],
        contact: Contact,
    ) -> (PlantState, f64) {
        let a = self.accel(s, f, tau, contact);
        let (sb, cb) = s.beta.sin_cos();
        (
            PlantState {
                y: -sb * s.speed + cb * s.slide_speed,
                z: cb * s.speed + sb * s.slide_speed,
                beta: s.beta_dot,
                gamma: s.gamma_dot,
                speed: a.speed,
                slide_speed: a.slide,
                beta_dot: a.beta,
                gamma_dot: a.gamma,
            },
            s.slide_speed.abs(),
        )
    }

    fn rk4(
        &self,
        s: &PlantState,
        f: f64,
        tau: [f64; 3],
        contact: Contact,
        h: f64,
    ) -> (PlantState, f64) {
        let add = |a: &PlantState, k: &PlantState, c: f64| PlantState {
            y: a.y + c * k.y,
            z: a.z + c * k.z,
            beta: a.beta + c * k.beta,
            gamma: a.gamma + c * k.gamma,
            speed: a.speed + c * k.speed,
            slide_speed: a.slide_speed + c * k.slide_speed,
            beta_dot: a.beta_dot + c * k.beta_dot,
            gamma_dot: a.gamma_dot + c * k.gamma_dot,
        };
        let (k1, d1) = self.derivative(s, f, tau, contact);
        let (k2, d2) = self.derivative(&add(s, &k1, h / 2.0), f, tau, contact);
        let (k3, d3) = self.derivative(&add(s, &k2, h / 2.0), f, tau, contact);
        let (k4, d4) = self.derivative(&add(s, &k3, h), f, tau, contact);
        let mut out = *s;
        for (k, c) in [(k1, 1.0), (k2, 2.0), (k3, 2.0), (k4, 1.0)] {
            out = add(&out, &k, c * h / 6.0);
        }
        (out, h / 6.0 * (d1 + 2.0 * d2 + 2.0 * d3 + d4))
    }

    /// Advances one step of `dt_s` with thrust `thrust` \[N\] and body torque `torque` [N m] held.
    /// Returns the truth at the state where the step began. After `detached` or `non_finite`
    /// the plant no longer moves.
    pub fn step(&mut self, thrust: f64, torque: [f64; 3]) -> Truth {
        let start = self.state;
        let lambda1 = self.grip_force(&start);
        let lambda2 = thrust * start.gamma.sin();
        let mu = self.params.mu_static;
        let mut truth = Truth {
            lambda1,
            lambda2,
            h_slip: mu * lambda2 - lambda1.abs(),
            ..Truth::default()
        };
        if self.detached
            || !start.is_finite()
            || !thrust.is_finite()
            || !torque.iter().all(|t| t.is_finite())
        {
            truth.detached = self.detached;
            truth.non_finite = !self.detached;
            truth.slide_distance_m = self.slide_distance_m;
            return truth;
        }
        if lambda2 < 0.0 {
            self.detached = true;
            truth.detached = true;
            truth.slide_distance_m = self.slide_distance_m;
            return truth;
        }
        let n = self.params.substeps.max(1);
        let h = self.params.dt_s / f64::from(n);
        for _ in 0..n {
            let s = self.state;
            if self.contact == Contact::Grip {
                let l1 = self.grip_force(&s);
                let l2 = thrust * s.gamma.sin();
                if l1.abs() > mu * l2 {
                    self.contact = Contact::Slide(if l1 >= 0.0 { 1.0 } else { -1.0 });
                }
            }
            let (mut next, slid) = self.rk4(&s, thrust, torque, self.contact, h);
            if let Contact::Slide(sign) = self.contact {
                truth.slipping = true;
                self.slide_distance_m += slid;
                if next.slide_speed * sign <= 0.0 {
                    // Friction stopped the slide within the substep: grip again.
                    next.slide_speed = 0.0;
                    self.contact = Contact::Grip;
                }
            }
            self.state = next;
        }
        truth.slide_distance_m = self.slide_distance_m;
        truth.non_finite = !self.state.is_finite();
        truth
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use gecko_control::model::{body_torque, thrust_for_accel};

    /// Deterministic pseudo-random numbers in [lo, hi).
    struct Lcg(u64);
    impl Lcg {
        fn next(&mut self, lo: f64, hi: f64) -> f64 {
            self.0 = self
                .0
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            lo + (hi - lo) * ((self.0 >> 11) as f64 / (1u64 << 53) as f64)
        }
    }

    #[test]
    fn feedback_linearisation_gives_the_commanded_accelerations() {
        // The controller's tau~ -> tau^b map (Euler's equations) against the plant's
        // Lagrange equations: for random states the plant's b'', g'' equal tau~.
        let p = Plant::new(PlantParams::paper(), PlantState::default());
        let m = ModelParams::PAPER;
        let mut r = Lcg(1);
        for _ in 0..10_000 {
            let s = PlantState {
                beta: r.next(-1.5, 1.5),
                gamma: r.next(-1.2, 1.2),
                speed: r.next(-1.0, 1.0),
                beta_dot: r.next(-3.0, 3.0),
                gamma_dot: r.next(-3.0, 3.0),
                ..PlantState::default()
            };
            let (tb, tg, a) = (r.next(-10.0, 10.0), r.next(-10.0, 10.0), r.next(-3.0, 3.0));
            let tau = body_torque(&m, s.gamma, s.beta_dot, s.gamma_dot, tb, tg);
            let f = thrust_for_accel(&m, s.beta, s.gamma, a);
            let acc = p.accelerations(&s, f, tau.into());
            assert!(
                (acc.beta - tb).abs() < 1e-9 * (1.0 + tb.abs()),
                "beta'' {} vs {}",
                acc.beta,
                tb
            );
            assert!((acc.gamma - tg).abs() < 1e-9 * (1.0 + tg.abs()));
            assert!(
                (acc.speed - a).abs() < 1e-9 * (1.0 + a.abs()),
                "V' from the thrust formula"
            );
        }
    }

    #[test]
    fn rk4_converges_at_fourth_order() {
        // Halving the step shrinks the error about 16 times.
        let run = |substeps: u32| {
            let mut params = PlantParams::paper();
            params.substeps = substeps;
            let init = PlantState {
                gamma: 0.4,
                speed: 0.3,
                beta_dot: 0.8,
                gamma_dot: -0.5,
                ..Default::default()
            };
            let mut p = Plant::new(params, init);
            for _ in 0..200 {
                p.step(12.0, [0.01, -0.02, 0.015]);
            }
            *p.state()
        };
        let (a, b, c) = (run(1), run(2), run(4));
        let e1 = (a.beta - c.beta).abs() + (a.y - c.y).abs();
        let e2 = (b.beta - c.beta).abs() + (b.y - c.y).abs();
        assert!(e1 / e2 > 8.0, "ratio {}", e1 / e2);
    }

    #[test]
    fn gravity_slides_an_unpressed_drone_and_friction_stops_it() {
        // Heading 30 deg with 10 deg pitch: |lambda1| = m g sin 30 > mu lambda2, it slides.
        let m = ModelParams::PAPER;
        let mut p = Plant::new(
            PlantParams::paper(),
            PlantState {
                beta: 0.5,
                gamma: 0.17,
                ..Default::default()
            },
        );
        let f = m.mass_kg * m.gravity_m_s2 * 0.5f64.cos() / 0.17f64.cos();
        let t = p.step(f, [0.0; 3]);
        assert!(t.slipping && t.h_slip < 0.0);
        for _ in 0..100 {
            p.step(f, [0.0; 3]);
        }
        assert!(p.state().slide_speed.abs() > 0.0 && p.slide_distance_m > 0.0);
        // Pressed hard (pitch 60 deg, thrust up), it grips again.
        let mut p2 = Plant::new(
            PlantParams::paper(),
            PlantState {
                beta: 0.5,
                gamma: 1.05,
                slide_speed: 0.05,
                ..Default::default()
            },
        );
        p2.contact = Contact::Slide(1.0);
        for _ in 0..200 {
            p2.step(30.0, [0.0; 3]);
        }
        assert_eq!(p2.contact, Contact::Grip);
        assert_eq!(p2.state().slide_speed, 0.0);
    }

    #[test]
    fn negative_normal_force_detaches() {
        let mut p = Plant::new(
            PlantParams::paper(),
            PlantState {
                gamma: -0.1,
                ..Default::default()
            },
        );
        assert!(p.step(9.0, [0.0; 3]).detached);
        let before = *p.state();
        assert!(p.step(9.0, [0.0; 3]).detached);
        assert_eq!(*p.state(), before);
    }
}
