//! The ranges a sweep draws its scenarios from (`configs/sweep-ranges.toml` is the default and
//! documents each key). Parsed strictly: unknown keys are errors, every number is checked, and
//! every error names the file and the key.

use std::path::Path;

use serde::{Deserialize, Serialize};

/// The default ranges, compiled in from `configs/sweep-ranges.toml`.
pub const DEFAULT_RANGES_TOML: &str = include_str!("../../../configs/sweep-ranges.toml");

/// The name the default ranges go by in errors and in `sweep.json`.
pub const DEFAULT_RANGES_NAME: &str = "configs/sweep-ranges.toml (built in)";

/// Why ranges were refused: the config loader's error type (file, key, value, reason).
pub type RangesError = gecko_config::ConfigError;

/// Everything a sweep draws, as `[lo, hi]` pairs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Ranges {
    /// Simulated time per scenario \[s\].
    pub duration_s: f64,
    /// Obstacles.
    pub obstacles: ObstacleRanges,
    /// Friction.
    pub wall: WallRanges,
    /// Controller settings that vary.
    pub controller: ControllerRanges,
    /// The target.
    pub target: TargetRanges,
    /// The start.
    pub initial: InitialRanges,
    /// How outcomes are classified.
    pub classify: ClassifyParams,
}

/// Obstacle count, size and placement.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ObstacleRanges {
    /// Obstacles per scenario.
    pub count: [u32; 2],
    /// Radius \[m\].
    pub radius_m: [f64; 2],
    /// Probability of a centre on the target's final point.
    pub goal_probability: f64,
    /// Probability of a centre straight ahead of the start.
    pub ahead_probability: f64,
    /// Probability of a centre on the target's path.
    pub on_path_probability: f64,
    /// Start to the edge of a straight-ahead obstacle \[m\].
    pub ahead_gap_m: [f64; 2],
    /// Fraction of the target's run time at which an on-path centre is met.
    pub on_path_time: [f64; 2],
    /// Free placement, centre y \[m\].
    pub region_y_m: [f64; 2],
    /// Free placement, centre z \[m\].
    pub region_z_m: [f64; 2],
    /// The least gap between the start and an obstacle's edge \[m\].
    pub start_clearance_m: f64,
}

/// Friction.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WallRanges {
    /// Static friction coefficient.
    pub mu: [f64; 2],
    /// mu_k / mu.
    pub mu_kinetic_ratio: [f64; 2],
}

/// Controller settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ControllerRanges {
    /// Desired pitch \[deg\].
    pub gamma_d_deg: [f64; 2],
}

/// Target shapes and their parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TargetRanges {
    /// Weight of the paper's shape.
    pub paper_weight: f64,
    /// Weight of straight lines.
    pub line_weight: f64,
    /// Weight of waypoint paths.
    pub waypoints_weight: f64,
    /// Speed [m/s] (climb rate, line speed, or peak speed).
    pub speed_m_s: [f64; 2],
    /// The paper's A \[m\].
    pub paper_amplitude_m: [f64; 2],
    /// The paper's w [deg/s].
    pub paper_omega_deg_s: [f64; 2],
    /// The paper's switch time \[s\].
    pub paper_switch_s: [f64; 2],
    /// Line direction, as a heading \[deg\].
    pub line_angle_deg: [f64; 2],
    /// Waypoints after the start.
    pub waypoint_count: [u32; 2],
    /// Segment length \[m\].
    pub waypoint_step_m: [f64; 2],
    /// Segment direction, as a heading \[deg\].
    pub waypoint_angle_deg: [f64; 2],
}

/// Initial heading and pitch.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct InitialRanges {
    /// Initial heading \[deg\].
    pub heading_deg: [f64; 2],
    /// Initial pitch \[deg\].
    pub pitch_deg: [f64; 2],
    /// Tries at a start that grips before the heading falls back to 0.
    pub max_draws: u32,
}

/// Classification settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ClassifyParams {
    /// Within this of the goal at the end of a run the goal counts as reached \[m\]: every
    /// scenario's `sim.goal_tolerance_m` (the base config's is overridden).
    pub goal_tolerance_m: f64,
}

struct Check<'a> {
    file: &'a Path,
}

impl Check<'_> {
    fn fail(&self, key: &str, value: impl std::fmt::Debug, reason: &str) -> RangesError {
        RangesError::Invalid {
            file: self.file.to_path_buf(),
            key: key.to_string(),
            value: format!("{value:?}"),
            reason: reason.to_string(),
        }
    }

    /// A finite `[lo, hi]` with lo <= hi, inside [min, max].
    fn range(&self, key: &str, r: [f64; 2], min: f64, max: f64) -> Result<(), RangesError> {
        let [lo, hi] = r;
        if !(lo.is_finite() && hi.is_finite()) {
            return Err(self.fail(key, r, "both ends must be finite numbers"));
        }
        if lo > hi {
            return Err(self.fail(key, r, "must be [lo, hi] with lo <= hi"));
        }
        if lo < min || hi > max {
            return Err(self.fail(key, r, &format!("must lie within [{min}, {max}]")));
        }
        Ok(())
    }

    fn int_range(&self, key: &str, r: [u32; 2], min: u32, max: u32) -> Result<(), RangesError> {
        if r[0] > r[1] {
            return Err(self.fail(key, r, "must be [lo, hi] with lo <= hi"));
        }
        if r[0] < min || r[1] > max {
            return Err(self.fail(key, r, &format!("must lie within [{min}, {max}]")));
        }
        Ok(())
    }

    fn value(&self, key: &str, v: f64, min: f64, max: f64) -> Result<(), RangesError> {
        if v.is_finite() && v >= min && v <= max {
            Ok(())
        } else {
            Err(self.fail(key, v, &format!("must be a number in [{min}, {max}]")))
        }
    }
}

impl Ranges {
    /// The built-in defaults (`configs/sweep-ranges.toml`).
    pub fn defaults() -> Result<Self, RangesError> {
        Self::from_toml(DEFAULT_RANGES_TOML, Path::new(DEFAULT_RANGES_NAME))
    }

    /// Reads and validates a ranges file.
    pub fn from_file(path: impl AsRef<Path>) -> Result<Self, RangesError> {
        let path = path.as_ref();
        let text = std::fs::read_to_string(path).map_err(|source| RangesError::Read {
            file: path.to_path_buf(),
            source,
        })?;
        Self::from_toml(&text, path)
    }

    /// Parses and validates TOML text; `file` is used in the errors.
    pub fn from_toml(text: &str, file: &Path) -> Result<Self, RangesError> {
        let r: Ranges = toml::from_str(text).map_err(|e| RangesError::Parse {
            file: file.to_path_buf(),
            message: e.to_string().trim_end().replace('\n', " | "),
        })?;
        r.validate(file)?;
        Ok(r)
    }

    fn validate(&self, file: &Path) -> Result<(), RangesError> {
        let c = Check { file };
        let inf = f64::INFINITY;
        if !(self.duration_s.is_finite() && self.duration_s > 0.0) {
            return Err(c.fail("duration_s", self.duration_s, "must be > 0"));
        }
        let o = &self.obstacles;
        c.int_range("obstacles.count", o.count, 0, 16)?;
        c.range("obstacles.radius_m", o.radius_m, 1e-3, inf)?;
        c.value("obstacles.goal_probability", o.goal_probability, 0.0, 1.0)?;
        c.value("obstacles.ahead_probability", o.ahead_probability, 0.0, 1.0)?;
        c.value(
            "obstacles.on_path_probability",
            o.on_path_probability,
            0.0,
            1.0,
        )?;
        let total = o.goal_probability + o.ahead_probability + o.on_path_probability;
        if total > 1.0 + 1e-12 {
            return Err(c.fail(
                "obstacles.on_path_probability",
                o.on_path_probability,
                &format!(
                    "goal_probability + ahead_probability + on_path_probability = {total} must be <= 1"
                ),
            ));
        }
        c.range("obstacles.ahead_gap_m", o.ahead_gap_m, 0.0, inf)?;
        c.range("obstacles.on_path_time", o.on_path_time, 0.0, 1.0)?;
        c.range("obstacles.region_y_m", o.region_y_m, -inf, inf)?;
        c.range("obstacles.region_z_m", o.region_z_m, -inf, inf)?;
        c.value("obstacles.start_clearance_m", o.start_clearance_m, 0.0, inf)?;
        if o.ahead_gap_m[0] < o.start_clearance_m {
            return Err(c.fail(
                "obstacles.ahead_gap_m",
                o.ahead_gap_m,
                "its lower end must be >= obstacles.start_clearance_m",
            ));
        }
        c.range("wall.mu", self.wall.mu, 1e-3, 10.0)?;
        c.range(
            "wall.mu_kinetic_ratio",
            self.wall.mu_kinetic_ratio,
            0.0,
            1.0,
        )?;
        c.range(
            "controller.gamma_d_deg",
            self.controller.gamma_d_deg,
            1e-3,
            89.0,
        )?;
        let t = &self.target;
        c.value("target.paper_weight", t.paper_weight, 0.0, inf)?;
        c.value("target.line_weight", t.line_weight, 0.0, inf)?;
        c.value("target.waypoints_weight", t.waypoints_weight, 0.0, inf)?;
        if t.paper_weight + t.line_weight + t.waypoints_weight <= 0.0 {
            return Err(c.fail(
                "target.paper_weight",
                t.paper_weight,
                "at least one of target.paper_weight, line_weight, waypoints_weight must be > 0",
            ));
        }
        c.range("target.speed_m_s", t.speed_m_s, 1e-3, inf)?;
        c.range("target.paper_amplitude_m", t.paper_amplitude_m, -inf, inf)?;
        c.range("target.paper_omega_deg_s", t.paper_omega_deg_s, 1e-3, inf)?;
        c.range("target.paper_switch_s", t.paper_switch_s, 0.0, inf)?;
        c.range("target.line_angle_deg", t.line_angle_deg, -360.0, 360.0)?;
        let most = (gecko_control::trajectory::MAX_WAYPOINTS - 1) as u32;
        c.int_range("target.waypoint_count", t.waypoint_count, 1, most)?;
        c.range("target.waypoint_step_m", t.waypoint_step_m, 1e-3, inf)?;
        c.range(
            "target.waypoint_angle_deg",
            t.waypoint_angle_deg,
            -360.0,
            360.0,
        )?;
        let i = &self.initial;
        c.range("initial.heading_deg", i.heading_deg, -89.0, 89.0)?;
        c.range("initial.pitch_deg", i.pitch_deg, 0.0, 89.0)?;
        if i.max_draws == 0 {
            return Err(c.fail("initial.max_draws", 0, "must be >= 1"));
        }
        c.value(
            "classify.goal_tolerance_m",
            self.classify.goal_tolerance_m,
            1e-9,
            inf,
        )?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_shipped_defaults_load() {
        let r = Ranges::defaults().unwrap();
        assert_eq!(r.obstacles.count, [1, 4]);
        assert!(r.duration_s > 0.0);
    }

    fn with(replace: &str, by: &str) -> String {
        assert!(DEFAULT_RANGES_TOML.contains(replace), "{replace}");
        DEFAULT_RANGES_TOML.replacen(replace, by, 1)
    }

    fn error_of(text: &str) -> String {
        match Ranges::from_toml(text, Path::new("r.toml")) {
            Ok(_) => panic!("accepted"),
            Err(e) => e.to_string(),
        }
    }

    #[test]
    fn bad_ranges_name_their_key() {
        let e = error_of(&with("mu = [0.35, 0.9]", "mu = [0.9, 0.35]"));
        assert!(e.contains("`wall.mu`") && e.contains("lo <= hi"), "{e}");
        let e = error_of(&with("count = [1, 4]", "count = [1, 40]"));
        assert!(e.contains("`obstacles.count`"), "{e}");
        let e = error_of(&with("[wall]", "[wall]\nmu_static = 0.5"));
        assert!(e.contains("mu_static") && e.contains("r.toml"), "{e}");
        let e = error_of(&with("goal_probability = 0.05", "goal_probability = 0.6"));
        assert!(e.contains("must be <= 1"), "{e}");
        let e = error_of(&with("duration_s = 20.0", "duration_s = -1.0"));
        assert!(e.contains("`duration_s`"), "{e}");
        let e = error_of(&with("radius_m = [0.15, 0.6]", "radius_m = [0.15, nan]"));
        assert!(
            e.contains("`obstacles.radius_m`") && e.contains("finite"),
            "{e}"
        );
    }
}
