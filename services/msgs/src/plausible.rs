//! Whether a state sample from outside can be believed: finite, physical, inside the wall's
//! working area, and a state that could follow the last accepted one (an innovation gate).
//! Pure: the receiver's clock comes in as an argument. The bridge checks each state as it
//! turns the autopilot's messages into a sample, and the controller checks each sample it
//! takes from shared memory, each against its own last accepted one.

use crate::StateSample;

/// Limits a state sample must respect to be used.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StateLimits {
    /// |p'| above this is not physical, and the position cannot move faster [m/s].
    pub max_speed_m_s: f64,
    /// The heading cannot turn faster than this [rad/s].
    pub max_rate_rad_s: f64,
    /// The sample time may advance by at most this per seq step, or by at most this more
    /// than the receive stamps (`stamp_ns`) advanced \[s\] (the stale-state limit: a link
    /// that delivers states further apart is stale anyway).
    pub max_step_s: f64,
    /// A sample time more than this ahead of the receiver's clock is refused \[ns\].
    pub max_future_ns: u64,
    /// The wall's working area \[y_min, y_max, z_min, z_max\] \[m\].
    pub area_m: [f64; 4],
}

/// Slack of the innovation gates, for rounding on the link (MAVLink carries f32) \[m\], \[rad\].
const GATE_SLACK: f64 = 0.01;

/// Why a state sample was refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StateRejection {
    /// A value is NaN or infinite.
    NotFinite,
    /// A heading, pitch or speed no drone on a wall has.
    NotPhysical,
    /// Stamped later than the receiver's clock allows.
    StampedInTheFuture,
    /// Its seq is not above the last accepted one of its publisher.
    SeqNotIncreasing,
    /// Its sample time is before the last accepted one (and not a new pass from 0).
    TimeWentBack,
    /// Its sample time is further ahead than both the seqs between and the receive stamps
    /// between allow.
    TimeJumped,
    /// Its position is further from the last accepted one than the speed limit allows in
    /// the time between (an innovation gate).
    PositionJumped,
    /// Its heading turned further than the rate limit allows in the time between.
    HeadingJumped,
    /// Its position is outside the wall's working area (`wall.area_m`).
    OutsideArea,
}

impl StateRejection {
    /// How many reasons there are.
    pub const COUNT: usize = 9;

    /// Every reason, in the order in which receivers count them.
    pub const ALL: [StateRejection; Self::COUNT] = [
        StateRejection::NotFinite,
        StateRejection::NotPhysical,
        StateRejection::StampedInTheFuture,
        StateRejection::SeqNotIncreasing,
        StateRejection::TimeWentBack,
        StateRejection::TimeJumped,
        StateRejection::PositionJumped,
        StateRejection::HeadingJumped,
        StateRejection::OutsideArea,
    ];

    /// For reports (a JSON key).
    pub fn key(self) -> &'static str {
        match self {
            StateRejection::NotFinite => "not_finite",
            StateRejection::NotPhysical => "not_physical",
            StateRejection::StampedInTheFuture => "stamped_in_the_future",
            StateRejection::SeqNotIncreasing => "seq_not_increasing",
            StateRejection::TimeWentBack => "time_went_back",
            StateRejection::TimeJumped => "time_jumped",
            StateRejection::PositionJumped => "position_jumped",
            StateRejection::HeadingJumped => "heading_jumped",
            StateRejection::OutsideArea => "outside_area",
        }
    }

    /// For logs.
    pub fn name(self) -> &'static str {
        match self {
            StateRejection::NotFinite => "not finite",
            StateRejection::NotPhysical => "not physical",
            StateRejection::StampedInTheFuture => "stamped in the future",
            StateRejection::SeqNotIncreasing => "seq not increasing",
            StateRejection::TimeWentBack => "time went back",
            StateRejection::TimeJumped => "time jumped",
            StateRejection::PositionJumped => "position jumped",
            StateRejection::HeadingJumped => "heading jumped",
            StateRejection::OutsideArea => "outside the wall's working area",
        }
    }
}

/// Checks a state sample from outside: finite, physical, inside the wall's working area, not
/// stamped in the future, and,
/// against `prev` (the last accepted sample of the same publisher), a state that could
/// follow it: seq increasing, sample time going forward no faster than its seqs allow,
/// position and heading within what the speed and rate limits allow in that time. A sample
/// time back to a new pass through the scenario (a looping plant) is accepted, and the caller
/// restarts the law: back at exactly 0, or as far past 0 as the samples missed since `prev`
/// could have taken it (a receiver descheduled at the pass's start sees its first sample
/// only later). (A stamp far in the past is caught by the staleness watchdog.)
pub fn check(
    s: &StateSample,
    prev: Option<&StateSample>,
    limits: &StateLimits,
    now_ns: u64,
) -> Result<(), StateRejection> {
    let values = [
        s.y,
        s.z,
        s.y_dot,
        s.z_dot,
        s.beta,
        s.gamma,
        s.beta_dot,
        s.gamma_dot,
        s.sim_time_s,
    ];
    if !values.iter().all(|v| v.is_finite()) {
        return Err(StateRejection::NotFinite);
    }
    if s.beta.abs() > std::f64::consts::PI
        || s.gamma.abs() >= std::f64::consts::FRAC_PI_2
        || s.y_dot.hypot(s.z_dot) > limits.max_speed_m_s
    {
        return Err(StateRejection::NotPhysical);
    }
    let [y_min, y_max, z_min, z_max] = limits.area_m;
    if !((y_min..=y_max).contains(&s.y) && (z_min..=z_max).contains(&s.z)) {
        return Err(StateRejection::OutsideArea);
    }
    if s.stamp_ns > now_ns.saturating_add(limits.max_future_ns) {
        return Err(StateRejection::StampedInTheFuture);
    }
    let Some(p) = prev else {
        return Ok(());
    };
    if s.seq <= p.seq {
        return Err(StateRejection::SeqNotIncreasing);
    }
    let dt = s.sim_time_s - p.sim_time_s;
    let stamped_s = s.stamp_ns.saturating_sub(p.stamp_ns) as f64 * 1e-9;
    if dt < 0.0 {
        // The new pass started at 0 with one of the samples from p.seq + 1 on.
        let missed = (s.seq - p.seq - 1) as f64 * limits.max_step_s;
        return if s.sim_time_s >= 0.0 && s.sim_time_s <= missed.max(stamped_s) {
            Ok(())
        } else {
            Err(StateRejection::TimeWentBack)
        };
    }
    if dt > (s.seq - p.seq) as f64 * limits.max_step_s && dt > stamped_s + limits.max_step_s {
        return Err(StateRejection::TimeJumped);
    }
    if (s.y - p.y).hypot(s.z - p.z) > limits.max_speed_m_s * dt + GATE_SLACK {
        return Err(StateRejection::PositionJumped);
    }
    let turn = (s.beta - p.beta + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU)
        - std::f64::consts::PI;
    if turn.abs() > limits.max_rate_rad_s * dt + GATE_SLACK {
        return Err(StateRejection::HeadingJumped);
    }
    Ok(())
}
