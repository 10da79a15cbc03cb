//! gecko's simulated autopilot for HIL: a MAVLink peer that behaves like the drone's flight
//! controller, with the plant physics ([`gecko_plant::Rig`]) behind it, as a node on gecko's
//! runtime.
//!
//! It is a PX4 to the tools (docs/hil.md): PX4's HEARTBEAT (MAV_AUTOPILOT_PX4, its modes in
//! `custom_mode`, SAFETY_ARMED only armed), disarmed in HOLD until armed in OFFBOARD
//! ([`vehicle`]), COMMAND_LONG answered with COMMAND_ACK, its parameters ([`params`]) over
//! the parameter protocol, SYS_STATUS and ATTITUDE streams, STATUSTEXT for failsafes and
//! refusals.
//!
//! On the link (the config's `mavlink.autopilot_link`): while armed in OFFBOARD it applies
//! each valid SET_ACTUATOR_CONTROL_TARGET (#139, group 0) from the bridge, or follows each
//! valid SET_ATTITUDE_TARGET (#82, body rates, attitude ignored) with its own rate loop
//! ([`rate_loop`], like PX4's in offboard mode); it streams
//! ATTITUDE_QUATERNION (#31) and LOCAL_POSITION_NED (#32) at `mavlink.state_rate_hz`, sends
//! HEARTBEAT at 1 Hz, answers TIMESYNC, and checks signatures when a key is configured. On
//! the ground-station stream (`mavlink.autopilot_gcs_link`, unsigned): HEARTBEAT, telemetry
//! at tens of Hz, and the same answers to commands and parameters.
//!
//! Offboard-loss failsafe, PX4's COM_OF_LOSS_T: no valid command for
//! `mavlink.offboard_loss_timeout_ms` in OFFBOARD -> HOLD: it applies the documented hold
//! law ([`gecko_control::Controller::hold_command`]) itself and reports MAV_STATE_CRITICAL
//! in its heartbeat until commands return; the mode stays HOLD until OFFBOARD is asked
//! again.
//!
//! For the recorder (the rig's side, not MAVLink): the true state and the truth of every step
//! on `<prefix>/rig/state` and `<prefix>/rig/truth`, in the loopback plant's format, where
//! `TruthSample::command_seq` is the autopilot step whose state the applied command answered
//! (from the command's `time_usec`), `u64::MAX` under the hold, and `0` when unknown; health
//! on `<prefix>/health` at `[realtime] health_hz`.
//!
//! It measures `mavlink_state_to_command`: from sending a state to receiving the first
//! command that answers it.
//!
//! The decisions are [`AutopilotNode`]'s, with time injected, so they are unit-tested by
//! stepping time; [`AutopilotPorts`] holds the link and the topics. It runs in real time,
//! one plant step per controller period on absolute deadlines, and reads the link every
//! 50 us between steps so that arrival times are measured.

mod node;
pub mod params;
mod ports;
pub mod rate_loop;
mod report;
pub mod vehicle;

pub use node::{
    timesync_reply, Arrived, AutopilotInputs, AutopilotNode, AutopilotOutputs, LinkId, Outbox,
    StateMessages, StateSent, HEARTBEAT_PERIOD_NS, MAX_FRAMES, OUTBOX, WAIT_FOR_OFFBOARD_NS,
};
pub use ports::AutopilotPorts;
pub use report::{AutopilotReport, Percentiles};

use gecko_config::mavlink::{LinkAddress, MavlinkParams};
use gecko_config::Scenario;
use gecko_mavlink::transport::LinkError;
use gecko_mavlink::{SetupError, SigningSetup};
use gecko_runtime::executor::{self, Clocking, LoopFaults, Schedule};
use gecko_runtime::{now_ns, PortError};

/// How often the link is read between steps \[ns\].
pub const POLL_NS: u64 = 50_000;

/// Why the sim-autopilot stopped with an error.
#[derive(Debug, thiserror::Error)]
pub enum AutopilotError {
    /// The config cannot run in HIL.
    #[error("{0}")]
    Config(String),
    /// No \[mavlink\] table, or a bad key file.
    #[error(transparent)]
    Setup(#[from] SetupError),
    /// The link could not be opened.
    #[error(transparent)]
    Link(#[from] LinkError),
    /// The link failed while running.
    #[error("link I/O: {0}")]
    Io(#[from] std::io::Error),
    /// A node, topic or port failed.
    #[error(transparent)]
    Port(#[from] PortError),
    /// The hold law could not be built.
    #[error(transparent)]
    Control(#[from] gecko_control::ControlError),
    /// Not armed in OFFBOARD within [`WAIT_FOR_OFFBOARD_NS`] of the start.
    #[error(
        "not armed in OFFBOARD within {waited_s} s on {link}: it needs a stream of valid \
         SET_ACTUATOR_CONTROL_TARGET, MAV_CMD_DO_SET_MODE OFFBOARD and MAV_CMD_COMPONENT_ARM_DISARM"
    )]
    NoOffboard {
        /// How long it waited \[s\].
        waited_s: u64,
        /// The link it listened on.
        link: String,
    },
    /// The report could not be written.
    #[error("cannot write the report {path}: {reason}")]
    Report {
        /// The file.
        path: String,
        /// Why.
        reason: String,
    },
}

/// The sim-autopilot's part of a scenario, checked once before it runs.
#[derive(Clone)]
pub struct Settings {
    /// The `[mavlink]` table.
    pub mavlink: MavlinkParams,
    /// The autopilot's end of the link.
    pub link: LinkAddress,
    /// The signing (key, saved timestamps), unless the config runs unsigned.
    pub signing: Option<SigningSetup>,
    /// The step \[ms\] (MAVLink's `time_boot_ms` counts whole milliseconds).
    pub dt_ms: u64,
    /// A state pair is sent every this many steps (`mavlink.state_rate_hz`).
    pub state_every: u64,
    /// Plant steps of the scenario.
    pub steps: u64,
    /// The step \[ns\].
    pub period_ns: u64,
}

impl std::fmt::Debug for Settings {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        // The key stays out of logs.
        f.debug_struct("Settings")
            .field("mavlink", &self.mavlink)
            .field("link", &self.link)
            .field("signing", &self.signing)
            .field("dt_ms", &self.dt_ms)
            .field("state_every", &self.state_every)
            .field("steps", &self.steps)
            .field("period_ns", &self.period_ns)
            .finish()
    }
}

impl Settings {
    /// Checks that `scenario` can run on the sim-autopilot: a `[mavlink]` table with an
    /// `autopilot_link`, a whole number of milliseconds per step, a readable key, and (on a
    /// serial link) a baud rate that carries the state stream.
    pub fn from_scenario(scenario: &Scenario) -> Result<Self, AutopilotError> {
        let m = gecko_mavlink::mavlink_params(scenario)?.clone();
        let link = m.autopilot_link.clone().ok_or_else(|| {
            AutopilotError::Config(format!(
                "{}: [mavlink] has no autopilot_link: the sim-autopilot's end of the link",
                scenario.source.display()
            ))
        })?;
        let dt = scenario.controller.dt_s;
        let dt_ms = dt * 1e3;
        if (dt_ms - dt_ms.round()).abs() > 1e-9 || dt_ms.round() < 1.0 {
            return Err(AutopilotError::Config(format!(
                "{}: controller.rate_hz must give a whole number of milliseconds per step for \
                 MAVLink's time_boot_ms (got {dt_ms} ms)",
                scenario.source.display()
            )));
        }
        let signing = SigningSetup::load(&m, "sim-autopilot")?;
        let state_every = ((1.0 / dt) / m.state_rate_hz).round().max(1.0) as u64;
        if let Some(baud) = link.baud() {
            let rate = 1.0 / dt / state_every as f64;
            gecko_mavlink::codec::check_serial_budget(
                baud,
                rate,
                gecko_mavlink::codec::state_frames_bytes(signing.is_some()),
                "ATTITUDE_QUATERNION + LOCAL_POSITION_NED",
            )
            .map_err(AutopilotError::Config)?;
        }
        Ok(Settings {
            mavlink: m,
            link,
            signing,
            dt_ms: dt_ms.round() as u64,
            state_every,
            steps: (scenario.duration_s / dt).round() as u64,
            period_ns: (dt * 1e9).round() as u64,
        })
    }
}

/// Runs the scenario for its duration (or until SIGTERM/SIGINT) and returns its report.
pub fn run(scenario: &Scenario, prefix: &str) -> Result<AutopilotReport, AutopilotError> {
    let settings = Settings::from_scenario(scenario)?;
    let mut ports = AutopilotPorts::open(&settings, prefix)?;
    tracing::info!(
        link = %settings.link,
        gcs_link = ?settings.mavlink.autopilot_gcs_link.as_ref().map(ToString::to_string),
        signing = settings.signing.is_some(),
        state_rate_hz = 1.0 / scenario.controller.dt_s / settings.state_every as f64,
        steps = settings.steps,
        "sim-autopilot running"
    );
    let mut node = AutopilotNode::new(scenario, &settings)?;
    if let Err(e) = gecko_runtime::rt::fine_timer_slack() {
        tracing::warn!("timer slack of 1 ns refused: {e}");
    }
    let schedule = Schedule {
        clocking: Clocking::RealTime,
        period_ns: settings.period_ns,
        poll_ns: POLL_NS,
        // Its only inputs are datagrams, which wake it from ppoll() as soon as they come
        // (`Ports::wait_until`): spinning would only take a core from the bridge and the
        // controller, which share the machine with it in HIL (a real autopilot has its own).
        spin_ns: 0,
        spin_late_ns: 0,
        idle_ns: 0,
    };
    let mut inputs = AutopilotInputs::default();
    let ended = executor::run(
        &mut node,
        &mut ports,
        &mut inputs,
        schedule,
        LoopFaults::default(),
        now_ns,
    );
    // The signing timestamps are saved however the loop ended.
    ports.save_signing_state();
    let ended = ended?;
    let mut report = node.report();
    report.send_dropped = ports.send_dropped();
    report.take_counters(ports.rx_counters());
    if let Some(g) = ports.gcs_counters() {
        report.gcs_frames = g.frames_ok;
        report.gcs_refused = g.signature_failures + g.replays + g.v1_refused;
        report.v1_frames += g.v1_frames;
    }
    let peer = ports.peer_counters();
    report.peer_refused = peer.refused();
    report.peer_address_changes = peer.address_changes;
    report.interrupted = ended.interrupted;
    tracing::info!(?report, "sim-autopilot stopped");
    Ok(report)
}
