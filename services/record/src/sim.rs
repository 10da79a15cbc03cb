//! `gecko sim`'s recording: the trace's rows as the messages the processes would have sent,
//! on the simulated clock (tick k at k dt).

use std::path::Path;

use gecko_control::Command;
use gecko_msgs::{CommandSample, TruthSample};
use gecko_sim::TraceRow;

use crate::writer::{topics, McapWriter};
use crate::RecordError;

/// The command message of tick `k` (seq k + 1, answering state k), as the controller node
/// builds it (no lateness, no failsafe in a simulation).
pub fn command_sample(k: u64, stamp_ns: u64, c: &Command) -> CommandSample {
    gecko_controller::command_sample(k + 1, (k, stamp_ns), c, 0, false)
}

/// Writes `path` from a simulated run's trace: per row one `/state`, one `/command` and one
/// `/truth` message, all logged at the row's tick time. Returns the number of messages.
pub fn write_sim(
    path: &Path,
    rows: &[TraceRow],
    dt_s: f64,
    scenario: &str,
) -> Result<u64, RecordError> {
    let mut w = McapWriter::create(path)?;
    w.metadata(
        "gecko",
        &[
            ("source", "gecko sim"),
            ("scenario", scenario),
            ("clock", "simulated: tick k is logged at k dt"),
        ],
    )?;
    let dt_ns = (dt_s * 1e9).round() as u64;
    for (k, r) in rows.iter().enumerate() {
        let k = k as u64;
        let t_ns = k * dt_ns;
        let state = gecko_plant::rig::state_sample(k, r.t, &r.state, t_ns);
        w.write(topics::STATE, t_ns, &state)?;
        w.write(topics::COMMAND, t_ns, &command_sample(k, t_ns, &r.cmd))?;
        let truth = TruthSample {
            seq: k,
            command_seq: k + 1,
            command_received_ns: 0,
            thrust_n: r.cmd.thrust_n,
            torque_nm: r.cmd.torque_nm,
            lambda1: r.truth.lambda1,
            lambda2: r.truth.lambda2,
            h_slip: r.truth.h_slip,
            h_obst: r.h_obst,
            slide_distance_m: r.truth.slide_distance_m,
            slide_speed_m_s: r.state.slide_speed,
            slipping: u8::from(r.truth.slipping),
            detached: u8::from(r.truth.detached),
            holding: 0,
            _pad: [0; 5],
        };
        w.write(topics::TRUTH, t_ns, &truth)?;
    }
    let n = w.messages();
    w.finish()?;
    Ok(n)
}
