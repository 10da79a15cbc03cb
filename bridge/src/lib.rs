//! gecko's MAVLink bridge: the controller's commands over iceoryx2 become
//! SET_ACTUATOR_CONTROL_TARGET (#139) frames to the autopilot (or, with
//! `mavlink.output = "attitude_target_rates"`, SET_ATTITUDE_TARGET (#82) body-rate set-points
//! for the autopilot's own rate loop, [`rates`]), and the autopilot's
//! ATTITUDE_QUATERNION (#31) and LOCAL_POSITION_NED (#32) become gecko's state sample.
//!
//! Inputs: `<prefix>/command` (newest sample) and the link. Outputs: `<prefix>/state` (one
//! sample per complete #31/#32 pair), #139 at `mavlink.command_rate_hz`, HEARTBEAT at 1 Hz,
//! TIMESYNC at 2 Hz, `<prefix>/link` and `<prefix>/health` at the health period. The link,
//! the framing, the frames and the messages are gecko-mavlink's (shared with
//! `gecko-sim-autopilot`, the far end of the link in HIL); this crate is the process.
//!
//! The bridge is event-driven, not periodic: the executor's state-triggered loop reads the
//! ports every 50 us ([`POLL_NS`]) (a datagram wakes it sooner: it waits in ppoll() on the
//! link), and without sleeping for `[realtime] spin_late_us` after a state went out until
//! its command came; an update runs as soon as anything arrived
//! (frames, commands), or 50 us after the last. A new command is sent at once (within the
//! command rate), and the node keeps its own clocks (the command slot without a new
//! command, the heartbeat, TIMESYNC, health). The
//! decisions are [`BridgeNode`]'s, with time injected; [`BridgePorts`] hold the I/O:
//! * **command stale** (none for `mavlink.command_timeout_ms`): the bridge sends the hold law
//!   of [`gecko_control::Controller::hold_command`] from the newest state, counts and logs it;
//! * **PX4's offboard start-up** ([`OffboardStart`]): with the controller's set-points
//!   streaming, MAV_CMD_DO_SET_MODE OFFBOARD and arm, again about once a second until the
//!   autopilot's HEARTBEAT says OFFBOARD and armed; after the autopilot left OFFBOARD on its
//!   own it is left in HOLD unless `mavlink.reengage_offboard`;
//! * **heartbeat**: sent at 1 Hz only while the controller's commands are fresh, so a hung
//!   controller is not hidden behind a healthy bridge;
//! * **link lost** (no autopilot HEARTBEAT for `mavlink.heartbeat_timeout_ms`, or an I/O
//!   error on the link): said on the health and link topics, and the bridge stops publishing
//!   state, so the controller's own stale-state watchdog puts it in its failsafe; state flows
//!   again with the next heartbeat; a failed link is reopened every second;
//! * **whose frames**: only the autopilot's (`mavlink.system_id`,
//!   `mavlink.autopilot_component_id`), signed when signing is on, never one that names the
//!   bridge itself (reflected), and on udpin only from the address the autopilot was first
//!   heard from, until it has been silent past `mavlink.heartbeat_timeout_ms`
//!   ([`gecko_mavlink::peer::PeerGate`]); the others are refused and counted
//!   (`peer_refused`, `peer_address_changes` on the link topic) before the node sees them.
//! * **ground stations** (`mavlink.gcs_links`, none by default): the autopilot's accepted
//!   frames forwarded at most `mavlink.gcs_rate_hz` per message id, and the bridge's own
//!   HEARTBEAT, SYS_STATUS, STATUSTEXT (one per event) and NAMED_VALUE_FLOAT as component 191
//!   (decisions in [`GcsReporter`] and [`ForwardLimiter`], I/O after the autopilot's frames);
//!   what a ground station sends is counted and dropped unless
//!   `mavlink.gcs_forward_to_autopilot`, and never reaches the peer gate (docs/hil.md).
//!
//! ```
//! use gecko_bridge::{BridgeInputs, BridgeNode};
//! use gecko_mavlink::{codec::Frame, frames::WallFrame, messages};
//! use gecko_runtime::executor::{Node, Step, Tick};
//!
//! let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../configs/hil-udp.toml");
//! let scenario = gecko_config::Scenario::from_file(path)?;
//! let mut node = BridgeNode::new(&scenario)?;
//! let autopilot = |message| Frame {
//!     header: mavlink::MavHeader { system_id: 1, component_id: 1, sequence: 0 },
//!     signed: false,
//!     message,
//! };
//! let wall = WallFrame::new(90f64.to_radians());
//! let (att, pos) = messages::state_messages(&wall, &Default::default(), 7);
//! let mut inputs = BridgeInputs { link_open: true, ..Default::default() };
//! for m in [messages::autopilot_heartbeat(false), att, pos] {
//!     inputs.frames.push(autopilot(m), 1_000);
//! }
//! let tick = Tick { now_ns: 1_000, ..Tick::default() };
//! let Ok(Step::Publish(out)) = node.update(tick, &mut inputs) else {
//!     panic!("the bridge always publishes");
//! };
//! // The heartbeat brought the link up: the pair is published, stamped on arrival.
//! assert_eq!(out.states.as_slice()[0].stamp_ns, 1_000);
//! assert!((out.states.as_slice()[0].sim_time_s - 0.007).abs() < 1e-12);
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

mod gcs;
mod gcs_link;
mod node;
mod ports;
pub mod rates;

pub use gcs::{
    ForwardLimiter, GcsOutputs, GcsReporter, GcsView, NamedValue, StatusText, SysStatus,
    GCS_STATUS_PERIOD_NS, GCS_TEXTS_PER_UPDATE, GCS_VALUES_PERIOD_NS,
};
pub use gcs_link::GcsCounters;
pub use node::offboard::{OffboardCounters, OffboardStart, Phase, Requests};
pub use node::{
    ActuatorCommand, Arrived, BridgeInputs, BridgeNode, BridgeOutputs, FrameInbox, TimesyncAnswer,
    TimesyncRequest, FRAMES_PER_UPDATE, HEARTBEAT_PERIOD_NS, STATES_PER_UPDATE, TIMESYNC_PERIOD_NS,
    UNSIGNED_WARNING_PERIOD_NS,
};
pub use ports::BridgePorts;

use gecko_config::Scenario;
use gecko_mavlink::{mavlink_params, SetupError, SigningSetup};
use gecko_msgs::LinkSample;
use gecko_runtime::executor::{self, Clocking, LoopFaults, Schedule};
use gecko_runtime::{now_ns, PortError};

/// How often the loop reads the link and the command topic, and updates the node \[ns\].
pub const POLL_NS: u64 = 50_000;

/// Why the bridge stopped with an error.
#[derive(Debug, thiserror::Error)]
pub enum BridgeError {
    /// No `[mavlink]` table, or an unusable signing key.
    #[error(transparent)]
    Setup(#[from] SetupError),
    /// The serial link cannot carry the configured rate.
    #[error("serial link {link}: {reason}")]
    Budget {
        /// The link.
        link: String,
        /// Why.
        reason: String,
    },
    /// The link could not be opened.
    #[error(transparent)]
    Link(#[from] gecko_mavlink::transport::LinkError),
    /// The link failed (while running the bridge closes and reopens it instead).
    #[error("link I/O: {0}")]
    Io(#[from] std::io::Error),
    /// A node, topic or port failed.
    #[error(transparent)]
    Port(#[from] PortError),
    /// The hold law could not be built.
    #[error(transparent)]
    Control(#[from] gecko_control::ControlError),
}

impl From<std::convert::Infallible> for BridgeError {
    fn from(never: std::convert::Infallible) -> Self {
        match never {}
    }
}

/// What the bridge counted.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct BridgeReport {
    /// The link topic's figures at the end.
    pub link: LinkSample,
    /// What PX4's offboard start-up sent and heard.
    pub offboard: OffboardCounters,
}

/// Checks what the bridge checks before it opens anything: the `[mavlink]` table, the
/// signing key file and the signing state file, and that a serial link can carry the
/// command rate. Returns the signing (`None`: `insecure_unsigned`).
pub fn preflight(scenario: &Scenario) -> Result<Option<SigningSetup>, BridgeError> {
    let m = mavlink_params(scenario)?;
    let signing = SigningSetup::load(m, "bridge")?;
    if let Some(baud) = m.bridge_link.baud() {
        // #82 with body rates is no longer on the wire than #139 (its zero thrust_body
        // extension is trimmed), so #139's budget covers both outputs.
        let bytes = gecko_mavlink::codec::actuator_frame_bytes(signing.is_some());
        gecko_mavlink::codec::check_serial_budget(
            baud,
            m.command_rate_hz,
            bytes,
            "SET_ACTUATOR_CONTROL_TARGET",
        )
        .map_err(|reason| BridgeError::Budget {
            link: m.bridge_link.to_string(),
            reason,
        })?;
    }
    Ok(signing)
}

/// Runs the bridge until SIGTERM/SIGINT.
pub fn run(scenario: &Scenario, prefix: &str) -> Result<BridgeReport, BridgeError> {
    let signing = preflight(scenario)?;
    let m = mavlink_params(scenario)?;
    let mut node = BridgeNode::new(scenario)?;
    let mut ports = BridgePorts::open(m, signing.as_ref(), prefix)?;
    let rt = scenario.realtime;
    let got = gecko_runtime::rt::apply(rt.sched_fifo_priority, rt.cpu, rt.mlockall);
    tracing::info!(
        prefix,
        link = %m.bridge_link,
        signing = signing.is_some(),
        command_rate_hz = m.command_rate_hz,
        policy = got.policy,
        "bridge running"
    );
    let schedule = Schedule {
        clocking: Clocking::Triggered,
        period_ns: POLL_NS,
        poll_ns: POLL_NS,
        spin_ns: rt.spin_ns,
        spin_late_ns: rt.spin_late_ns,
        idle_ns: 0,
    };
    let mut inputs = BridgeInputs::default();
    let ran = executor::run(
        &mut node,
        &mut ports,
        &mut inputs,
        schedule,
        LoopFaults::default(),
        now_ns,
    );
    // The signing timestamps are saved however the loop ended.
    ports.save_signing_state();
    ran?;
    let link = ports.with_link_counters(node.link_sample());
    tracing::info!(
        counters = ?ports.rx_counters(),
        peer = ?ports.peer_counters(),
        link = ?link,
        dropped = ports.send_dropped(),
        frames_dropped = node.frames_dropped(),
        gcs = ?ports.gcs_counters(),
        offboard = ?node.offboard_counters(),
        "bridge stopped"
    );
    Ok(BridgeReport {
        link,
        offboard: node.offboard_counters(),
    })
}
