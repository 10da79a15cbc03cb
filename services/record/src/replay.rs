//! Replay: a recorded state stream fed through the controller node (the one the controller
//! process runs, lockstep: each state answered once), its commands compared with the
//! recorded ones. A regression check for a new controller build or config.
//!
//! States are fed in the order of the file with the clock at their own stamp, so the node
//! sees what the recorded controller saw when the recording is a lockstep one (`gecko sim`,
//! `gecko run --lockstep`): the same build and config then answer bit for bit the same. A
//! real-time recording replays too, but its controller ticked on its own clock and may have
//! skipped or repeated states, which shows as differences.

use std::collections::HashMap;

use serde::Serialize;

use gecko_config::Scenario;
use gecko_controller::{ControllerInputs, ControllerNode};
use gecko_msgs::{CommandSample, StateSample};
use gecko_runtime::executor::{Clocking, Node, Step, Tick};
use gecko_runtime::Received;

use crate::RecordError;

/// The numbers of a command that are compared, by name.
pub const FIELDS: [&str; 14] = [
    "thrust_n",
    "torque_nm[0]",
    "torque_nm[1]",
    "torque_nm[2]",
    "tau_beta",
    "tau_gamma",
    "accel",
    "nominal[0]",
    "nominal[1]",
    "nominal[2]",
    "slack",
    "reference_m[0]",
    "reference_m[1]",
    "h_slip",
];

fn values(c: &CommandSample) -> [f64; 14] {
    [
        c.thrust_n,
        c.torque_nm[0],
        c.torque_nm[1],
        c.torque_nm[2],
        c.tau_beta,
        c.tau_gamma,
        c.accel,
        c.nominal[0],
        c.nominal[1],
        c.nominal[2],
        c.slack,
        c.reference_m[0],
        c.reference_m[1],
        c.h_slip,
    ]
}

/// |a - b|, 0 when both are the same non-finite value, +inf when only one is finite.
fn diff(a: f64, b: f64) -> f64 {
    if a.is_finite() && b.is_finite() {
        (a - b).abs()
    } else if a.to_bits() == b.to_bits() || (a.is_nan() && b.is_nan()) {
        0.0
    } else {
        f64::INFINITY
    }
}

/// Where a replayed command first differed from the recorded one.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Difference {
    /// The replay's tick (0-based index of the state in the recording).
    pub tick: u64,
    /// The state's seq.
    pub state_seq: u64,
    /// The state's simulated time \[s\].
    pub sim_time_s: f64,
    /// The field that differed most (or `filter_status` / `flags`).
    pub field: String,
    /// The recorded value.
    pub recorded: f64,
    /// The replayed value.
    pub replayed: f64,
}

/// `replay.json`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ReplayReport {
    /// States fed to the controller (one update each).
    pub ticks: u64,
    /// Commands in the recording.
    pub commands_recorded: u64,
    /// Commands the replay made.
    pub commands_replayed: u64,
    /// Ticks with both a recorded and a replayed command for the same state: the ones compared.
    pub compared: u64,
    /// States the recording has no command for (the replay's command is not compared).
    pub unanswered_in_recording: u64,
    /// States the replayed controller did not answer (it rejected them) although the
    /// recording has a command for them.
    pub unanswered_in_replay: u64,
    /// The largest |recorded - replayed| over the compared ticks and [`FIELDS`] (units of
    /// each field: N, N m, rad/s^2, m/s^2, m; +inf, written as null, where only one is finite).
    pub max_command_diff: f64,
    /// The field of that largest difference (null: no difference).
    pub max_command_diff_field: Option<String>,
    /// A compared tick differs when a field differs by more than this, or its filter
    /// status or flags differ.
    pub tolerance: f64,
    /// The fields compared, besides `filter_status` and `flags` (compared exactly).
    pub fields: Vec<&'static str>,
    /// Compared ticks that differ.
    pub differing_ticks: u64,
    /// The first of them.
    pub first_difference: Option<Difference>,
    /// No compared tick differs, every recorded command was answered, and something was compared.
    pub identical: bool,
}

/// Feeds `states` through the controller of `scenario` and compares its commands with
/// `commands` (matched by the state seq they answer).
pub fn replay(
    scenario: &Scenario,
    states: &[StateSample],
    commands: &[CommandSample],
    tolerance: f64,
) -> Result<ReplayReport, RecordError> {
    let mut recorded: HashMap<u64, &CommandSample> = HashMap::with_capacity(commands.len());
    for c in commands {
        recorded.entry(c.state_seq).or_insert(c);
    }
    let mut node = ControllerNode::new(scenario, Clocking::Lockstep)
        .map_err(|e| RecordError::Controller(e.to_string()))?;
    let mut inbox = ControllerInputs::default();
    let mut r = ReplayReport {
        ticks: 0,
        commands_recorded: commands.len() as u64,
        commands_replayed: 0,
        compared: 0,
        unanswered_in_recording: 0,
        unanswered_in_replay: 0,
        max_command_diff: 0.0,
        max_command_diff_field: None,
        tolerance,
        fields: FIELDS.to_vec(),
        differing_ticks: 0,
        first_difference: None,
        identical: false,
    };
    for (k, s) in states.iter().enumerate() {
        inbox.push(Received {
            payload: *s,
            origin: 1,
            received_ns: s.stamp_ns,
        });
        let tick = Tick {
            now_ns: s.stamp_ns,
            lateness_ns: 0,
            triggered: true,
        };
        let step = node
            .update(tick, &mut inbox)
            .map_err(|e| RecordError::Controller(e.to_string()))?;
        r.ticks += 1;
        let replayed = match step {
            Step::Publish(o) | Step::Last(o) => o.command,
            Step::Wait => None,
        };
        r.commands_replayed += u64::from(replayed.is_some());
        let Some(rec) = recorded.get(&s.seq) else {
            r.unanswered_in_recording += 1;
            continue;
        };
        let Some(rep) = replayed else {
            r.unanswered_in_replay += 1;
            continue;
        };
        r.compared += 1;
        let (a, b) = (values(rec), values(&rep));
        let mut worst: Option<(usize, f64)> = None;
        for i in 0..FIELDS.len() {
            let d = diff(a[i], b[i]);
            if d > r.max_command_diff {
                r.max_command_diff = d;
                r.max_command_diff_field = Some(FIELDS[i].to_string());
            }
            if d > tolerance && worst.is_none_or(|(_, w)| d > w) {
                worst = Some((i, d));
            }
        }
        let difference = if let Some((i, _)) = worst {
            Some((FIELDS[i], a[i], b[i]))
        } else if rec.filter_status != rep.filter_status {
            Some((
                "filter_status",
                f64::from(rec.filter_status),
                f64::from(rep.filter_status),
            ))
        } else if rec.flags != rep.flags {
            Some(("flags", f64::from(rec.flags), f64::from(rep.flags)))
        } else {
            None
        };
        if let Some((field, recorded, replayed)) = difference {
            r.differing_ticks += 1;
            if r.first_difference.is_none() {
                r.first_difference = Some(Difference {
                    tick: k as u64,
                    state_seq: s.seq,
                    sim_time_s: s.sim_time_s,
                    field: field.to_string(),
                    recorded,
                    replayed,
                });
            }
        }
    }
    r.identical = r.compared > 0 && r.differing_ticks == 0 && r.unanswered_in_replay == 0;
    Ok(r)
}
