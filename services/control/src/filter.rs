//! The safety filters: `none`, the paper's cascade of one-variable ECBF-QPs, and the joint QP.

use crate::barrier::{
    heading_range_constraints, obstacle_constraint, pitch_range_constraints, slip_constraint,
    slip_next_tick_constraint, speed_limit_accel_bounds, AccelModel, Constraint, Frozen, Obstacle,
};
use crate::model::{
    accel_for_thrust, body_torque_affine, grip_force, thrust_for_accel, ModelParams, WallState,
};
use crate::qp::{JointOutcome, JointProblem, JointQp, JointStats, JointWeights};

/// Which safety filter runs after the tracking controller.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FilterMode {
    /// The nominal controller alone.
    None,
    /// The paper's cascade: obstacle ECBF on tau_beta~, then slip ECBF on tau_gamma~ (closed form).
    Paper,
    /// One QP over (tau_beta~, tau_gamma~, a) with every barrier and the actuator box (Clarabel).
    Joint,
}

impl FilterMode {
    /// The config / CLI name.
    pub fn name(self) -> &'static str {
        match self {
            FilterMode::None => "none",
            FilterMode::Paper => "paper",
            FilterMode::Joint => "joint",
        }
    }

    /// Parses a config / CLI name.
    pub fn from_name(s: &str) -> Option<FilterMode> {
        match s {
            "none" => Some(FilterMode::None),
            "paper" => Some(FilterMode::Paper),
            "joint" => Some(FilterMode::Joint),
            _ => None,
        }
    }
}

/// What the filter did this tick.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
#[repr(u8)]
pub enum FilterStatus {
    /// The nominal input passed unchanged.
    #[default]
    Nominal = 0,
    /// The filter changed the input and every barrier condition holds.
    Active = 1,
    /// Joint: the barrier conditions could not all hold; the penalised slack was used.
    SlackUsed = 2,
    /// Paper: a violated condition had g_x = 0 (no input can fix it); the degenerate answer was used.
    Degenerate = 3,
    /// Paper: the one-variable constraints contradict each other.
    Infeasible = 4,
    /// Joint: Clarabel's answer was not accepted; the paper cascade was used instead.
    SolverFallback = 5,
}

/// Safety-filter parameters.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FilterParams {
    /// The mode.
    pub mode: FilterMode,
    /// [alpha1, alpha2, alpha3]: h''' + alpha3 h'' + alpha2 h' + alpha1 h >= 0.
    pub obstacle_alphas: [f64; 3],
    /// [alpha4, alpha5]: h'' + alpha4 h' + alpha5 h >= 0.
    pub slip_alphas: [f64; 2],
    /// The static friction coefficient the controller assumes.
    pub mu: f64,
    /// Whether the slip barrier runs (off only to show what it prevents).
    pub slip_barrier: bool,
    /// Paper: on a violated obstacle condition with g_x = 0, brake along the heading
    /// (the hold's acceleration) instead of passing the nominal input on.
    pub brake_when_degenerate: bool,
    /// Joint: the obstacles' radius is enlarged by this margin in the controller \[m\].
    pub joint_margin_m: f64,
    /// Joint: grip margin, a fraction of mu: the joint filter keeps |lambda1| <= (1 - margin) mu lambda2,
    /// because at the edge of static friction any disturbance starts a slide.
    pub joint_grip_margin: f64,
    /// Joint: the speed along the heading is kept within this both ways, |V| <= max [m/s].
    pub max_speed_m_s: f64,
    /// Joint: |da/dt| of the commanded acceleration along the heading is kept below this
    /// [m/s^3], so the thrust moves continuously and the obstacle ECBF sees each step of it.
    pub max_jerk_m_s3: f64,
    /// Joint: the pitch is kept below this \[rad\].
    pub max_pitch: f64,
    /// Joint: |tan beta| is kept below this fraction of mu (1 - grip_margin) tan(max_pitch)
    /// ([`max_heading`]); the rest is left for braking.
    pub joint_heading_fraction: f64,
    /// Joint: the nominal pitch is at least the one that grips at rest while braking at this
    /// [m/s^2] ([`crate::nominal::grip_pitch`]).
    pub joint_braking_reserve_m_s2: f64,
    /// Joint: cost weights.
    pub joint_weights: JointWeights,
    /// Joint: Clarabel's iteration bound.
    pub joint_max_iter: u32,
    /// Joint: answer from the active-set fast path when its answer passes the KKT check
    /// ([`crate::qp::active_set`]); off, every solving tick goes to Clarabel.
    pub joint_fast_path: bool,
}

/// Actuator limits, used as the joint QP's box and as a clamp in every mode.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ActuatorLimits {
    /// \[N\].
    pub thrust_min_n: f64,
    /// \[N\].
    pub thrust_max_n: f64,
    /// |tau^b_k| <= this [N m].
    pub torque_max_nm: [f64; 3],
}

/// The filter's input: nominal command and state.
#[derive(Debug, Clone, Copy)]
pub struct FilterInput<'a> {
    /// The measured state.
    pub state: &'a WallState,
    /// Nominal (tau_beta~, tau_gamma~, a).
    pub nominal: (f64, f64, f64),
    /// The braking acceleration of the hold: the paper cascade's degenerate case and the joint
    /// filter's solver fallback brake with it.
    pub brake_accel: f64,
    /// Tick length \[s\].
    pub dt: f64,
}

/// The filter's answer.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct FilterOutput {
    /// Filtered tau_beta~.
    pub tau_beta: f64,
    /// Filtered tau_gamma~.
    pub tau_gamma: f64,
    /// Filtered a [m/s^2].
    pub accel: f64,
    /// What happened.
    pub status: FilterStatus,
    /// The slack used (joint), 0 otherwise.
    pub slack: f64,
    /// Clarabel's iterations this tick (joint), 0 otherwise.
    pub iterations: u32,
}

/// Double pole [1/s] of the joint filter's pitch-range barrier.
const PITCH_RANGE_RATE: f64 = 5.0;

/// The joint filter's grip rows: slip ECBF and next-tick condition for each side.
const N_GRIP_ROWS: usize = 4;

/// The joint filter's heading-range rows: upper and lower.
const N_HEADING_ROWS: usize = 2;

/// Double pole [1/s] of the joint filter's heading-range barrier.
const HEADING_RANGE_RATE: f64 = 5.0;

/// Rate [1/s] of the joint filter's speed-limit barrier.
pub(crate) const SPEED_LIMIT_RATE: f64 = 2.0;

/// The joint QP's nominal a is kept within this of its bounds [m/s^2]: the cost's pull on a,
/// 2 w_a (a - a0), then stays at most 2 w_a (NOMINAL_ACCEL_REACH + jerk window), 6.2e4 with the
/// paper config's w_a = 3e4, well below the slack's exact penalty (1e6 per unit of a scaled
/// row, whose largest coefficient is 1).
const NOMINAL_ACCEL_REACH: f64 = 1.0;

/// Small coefficient below which a one-variable constraint has no grip on its input.
const DEGENERATE_EPS: f64 = 1e-9;

/// The joint filter's heading bound beta_max \[rad\]: tan(beta_max) = heading_fraction
/// mu (1 - grip_margin) tan(max_pitch), below 90 deg (e.g. 23.6 deg at mu = 0.35 and 48.2 deg
/// at mu = 0.9 with the paper config's 0.8, 10 % and 60 deg).
///
/// At mu (1 - grip_margin) tan(max_pitch) the drone could just stand at the highest pitch it
/// may take and could not brake; heading downhill it cannot brake at all. Below the bound, at
/// the highest pitch, the grip holds while braking at up to (1 - fraction) g cos(beta).
pub fn max_heading(p: &FilterParams) -> f64 {
    let mu = p.mu * (1.0 - p.joint_grip_margin);
    (p.joint_heading_fraction * mu * p.max_pitch.tan()).atan()
}

/// Result of [`project_1d`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Projection {
    /// argmin (u - u0)^2 over the constraints.
    pub u: f64,
    /// A violated constraint had a zero coefficient.
    pub degenerate: bool,
    /// The constraints' interval is empty.
    pub infeasible: bool,
}

/// argmin_u (u - u0)^2 s.t. c0_i + c1_i u >= 0, in closed form (the paper's one-variable QPs).
///
/// Each constraint is a half-line; their intersection is [lo, hi] and the answer is u0 clamped
/// to it. A constraint with c1 = 0 cannot be changed by u: if it is violated the problem is
/// degenerate and it is skipped. If lo > hi no u satisfies all: the midpoint is returned.
pub fn project_1d(u0: f64, constraints: impl IntoIterator<Item = (f64, f64)>) -> Projection {
    let (mut lo, mut hi) = (f64::NEG_INFINITY, f64::INFINITY);
    let mut degenerate = false;
    for (c0, c1) in constraints {
        if c1.abs() <= DEGENERATE_EPS {
            degenerate |= c0 < 0.0;
        } else if c1 > 0.0 {
            lo = lo.max(-c0 / c1);
        } else {
            hi = hi.min(-c0 / c1);
        }
    }
    if lo > hi {
        return Projection {
            u: 0.5 * (lo + hi),
            degenerate,
            infeasible: true,
        };
    }
    Projection {
        u: u0.max(lo).min(hi),
        degenerate,
        infeasible: false,
    }
}

/// The safety filter with its solver, built once.
#[derive(Debug)]
pub struct SafetyFilter {
    params: FilterParams,
    model: ModelParams,
    limits: ActuatorLimits,
    obstacles: Vec<Obstacle>,
    inflated: Vec<Obstacle>,
    rows: Vec<Constraint>,
    /// The joint filter's heading bound \[rad\] ([`max_heading`]).
    max_heading: f64,
    /// The thrust chosen last tick \[N\]; the held thrust's V' at the current state is where a
    /// starts from this tick.
    last_thrust: Option<f64>,
    qp: Option<JointQp>,
    /// The last joint tick's problem (its soft rows are `rows`) and answer.
    last_joint: Option<(JointProblem<'static>, JointOutcome)>,
}

/// Why the filter could not be built.
#[derive(Debug, thiserror::Error)]
pub enum FilterError {
    /// The joint QP could not be set up.
    #[error(transparent)]
    Qp(#[from] crate::qp::JointQpError),
}

impl SafetyFilter {
    /// Builds the filter; for `joint` this sets up Clarabel once.
    pub fn new(
        params: FilterParams,
        model: ModelParams,
        limits: ActuatorLimits,
        obstacles: &[Obstacle],
    ) -> Result<Self, FilterError> {
        // Joint: one soft row per obstacle (its third-order ECBF), then the grip rows.
        let n_rows = obstacles.len() + N_GRIP_ROWS + N_HEADING_ROWS;
        let qp = match params.mode {
            FilterMode::Joint => {
                let mut qp = JointQp::new(n_rows, params.joint_weights, params.joint_max_iter)?;
                qp.set_fast_path(params.joint_fast_path);
                Some(qp)
            }
            _ => None,
        };
        let inflated = obstacles
            .iter()
            .map(|o| Obstacle {
                centre: o.centre,
                radius_m: o.radius_m + params.joint_margin_m,
            })
            .collect();
        Ok(SafetyFilter {
            params,
            model,
            limits,
            obstacles: obstacles.to_vec(),
            inflated,
            rows: vec![Constraint::default(); n_rows],
            max_heading: max_heading(&params),
            last_thrust: None,
            qp,
            last_joint: None,
        })
    }

    /// The parameters.
    pub fn params(&self) -> &FilterParams {
        &self.params
    }

    /// The obstacles (true radii).
    pub fn obstacles(&self) -> &[Obstacle] {
        &self.obstacles
    }

    /// Joint: how the QP's ticks were answered so far (fast path, Clarabel, and why).
    pub fn joint_stats(&self) -> Option<JointStats> {
        self.qp.as_ref().map(JointQp::stats)
    }

    /// Joint: the solver, to read its last path and working set.
    pub fn joint_qp(&self) -> Option<&JointQp> {
        self.qp.as_ref()
    }

    /// Joint: the last tick's QP and the answer it got (to re-solve it elsewhere, e.g. with
    /// Clarabel alone in the equality test).
    pub fn last_joint(&self) -> Option<(JointProblem<'_>, JointOutcome)> {
        self.last_joint.map(|(p, outcome)| {
            (
                JointProblem {
                    soft: &self.rows,
                    ..p
                },
                outcome,
            )
        })
    }

    /// Filters one tick's nominal input. Allocates nothing (Clarabel's own solve() aside).
    pub fn filter(&mut self, input: &FilterInput<'_>) -> FilterOutput {
        let (tb0, tg0, a0) = input.nominal;
        let out = match self.params.mode {
            FilterMode::None => FilterOutput {
                tau_beta: tb0,
                tau_gamma: tg0,
                accel: a0,
                status: FilterStatus::Nominal,
                slack: 0.0,
                iterations: 0,
            },
            FilterMode::Paper => self.paper(input),
            FilterMode::Joint => self.joint(input),
        };
        self.last_thrust = Some(thrust_for_accel(
            &self.model,
            input.state.beta,
            input.state.gamma,
            out.accel,
        ));
        if out.status == FilterStatus::Nominal {
            let changed = (out.tau_beta - tb0).abs() > 1e-9
                || (out.tau_gamma - tg0).abs() > 1e-9
                || (out.accel - a0).abs() > 1e-9;
            if changed {
                return FilterOutput {
                    status: FilterStatus::Active,
                    ..out
                };
            }
        }
        out
    }

    /// The paper's cascade (section 4, Fig. 4): the obstacle QP on tau_beta~ with the thrust of
    /// the nominal input, then the slip QP on tau_gamma~ with tau_beta~ frozen at the obstacle
    /// QP's answer and h_slip1 or h_slip2 chosen by the sign of lambda1.
    pub fn paper(&self, input: &FilterInput<'_>) -> FilterOutput {
        let x = input.state;
        let (tb0, tg0, a0) = input.nominal;
        let alphas = self.params.obstacle_alphas;
        let model = self.model;
        let obst = project_1d(
            tb0,
            self.obstacles.iter().map(|o| {
                let c = obstacle_constraint(
                    &model,
                    x,
                    o,
                    alphas,
                    AccelModel::Fixed {
                        accel: a0,
                        rate: 0.0,
                    },
                );
                (c.k0, c.k_tb)
            }),
        );
        let mut accel = a0;
        let mut status = FilterStatus::Nominal;
        if obst.degenerate {
            status = FilterStatus::Degenerate;
            if self.params.brake_when_degenerate {
                accel = input.brake_accel;
            }
        }
        if obst.infeasible {
            status = FilterStatus::Infeasible;
        }
        let tau_beta = obst.u;
        let mut tau_gamma = tg0;
        if self.params.slip_barrier {
            let thrust = thrust_for_accel(&model, x.beta, x.gamma, accel);
            let side = if grip_force(&model, x.speed(), x.beta, x.beta_dot) >= 0.0 {
                1.0
            } else {
                -1.0
            };
            let frozen = Frozen { accel, thrust };
            let c = slip_constraint(
                &model,
                x,
                self.params.mu,
                side,
                self.params.slip_alphas,
                &frozen,
            );
            let slip = project_1d(tg0, [(c.k0 + c.k_tb * tau_beta + c.k_a * accel, c.k_tg)]);
            if slip.degenerate && status == FilterStatus::Nominal {
                status = FilterStatus::Degenerate;
            }
            tau_gamma = slip.u;
        }
        FilterOutput {
            tau_beta,
            tau_gamma,
            accel,
            status,
            slack: 0.0,
            iterations: 0,
        }
    }

    fn joint(&mut self, input: &FilterInput<'_>) -> FilterOutput {
        let x = input.state;
        let (tb0, tg0, a0) = input.nominal;
        let model = self.model;
        let p = self.params;
        // V' that last tick's thrust gives at this state: the jump of a this tick is from here.
        let a_held = self
            .last_thrust
            .map(|f| accel_for_thrust(&model, x.beta, x.gamma, f));
        // Soft rows: each obstacle's third-order ECBF (steering and braking: a is a decision
        // variable), the grip rows, then the heading range.
        let mut row = 0;
        for o in self.inflated.iter() {
            self.rows[row] = obstacle_constraint(
                &model,
                x,
                o,
                p.obstacle_alphas,
                AccelModel::Decision {
                    step_from: a_held.map(|a| (a, input.dt)),
                },
            );
            row += 1;
        }
        // The thrust box in terms of a (f is increasing in a), intersected with the jerk limit
        // around the last tick's a; if the two do not meet, the thrust box wins.
        let a_lo = accel_for_thrust(&model, x.beta, x.gamma, self.limits.thrust_min_n);
        let a_hi = accel_for_thrust(&model, x.beta, x.gamma, self.limits.thrust_max_n);
        let (lo, hi) = match a_held {
            Some(prev) => {
                let step = p.max_jerk_m_s3 * input.dt;
                let (lo, hi) = (a_lo.max(prev - step), a_hi.min(prev + step));
                if lo <= hi {
                    (lo, hi)
                } else {
                    (a_lo, a_hi)
                }
            }
            None => (a_lo, a_hi),
        };
        // The speed limit (|V| <= max_speed) bounds a both ways; it gives way to the thrust
        // box and the jerk window (its lower bound is never above its upper one).
        let (v_lo, v_hi) = speed_limit_accel_bounds(x, p.max_speed_m_s, SPEED_LIMIT_RATE);
        let lo = lo.max(v_lo.min(hi));
        let accel_bounds = (lo, hi.min(v_hi).max(lo));
        // The products a tau_beta~ and f tau_gamma~ in h_slip'' are frozen at the nominal a
        // moved into this tick's bounds on a: a is kept within max_jerk dt of the last tick's,
        // so the nominal itself can be far from any a the QP may choose, and frozen there the
        // rows would give tau_beta~ the wrong effect on the grip and could make a feasible
        // slip row look infeasible.
        let a_frozen = a0.clamp(accel_bounds.0, accel_bounds.1);
        let mu = p.mu * (1.0 - p.joint_grip_margin);
        let frozen = Frozen {
            accel: a_frozen,
            thrust: thrust_for_accel(&model, x.beta, x.gamma, a_frozen),
        };
        let always = Constraint {
            k0: 1.0,
            ..Default::default()
        };
        let grip: [Constraint; N_GRIP_ROWS] = if p.slip_barrier {
            [
                slip_constraint(&model, x, mu, 1.0, p.slip_alphas, &frozen),
                slip_constraint(&model, x, mu, -1.0, p.slip_alphas, &frozen),
                slip_next_tick_constraint(&model, x, mu, 1.0, input.dt, &frozen),
                slip_next_tick_constraint(&model, x, mu, -1.0, input.dt, &frozen),
            ]
        } else {
            [always; N_GRIP_ROWS]
        };
        self.rows[row..row + N_GRIP_ROWS].copy_from_slice(&grip);
        row += N_GRIP_ROWS;
        let (beta_hi, beta_lo) = heading_range_constraints(x, self.max_heading, HEADING_RANGE_RATE);
        self.rows[row] = beta_hi;
        self.rows[row + 1] = beta_lo;
        // The pitch range bounds tau_gamma~ (upper: k0 - tau >= 0, lower: k0 + tau >= 0).
        let (pitch_hi, pitch_lo) = pitch_range_constraints(x, p.max_pitch, PITCH_RANGE_RATE);
        let (g_lo, g_hi) = (-pitch_lo.k0, pitch_hi.k0);
        let tau_gamma_bounds = if g_lo <= g_hi {
            (g_lo, g_hi)
        } else {
            (0.5 * (g_lo + g_hi), 0.5 * (g_lo + g_hi))
        };
        let [t0, tb, tg] = body_torque_affine(&model, x.gamma, x.beta_dot, x.gamma_dot);
        // The QP projects the nominal with a moved to within NOMINAL_ACCEL_REACH of its bounds
        // and tau_gamma~ into its bounds, not the nominal itself: a target far ahead can ask
        // for an a far outside the jerk window around the last tick's, and the cost's pull
        // 2 w_a (a - a0) would then outweigh the slack's exact penalty, so that the QP prefers
        // a little violation each tick (a case: `gecko sweep --only 388827238194993751`). Not
        // into the bounds themselves: the pull is what makes steering cheaper than braking,
        // and without it the drone stops at the paper's obstacle instead of going round it.
        let a_pull = a0.clamp(
            accel_bounds.0 - NOMINAL_ACCEL_REACH,
            accel_bounds.1 + NOMINAL_ACCEL_REACH,
        );
        let problem = JointProblem {
            nominal: (
                tb0,
                tg0.clamp(tau_gamma_bounds.0, tau_gamma_bounds.1),
                a_pull,
            ),
            soft: &self.rows,
            accel_bounds,
            tau_gamma_bounds,
            torque_affine: [t0.into(), tb.into(), tg.into()],
            torque_max: self.limits.torque_max_nm,
        };
        let Some(qp) = self.qp.as_mut() else {
            return FilterOutput {
                status: FilterStatus::SolverFallback,
                ..self.paper(input)
            };
        };
        let outcome = qp.solve(&problem);
        let iterations = qp.last_iterations();
        self.last_joint = Some((
            JointProblem {
                soft: &[],
                ..problem
            },
            outcome,
        ));
        match outcome {
            JointOutcome::Solved {
                inputs: (tau_beta, tau_gamma, accel),
                slack,
            } => {
                let s = slack.0;
                let status = if s > 1e-6 {
                    FilterStatus::SlackUsed
                } else {
                    FilterStatus::Nominal
                };
                FilterOutput {
                    tau_beta,
                    tau_gamma,
                    accel,
                    status,
                    slack: s,
                    iterations,
                }
            }
            JointOutcome::Rejected(_) => {
                // The paper cascade, braking: the hold's braking a moved into its bounds
                // (thrust, jerk and speed limits), then the cascade's obstacle QP on tau_beta~
                // and its slip QP on tau_gamma~ at that a, so that the slip QP sees the thrust
                // that is sent. Not the cascade at the nominal a: it knows no bound on a, and
                // at the nominal a it breaks barriers that braking keeps; at the nominal a
                // clamped into the bounds it still drives into the paper's obstacle with
                // `max_iter = 1` (tests/faults.rs). tau_gamma~ is moved into the pitch range:
                // the cascade's slip QP can ask for a pitch rate that tips the drone past where
                // the thrust holds it (a case: `gecko sweep --only 9385570717127186241`);
                // tau_beta~ is left to the actuator clamp every mode has.
                let fallback = self.paper(&FilterInput {
                    nominal: (
                        tb0,
                        tg0,
                        input.brake_accel.clamp(accel_bounds.0, accel_bounds.1),
                    ),
                    ..*input
                });
                let (tau_beta, tau_gamma, accel) = (
                    fallback.tau_beta,
                    fallback
                        .tau_gamma
                        .clamp(tau_gamma_bounds.0, tau_gamma_bounds.1),
                    fallback.accel,
                );
                FilterOutput {
                    tau_beta,
                    tau_gamma,
                    accel,
                    status: FilterStatus::SolverFallback,
                    slack: 0.0,
                    iterations,
                }
            }
        }
    }
}

#[cfg(test)]
mod tests;
