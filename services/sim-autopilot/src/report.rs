//! What a sim-autopilot run counted, written as JSON for `gecko hil`.

use std::path::Path;

use gecko_mavlink::codec::RxCounters;
use hdrhistogram::Histogram;

use crate::AutopilotError;

/// Latency percentiles \[us\].
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize)]
pub struct Percentiles {
    /// Samples.
    pub n: u64,
    /// Median.
    pub p50: f64,
    /// 99th percentile.
    pub p99: f64,
    /// 99.9th percentile.
    pub p999: f64,
    /// Largest.
    pub max: f64,
}

impl Percentiles {
    /// The percentiles of a histogram of nanoseconds.
    pub fn of(h: &Histogram<u64>) -> Self {
        if h.is_empty() {
            return Percentiles::default();
        }
        let us = |v: u64| v as f64 / 1000.0;
        Percentiles {
            n: h.len(),
            p50: us(h.value_at_quantile(0.5)),
            p99: us(h.value_at_quantile(0.99)),
            p999: us(h.value_at_quantile(0.999)),
            max: us(h.max()),
        }
    }
}

/// What the sim-autopilot counted; written as JSON with `--report`.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize)]
pub struct AutopilotReport {
    /// Plant steps.
    pub steps: u64,
    /// Steps under the offboard-loss hold.
    pub hold_steps: u64,
    /// Transitions into the offboard-loss failsafe.
    pub offboard_loss_events: u64,
    /// When each failsafe began, and how long after the last valid command \[ms\].
    pub offboard_loss_detect_ms: Vec<f64>,
    /// Valid #139 or #82 received.
    pub commands: u64,
    /// Of `commands`, the #82 (body-rate set-points, followed by the rate loop).
    pub rate_commands: u64,
    /// #139 or #82 refused: out of range, not finite, other group or target, a #82 whose
    /// type_mask does not ignore the attitude (or ignores a rate or the thrust), or answering
    /// a step this autopilot has not reached (another run's).
    pub commands_rejected: u64,
    /// #139 not followed because the state it answers was older than `[realtime]
    /// stale_command_ms` when it would have been applied (a link or router that delays the
    /// round trip): the hold took over.
    pub commands_late: u64,
    /// COMMAND_LONG (and COMMAND_INT) for this autopilot, answered (COMMAND_ACK) on either link.
    pub command_longs: u64,
    /// Of those, answered with another result than ACCEPTED.
    pub commands_refused: u64,
    /// PARAM_SET taken.
    pub params_set: u64,
    /// PARAM_SET refused (unknown name, not REAL32, not finite or out of range).
    pub params_refused: u64,
    /// STATUSTEXT sent (failsafes, refusals, arming).
    pub statustexts_sent: u64,
    /// STATUSTEXT not sent: more than one a second.
    pub statustexts_suppressed: u64,
    /// Answers or stream messages that found an update's outbox full.
    pub outbox_dropped: u64,
    /// Armed at the end.
    pub armed: bool,
    /// In OFFBOARD at the end.
    pub offboard: bool,
    /// MAVLink 1 frames taken (signing off), on either link.
    pub v1_frames: u64,
    /// MAVLink 1 frames refused because the offboard link is signed.
    pub v1_refused: u64,
    /// Frames taken from the ground-station stream.
    pub gcs_frames: u64,
    /// Ground-station frames refused because the autopilot signs and they were not signed
    /// with its key (unsigned, MAVLink 1, another key, replays).
    pub gcs_refused: u64,
    /// State updates sent (pairs of #31 and #32).
    pub states_sent: u64,
    /// Frames that could not be sent (the link's buffer was full).
    pub send_dropped: u64,
    /// From a state's send to the receipt of the first command answering it.
    pub mavlink_state_to_command_us: Percentiles,
    /// The receive path's counters.
    pub frames_ok: u64,
    /// See [`RxCounters`].
    pub crc_errors: u64,
    /// See [`RxCounters`].
    pub unknown_ids: u64,
    /// See [`RxCounters`].
    pub seq_lost: u64,
    /// See [`RxCounters`].
    pub signature_failures: u64,
    /// See [`RxCounters`]: signed with the key but not newer than the stream's last.
    pub replays: u64,
    /// See [`RxCounters`].
    pub truncated: u64,
    /// Frames refused by the peer gate: not the configured bridge, our own identity
    /// reflected, unsigned with signing on, or from another address than the bridge's.
    pub peer_refused: u64,
    /// Times the bridge's address was pinned or changed (the first pin counts).
    pub peer_address_changes: u64,
    /// The drone left the wall.
    pub detached: bool,
    /// Stopped by SIGTERM/SIGINT before the scenario's end.
    pub interrupted: bool,
}

impl AutopilotReport {
    /// Copies the receive path's counters (bad flags and undecodable payloads count as CRC
    /// errors: frames that arrived damaged).
    pub fn take_counters(&mut self, c: &RxCounters) {
        self.frames_ok = c.frames_ok;
        self.crc_errors = c.crc_errors + c.bad_flags + c.decode_errors;
        self.unknown_ids = c.unknown_ids;
        self.seq_lost = c.seq_lost;
        self.signature_failures = c.signature_failures;
        self.replays = c.replays;
        self.truncated = c.truncated;
        self.v1_frames += c.v1_frames;
        self.v1_refused += c.v1_refused;
    }

    /// Writes the report as JSON.
    pub fn write(&self, path: &Path) -> Result<(), AutopilotError> {
        let err = |reason: String| AutopilotError::Report {
            path: path.display().to_string(),
            reason,
        };
        let text = serde_json::to_string_pretty(self).map_err(|e| err(e.to_string()))?;
        std::fs::write(path, text + "\n").map_err(|e| err(e.to_string()))
    }
}
