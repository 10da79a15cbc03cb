//! gecko's configs: the TOML schema of a scenario, its units, and its validation.
//!
//! The schema is data: one table per section ([`sections`], and [`mavlink::MAVLINK`]) gives
//! each key's type, unit, default, range and meaning. The loader takes defaults and ranges
//! from it, `gecko check-config --explain` prints it beside a file's values ([`explain`]), and
//! docs/config.md is generated from it ([`markdown`]).
//!
//! A file may `extends = "base.toml"` and list only what differs ([`extends`]). It is read
//! strictly (unknown keys are errors), every number is checked for range and finiteness,
//! keys that only work together are checked together (`checks.rs`), and every error names
//! the file and the key. Units are in the key names (`mass_kg`, `gamma_d_deg`); degrees
//! become radians once, here.
//!
//! ```
//! let s = gecko_config::Scenario::from_file("../../configs/paper.toml").unwrap();
//! assert_eq!(s.controller.obstacles.len(), 1);
//! // no-obstacle.toml extends paper.toml with `obstacles = []`.
//! let n = gecko_config::Scenario::from_file("../../configs/no-obstacle.toml").unwrap();
//! assert!(n.controller.obstacles.is_empty());
//! assert_eq!(n.controller.gains, s.controller.gains);
//! ```

use std::path::{Path, PathBuf};

mod build;
mod checks;
mod explain;
pub mod extends;
pub mod map;
pub mod mavlink;
mod read;
pub mod schema;
pub mod sections;

pub use checks::{Pair, PAIRS};
pub use explain::{explain, markdown};
pub use mavlink::{LinkAddress, MavlinkParams, OutputMode, RateLoopParams};
pub use schema::{KeySpec, SectionSpec};

use gecko_control::ControllerParams;
use gecko_plant::{PlantParams, PlantState};

/// Real-time settings of the processes: watchdog thresholds and scheduling.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RealtimeParams {
    /// The controller goes to its failsafe when the newest state is older than this \[ns\].
    pub stale_state_ns: u64,
    /// The plant holds when the newest command is older than this \[ns\].
    pub stale_command_ns: u64,
    /// A tick that starts later than this after its deadline is a deadline miss \[ns\].
    pub deadline_miss_ns: u64,
    /// A tick whose compute takes longer than this is over budget \[ns\].
    pub compute_budget_ns: u64,
    /// After this many consecutive deadline misses the controller goes to its failsafe.
    pub failsafe_after_misses: u32,
    /// Health publication period \[ns\].
    pub health_period_ns: u64,
    /// SCHED_FIFO priority (1-99), or 0 for the default scheduler.
    pub sched_fifo_priority: u8,
    /// Pin the loop's thread to this CPU.
    pub cpu: Option<usize>,
    /// Lock all memory (mlockall) before the loop.
    pub mlockall: bool,
    /// The controller ticks on each new state (true) or on its own clock (false).
    pub state_triggered: bool,
    /// Poll without sleeping from this long before an expected input until this long after
    /// it \[ns\] (0: never).
    pub spin_ns: u64,
    /// When the expected input is late, go on polling without sleeping until this long after
    /// it was expected \[ns\] (at least `spin_ns`; with `spin_ns` 0, never).
    pub spin_late_ns: u64,
}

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
        /// What is wrong; it names the key (and the line, for TOML syntax).
        message: String,
    },
    /// A value outside its range, or two keys that do not work together.
    #[error("{file}: `{key}` = {value}: {reason}")]
    Invalid {
        /// The file.
        file: PathBuf,
        /// The dotted key, e.g. `model.mass_kg`.
        key: String,
        /// The value as written.
        value: String,
        /// What it must be (for a pair of keys, it names the other key).
        reason: String,
    },
    /// The file's `extends` names a base that cannot be read.
    #[error("{file}: `extends`: cannot read {base}: {source}")]
    Base {
        /// The extending file.
        file: PathBuf,
        /// The base it names, resolved against its directory.
        base: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// The obstacle map named by `obstacles_file` is missing, unreadable, too large, not a
    /// regular file, or has a bad row (the reason names its line).
    #[error("{file}: `obstacles_file` {map}: {reason}")]
    Map {
        /// The config that names the map.
        file: PathBuf,
        /// The map, resolved against the directory of the config that names it.
        map: PathBuf,
        /// What is wrong.
        reason: String,
    },
    /// A chain of `extends` that comes back to a file already in it.
    #[error("{file}: `extends` cycle: {chain}")]
    Cycle {
        /// The file being loaded.
        file: PathBuf,
        /// The files of the chain, `a.toml -> b.toml -> a.toml`.
        chain: String,
    },
    /// A bug: the loader asked for a key its schema does not list.
    #[error("gecko-config: `{0}` is not in the schema")]
    Schema(String),
}

/// When a simulated run counts as diverged.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DivergenceLimits {
    /// |V| or |s| above this [m/s].
    pub max_speed_m_s: f64,
    /// |beta'| or |gamma'| above this [rad/s].
    pub max_rate_rad_s: f64,
    /// |p| above this \[m\].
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
    /// Simulated duration \[s\]: the target's end point at this time is the goal.
    pub duration_s: f64,
    /// A run that has not reached the goal by `duration_s` goes on until it does, or until
    /// this factor times `duration_s` (`sim.goal_time_factor`, >= 1).
    pub goal_time_factor: f64,
    /// Within this of the goal it counts as reached \[m\] (`sim.goal_tolerance_m`).
    pub goal_tolerance_m: f64,
    /// Divergence detection.
    pub divergence: DivergenceLimits,
    /// The wall's working area \[y_min, y_max, z_min, z_max\] \[m\] (`wall.area_m`).
    pub wall_area_m: [f64; 4],
    /// Things that are allowed but wrong (e.g. barrier gains that are not Hurwitz).
    pub warnings: Vec<String>,
    /// Real-time settings of the processes.
    pub realtime: RealtimeParams,
    /// The MAVLink link (bridge and sim-autopilot), if the file has a `[mavlink]` table.
    pub mavlink: Option<MavlinkParams>,
}

impl Scenario {
    /// The goal's time on the trajectory's clock \[s\]: `sim.duration_s` less the start-up
    /// press (the target at this time is the goal).
    pub fn goal_time_s(&self) -> f64 {
        (self.duration_s - self.controller.startup_press_s).max(0.0)
    }

    /// What a state sample of this scenario may do ([`gecko_msgs::plausible`]): move and turn
    /// no faster than the divergence limits, advance by at most the stale-state time, stay in
    /// the wall's working area, and be stamped at most 1 ms ahead of the receiver's clock (a
    /// receiver that stamps the samples itself allows 0).
    pub fn state_limits(&self) -> gecko_msgs::plausible::StateLimits {
        gecko_msgs::plausible::StateLimits {
            max_speed_m_s: self.divergence.max_speed_m_s,
            max_rate_rad_s: self.divergence.max_rate_rad_s,
            max_step_s: self.realtime.stale_state_ns as f64 * 1e-9,
            max_future_ns: 1_000_000,
            area_m: self.wall_area_m,
        }
    }
}

impl Scenario {
    /// Reads and validates a scenario file (and the files it extends).
    pub fn from_file(path: impl AsRef<Path>) -> Result<Self, ConfigError> {
        let path = path.as_ref();
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
            file: path.to_path_buf(),
            source,
        })?;
        Self::from_toml(&text, path)
    }

    /// Parses and validates TOML text; `file` is used in the errors, and an `extends` in the
    /// text is resolved against its directory.
    pub fn from_toml(text: &str, file: &Path) -> Result<Self, ConfigError> {
        let merged = extends::load(text, file)?;
        build::scenario(&merged, file)
    }
}
