//! The sim-autopilot's parameters, as MAVLink's parameter protocol serves them
//! (PARAM_REQUEST_LIST, PARAM_REQUEST_READ, PARAM_SET, answered with PARAM_VALUE).
//!
//! The table is [`SPECS`], one row a parameter: its name (at most 16 characters, as on the
//! wire), unit, range and meaning. Every value is a REAL32 (so PX4's bytewise and C-cast
//! encodings agree). A value comes from the row's default or the config (see
//! [`Params::new`]), and changes only through [`Params::set`], which refuses what is not
//! finite or outside the row's range. A new parameter is one more row and one more index
//! constant; the node reads values by index. The rate loop's gains carry PX4's names.

use gecko_config::mavlink::{MavlinkParams, RateLoopParams};

/// One parameter.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ParamSpec {
    /// Its MAVLink name (at most 16 bytes).
    pub name: &'static str,
    /// The unit of its value.
    pub unit: &'static str,
    /// The smallest value it takes.
    pub min: f32,
    /// The largest value it takes.
    pub max: f32,
    /// Its value unless the config says otherwise.
    pub default: f32,
    /// What it does.
    pub meaning: &'static str,
}

/// Offboard-loss timeout (PX4's own name and unit): no valid set-point this long in OFFBOARD
/// -> HOLD. Its default is `mavlink.offboard_loss_timeout_ms`.
pub const COM_OF_LOSS_T: usize = 0;
/// ATTITUDE (#30) on the ground-station stream.
pub const GCS_ATTITUDE_HZ: usize = 1;
/// LOCAL_POSITION_NED (#32) on the ground-station stream.
pub const GCS_POSITION_HZ: usize = 2;
/// SYS_STATUS (#1) on the ground-station stream.
pub const GCS_SYS_STATUS_HZ: usize = 3;
/// SYS_STATUS (#1) on the offboard link.
pub const OFFBOARD_SYS_STATUS_HZ: usize = 4;
/// ATTITUDE (#30) on the offboard link.
pub const OFFBOARD_ATTITUDE_HZ: usize = 5;

/// The rate loop's gains for #82 (PX4's names), each three rows: roll, pitch, yaw. Their
/// defaults are `mavlink.rate_p`, `rate_i`, `rate_d`, `rate_ff` and `rate_i_limit`.
pub const RATE_P: usize = 6;
/// I, roll/pitch/yaw.
pub const RATE_I: usize = 9;
/// D, roll/pitch/yaw.
pub const RATE_D: usize = 12;
/// Feed-forward, roll/pitch/yaw.
pub const RATE_FF: usize = 15;
/// The integrator limits, roll/pitch/yaw.
pub const RATE_I_LIMIT: usize = 18;

/// A gain of the rate loop: normalised torque per unit of its input.
const fn gain(name: &'static str, unit: &'static str, meaning: &'static str) -> ParamSpec {
    ParamSpec {
        name,
        unit,
        min: 0.0,
        max: 100.0,
        default: 0.0,
        meaning,
    }
}

/// The most a ground-station stream is sent at \[Hz\]: tens of Hz, as PX4's "normal" mode on
/// 14550, far below the offboard link's 1 kHz.
pub const GCS_MAX_HZ: f32 = 50.0;

/// The parameter table (index = position; the constants above name them).
pub const SPECS: &[ParamSpec] = &[
    ParamSpec {
        name: "COM_OF_LOSS_T",
        unit: "s",
        min: 0.002,
        max: 60.0,
        default: 0.1,
        meaning: "No valid set-point this long in OFFBOARD -> HOLD (PX4's offboard-loss failsafe)",
    },
    ParamSpec {
        name: "GK_GCS_ATT_HZ",
        unit: "Hz",
        min: 0.0,
        max: GCS_MAX_HZ,
        default: 25.0,
        meaning: "ATTITUDE on the ground-station stream (0: off)",
    },
    ParamSpec {
        name: "GK_GCS_POS_HZ",
        unit: "Hz",
        min: 0.0,
        max: GCS_MAX_HZ,
        default: 10.0,
        meaning: "LOCAL_POSITION_NED on the ground-station stream (0: off)",
    },
    ParamSpec {
        name: "GK_GCS_SYS_HZ",
        unit: "Hz",
        min: 0.0,
        max: 10.0,
        default: 1.0,
        meaning: "SYS_STATUS on the ground-station stream (0: off)",
    },
    ParamSpec {
        name: "GK_OB_SYS_HZ",
        unit: "Hz",
        min: 0.0,
        max: 10.0,
        default: 1.0,
        meaning: "SYS_STATUS on the offboard link (0: off)",
    },
    ParamSpec {
        name: "GK_OB_ATT_HZ",
        unit: "Hz",
        min: 0.0,
        max: 250.0,
        default: 0.0,
        meaning: "ATTITUDE on the offboard link beside the state pair (0: off)",
    },
    gain(
        "MC_ROLLRATE_P",
        "1/(rad/s)",
        "Rate loop (#82): P of the roll rate",
    ),
    gain(
        "MC_PITCHRATE_P",
        "1/(rad/s)",
        "Rate loop (#82): P of the pitch rate",
    ),
    gain(
        "MC_YAWRATE_P",
        "1/(rad/s)",
        "Rate loop (#82): P of the yaw rate",
    ),
    gain(
        "MC_ROLLRATE_I",
        "1/rad",
        "Rate loop (#82): I of the roll rate",
    ),
    gain(
        "MC_PITCHRATE_I",
        "1/rad",
        "Rate loop (#82): I of the pitch rate",
    ),
    gain(
        "MC_YAWRATE_I",
        "1/rad",
        "Rate loop (#82): I of the yaw rate",
    ),
    gain(
        "MC_ROLLRATE_D",
        "1/(rad/s^2)",
        "Rate loop (#82): D of the roll rate (measured)",
    ),
    gain(
        "MC_PITCHRATE_D",
        "1/(rad/s^2)",
        "Rate loop (#82): D of the pitch rate (measured)",
    ),
    gain(
        "MC_YAWRATE_D",
        "1/(rad/s^2)",
        "Rate loop (#82): D of the yaw rate (measured)",
    ),
    gain(
        "MC_ROLLRATE_FF",
        "1/(rad/s)",
        "Rate loop (#82): feed-forward of the roll rate",
    ),
    gain(
        "MC_PITCHRATE_FF",
        "1/(rad/s)",
        "Rate loop (#82): feed-forward of the pitch rate",
    ),
    gain(
        "MC_YAWRATE_FF",
        "1/(rad/s)",
        "Rate loop (#82): feed-forward of the yaw rate",
    ),
    ParamSpec {
        max: 1.0,
        ..gain(
            "MC_RR_INT_LIM",
            "",
            "Rate loop (#82): roll integrator limit",
        )
    },
    ParamSpec {
        max: 1.0,
        ..gain(
            "MC_PR_INT_LIM",
            "",
            "Rate loop (#82): pitch integrator limit",
        )
    },
    ParamSpec {
        max: 1.0,
        ..gain("MC_YR_INT_LIM", "", "Rate loop (#82): yaw integrator limit")
    },
];

/// The number of parameters (PARAM_VALUE's `param_count`).
pub const COUNT: usize = SPECS.len();

/// Why a PARAM_SET was refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ParamError {
    /// No parameter of that name.
    #[error("unknown parameter {0:?}")]
    Unknown(String),
    /// Not sent as a REAL32 (every parameter here is one).
    #[error("{0} refused: its type is REAL32")]
    NotReal32(String),
    /// The value is not finite or outside the range.
    #[error("{name} = {value} refused: must be within {min}..={max} {unit}")]
    OutOfRange {
        /// The parameter.
        name: &'static str,
        /// The value asked for.
        value: f32,
        /// Its smallest value.
        min: f32,
        /// Its largest value.
        max: f32,
        /// Its unit.
        unit: &'static str,
    },
}

/// The values now.
#[derive(Debug, Clone, PartialEq)]
pub struct Params {
    values: [f32; COUNT],
    /// Per-parameter lower bounds above the table's (COM_OF_LOSS_T: two command periods,
    /// the config's own rule).
    floor: [f32; COUNT],
}

impl Params {
    /// The table's defaults, with COM_OF_LOSS_T from `mavlink.offboard_loss_timeout_ms` and
    /// at least two command periods (as the config checks it).
    pub fn new(m: &MavlinkParams) -> Self {
        let mut values: [f32; COUNT] = std::array::from_fn(|i| SPECS[i].default);
        let mut floor: [f32; COUNT] = std::array::from_fn(|i| SPECS[i].min);
        values[COM_OF_LOSS_T] = (m.offboard_loss_timeout_ns as f64 * 1e-9) as f32;
        floor[COM_OF_LOSS_T] = floor[COM_OF_LOSS_T].max((2.0 / m.command_rate_hz) as f32);
        let r = &m.rate_loop;
        for (first, gains) in [
            (RATE_P, r.p),
            (RATE_I, r.i),
            (RATE_D, r.d),
            (RATE_FF, r.ff),
            (RATE_I_LIMIT, r.i_limit),
        ] {
            for (axis, g) in gains.iter().enumerate() {
                values[first + axis] = *g as f32;
            }
        }
        Params { values, floor }
    }

    /// Whether parameter `i` is a gain of the rate loop.
    pub fn is_rate_gain(i: usize) -> bool {
        (RATE_P..RATE_I_LIMIT + 3).contains(&i)
    }

    /// The rate loop of `base` (its rate) with the gains as they are now.
    pub fn rate_loop(&self, base: &RateLoopParams) -> RateLoopParams {
        let axes = |first: usize| std::array::from_fn(|a| f64::from(self.values[first + a]));
        RateLoopParams {
            rate_hz: base.rate_hz,
            p: axes(RATE_P),
            i: axes(RATE_I),
            d: axes(RATE_D),
            ff: axes(RATE_FF),
            i_limit: axes(RATE_I_LIMIT),
        }
    }

    /// The value of parameter `i` (one of the index constants).
    pub fn get(&self, i: usize) -> f32 {
        self.values[i]
    }

    /// The index of the parameter called `name`.
    pub fn index_of(name: &str) -> Option<usize> {
        SPECS.iter().position(|s| s.name == name)
    }

    /// Sets `name` to `value` if it is finite and within its range; returns its index.
    pub fn set(&mut self, name: &str, value: f32) -> Result<usize, ParamError> {
        let i = Self::index_of(name).ok_or_else(|| ParamError::Unknown(name.to_string()))?;
        self.set_index(i, value)
    }

    /// Sets parameter `i` to `value` if it is finite and within its range.
    pub fn set_index(&mut self, i: usize, value: f32) -> Result<usize, ParamError> {
        let s = &SPECS[i];
        let min = self.floor[i];
        if !value.is_finite() || value < min || value > s.max {
            return Err(ParamError::OutOfRange {
                name: s.name,
                value,
                min,
                max: s.max,
                unit: s.unit,
            });
        }
        self.values[i] = value;
        Ok(i)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn mavlink() -> MavlinkParams {
        let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../../configs/hil-udp.toml");
        let s = gecko_config::Scenario::from_file(path).unwrap_or_else(|e| panic!("{e}"));
        s.mavlink.unwrap_or_else(|| panic!("no [mavlink]"))
    }

    #[test]
    fn names_fit_mavlink_and_are_unique_and_defaults_are_in_range() {
        for (i, s) in SPECS.iter().enumerate() {
            assert!(
                !s.name.is_empty() && s.name.len() <= 16 && s.name.is_ascii(),
                "{s:?}"
            );
            assert_eq!(Params::index_of(s.name), Some(i), "{} twice", s.name);
            assert!(s.min <= s.default && s.default <= s.max, "{s:?}");
        }
    }

    #[test]
    fn the_offboard_loss_timeout_comes_from_the_config() {
        let p = Params::new(&mavlink());
        assert!((p.get(COM_OF_LOSS_T) - 0.1).abs() < 1e-6);
    }

    #[test]
    fn the_rate_gains_come_from_the_config_and_a_set_changes_the_loop() {
        let m = mavlink();
        let mut p = Params::new(&m);
        let close = |a: [f64; 3], b: [f64; 3]| a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-6);
        let now = p.rate_loop(&m.rate_loop);
        assert!(close(now.p, m.rate_loop.p) && close(now.i, m.rate_loop.i));
        assert!(close(now.d, m.rate_loop.d) && close(now.ff, m.rate_loop.ff));
        assert!(close(now.i_limit, m.rate_loop.i_limit));
        assert_eq!(p.set("MC_PITCHRATE_P", 0.5), Ok(RATE_P + 1));
        assert!(Params::is_rate_gain(RATE_P + 1) && !Params::is_rate_gain(COM_OF_LOSS_T));
        assert!((p.rate_loop(&m.rate_loop).p[1] - 0.5).abs() < 1e-9);
        assert!(p.set("MC_YR_INT_LIM", 1.5).is_err());
        assert!(p.set("MC_ROLLRATE_D", -0.1).is_err());
        assert_eq!(SPECS[RATE_I_LIMIT + 2].name, "MC_YR_INT_LIM");
    }

    #[test]
    fn set_takes_values_in_range_and_refuses_the_others_unchanged() {
        let mut p = Params::new(&mavlink());
        assert_eq!(p.set("GK_GCS_ATT_HZ", 40.0), Ok(GCS_ATTITUDE_HZ));
        assert_eq!(p.get(GCS_ATTITUDE_HZ), 40.0);
        for bad in [f32::NAN, f32::INFINITY, -1.0, GCS_MAX_HZ + 1.0] {
            assert!(matches!(
                p.set("GK_GCS_ATT_HZ", bad),
                Err(ParamError::OutOfRange { .. })
            ));
            assert_eq!(p.get(GCS_ATTITUDE_HZ), 40.0);
        }
        // Below two command periods (2 ms at 1 kHz) the autopilot would hold between commands.
        let e = p.set("COM_OF_LOSS_T", 0.0015).unwrap_err();
        assert_eq!(
            e.to_string(),
            "COM_OF_LOSS_T = 0.0015 refused: must be within 0.002..=60 s"
        );
        assert_eq!(
            p.set("NO_SUCH", 1.0),
            Err(ParamError::Unknown("NO_SUCH".into()))
        );
    }
}
