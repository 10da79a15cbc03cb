//! Keys that only make sense together, checked together.
//!
//! A range (in the schema's tables) bounds one key; a [`Pair`] bounds one key by others: a
//! watchdog shorter than the period of the stream it watches fires on every late sample, a
//! compute budget above the tick period flags nothing. Each pair says its rule once; the
//! loader runs it and docs/config.md lists it.

use crate::schema::Checker;
use crate::{ConfigError, Scenario};

/// A rule over several keys.
pub struct Pair {
    /// The keys; the first is the one an error names as wrong.
    pub keys: &'static [&'static str],
    /// The rule, naming every key.
    pub rule: &'static str,
    /// Given the scenario and `controller.rate_hz`: `Some((value of the first key, what the
    /// others make its limit))` if the rule is broken.
    check: fn(&Scenario, f64) -> Option<(f64, String)>,
}

/// Periods of a rate [ms].
fn periods_ms(n: f64, rate_hz: f64) -> f64 {
    n * 1e3 / rate_hz
}

fn ms(ns: u64) -> f64 {
    ns as f64 / 1e6
}

/// The rate of the state the controller sees [Hz]: the MAVLink state stream in HIL and on the
/// drone, the plant's tick (the controller's rate) otherwise.
fn state_rate_hz(s: &Scenario, rate_hz: f64) -> f64 {
    match &s.mavlink {
        Some(m) => m.state_rate_hz,
        None => rate_hz,
    }
}

/// Every rule, in the order they are checked.
pub const PAIRS: &[Pair] = &[
    Pair {
        keys: &["wall.mu_kinetic", "wall.mu_static"],
        rule: "wall.mu_kinetic <= wall.mu_static",
        check: |s, _rate| {
            (s.plant.mu_kinetic > s.plant.mu_static)
                .then(|| (s.plant.mu_kinetic, format!("wall.mu_static = {}", s.plant.mu_static)))
        },
    },
    Pair {
        keys: &["limits.thrust_max_n", "limits.thrust_min_n"],
        rule: "limits.thrust_max_n > limits.thrust_min_n",
        check: |s, _rate| {
            let l = &s.controller.limits;
            (l.thrust_max_n <= l.thrust_min_n)
                .then(|| (l.thrust_max_n, format!("limits.thrust_min_n = {}", l.thrust_min_n)))
        },
    },
    Pair {
        keys: &["planner.speed_m_s", "filter.joint.max_speed_m_s"],
        rule: "planner.speed_m_s <= filter.joint.max_speed_m_s: faster legs, and the filter brakes every one",
        check: |s, _rate| {
            let (p, f) = (s.controller.planner.speed_m_s, s.controller.filter.max_speed_m_s);
            (p > f).then(|| (p, format!("filter.joint.max_speed_m_s = {f}")))
        },
    },
    Pair {
        keys: &["realtime.stale_state_ms", "controller.rate_hz", "mavlink.state_rate_hz"],
        rule: "realtime.stale_state_ms >= 2 periods of the state (mavlink.state_rate_hz with a \
               [mavlink] table, else controller.rate_hz): a shorter watchdog sends the \
               controller to its failsafe between two fresh states",
        check: |s, rate| {
            let state_rate = state_rate_hz(s, rate);
            let limit = periods_ms(2.0, state_rate);
            let key = if s.mavlink.is_some() { "mavlink.state_rate_hz" } else { "controller.rate_hz" };
            (ms(s.realtime.stale_state_ns) < limit).then(|| {
                (ms(s.realtime.stale_state_ns), format!("{limit} ms at {key} = {}", state_rate))
            })
        },
    },
    Pair {
        keys: &["realtime.stale_command_ms", "controller.rate_hz"],
        rule: "realtime.stale_command_ms >= 2 controller periods (controller.rate_hz): a shorter \
               watchdog holds the plant between two fresh commands",
        check: |s, rate| {
            let limit = periods_ms(2.0, rate);
            (ms(s.realtime.stale_command_ns) < limit).then(|| {
                (ms(s.realtime.stale_command_ns), format!("{limit} ms at controller.rate_hz = {}", rate))
            })
        },
    },
    Pair {
        keys: &["realtime.compute_budget_us", "controller.rate_hz"],
        rule: "realtime.compute_budget_us <= 1 controller period (controller.rate_hz): a tick \
               that computes longer misses the next one, and a budget above it flags nothing",
        check: |s, rate| {
            let limit = 1e6 / rate;
            let budget = s.realtime.compute_budget_ns as f64 / 1e3;
            (budget > limit)
                .then(|| (budget, format!("{limit} us at controller.rate_hz = {}", rate)))
        },
    },
    Pair {
        keys: &["mavlink.command_rate_hz", "controller.rate_hz"],
        rule: "mavlink.command_rate_hz <= controller.rate_hz: the bridge has no more commands to send",
        check: |s, rate| {
            let m = s.mavlink.as_ref()?;
            (m.command_rate_hz > rate)
                .then(|| (m.command_rate_hz, format!("controller.rate_hz = {}", rate)))
        },
    },
    Pair {
        keys: &["mavlink.state_rate_hz", "controller.rate_hz"],
        rule: "mavlink.state_rate_hz <= controller.rate_hz: the controller would not see the extra states",
        check: |s, rate| {
            let m = s.mavlink.as_ref()?;
            (m.state_rate_hz > rate)
                .then(|| (m.state_rate_hz, format!("controller.rate_hz = {}", rate)))
        },
    },
    Pair {
        keys: &["mavlink.command_timeout_ms", "mavlink.command_rate_hz"],
        rule: "mavlink.command_timeout_ms >= 2 command periods (mavlink.command_rate_hz): the \
               bridge would send its hold between two fresh commands",
        check: |s, _rate| {
            let m = s.mavlink.as_ref()?;
            let limit = periods_ms(2.0, m.command_rate_hz);
            (ms(m.command_timeout_ns) < limit).then(|| {
                (ms(m.command_timeout_ns), format!("{limit} ms at mavlink.command_rate_hz = {}", m.command_rate_hz))
            })
        },
    },
    Pair {
        keys: &["mavlink.offboard_loss_timeout_ms", "mavlink.command_rate_hz"],
        rule: "mavlink.offboard_loss_timeout_ms >= 2 command periods (mavlink.command_rate_hz): \
               the sim-autopilot would hold between two fresh commands",
        check: |s, _rate| {
            let m = s.mavlink.as_ref()?;
            let limit = periods_ms(2.0, m.command_rate_hz);
            (ms(m.offboard_loss_timeout_ns) < limit).then(|| {
                (ms(m.offboard_loss_timeout_ns), format!("{limit} ms at mavlink.command_rate_hz = {}", m.command_rate_hz))
            })
        },
    },
];

/// Runs every [`Pair`]; the first broken one is the error, naming its first key and the rule.
pub(crate) fn together(c: &Checker<'_>, s: &Scenario, rate_hz: f64) -> Result<(), ConfigError> {
    for p in PAIRS {
        if let Some((value, limit)) = (p.check)(s, rate_hz) {
            return Err(c.fail(
                p.keys[0],
                value,
                &format!("must satisfy {} (the limit here: {limit})", p.rule),
            ));
        }
    }
    Ok(())
}
