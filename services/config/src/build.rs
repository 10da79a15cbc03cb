//! From a merged table to a [`Scenario`]: each section is read through its [`SectionSpec`]
//! (types, defaults, ranges), converted to SI once, and the keys that work together are
//! checked together at the end.

use std::path::Path;

use toml::Table;

use crate::RealtimeParams;
use gecko_control::{
    ActuatorLimits, ControllerParams, FilterMode, FilterParams, JointWeights, ModelParams,
    Obstacle, PlannerParams, TrackingGains, Trajectory,
};
use gecko_plant::{PlantParams, PlantState};

use crate::extends::Merged;
use crate::read::{sub_table, table_array, Checker, Section};
use crate::schema::SectionSpec;
use crate::sections as s;
use crate::{checks, mavlink, ConfigError, DivergenceLimits, Scenario};

/// Opens the table `spec.name` (dotted) of `root`.
pub(crate) fn open<'a>(
    c: &'a Checker<'a>,
    root: &'a Table,
    spec: &'static SectionSpec,
    extra: &[&str],
) -> Result<Section<'a>, ConfigError> {
    let mut table = Some(root);
    let mut path = String::new();
    for part in spec.name.split('.').filter(|p| !p.is_empty()) {
        table = match table {
            Some(t) => sub_table(c, t, &path, part)?,
            None => None,
        };
        path = crate::read::join(&path, part);
    }
    Section::open(c, path, table, spec, extra)
}

/// The validated scenario of `merged`, the contents of `file` over its bases.
pub(crate) fn scenario(merged: &Merged, file: &Path) -> Result<Scenario, ConfigError> {
    let c = Checker {
        file,
        origins: &merged.origins,
    };
    let root = &merged.table;
    let top = open(&c, root, &s::TOP, &[])?;
    let mut warnings = Vec::new();

    let m = open(&c, root, &s::MODEL, &[])?;
    let model = ModelParams {
        mass_kg: m.f64("mass_kg")?,
        inertia_kg_m2: m.f64s("inertia_kg_m2")?,
        gravity_m_s2: m.f64("gravity_m_s2")?,
    };
    let w = open(&c, root, &s::WALL, &[])?;
    let mu_static = w.f64("mu_static")?;
    let mu_kinetic = w.f64("mu_kinetic")?;
    let wall_area_m: [f64; 4] = w.f64s("area_m")?;

    let r = open(&c, root, &s::CONTROLLER, &[])?;
    let gains = TrackingGains {
        k3: r.f64("k3")?,
        kp: r.f64s("kp")?,
        k_r: r.f64("k_r")?,
        k_beta: r.f64("k_beta")?,
        kp_gamma: r.f64("kp_gamma")?,
        kd_gamma: r.f64("kd_gamma")?,
        gamma_d: r.f64("gamma_d_deg")?.to_radians(),
    };
    let startup_press_s = r.f64("startup_press_s")?;
    let rate_hz = r.f64("rate_hz")?;

    let f = open(&c, root, &s::FILTER, &[])?;
    let mode_name = f.str("mode")?;
    let mode = FilterMode::from_name(mode_name).ok_or_else(|| {
        c.fail(
            "filter.mode",
            format!("{mode_name:?}"),
            "unknown filter mode",
        )
    })?;
    let obstacle_alphas = f.f64s("obstacle_alphas")?;
    let [a1, a2, a3] = obstacle_alphas;
    if a3 * a2 <= a1 {
        warnings.push(format!(
            "filter.obstacle_alphas = {obstacle_alphas:?}: s^3 + {a3} s^2 + {a2} s + {a1} is not Hurwitz \
             (needs alpha3 alpha2 > alpha1); the obstacle barrier is not guaranteed to hold"
        ));
    }
    let j = open(&c, root, &s::JOINT, &[])?;
    let filter = FilterParams {
        mode,
        obstacle_alphas,
        slip_alphas: f.f64s("slip_alphas")?,
        mu: f.opt_f64("mu_assumed")?.unwrap_or(mu_static),
        slip_barrier: f.bool("slip_barrier")?,
        brake_when_degenerate: f.bool("brake_when_degenerate")?,
        joint_margin_m: j.f64("obstacle_margin_m")?,
        joint_grip_margin: j.f64("grip_margin")?,
        max_speed_m_s: j.f64("max_speed_m_s")?,
        max_jerk_m_s3: j.f64("max_jerk_m_s3")?,
        max_pitch: j.f64("max_pitch_deg")?.to_radians(),
        joint_weights: JointWeights {
            tau_beta: j.f64("weight_tau_beta")?,
            tau_gamma: j.f64("weight_tau_gamma")?,
            accel: j.f64("weight_accel")?,
            slack_quadratic: j.f64("slack_weight")?,
            slack_linear: j.f64("slack_linear_weight")?,
        },
        joint_max_iter: j.int("max_iter")?,
        joint_fast_path: j.bool("fast_path")?,
        joint_heading_fraction: j.f64("heading_fraction")?,
        joint_braking_reserve_m_s2: j.f64("braking_reserve_m_s2")?,
        joint_cull: j.bool("cull_obstacles")?,
    };

    let l = open(&c, root, &s::LIMITS, &[])?;
    let limits = ActuatorLimits {
        thrust_min_n: l.f64("thrust_min_n")?,
        thrust_max_n: l.f64("thrust_max_n")?,
        torque_max_nm: l.f64s("torque_max_nm")?,
    };

    let mut obstacles = Vec::new();
    for (i, t) in table_array(&c, root, s::OBSTACLE.name)?
        .into_iter()
        .enumerate()
    {
        let o = Section::open(&c, format!("obstacles[{i}]"), Some(t), &s::OBSTACLE, &[])?;
        obstacles.push(Obstacle {
            centre: o.f64s("centre_m")?,
            radius_m: o.f64("radius_m")?,
        });
    }

    if let Some(name) = top.opt_str("obstacles_file")? {
        let map = c.dir_of("obstacles_file").join(name);
        obstacles.extend(crate::map::read(file, &map)?);
    }

    let trajectory = trajectory(&c, root)?;

    let i = open(&c, root, &s::INITIAL, &[])?;
    let [y, z] = i.f64s("position_m")?;
    let initial = PlantState {
        y,
        z,
        beta: i.f64("heading_deg")?.to_radians(),
        gamma: i.f64("pitch_deg")?.to_radians(),
        speed: i.f64("speed_m_s")?,
        ..PlantState::default()
    };

    let [y_min, y_max, z_min, z_max] = wall_area_m;
    if !(y_min < y_max && z_min < z_max) {
        return Err(c.fail(
            "wall.area_m",
            format!("{wall_area_m:?}"),
            "needs y_min < y_max and z_min < z_max",
        ));
    }
    if !((y_min..=y_max).contains(&y) && (z_min..=z_max).contains(&z)) {
        return Err(c.fail(
            "initial.position_m",
            format!("[{y}, {z}]"),
            "outside wall.area_m: the controller would refuse every state",
        ));
    }

    let sim = open(&c, root, &s::SIM, &[])?;
    let dt_s = 1.0 / rate_hz;
    let name = match top.opt_str("name")? {
        Some(n) => n.to_string(),
        None => file
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_default(),
    };
    let scenario = Scenario {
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
            planner: planner(&open(&c, root, &s::PLANNER, &[])?, wall_area_m)?,
        },
        plant: PlantParams {
            model,
            mu_static,
            mu_kinetic,
            dt_s,
            substeps: sim.int("substeps")?,
        },
        initial,
        duration_s: sim.f64("duration_s")?,
        goal_time_factor: sim.f64("goal_time_factor")?,
        goal_tolerance_m: sim.f64("goal_tolerance_m")?,
        divergence: DivergenceLimits {
            max_speed_m_s: sim.f64("max_speed_m_s")?,
            max_rate_rad_s: sim.f64("max_rate_rad_s")?,
            max_distance_m: sim.f64("max_distance_m")?,
        },
        wall_area_m,
        warnings,
        realtime: realtime(&open(&c, root, &s::REALTIME, &[])?)?,
        mavlink: match sub_table(&c, root, "", mavlink::MAVLINK.name)? {
            Some(_) => Some(mavlink::read(&c, &open(&c, root, &mavlink::MAVLINK, &[])?)?),
            None => None,
        },
    };
    checks::together(&c, &scenario, rate_hz)?;
    let mut scenario = scenario;
    if let Some(m) = &scenario.mavlink {
        let w = mavlink::horizon_mismatch(
            m,
            scenario.plant.model.inertia_kg_m2,
            scenario.controller.limits.torque_max_nm,
            scenario.controller.dt_s,
        );
        scenario.warnings.extend(w);
    }
    Ok(scenario)
}

fn trajectory(c: &Checker<'_>, root: &Table) -> Result<Trajectory, ConfigError> {
    // The kind's own keys are checked when its section is opened.
    let variant_keys: Vec<&str> = [
        &s::TRAJECTORY_PAPER,
        &s::TRAJECTORY_LINE,
        &s::TRAJECTORY_WAYPOINTS,
    ]
    .iter()
    .flat_map(|v| v.keys.iter().map(|k| k.key))
    .collect();
    let kind = open(c, root, &s::TRAJECTORY, &variant_keys)?;
    let kind = kind.str("kind")?;
    let spec = match kind {
        "paper" => &s::TRAJECTORY_PAPER,
        "line" => &s::TRAJECTORY_LINE,
        _ => &s::TRAJECTORY_WAYPOINTS,
    };
    let t = open(c, root, spec, &["kind"])?;
    Ok(match kind {
        "paper" => Trajectory::Paper {
            amplitude_m: t.f64("amplitude_m")?,
            omega_rad_s: t.f64("omega_deg_s")?.to_radians(),
            switch_s: t.f64("switch_s")?,
            climb_m_s: t.f64("climb_m_s")?,
        },
        "line" => Trajectory::Line {
            start: t.f64s("start_m")?,
            velocity: t.f64s("velocity_m_s")?,
        },
        _ => {
            let points = t.points("points_m")?;
            let max = gecko_control::trajectory::MAX_WAYPOINTS;
            if !(2..=max).contains(&points.len()) {
                return Err(c.fail(
                    "trajectory.points_m",
                    format!("{} point(s)", points.len()),
                    &format!("must have 2 to {max} points [y, z]"),
                ));
            }
            let speed = t.f64("speed_m_s")?;
            Trajectory::waypoints(&points, speed)
                .map_err(|e| c.fail("trajectory.points_m", format!("{points:?}"), &e.to_string()))?
        }
    })
}

fn planner(p: &Section<'_>, area_m: [f64; 4]) -> Result<PlannerParams, ConfigError> {
    Ok(PlannerParams {
        enabled: p.bool("enabled")?,
        resolution_m: p.f64("resolution_m")?,
        clearance_m: p.f64("clearance_m")?,
        cone_fraction: p.f64("cone_fraction")?,
        speed_m_s: p.f64("speed_m_s")?,
        accel_m_s2: p.f64("accel_m_s2")?,
        cusp_cost_m: p.f64("cusp_cost_m")?,
        cusp_dwell_s: p.f64("cusp_dwell_s")?,
        stall_s: p.f64("stall_s")?,
        off_reference_m: p.f64("off_reference_m")?,
        adopt_after_ticks: p.int("adopt_after_ticks")?,
        area_m,
    })
}

fn realtime(r: &Section<'_>) -> Result<RealtimeParams, ConfigError> {
    let ns = |key: &str, unit: f64| -> Result<u64, ConfigError> { Ok((r.f64(key)? * unit) as u64) };
    Ok(RealtimeParams {
        stale_state_ns: ns("stale_state_ms", 1e6)?,
        stale_command_ns: ns("stale_command_ms", 1e6)?,
        deadline_miss_ns: ns("deadline_miss_us", 1e3)?,
        compute_budget_ns: ns("compute_budget_us", 1e3)?,
        failsafe_after_misses: r.int("failsafe_after_misses")?,
        health_period_ns: (1e9 / r.f64("health_hz")?) as u64,
        sched_fifo_priority: r.int("sched_fifo_priority")?,
        cpu: r.opt_int_as("cpu")?,
        mlockall: r.bool("mlockall")?,
        state_triggered: r.str("trigger")? == "state",
        spin_ns: ns("spin_us", 1e3)?,
        spin_late_ns: ns("spin_late_us", 1e3)?,
    })
}
