//! gecko's configs: the TOML schema of a scenario, its units, and its validation.
//!
//! A config file is parsed strictly (unknown keys are errors), every number is checked for
//! range and finiteness, and every error names the file and the key. Units are in the key
//! names (`mass_kg`, `gamma_d_deg`); degrees become radians once, here.
//!
//! ```
//! let s = gecko_config::Scenario::from_file("../../configs/paper.toml").unwrap();
//! assert_eq!(s.controller.obstacles.len(), 1);
//! ```

use std::path::{Path, PathBuf};

pub mod mavlink;

pub use mavlink::{LinkAddress, MavlinkParams};

use serde::Deserialize;

use gecko_control::{
    ActuatorLimits, ControllerParams, FilterMode, FilterParams, JointWeights, ModelParams,
    Obstacle, PlannerParams, TrackingGains, Trajectory,
};
use gecko_plant::{PlantParams, PlantState};

/// Why a config was refused.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// The file could not be read.
    #[error("{file}: cannot read: {source}")]
    Read {
        /// The file.
        file: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// Not valid TOML, an unknown key, a missing key or a wrong type.
    #[error("{file}: {message}")]
    Parse {
        /// The file.
        file: PathBuf,
        /// The parser's message (it names the key and the line).
        message: String,
    },
    /// A value outside its range.
    #[error("{file}: `{key}` = {value}: {reason}")]
    Invalid {
        /// The file.
        file: PathBuf,
        /// The dotted key, e.g. `model.mass_kg`.
        key: String,
        /// The value as written.
        value: String,
        /// What it must be.
        reason: String,
    },
}

/// Real-time settings of the processes: watchdog thresholds and scheduling.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RealtimeParams {
    /// The controller goes to its failsafe when the newest state is older than this [ns].
    pub stale_state_ns: u64,
    /// The plant holds when the newest command is older than this [ns].
    pub stale_command_ns: u64,
    /// A tick that starts later than this after its deadline is a deadline miss [ns].
    pub deadline_miss_ns: u64,
    /// A tick whose compute takes longer than this is over budget [ns].
    pub compute_budget_ns: u64,
    /// After this many consecutive deadline misses the controller goes to its failsafe.
    pub failsafe_after_misses: u32,
    /// Health publication period [ns].
    pub health_period_ns: u64,
    /// SCHED_FIFO priority (1-99), or 0 for the default scheduler.
    pub sched_fifo_priority: u8,
    /// Pin the loop's thread to this CPU.
    pub cpu: Option<usize>,
    /// Lock all memory (mlockall) before the loop.
    pub mlockall: bool,
}

// ---------------------------------------------------------------- the schema as written

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawFile {
    #[serde(default)]
    name: Option<String>,
    model: RawModel,
    wall: RawWall,
    controller: RawController,
    #[serde(default)]
    filter: RawFilter,
    #[serde(default)]
    limits: RawLimits,
    #[serde(default)]
    obstacles: Vec<RawObstacle>,
    #[serde(default)]
    initial: RawInitial,
    trajectory: RawTrajectory,
    #[serde(default)]
    sim: RawSim,
    #[serde(default)]
    realtime: RawRealtime,
    #[serde(default)]
    planner: RawPlanner,
    #[serde(default)]
    mavlink: Option<mavlink::RawMavlink>,
}

/// `[planner]`: every key optional; the defaults are [`PlannerParams::DEFAULT`] (on).
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields, default)]
struct RawPlanner {
    enabled: bool,
    resolution_m: f64,
    clearance_m: f64,
    cone_fraction: f64,
    speed_m_s: f64,
    accel_m_s2: f64,
    cusp_cost_m: f64,
    cusp_dwell_s: f64,
    stall_s: f64,
    off_reference_m: f64,
    adopt_after_ticks: u32,
}

impl Default for RawPlanner {
    fn default() -> Self {
        let d = PlannerParams::DEFAULT;
        RawPlanner {
            enabled: d.enabled,
            resolution_m: d.resolution_m,
            clearance_m: d.clearance_m,
            cone_fraction: d.cone_fraction,
            speed_m_s: d.speed_m_s,
            accel_m_s2: d.accel_m_s2,
            cusp_cost_m: d.cusp_cost_m,
            cusp_dwell_s: d.cusp_dwell_s,
            stall_s: d.stall_s,
            off_reference_m: d.off_reference_m,
            adopt_after_ticks: d.adopt_after_ticks,
        }
    }
}

fn planner(
    c: &Checker<'_>,
    r: &RawPlanner,
    max_speed_m_s: f64,
) -> Result<PlannerParams, ConfigError> {
    let speed = c.positive("planner.speed_m_s", r.speed_m_s)?;
    if speed > max_speed_m_s {
        return Err(c.fail(
            "planner.speed_m_s",
            speed,
            &format!(
                "must be <= filter.joint.max_speed_m_s ({max_speed_m_s}): the filter would brake every leg"
            ),
        ));
    }
    let fraction = c.positive("planner.cone_fraction", r.cone_fraction)?;
    if fraction > 1.0 {
        return Err(c.fail(
            "planner.cone_fraction",
            fraction,
            "must be in (0, 1]: beyond the joint filter's heading bound the filter turns the drone back",
        ));
    }
    Ok(PlannerParams {
        enabled: r.enabled,
        resolution_m: c.within("planner.resolution_m", r.resolution_m, 0.005, 1.0)?,
        clearance_m: c.non_negative("planner.clearance_m", r.clearance_m)?,
        cone_fraction: fraction,
        speed_m_s: speed,
        accel_m_s2: c.positive("planner.accel_m_s2", r.accel_m_s2)?,
        cusp_cost_m: c.non_negative("planner.cusp_cost_m", r.cusp_cost_m)?,
        cusp_dwell_s: c.non_negative("planner.cusp_dwell_s", r.cusp_dwell_s)?,
        stall_s: c.positive("planner.stall_s", r.stall_s)?,
        off_reference_m: c.positive("planner.off_reference_m", r.off_reference_m)?,
        adopt_after_ticks: r.adopt_after_ticks,
    })
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields, default)]
struct RawRealtime {
    stale_state_ms: f64,
    stale_command_ms: f64,
    deadline_miss_us: f64,
    compute_budget_us: f64,
    failsafe_after_misses: u32,
    health_hz: f64,
    sched_fifo_priority: u8,
    cpu: Option<usize>,
    mlockall: bool,
}

impl Default for RawRealtime {
    fn default() -> Self {
        RawRealtime {
            stale_state_ms: 5.0,
            stale_command_ms: 5.0,
            deadline_miss_us: 500.0,
            compute_budget_us: 500.0,
            failsafe_after_misses: 10,
            health_hz: 10.0,
            sched_fifo_priority: 0,
            cpu: None,
            mlockall: false,
        }
    }
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawModel {
    mass_kg: f64,
    inertia_kg_m2: [f64; 3],
    gravity_m_s2: f64,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawWall {
    mu_static: f64,
    mu_kinetic: f64,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawController {
    k3: f64,
    kp: [f64; 2],
    k_r: f64,
    k_beta: f64,
    kp_gamma: f64,
    kd_gamma: f64,
    gamma_d_deg: f64,
    #[serde(default)]
    startup_press_s: f64,
    #[serde(default = "default_rate_hz")]
    rate_hz: f64,
}

fn default_rate_hz() -> f64 {
    1000.0
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawFilter {
    #[serde(default = "default_mode")]
    mode: String,
    #[serde(default = "default_obstacle_alphas")]
    obstacle_alphas: [f64; 3],
    #[serde(default = "default_slip_alphas")]
    slip_alphas: [f64; 2],
    #[serde(default = "yes")]
    slip_barrier: bool,
    #[serde(default = "yes")]
    brake_when_degenerate: bool,
    #[serde(default)]
    mu_assumed: Option<f64>,
    #[serde(default)]
    joint: RawJoint,
}

impl Default for RawFilter {
    fn default() -> Self {
        RawFilter {
            mode: default_mode(),
            obstacle_alphas: default_obstacle_alphas(),
            slip_alphas: default_slip_alphas(),
            slip_barrier: true,
            brake_when_degenerate: true,
            mu_assumed: None,
            joint: RawJoint::default(),
        }
    }
}

fn default_mode() -> String {
    "joint".into()
}
fn default_obstacle_alphas() -> [f64; 3] {
    [8.0, 12.0, 6.0]
}
fn default_slip_alphas() -> [f64; 2] {
    [20.0, 10.0]
}
fn yes() -> bool {
    true
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields, default)]
struct RawJoint {
    obstacle_margin_m: f64,
    max_pitch_deg: f64,
    grip_margin: f64,
    max_speed_m_s: f64,
    max_jerk_m_s3: f64,
    heading_fraction: f64,
    braking_reserve_m_s2: f64,
    weight_tau_beta: f64,
    weight_tau_gamma: f64,
    weight_accel: f64,
    slack_weight: f64,
    slack_linear_weight: f64,
    max_iter: u32,
}

impl Default for RawJoint {
    fn default() -> Self {
        RawJoint {
            obstacle_margin_m: 0.02,
            max_pitch_deg: 60.0,
            grip_margin: 0.1,
            max_speed_m_s: 0.35,
            max_jerk_m_s3: 20.0,
            heading_fraction: 0.8,
            braking_reserve_m_s2: 1.0,
            weight_tau_beta: 1.0,
            weight_tau_gamma: 0.1,
            weight_accel: 3e4,
            slack_weight: 1e6,
            slack_linear_weight: 1e6,
            max_iter: 50,
        }
    }
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields, default)]
struct RawLimits {
    thrust_min_n: f64,
    thrust_max_n: f64,
    torque_max_nm: [f64; 3],
}

impl Default for RawLimits {
    fn default() -> Self {
        RawLimits {
            thrust_min_n: 0.0,
            thrust_max_n: 25.0,
            torque_max_nm: [0.5, 0.5, 0.5],
        }
    }
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawObstacle {
    centre_m: [f64; 2],
    radius_m: f64,
}

#[derive(Debug, Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
struct RawInitial {
    position_m: [f64; 2],
    heading_deg: f64,
    pitch_deg: f64,
    speed_m_s: f64,
}

#[derive(Debug, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase", deny_unknown_fields)]
enum RawTrajectory {
    Paper {
        amplitude_m: f64,
        omega_deg_s: f64,
        switch_s: f64,
        climb_m_s: f64,
    },
    Line {
        start_m: [f64; 2],
        velocity_m_s: [f64; 2],
    },
    Waypoints {
        points_m: Vec<[f64; 2]>,
        speed_m_s: f64,
    },
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields, default)]
struct RawSim {
    duration_s: f64,
    goal_time_factor: f64,
    goal_tolerance_m: f64,
    substeps: u32,
    max_speed_m_s: f64,
    max_rate_rad_s: f64,
    max_distance_m: f64,
}

impl Default for RawSim {
    fn default() -> Self {
        RawSim {
            duration_s: 20.0,
            goal_time_factor: 2.0,
            goal_tolerance_m: 0.05,
            substeps: 1,
            max_speed_m_s: 20.0,
            max_rate_rad_s: 100.0,
            max_distance_m: 100.0,
        }
    }
}

// ---------------------------------------------------------------- the validated scenario

/// When a simulated run counts as diverged.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DivergenceLimits {
    /// |V| or |s| above this [m/s].
    pub max_speed_m_s: f64,
    /// |beta'| or |gamma'| above this [rad/s].
    pub max_rate_rad_s: f64,
    /// |p| above this [m].
    pub max_distance_m: f64,
}

/// A validated scenario: controller, plant, initial state and run settings.
#[derive(Debug, Clone, PartialEq)]
pub struct Scenario {
    /// The file's `name`, or its stem.
    pub name: String,
    /// Where it came from.
    pub source: PathBuf,
    /// The controller's parameters.
    pub controller: ControllerParams,
    /// The plant's parameters.
    pub plant: PlantParams,
    /// The initial state.
    pub initial: PlantState,
    /// Simulated duration [s]: the target's end point at this time is the goal.
    pub duration_s: f64,
    /// A run that has not reached the goal by `duration_s` goes on until it does, or until
    /// this factor times `duration_s` (`sim.goal_time_factor`, >= 1).
    pub goal_time_factor: f64,
    /// Within this of the goal it counts as reached [m] (`sim.goal_tolerance_m`).
    pub goal_tolerance_m: f64,
    /// Divergence detection.
    pub divergence: DivergenceLimits,
    /// Things that are allowed but wrong (e.g. barrier gains that are not Hurwitz).
    pub warnings: Vec<String>,
    /// Real-time settings of the processes.
    pub realtime: RealtimeParams,
    /// The MAVLink link (bridge and sim-autopilot), if the file has a `[mavlink]` table.
    pub mavlink: Option<MavlinkParams>,
}

impl Scenario {
    /// The goal's time on the trajectory's clock [s]: `sim.duration_s` less the start-up
    /// press (the target at this time is the goal).
    pub fn goal_time_s(&self) -> f64 {
        (self.duration_s - self.controller.startup_press_s).max(0.0)
    }
}

struct Checker<'a> {
    file: &'a Path,
}

impl Checker<'_> {
    fn fail(&self, key: &str, value: impl std::fmt::Display, reason: &str) -> ConfigError {
        ConfigError::Invalid {
            file: self.file.to_path_buf(),
            key: key.to_string(),
            value: value.to_string(),
            reason: reason.to_string(),
        }
    }

    fn finite(&self, key: &str, v: f64) -> Result<f64, ConfigError> {
        if v.is_finite() {
            Ok(v)
        } else {
            Err(self.fail(key, v, "must be a finite number"))
        }
    }

    fn positive(&self, key: &str, v: f64) -> Result<f64, ConfigError> {
        self.finite(key, v)?;
        if v > 0.0 {
            Ok(v)
        } else {
            Err(self.fail(key, v, "must be > 0"))
        }
    }

    fn non_negative(&self, key: &str, v: f64) -> Result<f64, ConfigError> {
        self.finite(key, v)?;
        if v >= 0.0 {
            Ok(v)
        } else {
            Err(self.fail(key, v, "must be >= 0"))
        }
    }

    fn within(&self, key: &str, v: f64, lo: f64, hi: f64) -> Result<f64, ConfigError> {
        self.finite(key, v)?;
        if v > lo && v < hi {
            Ok(v)
        } else {
            Err(self.fail(key, v, &format!("must be in ({lo}, {hi})")))
        }
    }

    fn positive_n<const N: usize>(&self, key: &str, v: [f64; N]) -> Result<[f64; N], ConfigError> {
        for (i, x) in v.iter().enumerate() {
            self.positive(&format!("{key}[{i}]"), *x)?;
        }
        Ok(v)
    }

    fn finite_n<const N: usize>(&self, key: &str, v: [f64; N]) -> Result<[f64; N], ConfigError> {
        for (i, x) in v.iter().enumerate() {
            self.finite(&format!("{key}[{i}]"), *x)?;
        }
        Ok(v)
    }
}

impl Scenario {
    /// Reads and validates a scenario file.
    pub fn from_file(path: impl AsRef<Path>) -> Result<Self, ConfigError> {
        let path = path.as_ref();
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
            file: path.to_path_buf(),
            source,
        })?;
        Self::from_toml(&text, path)
    }

    /// Parses and validates TOML text; `file` is used in the errors.
    pub fn from_toml(text: &str, file: &Path) -> Result<Self, ConfigError> {
        let raw: RawFile = toml::from_str(text).map_err(|e| ConfigError::Parse {
            file: file.to_path_buf(),
            message: e.to_string().trim_end().replace('\n', " | "),
        })?;
        let c = Checker { file };
        let mut warnings = Vec::new();

        let model = ModelParams {
            mass_kg: c.positive("model.mass_kg", raw.model.mass_kg)?,
            inertia_kg_m2: c.positive_n("model.inertia_kg_m2", raw.model.inertia_kg_m2)?,
            gravity_m_s2: c.positive("model.gravity_m_s2", raw.model.gravity_m_s2)?,
        };
        let mu_static = c.positive("wall.mu_static", raw.wall.mu_static)?;
        let mu_kinetic = c.non_negative("wall.mu_kinetic", raw.wall.mu_kinetic)?;
        if mu_kinetic > mu_static {
            return Err(c.fail("wall.mu_kinetic", mu_kinetic, "must be <= wall.mu_static"));
        }

        let rc = &raw.controller;
        let gains = TrackingGains {
            k3: c.positive("controller.k3", rc.k3)?,
            kp: c.positive_n("controller.kp", rc.kp)?,
            k_r: c.positive("controller.k_r", rc.k_r)?,
            k_beta: c.positive("controller.k_beta", rc.k_beta)?,
            kp_gamma: c.positive("controller.kp_gamma", rc.kp_gamma)?,
            kd_gamma: c.positive("controller.kd_gamma", rc.kd_gamma)?,
            gamma_d: c
                .within("controller.gamma_d_deg", rc.gamma_d_deg, 0.0, 90.0)?
                .to_radians(),
        };
        let startup_press_s = c.non_negative("controller.startup_press_s", rc.startup_press_s)?;
        let rate_hz = c.within("controller.rate_hz", rc.rate_hz, 0.0, 100_000.0)?;

        let rf = &raw.filter;
        let mode = FilterMode::from_name(&rf.mode).ok_or_else(|| {
            c.fail(
                "filter.mode",
                format!("{:?}", rf.mode),
                "must be one of \"none\", \"paper\", \"joint\"",
            )
        })?;
        let obstacle_alphas = c.positive_n("filter.obstacle_alphas", rf.obstacle_alphas)?;
        let slip_alphas = c.positive_n("filter.slip_alphas", rf.slip_alphas)?;
        let [a1, a2, a3] = obstacle_alphas;
        if a3 * a2 <= a1 {
            warnings.push(format!(
                "filter.obstacle_alphas = {obstacle_alphas:?}: s^3 + {a3} s^2 + {a2} s + {a1} is not Hurwitz \
                 (needs alpha3 alpha2 > alpha1); the obstacle barrier is not guaranteed to hold"
            ));
        }
        let mu = match rf.mu_assumed {
            Some(mu) => c.positive("filter.mu_assumed", mu)?,
            None => mu_static,
        };
        let rj = &rf.joint;
        let joint_weights = JointWeights {
            tau_beta: c.positive("filter.joint.weight_tau_beta", rj.weight_tau_beta)?,
            tau_gamma: c.positive("filter.joint.weight_tau_gamma", rj.weight_tau_gamma)?,
            accel: c.positive("filter.joint.weight_accel", rj.weight_accel)?,
            slack_quadratic: c.positive("filter.joint.slack_weight", rj.slack_weight)?,
            slack_linear: c
                .non_negative("filter.joint.slack_linear_weight", rj.slack_linear_weight)?,
        };
        if rj.max_iter == 0 {
            return Err(c.fail("filter.joint.max_iter", 0, "must be >= 1"));
        }
        let filter = FilterParams {
            mode,
            obstacle_alphas,
            slip_alphas,
            mu,
            slip_barrier: rf.slip_barrier,
            brake_when_degenerate: rf.brake_when_degenerate,
            joint_margin_m: c
                .non_negative("filter.joint.obstacle_margin_m", rj.obstacle_margin_m)?,
            joint_grip_margin: {
                let g = c.finite("filter.joint.grip_margin", rj.grip_margin)?;
                if !(0.0..1.0).contains(&g) {
                    return Err(c.fail("filter.joint.grip_margin", g, "must be in [0, 1)"));
                }
                g
            },
            max_speed_m_s: c.positive("filter.joint.max_speed_m_s", rj.max_speed_m_s)?,
            max_jerk_m_s3: c.positive("filter.joint.max_jerk_m_s3", rj.max_jerk_m_s3)?,
            max_pitch: c
                .within("filter.joint.max_pitch_deg", rj.max_pitch_deg, 0.0, 90.0)?
                .to_radians(),
            joint_weights,
            joint_max_iter: rj.max_iter,
            joint_heading_fraction: {
                let v = c.finite("filter.joint.heading_fraction", rj.heading_fraction)?;
                if !(v > 0.0 && v <= 1.0) {
                    return Err(c.fail("filter.joint.heading_fraction", v, "must be in (0, 1]"));
                }
                v
            },
            joint_braking_reserve_m_s2: c
                .non_negative("filter.joint.braking_reserve_m_s2", rj.braking_reserve_m_s2)?,
        };

        let rl = &raw.limits;
        let limits = ActuatorLimits {
            thrust_min_n: c.non_negative("limits.thrust_min_n", rl.thrust_min_n)?,
            thrust_max_n: c.positive("limits.thrust_max_n", rl.thrust_max_n)?,
            torque_max_nm: c.positive_n("limits.torque_max_nm", rl.torque_max_nm)?,
        };
        if limits.thrust_max_n <= limits.thrust_min_n {
            return Err(c.fail(
                "limits.thrust_max_n",
                limits.thrust_max_n,
                "must be > limits.thrust_min_n",
            ));
        }

        let mut obstacles = Vec::with_capacity(raw.obstacles.len());
        for (i, o) in raw.obstacles.iter().enumerate() {
            obstacles.push(Obstacle {
                centre: c.finite_n(&format!("obstacles[{i}].centre_m"), o.centre_m)?,
                radius_m: c.positive(&format!("obstacles[{i}].radius_m"), o.radius_m)?,
            });
        }

        let trajectory = match raw.trajectory {
            RawTrajectory::Paper {
                amplitude_m,
                omega_deg_s,
                switch_s,
                climb_m_s,
            } => Trajectory::Paper {
                amplitude_m: c.finite("trajectory.amplitude_m", amplitude_m)?,
                omega_rad_s: c
                    .positive("trajectory.omega_deg_s", omega_deg_s)?
                    .to_radians(),
                switch_s: c.non_negative("trajectory.switch_s", switch_s)?,
                climb_m_s: c.finite("trajectory.climb_m_s", climb_m_s)?,
            },
            RawTrajectory::Line {
                start_m,
                velocity_m_s,
            } => Trajectory::Line {
                start: c.finite_n("trajectory.start_m", start_m)?,
                velocity: c.finite_n("trajectory.velocity_m_s", velocity_m_s)?,
            },
            RawTrajectory::Waypoints {
                points_m,
                speed_m_s,
            } => {
                let max = gecko_control::trajectory::MAX_WAYPOINTS;
                if !(2..=max).contains(&points_m.len()) {
                    return Err(c.fail(
                        "trajectory.points_m",
                        format!("{} point(s)", points_m.len()),
                        &format!("must have 2 to {max} points [y, z]"),
                    ));
                }
                for (i, pt) in points_m.iter().enumerate() {
                    c.finite_n(&format!("trajectory.points_m[{i}]"), *pt)?;
                }
                let speed = c.positive("trajectory.speed_m_s", speed_m_s)?;
                Trajectory::waypoints(&points_m, speed).map_err(|e| {
                    c.fail(
                        "trajectory.points_m",
                        format!("{points_m:?}"),
                        &e.to_string(),
                    )
                })?
            }
        };

        let ri = &raw.initial;
        let [y, z] = c.finite_n("initial.position_m", ri.position_m)?;
        let initial = PlantState {
            y,
            z,
            beta: c
                .within("initial.heading_deg", ri.heading_deg, -180.0, 180.0)?
                .to_radians(),
            gamma: c
                .within("initial.pitch_deg", ri.pitch_deg, -90.0, 90.0)?
                .to_radians(),
            speed: c.finite("initial.speed_m_s", ri.speed_m_s)?,
            ..PlantState::default()
        };

        let rs = &raw.sim;
        if rs.substeps == 0 {
            return Err(c.fail("sim.substeps", 0, "must be >= 1"));
        }
        let dt_s = 1.0 / rate_hz;
        let name = raw.name.clone().unwrap_or_else(|| {
            file.file_stem()
                .map(|s| s.to_string_lossy().into_owned())
                .unwrap_or_default()
        });
        Ok(Scenario {
            name,
            source: file.to_path_buf(),
            controller: ControllerParams {
                model,
                gains,
                filter,
                limits,
                obstacles,
                trajectory,
                startup_press_s,
                dt_s,
                planner: planner(&c, &raw.planner, filter.max_speed_m_s)?,
            },
            plant: PlantParams {
                model,
                mu_static,
                mu_kinetic,
                dt_s,
                substeps: rs.substeps,
            },
            initial,
            duration_s: c.positive("sim.duration_s", rs.duration_s)?,
            goal_time_factor: {
                let f = c.finite("sim.goal_time_factor", rs.goal_time_factor)?;
                if !(1.0..=100.0).contains(&f) {
                    return Err(c.fail(
                        "sim.goal_time_factor",
                        f,
                        "must be in [1, 100] (1: the run ends at sim.duration_s, goal or not)",
                    ));
                }
                f
            },
            goal_tolerance_m: c.positive("sim.goal_tolerance_m", rs.goal_tolerance_m)?,
            divergence: DivergenceLimits {
                max_speed_m_s: c.positive("sim.max_speed_m_s", rs.max_speed_m_s)?,
                max_rate_rad_s: c.positive("sim.max_rate_rad_s", rs.max_rate_rad_s)?,
                max_distance_m: c.positive("sim.max_distance_m", rs.max_distance_m)?,
            },
            warnings,
            realtime: realtime(&c, &raw.realtime)?,
            mavlink: match &raw.mavlink {
                Some(m) => Some(mavlink::validate(&c, m, rate_hz, file)?),
                None => None,
            },
        })
    }
}

fn realtime(c: &Checker<'_>, r: &RawRealtime) -> Result<RealtimeParams, ConfigError> {
    let ns = |key: &str, v: f64, unit: f64| -> Result<u64, ConfigError> {
        Ok((c.positive(key, v)? * unit) as u64)
    };
    if r.sched_fifo_priority > 99 {
        return Err(c.fail(
            "realtime.sched_fifo_priority",
            r.sched_fifo_priority,
            "must be 0 (default scheduler) or 1..=99",
        ));
    }
    if r.failsafe_after_misses == 0 {
        return Err(c.fail("realtime.failsafe_after_misses", 0, "must be >= 1"));
    }
    Ok(RealtimeParams {
        stale_state_ns: ns("realtime.stale_state_ms", r.stale_state_ms, 1e6)?,
        stale_command_ns: ns("realtime.stale_command_ms", r.stale_command_ms, 1e6)?,
        deadline_miss_ns: ns("realtime.deadline_miss_us", r.deadline_miss_us, 1e3)?,
        compute_budget_ns: ns("realtime.compute_budget_us", r.compute_budget_us, 1e3)?,
        failsafe_after_misses: r.failsafe_after_misses,
        health_period_ns: (1e9 / c.within("realtime.health_hz", r.health_hz, 0.0, 1000.0)?) as u64,
        sched_fifo_priority: r.sched_fifo_priority,
        cpu: r.cpu,
        mlockall: r.mlockall,
    })
}
