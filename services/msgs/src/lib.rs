//! gecko's wire types: the shared-memory contract between the processes.
//!
//! Every payload is `#[repr(C)]`, fixed size, without pointers, and carries its sequence
//! number and its sample time on CLOCK_MONOTONIC (nanoseconds, the same clock in every
//! process of the machine). Each has a `#[type_name]` so that every binary agrees on it.
//!
//! This crate is data only: no ports, no clock (those are gecko-runtime's), and the checks a
//! state sample from outside must pass before it is believed ([`plausible`]). It depends on
//! iceoryx2's derive macro and marker trait alone, so the physics and the tools that use
//! these types do not build iceoryx2.

pub mod plausible;

use iceoryx2_bb_derive_macros::ZeroCopySend;
use iceoryx2_bb_elementary_traits::zero_copy_send::ZeroCopySend;

/// The plant's (or the autopilot's) state: what the controller measures.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("gecko::StateSample")]
pub struct StateSample {
    /// Sequence number, +1 per plant step.
    pub seq: u64,
    /// Sample time on CLOCK_MONOTONIC \[ns\].
    pub stamp_ns: u64,
    /// The plant's simulated time of this state \[s\] (k dt; the trajectory's clock).
    pub sim_time_s: f64,
    /// y \[m\].
    pub y: f64,
    /// z \[m\].
    pub z: f64,
    /// dy/dt [m/s].
    pub y_dot: f64,
    /// dz/dt [m/s].
    pub z_dot: f64,
    /// beta \[rad\].
    pub beta: f64,
    /// gamma \[rad\].
    pub gamma: f64,
    /// d beta/dt [rad/s].
    pub beta_dot: f64,
    /// d gamma/dt [rad/s].
    pub gamma_dot: f64,
}

impl StateSample {
    /// The sample `seq` of the state `x` at `sim_time_s`, stamped `stamp_ns`.
    pub fn new(seq: u64, stamp_ns: u64, sim_time_s: f64, x: &gecko_control::WallState) -> Self {
        StateSample {
            seq,
            stamp_ns,
            sim_time_s,
            y: x.y,
            z: x.z,
            y_dot: x.y_dot,
            z_dot: x.z_dot,
            beta: x.beta,
            gamma: x.gamma,
            beta_dot: x.beta_dot,
            gamma_dot: x.gamma_dot,
        }
    }

    /// The state it carries (as the controller measures it).
    pub fn wall_state(&self) -> gecko_control::WallState {
        gecko_control::WallState {
            y: self.y,
            z: self.z,
            y_dot: self.y_dot,
            z_dot: self.z_dot,
            beta: self.beta,
            gamma: self.gamma,
            beta_dot: self.beta_dot,
            gamma_dot: self.gamma_dot,
        }
    }
}

/// Command flags.
pub mod command_flags {
    /// The controller's failsafe hold, not the controller's law.
    pub const FAILSAFE: u8 = 1;
    /// The start-up press is running.
    pub const PRESSING: u8 = 2;
    /// Thrust or torque clamped to the actuator limits.
    pub const SATURATED: u8 = 4;
}

/// One controller tick's answer.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("gecko::CommandSample")]
pub struct CommandSample {
    /// Sequence number, +1 per command.
    pub seq: u64,
    /// The seq of the state it answers.
    pub state_seq: u64,
    /// That state's sample time \[ns\].
    pub state_stamp_ns: u64,
    /// When this command was published \[ns\].
    pub publish_ns: u64,
    /// How late the tick that made it started, from its deadline \[ns\] (0 in lockstep).
    pub tick_lateness_ns: u64,
    /// f \[N\].
    pub thrust_n: f64,
    /// tau^b [N m].
    pub torque_nm: [f64; 3],
    /// The filtered virtual inputs [rad/s^2].
    pub tau_beta: f64,
    /// See `tau_beta`.
    pub tau_gamma: f64,
    /// The filtered acceleration along the heading [m/s^2].
    pub accel: f64,
    /// The nominal virtual inputs and acceleration.
    pub nominal: [f64; 3],
    /// The controller's belief of h_obst (nearest) [m^2] and h_slip \[N\].
    pub h_obst: f64,
    /// See `h_obst`.
    pub h_slip: f64,
    /// Joint QP slack.
    pub slack: f64,
    /// The point the tracking law followed [y, z] \[m\] (the target or the planner's reference).
    pub reference_m: [f64; 2],
    /// `gecko_control::FilterStatus` as u8.
    pub filter_status: u8,
    /// [`command_flags`].
    pub flags: u8,
    /// Padding.
    pub _pad: [u8; 6],
}

/// The plant's truth for one step: the safety figures come from here.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("gecko::TruthSample")]
pub struct TruthSample {
    /// The seq of the state at the start of the step.
    pub seq: u64,
    /// The seq of the command applied over the step (u64::MAX: the plant's own hold).
    pub command_seq: u64,
    /// When the plant first saw that command \[ns\] (0 if it was seen on an earlier step).
    pub command_received_ns: u64,
    /// The applied thrust \[N\] and body torque [N m].
    pub thrust_n: f64,
    /// See `thrust_n`.
    pub torque_nm: [f64; 3],
    /// lambda1 \[N\], lambda2 \[N\], mu lambda2 - |lambda1| \[N\].
    pub lambda1: f64,
    /// See `lambda1`.
    pub lambda2: f64,
    /// See `lambda1`.
    pub h_slip: f64,
    /// The true h_obst of the nearest obstacle [m^2].
    pub h_obst: f64,
    /// Total sideways slide \[m\].
    pub slide_distance_m: f64,
    /// The true sideways slide speed [m/s].
    pub slide_speed_m_s: f64,
    /// The wheels slid during the step (1) or not (0).
    pub slipping: u8,
    /// The drone left the wall.
    pub detached: u8,
    /// The plant applied its own hold (stale or missing command).
    pub holding: u8,
    /// Padding.
    pub _pad: [u8; 5],
}

/// Which process a health sample is from.
pub mod node_kind {
    /// The controller.
    pub const CONTROLLER: u8 = 1;
    /// The loopback plant.
    pub const PLANT: u8 = 2;
    /// The MAVLink bridge.
    pub const BRIDGE: u8 = 3;
    /// The simulated autopilot of a HIL run.
    pub const SIM_AUTOPILOT: u8 = 4;
}

/// A process's run state.
pub mod run_state {
    /// Opening its services.
    pub const STARTING: u8 = 0;
    /// Running normally.
    pub const RUNNING: u8 = 1;
    /// In its failsafe (controller: hold command; plant: holding on a stale command).
    pub const FAILSAFE: u8 = 2;
    /// Stopping.
    pub const STOPPING: u8 = 3;
}

/// Health of one process, published at 10 Hz.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("gecko::HealthSample")]
pub struct HealthSample {
    /// [`node_kind`].
    pub node: u8,
    /// [`run_state`].
    pub state: u8,
    /// Padding.
    pub _pad: [u8; 2],
    /// The process id.
    pub pid: u32,
    /// Sample time \[ns\].
    pub stamp_ns: u64,
    /// Loop iterations so far.
    pub ticks: u64,
    /// Ticks that started more than a period late (controller), steps late (plant).
    pub deadline_misses: u64,
    /// Ticks whose compute exceeded the budget.
    pub over_budget: u64,
    /// Times the input went stale (controller: state; plant: command).
    pub stale_events: u64,
    /// Ticks spent in failsafe / hold.
    pub failsafe_ticks: u64,
    /// Input samples rejected (non-finite, seq backwards, ...).
    pub rejected: u64,
    /// Worst tick lateness since start \[ns\].
    pub worst_lateness_ns: u64,
    /// Worst compute time since start \[ns\].
    pub worst_compute_ns: u64,
    /// Worst input age seen since start \[ns\].
    pub worst_input_age_ns: u64,
    /// The last seq published.
    pub last_seq: u64,
}

/// Link state of the MAVLink bridge.
pub mod link_state {
    /// No autopilot heartbeat yet.
    pub const WAITING: u8 = 0;
    /// Autopilot heartbeats arrive.
    pub const UP: u8 = 1;
    /// No autopilot heartbeat for the configured limit: the bridge withholds the state.
    pub const LOST: u8 = 2;
}

/// The MAVLink bridge's link health, published at 10 Hz on `<prefix>/link`.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("gecko::LinkSample")]
pub struct LinkSample {
    /// Sample time \[ns\].
    pub stamp_ns: u64,
    /// Frames received that passed CRC (and signature, when signing is on).
    pub frames_ok: u64,
    /// Frames whose CRC did not match.
    pub crc_errors: u64,
    /// Frames with a message id outside the dialect.
    pub unknown_ids: u64,
    /// Frames lost, from gaps in the sender's sequence numbers.
    pub seq_lost: u64,
    /// Frames refused by signing: unsigned, or not signed with the key.
    pub signature_failures: u64,
    /// Frames signed with the key but refused as not newer than the last accepted one of
    /// their stream, or than the bridge's start: replayed (or delayed past that).
    pub replays: u64,
    /// Frames that decoded but whose values were refused (not finite, out of range).
    pub rejected: u64,
    /// Commands sent to the autopilot.
    pub commands_sent: u64,
    /// Commands whose values had to be clamped to the actuator limits.
    pub clamped: u64,
    /// Holds sent by the bridge itself because the controller's command went stale.
    pub hold_sent: u64,
    /// Transitions into "command stale".
    pub command_stale_events: u64,
    /// When the newest "command stale" began \[ns\] (0: never).
    pub command_stale_since_ns: u64,
    /// Transitions into [`link_state::LOST`].
    pub link_lost_events: u64,
    /// State samples published.
    pub states_published: u64,
    /// Newest TIMESYNC round trip \[ns\] (0: none yet).
    pub timesync_rtt_ns: u64,
    /// Newest TIMESYNC clock offset, the autopilot's clock minus ours \[ns\].
    pub timesync_offset_ns: i64,
    /// Frames that passed CRC but not the peer checks: another system or component, our
    /// own identity reflected, unsigned with signing on, or from another address.
    pub peer_refused: u64,
    /// Times the peer's address was pinned or changed (the first pin counts).
    pub peer_address_changes: u64,
    /// Times the autopilot's clock (time_boot_ms) went back or leapt ahead: a reboot, a
    /// link event that holds until its next heartbeat; the state's time stays continuous.
    pub autopilot_clock_jumps: u64,
    /// States refused by the plausibility gate ([`plausible::check`]), by reason, in
    /// [`plausible::StateRejection::ALL`]'s order: they are not published.
    pub implausible_by: [u64; plausible::StateRejection::COUNT],
    /// Frames sent to the ground-station links (`mavlink.gcs_links`), each link counted.
    pub gcs_sent: u64,
    /// Frames a ground-station link refused (full buffer, udpin before a peer, I/O error):
    /// dropped, never waited for.
    pub gcs_dropped: u64,
    /// Autopilot frames not forwarded to the ground stations: over `mavlink.gcs_rate_hz`
    /// for their message id.
    pub gcs_throttled: u64,
    /// Frames received from the ground stations (decoded; dropped unless forwarded).
    pub gcs_received: u64,
    /// Of those, forwarded to the autopilot (`mavlink.gcs_forward_to_autopilot`).
    pub gcs_to_autopilot: u64,
    /// [`link_state`].
    pub link: u8,
    /// Heartbeats are being sent (the controller is alive and fresh).
    pub heartbeat_on: u8,
    /// Padding.
    pub _pad: [u8; 6],
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn payloads_have_fixed_sizes_without_implicit_padding() {
        // The sizes are the wire contract: a change here is a protocol change.
        assert_eq!(std::mem::size_of::<StateSample>(), 11 * 8);
        assert_eq!(std::mem::size_of::<CommandSample>(), 5 * 8 + 15 * 8 + 8);
        assert_eq!(std::mem::size_of::<TruthSample>(), 3 * 8 + 10 * 8 + 8);
        assert_eq!(std::mem::size_of::<HealthSample>(), 8 + 11 * 8);
        assert_eq!(std::mem::size_of::<LinkSample>(), 25 * 8 + 9 * 8 + 8);
    }
}
