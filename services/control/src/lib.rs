//! gecko's control core: the wall drone's tracking controller and its ECBF safety filters.
//!
//! Pure math: no I/O, no clocks (time is passed in), no heap allocation per tick (the joint
//! filter's Clarabel `solve()` makes one allocation of its own, in its timers; see
//! [`qp::JointQp::solve`]). Everything is sized when the [`Controller`] is built.
//!
//! One tick, [`Controller::step`]: measured [`WallState`] -> tracking controller
//! ([`nominal`]: the paper's (9), (10), (11), (13)-(14), 3.5) -> safety filter ([`filter`]:
//! `none`, `paper` or `joint`) -> feedback linearisation to the body torque and thrust
//! ([`model::body_torque`], [`model::thrust_for_accel`]) -> [`Command`].
//!
//! ```
//! use gecko_control::{Controller, ControllerParams, WallState};
//! let mut c = Controller::new(ControllerParams::paper_corrected()).unwrap();
//! let cmd = c.step(0.0, &WallState::default());
//! assert!(cmd.thrust_n > 0.0);
//! ```

pub mod barrier;
pub mod cull;
pub mod filter;
pub mod model;
pub mod nominal;
pub mod qp;
pub mod reference;
pub mod trajectory;

pub use barrier::Obstacle;
pub use filter::{ActuatorLimits, FilterMode, FilterParams, FilterStatus, UnknownFilterStatus};
pub use model::{ModelParams, WallState};
pub use nominal::TrackingGains;
pub use qp::JointWeights;
pub use reference::{PlannerParams, Reference};
pub use trajectory::Trajectory;

use filter::{FilterError, FilterInput, SafetyFilter};

/// Everything the controller needs, validated by the config loader.
#[derive(Debug, Clone, PartialEq)]
pub struct ControllerParams {
    /// Physical model the controller assumes.
    pub model: ModelParams,
    /// Tracking gains.
    pub gains: TrackingGains,
    /// Safety filter.
    pub filter: FilterParams,
    /// Actuator limits.
    pub limits: ActuatorLimits,
    /// Circular obstacles on the wall.
    pub obstacles: Vec<Obstacle>,
    /// The target.
    pub trajectory: Trajectory,
    /// Start-up press \[s\]: hold position and heading while pitching to gamma_d; the target's
    /// clock starts after it. 0 = no press (the paper as printed).
    pub startup_press_s: f64,
    /// Tick length \[s\] (1 ms at 1 kHz).
    pub dt_s: f64,
    /// The planner (gecko-planner builds the [`Reference`] that [`Controller::set_reference`]
    /// hands in; the controller only samples it).
    pub planner: PlannerParams,
}

impl ControllerParams {
    /// The paper's section 5 with gecko's documented corrections (configs/paper.toml is the
    /// source of truth; this is for examples and unit tests).
    pub fn paper_corrected() -> Self {
        ControllerParams {
            model: ModelParams::PAPER,
            gains: TrackingGains::PAPER,
            filter: FilterParams {
                mode: FilterMode::Joint,
                obstacle_alphas: [8.0, 12.0, 6.0],
                slip_alphas: [20.0, 10.0],
                mu: 0.5,
                slip_barrier: true,
                brake_when_degenerate: true,
                joint_margin_m: 0.02,
                joint_grip_margin: 0.1,
                max_speed_m_s: 0.35,
                max_jerk_m_s3: 20.0,
                max_pitch: 60f64.to_radians(),
                joint_weights: JointWeights {
                    tau_beta: 1.0,
                    tau_gamma: 0.1,
                    accel: 3e4,
                    slack_quadratic: 1e6,
                    slack_linear: 1e6,
                },
                joint_max_iter: 50,
                joint_fast_path: true,
                joint_heading_fraction: 0.8,
                joint_braking_reserve_m_s2: 1.0,
                joint_cull: true,
            },
            limits: ActuatorLimits {
                thrust_min_n: 0.0,
                thrust_max_n: 25.0,
                torque_max_nm: [0.5, 0.5, 0.5],
            },
            obstacles: vec![Obstacle {
                centre: [-0.2, 1.0],
                radius_m: 0.5,
            }],
            trajectory: Trajectory::Paper {
                amplitude_m: 0.2,
                omega_rad_s: 15f64.to_radians(),
                switch_s: 6.0,
                climb_m_s: 0.2,
            },
            startup_press_s: 1.0,
            dt_s: 0.001,
            planner: PlannerParams {
                enabled: false,
                ..PlannerParams::DEFAULT
            },
        }
    }
}

/// A reference at rest above (below) the drone by more than this fraction of its distance
/// is driven to forwards (backwards).
const REVERSE_HYSTERESIS: f64 = 0.3;

/// One tick's output: what gets published, and what was decided on the way.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Command {
    /// f \[N\], along body z.
    pub thrust_n: f64,
    /// tau^b [N m], body axes.
    pub torque_nm: [f64; 3],
    /// The filtered virtual inputs tau_beta~, tau_gamma~ [rad/s^2].
    pub tau_beta: f64,
    /// See `tau_beta`.
    pub tau_gamma: f64,
    /// The filtered acceleration along the heading [m/s^2].
    pub accel: f64,
    /// The nominal (unfiltered) virtual inputs and acceleration.
    pub nominal: (f64, f64, f64),
    /// The controller's belief of the nearest obstacle's h_obst [m^2] (+inf without obstacles).
    pub h_obst: f64,
    /// The controller's belief of h_slip = mu lambda2 - |lambda1| at the commanded thrust \[N\].
    pub h_slip: f64,
    /// What the filter did.
    pub status: FilterStatus,
    /// Slack used by the joint QP.
    pub slack: f64,
    /// Clarabel's iterations this tick (joint).
    pub qp_iterations: u32,
    /// The thrust or a torque hit an actuator limit and was clamped.
    pub saturated: bool,
    /// The start-up press is running.
    pub pressing: bool,
    /// The point the tracking law followed this tick [y, z] \[m\] (the target, or the
    /// planner's reference).
    pub reference: [f64; 2],
}

/// Why a controller could not be built.
#[derive(Debug, thiserror::Error)]
pub enum ControlError {
    /// The safety filter could not be set up.
    #[error(transparent)]
    Filter(#[from] FilterError),
}

/// Counters the controller keeps (no allocation, plain integers).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct ControllerCounters {
    /// Ticks run.
    pub ticks: u64,
    /// Ticks where the filter changed the nominal input.
    pub filter_active: u64,
    /// Joint ticks that needed slack.
    pub slack_used: u64,
    /// Paper ticks with a violated condition that no input could fix.
    pub degenerate: u64,
    /// Paper ticks with contradicting constraints.
    pub infeasible: u64,
    /// Joint ticks where Clarabel's answer was rejected.
    pub solver_fallback: u64,
    /// Ticks where a command was clamped to the actuator limits.
    pub saturated: u64,
    /// Joint ticks that found more obstacles within their culling distance than the capacity
    /// and solved the full QP instead ([`filter::CullStats`]).
    pub cull_full_fallbacks: u64,
}

/// The controller: tracking law, safety filter, feedback linearisation.
#[derive(Debug)]
pub struct Controller {
    params: ControllerParams,
    filter: SafetyFilter,
    beta_hold: Option<f64>,
    counters: ControllerCounters,
    reference: Option<Reference>,
    reverse: bool,
}

impl Controller {
    /// Builds the controller and its solver (allocates here, never in [`Controller::step`]).
    pub fn new(params: ControllerParams) -> Result<Self, ControlError> {
        let filter = SafetyFilter::new(
            params.filter,
            params.model,
            params.limits,
            &params.obstacles,
        )?;
        Ok(Controller {
            params,
            filter,
            beta_hold: None,
            counters: ControllerCounters::default(),
            reference: None,
            reverse: false,
        })
    }

    /// The parameters.
    pub fn params(&self) -> &ControllerParams {
        &self.params
    }

    /// The safety filter (its joint solver's counts and last problem).
    pub fn filter(&self) -> &SafetyFilter {
        &self.filter
    }

    /// The counters so far.
    pub fn counters(&self) -> ControllerCounters {
        self.counters
    }

    /// Follows `reference` from the next tick on instead of the target (`None`: the target
    /// again). Returns the reference it replaces, so that the caller drops it off the tick.
    pub fn set_reference(&mut self, reference: Option<Reference>) -> Option<Reference> {
        std::mem::replace(&mut self.reference, reference)
    }

    /// Starts the control law again, as [`Controller::new`] would, without rebuilding the
    /// solver (no allocation): the start-up press, the held pitch, the direction and the
    /// filter's memory of the last tick are forgotten; the reference and the counters are kept.
    pub fn restart(&mut self) {
        self.beta_hold = None;
        self.reverse = false;
        self.filter.restart();
    }

    /// The reference in use, if any.
    pub fn reference(&self) -> Option<&Reference> {
        self.reference.as_ref()
    }

    /// One tick at time `t` \[s\] since the start of the run, from the measured state.
    pub fn step(&mut self, t: f64, x: &WallState) -> Command {
        let p = &self.params;
        let beta_hold = *self.beta_hold.get_or_insert(x.beta);
        let pressing = t < p.startup_press_s;
        let hold = nominal::hold(&p.gains, x, if pressing { beta_hold } else { x.beta });
        let t_traj = t - p.startup_press_s;
        let (target, reverse, toward) = match &self.reference {
            Some(r) => {
                let s = r.sample(t_traj);
                (s.target, s.reverse, s.toward.map(nalgebra::Vector2::from))
            }
            None => (p.trajectory.sample(t_traj), Some(false), None),
        };
        match reverse {
            Some(rev) => self.reverse = rev,
            None => {
                // At rest on the reference: face the way to it, nose up (forwards if it is
                // above, backwards if below); beside the drone, keep the last choice.
                let e = target.p - x.position();
                if e.y > REVERSE_HYSTERESIS * e.norm() {
                    self.reverse = false;
                } else if e.y < -REVERSE_HYSTERESIS * e.norm() {
                    self.reverse = true;
                }
            }
        }
        let mut nom = if pressing {
            hold
        } else {
            // A planner's reference asks for its speed at the drone's own pitch; the paper's
            // target alone keeps (10)-(11) as printed.
            let planned = self.reference.as_ref().is_some_and(Reference::is_planned);
            nominal::track_facing(&p.gains, x, &target, self.reverse, planned, toward)
        };
        if p.filter.mode == FilterMode::Joint {
            // The joint filter's nominal pitch: gamma_d, or more where the heading needs it to
            // grip at rest while braking at `joint_braking_reserve_m_s2`. With gamma_d alone the
            // slip barrier holds the pitch just at the grip's edge, where braking (less thrust,
            // less normal force) is no longer possible, and an obstacle ahead can then only be
            // met by relaxing a barrier (a case: `gecko sweep --only 17078355582101366938`).
            let f = &p.filter;
            let grip = nominal::grip_pitch(
                x.beta,
                f.mu * (1.0 - f.joint_grip_margin),
                f.joint_braking_reserve_m_s2,
                p.model.gravity_m_s2,
                f.max_pitch,
            );
            nom.tau_gamma = nominal::pitch_to(&p.gains, x, p.gains.gamma_d.max(grip));
        }
        let out = self.filter.filter(&FilterInput {
            state: x,
            nominal: (nom.tau_beta, nom.tau_gamma, nom.accel),
            brake_accel: hold.accel,
            dt: p.dt_s,
        });
        let mut cmd = self.finish(x, out.tau_beta, out.tau_gamma, out.accel);
        cmd.nominal = (nom.tau_beta, nom.tau_gamma, nom.accel);
        cmd.status = out.status;
        cmd.slack = out.slack;
        cmd.qp_iterations = out.iterations;
        cmd.pressing = pressing;
        cmd.reference = [target.p.x, target.p.y];
        let c = &mut self.counters;
        c.ticks += 1;
        c.filter_active += u64::from(out.status != FilterStatus::Nominal);
        c.slack_used += u64::from(out.status == FilterStatus::SlackUsed);
        c.degenerate += u64::from(out.status == FilterStatus::Degenerate);
        c.infeasible += u64::from(out.status == FilterStatus::Infeasible);
        c.solver_fallback += u64::from(out.status == FilterStatus::SolverFallback);
        c.saturated += u64::from(cmd.saturated);
        c.cull_full_fallbacks = self.filter.cull_stats().map_or(0, |s| s.full_fallbacks);
        cmd
    }

    /// The joint filter's culling counters (`None` unless joint with `joint_cull`).
    pub fn cull_stats(&self) -> Option<filter::CullStats> {
        self.filter.cull_stats()
    }

    /// The joint filter's obstacle-row capacity (`None` unless joint with `joint_cull`).
    pub fn cull_capacity(&self) -> Option<usize> {
        self.filter.cull_capacity()
    }

    /// The failsafe hold ([`nominal::failsafe_hold`]): it brakes to a stop (V' = -k3 V, no
    /// harder than the grip allows), the heading and pitch rates are damped, the pitch goes to
    /// gamma_d or to what the heading needs to grip (with the joint filter's grip margin); no
    /// safety filter, no target.
    /// Used by the controller when its state is stale or its deadlines slip, and by the plant
    /// when commands stop.
    pub fn hold_command(&self, x: &WallState) -> Command {
        let f = &self.params.filter;
        let mu = f.mu * (1.0 - f.joint_grip_margin);
        let h = nominal::failsafe_hold(
            &self.params.gains,
            x,
            mu,
            self.params.model.gravity_m_s2,
            f.max_pitch,
        );
        // Braking lowers the thrust and with it the wall's normal force lambda2 = f sin g:
        // brake no harder than mu lambda2 >= |lambda1| allows (with the grip margin), and
        // never speed up to grip (at worst the hold keeps its speed, V' = 0).
        let m = &self.params.model;
        let lambda1 = model::grip_force(m, x.speed(), x.beta, x.beta_dot).abs();
        let sg = x.gamma.sin();
        let accel = if sg > 1e-3 {
            let a_grip = model::accel_for_thrust(m, x.beta, x.gamma, lambda1 / (mu * sg));
            h.accel.max(a_grip.min(0.0))
        } else {
            h.accel.max(0.0)
        };
        let mut cmd = self.finish(x, h.tau_beta, h.tau_gamma, accel);
        cmd.nominal = (h.tau_beta, h.tau_gamma, accel);
        cmd
    }

    /// Thrust and body torque from the chosen inputs, clamped to the actuator limits.
    fn finish(&self, x: &WallState, tau_beta: f64, tau_gamma: f64, accel: f64) -> Command {
        let p = &self.params;
        let lim = &p.limits;
        let f = model::thrust_for_accel(&p.model, x.beta, x.gamma, accel);
        let tau = model::body_torque(
            &p.model,
            x.gamma,
            x.beta_dot,
            x.gamma_dot,
            tau_beta,
            tau_gamma,
        );
        // The joint QP already respects the box; allow its solver tolerance before calling it a clamp.
        let tol = 1e-6;
        let thrust_n = f.clamp(lim.thrust_min_n, lim.thrust_max_n);
        let mut saturated = (thrust_n - f).abs() > tol;
        let mut torque_nm = [0.0; 3];
        for k in 0..3 {
            torque_nm[k] = tau[k].clamp(-lim.torque_max_nm[k], lim.torque_max_nm[k]);
            saturated |= (torque_nm[k] - tau[k]).abs() > tol;
        }
        let h_obst = self.filter.nearest_h(x.y, x.z);
        Command {
            thrust_n,
            torque_nm,
            tau_beta,
            tau_gamma,
            accel,
            h_obst,
            h_slip: barrier::h_slip(&p.model, x, p.filter.mu, thrust_n),
            saturated,
            ..Command::default()
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The state where a 1 s controller hang started in HIL (tests/hil.rs): heading -15 deg,
    /// pitch 33 deg, climbing at 0.22 m/s, the grip near its margin.
    fn hang_state() -> WallState {
        let (beta, v) = (-0.258f64, 0.217);
        WallState {
            y: 0.1,
            z: 0.39,
            y_dot: -beta.sin() * v,
            z_dot: beta.cos() * v,
            beta,
            gamma: 0.584,
            beta_dot: -0.07,
            gamma_dot: 0.0,
        }
    }

    /// Without the planner the controller keeps the paper's law: the pilot's forward-only
    /// reference over the target gives the commands of no reference at all, while a planner's
    /// reference over the same target (speed at the drone's own pitch) does not.
    #[test]
    fn the_paper_target_alone_keeps_the_printed_speed_law() {
        let p = ControllerParams::paper_corrected();
        let goal = 19.0;
        let mut bare = Controller::new(p.clone()).unwrap();
        let mut paper = Controller::new(p.clone()).unwrap();
        paper.set_reference(Some(Reference::follow(p.trajectory, goal).forward_only()));
        let mut planned = Controller::new(p.clone()).unwrap();
        planned.set_reference(Some(Reference::follow(p.trajectory, goal)));
        let mut x = hang_state();
        let mut differs = false;
        for k in 0..200 {
            // Past the press, pitched well above gamma_d (15 deg), moving.
            let t = 2.0 + f64::from(k) * 1e-3;
            x.gamma = 0.8 + 0.1 * (t * 3.0).sin();
            let (a, b, c) = (bare.step(t, &x), paper.step(t, &x), planned.step(t, &x));
            assert_eq!(
                (a.thrust_n, a.torque_nm),
                (b.thrust_n, b.torque_nm),
                "t {t}"
            );
            differs |= (c.thrust_n - a.thrust_n).abs() > 1e-6;
        }
        assert!(differs, "the own-pitch law changed nothing");
    }

    #[test]
    fn the_hold_brakes_no_harder_than_the_grip_allows() {
        let c = Controller::new(ControllerParams::paper_corrected()).unwrap();
        let p = ControllerParams::paper_corrected();
        let x = hang_state();
        let cmd = c.hold_command(&x);
        let m = &p.model;
        // It brakes: less thrust than holding the speed would take...
        let coast = model::thrust_for_accel(m, x.beta, x.gamma, 0.0);
        assert!(cmd.thrust_n < coast - 0.1, "{} vs {coast}", cmd.thrust_n);
        assert!(cmd.accel < 0.0);
        // ...but keeps mu (1 - margin) lambda2 >= |lambda1|.
        let mu = p.filter.mu * (1.0 - p.filter.joint_grip_margin);
        let lambda1 = model::grip_force(m, x.speed(), x.beta, x.beta_dot).abs();
        let lambda2 = model::normal_force(cmd.thrust_n, x.gamma);
        assert!(
            mu * lambda2 >= lambda1 - 1e-9,
            "{} < {lambda1}",
            mu * lambda2
        );
        // With grip to spare (straight up, slow) it brakes at the full V' = -k3 V.
        let easy = WallState {
            z_dot: 0.1,
            gamma: 0.5,
            ..Default::default()
        };
        let h = c.hold_command(&easy);
        assert!((h.accel + p.gains.k3 * 0.1).abs() < 1e-12, "{}", h.accel);
    }

    #[test]
    fn the_joint_filter_brakes_beyond_the_speed_limit_both_ways() {
        // Driving up or backwards (down the wall) at 0.6 m/s, above the 0.35 m/s limit: the
        // chosen a must be at the barrier's bound, -rate (|V| - v_max) towards a stop.
        let p = ControllerParams::paper_corrected();
        let v_max = p.filter.max_speed_m_s;
        for v in [0.6, -0.6] {
            let mut c = Controller::new(p.clone()).unwrap();
            let x = WallState {
                z: 0.2,
                z_dot: v,
                gamma: 0.6,
                ..Default::default()
            };
            let cmd = c.step(p.startup_press_s + 1.0, &x);
            let (lo, hi) = barrier::speed_limit_accel_bounds(&x, v_max, filter::SPEED_LIMIT_RATE);
            assert!(
                cmd.accel >= lo - 1e-6 && cmd.accel <= hi + 1e-6,
                "V {v}: a {} outside [{lo}, {hi}] ({:?})",
                cmd.accel,
                cmd.status
            );
            assert!(cmd.accel * v < 0.0, "V {v}: a {} does not brake", cmd.accel);
        }
    }
}
