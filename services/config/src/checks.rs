//! Keys that only make sense together, checked together.
//!
//! A range (in the schema's tables) bounds one key; a [`Pair`] bounds one key by others: a
//! watchdog shorter than the period of the stream it watches fires on every late sample, a
//! compute budget above the tick period flags nothing. Each pair says its rule once; the
//! loader runs it and docs/config.md lists it.

use crate::read::Checker;
use crate::{ConfigError, Scenario};

/// A rule over several keys.
pub struct Pair {
    /// The keys; the first is the one an error names as wrong.
    pub keys: &'static [&'static str],
    /// The rule, naming every key.
    pub rule: &'static str,
    /// Given the scenario and `controller.rate_hz`: the first key's value and the limit the
    /// others set it (in the first key's unit), if the rule is broken.
    check: fn(&Scenario, f64) -> Option<(f64, f64)>,
}

/// `n` periods of a stream at `rate_hz` \[ms\].
fn periods_ms(n: f64, rate_hz: f64) -> f64 {
    n * 1e3 / rate_hz
}

fn ms(ns: u64) -> f64 {
    ns as f64 / 1e6
}

/// `Some((value, limit))` if the rule is `broken`.
fn broken(broken: bool, value: f64, limit: f64) -> Option<(f64, f64)> {
    broken.then_some((value, limit))
}

/// The rate of the state the controller sees \[Hz\]: the MAVLink state stream in HIL and on the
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
        check: |s, _| {
            let (k, st) = (s.plant.mu_kinetic, s.plant.mu_static);
            broken(k > st, k, st)
        },
    },
    Pair {
        keys: &["limits.thrust_max_n", "limits.thrust_min_n"],
        rule: "limits.thrust_max_n > limits.thrust_min_n",
        check: |s, _| {
            let l = &s.controller.limits;
            broken(
                l.thrust_max_n <= l.thrust_min_n,
                l.thrust_max_n,
                l.thrust_min_n,
            )
        },
    },
    Pair {
        keys: &["planner.speed_m_s", "filter.joint.max_speed_m_s"],
        rule: "planner.speed_m_s <= filter.joint.max_speed_m_s: with faster legs the filter \
               would brake every one",
        check: |s, _| {
            let (p, f) = (
                s.controller.planner.speed_m_s,
                s.controller.filter.max_speed_m_s,
            );
            broken(p > f, p, f)
        },
    },
    Pair {
        keys: &[
            "realtime.stale_state_ms",
            "controller.rate_hz",
            "mavlink.state_rate_hz",
        ],
        rule: "realtime.stale_state_ms >= 2 periods of the state (mavlink.state_rate_hz with a \
               [mavlink] table, else controller.rate_hz): a shorter watchdog sends the \
               controller to its failsafe between two fresh states",
        check: |s, rate| {
            let limit = periods_ms(2.0, state_rate_hz(s, rate));
            let v = ms(s.realtime.stale_state_ns);
            broken(v < limit, v, limit)
        },
    },
    Pair {
        keys: &["realtime.stale_command_ms", "controller.rate_hz"],
        rule: "realtime.stale_command_ms >= 2 controller periods (controller.rate_hz): a shorter \
               watchdog holds the plant between two fresh commands",
        check: |s, rate| {
            let limit = periods_ms(2.0, rate);
            let v = ms(s.realtime.stale_command_ns);
            broken(v < limit, v, limit)
        },
    },
    Pair {
        keys: &["realtime.compute_budget_us", "controller.rate_hz"],
        rule: "realtime.compute_budget_us <= 1 controller period (controller.rate_hz): a tick \
               that computes longer misses the next one, and a budget above it flags nothing",
        check: |s, rate| {
            let limit = 1e6 / rate;
            let v = s.realtime.compute_budget_ns as f64 / 1e3;
            broken(v > limit, v, limit)
        },
    },
    Pair {
        keys: &["mavlink.command_rate_hz", "controller.rate_hz"],
        rule: "mavlink.command_rate_hz <= controller.rate_hz: the bridge has no more commands \
               to send",
        check: |s, rate| {
            let m = s.mavlink.as_ref()?;
            broken(m.command_rate_hz > rate, m.command_rate_hz, rate)
        },
    },
    Pair {
        keys: &["mavlink.state_rate_hz", "controller.rate_hz"],
        rule: "mavlink.state_rate_hz <= controller.rate_hz: the controller would not see the \
               extra states",
        check: |s, rate| {
            let m = s.mavlink.as_ref()?;
            broken(m.state_rate_hz > rate, m.state_rate_hz, rate)
        },
    },
    Pair {
        keys: &["mavlink.command_timeout_ms", "mavlink.command_rate_hz"],
        rule: "mavlink.command_timeout_ms >= 2 command periods (mavlink.command_rate_hz): the \
               bridge would send its hold between two fresh commands",
        check: |s, _| {
            let m = s.mavlink.as_ref()?;
            let limit = periods_ms(2.0, m.command_rate_hz);
            let v = ms(m.command_timeout_ns);
            broken(v < limit, v, limit)
        },
    },
    Pair {
        keys: &[
            "mavlink.offboard_loss_timeout_ms",
            "mavlink.command_rate_hz",
        ],
        rule: "mavlink.offboard_loss_timeout_ms >= 2 command periods (mavlink.command_rate_hz): \
               the sim-autopilot would hold between two fresh commands",
        check: |s, _| {
            let m = s.mavlink.as_ref()?;
            let limit = periods_ms(2.0, m.command_rate_hz);
            let v = ms(m.offboard_loss_timeout_ns);
            broken(v < limit, v, limit)
        },
    },
    Pair {
        keys: &["mavlink.rate_loop_hz", "controller.rate_hz"],
        rule: "mavlink.rate_loop_hz divides controller.rate_hz (at most it): the sim-autopilot's \
               rate loop runs once every whole number of plant steps",
        check: |s, rate| {
            let m = s.mavlink.as_ref()?;
            let v = m.rate_loop.rate_hz;
            let every = rate / v;
            let whole = every.round();
            let limit = rate / whole.max(1.0);
            broken(whole < 1.0 || (every - whole).abs() > 1e-9, v, limit)
        },
    },
    Pair {
        keys: &["mavlink.rate_horizon_ms", "mavlink.rate_loop_hz"],
        rule: "mavlink.rate_horizon_ms >= 1 rate-loop period (mavlink.rate_loop_hz): a rate loop \
               stiff enough to reach the set-point within less than one of its own periods \
               overshoots it",
        check: |s, _| {
            let m = s.mavlink.as_ref()?;
            let limit = periods_ms(1.0, m.rate_loop.rate_hz);
            let v = m
                .rate_horizon_s
                .iter()
                .fold(f64::INFINITY, |a, &b| a.min(b))
                * 1e3;
            broken(v < limit - 1e-9, v, limit)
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
