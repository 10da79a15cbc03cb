//! gecko's controller process: [`gecko_planner::pilot::Pilot`] (the control law, the joint
//! filter and the planner) as a node on gecko's runtime.
//!
//! Inputs: `<prefix>/state` (newest sample, never blocks). Outputs: `<prefix>/command` (one per
//! tick), `<prefix>/health` (10 Hz). Real time, state-triggered (`[realtime] trigger =
//! "state"`, the default): answers each new state as soon as it arrives, polling for it
//! without sleeping around the time it is expected; a period without one is the watchdog
//! update, which publishes the failsafe hold once the state is stale. Real time, clocked
//! (`trigger = "clock"`): ticks on absolute CLOCK_MONOTONIC deadlines with the newest state.
//! Lockstep: answers each new state once, as soon as it arrives.
//!
//! The decisions are [`ControllerNode`]'s `update`, with time injected (thresholds in the
//! config's `[realtime]`):
//! * **Rejection.** States that are not finite, not physical, stamped in the future or whose
//!   seq goes backwards are rejected and counted ([`validate_state`]); seq is compared per
//!   publisher, so a restarted plant (a new publisher, seq from 0 again) is followed.
//! * **Failsafe.** On a stale state (real time), or after N consecutive deadline misses, the
//!   node publishes the failsafe hold ([`gecko_control::Controller::hold_command`]) from the
//!   newest valid state, says so on its health topic and in the log, and goes back to the
//!   control law as soon as fresh state returns.
//! * **Restart.** The control law starts again in place ([`gecko_planner::Pilot::restart`]:
//!   trajectory clock, held pitch, the joint filter's last thrust, a new plan asked for) when
//!   the state's `sim_time_s` goes back or a new publisher sends the state: a looping plant
//!   (`gecko soak`) or a restarted one. The tick that restarts waits for nothing (a plan being
//!   made is left to finish and discarded) and allocates nothing of ours; it is counted.
//! * **Solver fallback.** A joint-QP answer that Clarabel did not solve is replaced by the
//!   paper cascade, braking, within the same tick (`FilterStatus::SolverFallback`); the node
//!   counts those ticks and logs the count at the health period.

pub mod cli;
mod node;

pub use node::{
    command_sample, validate_state, ControllerInputs, ControllerNode, ControllerOutputs, Counters,
    StateLimits,
};

use gecko_config::Scenario;
use gecko_runtime::executor::{self, Clocking, LoopFaults, Ports, Schedule};
use gecko_runtime::{
    make_node, now_ns, publisher, subscriber, topic, IpcNode, PortError, Publisher, Subscriber,
};

/// Why the controller process stopped with an error.
#[derive(Debug, thiserror::Error)]
pub enum ControllerError {
    /// The control core could not be built.
    #[error(transparent)]
    Control(#[from] gecko_control::ControlError),
    /// The controller with its planner could not be built.
    #[error(transparent)]
    Pilot(#[from] gecko_planner::pilot::PilotError),
    /// A node, topic or port failed.
    #[error(transparent)]
    Port(#[from] PortError),
}

/// State-triggered: how often the state port is read outside the spin window \[ns\].
pub const POLL_NS: u64 = 50_000;

/// How the controller runs in real time: `[realtime] trigger`, or its override.
pub fn real_time_clocking(scenario: &Scenario) -> Clocking {
    if scenario.realtime.state_triggered {
        Clocking::Triggered
    } else {
        Clocking::RealTime
    }
}

/// Test-only faults the loop can be asked to inject (hidden CLI flags).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Faults {
    /// After this many ticks the loop hangs (sleeps forever without ticking or pinging the
    /// systemd watchdog), to test that a hung loop is noticed.
    pub hang_after_ticks: Option<u64>,
}

/// The controller's iceoryx2 ports.
pub struct ControllerPorts {
    node: IpcNode,
    state: Subscriber<topic::State>,
    command: Publisher<topic::Command>,
    health: Publisher<topic::Health>,
}

impl ControllerPorts {
    /// Opens the controller's ports under `prefix`.
    pub fn open(prefix: &str) -> Result<Self, PortError> {
        let node = make_node("gecko-controller")?;
        Ok(ControllerPorts {
            state: subscriber::<topic::State>(&node, prefix, 1)?,
            command: publisher::<topic::Command>(&node, prefix)?,
            health: publisher::<topic::Health>(&node, prefix)?,
            node,
        })
    }
}

impl Ports<ControllerNode> for ControllerPorts {
    type Error = ControllerError;

    fn read(&mut self, _now_ns: u64, inputs: &mut ControllerInputs) -> Result<(), ControllerError> {
        while let Some(r) = self.state.receive()? {
            inputs.push(r);
        }
        Ok(())
    }

    fn write(&mut self, _now_ns: u64, out: &ControllerOutputs) -> Result<(), ControllerError> {
        if let Some(mut c) = out.command {
            // Stamped as it leaves: the plant ages commands by this time.
            c.publish_ns = now_ns();
            self.command.publish(c)?;
        }
        if let Some(h) = out.health {
            self.health.publish(h)?;
        }
        Ok(())
    }

    fn interrupted(&self) -> bool {
        self.node.wait(std::time::Duration::ZERO).is_err()
    }
}

/// Runs the controller loop until SIGTERM/SIGINT. Returns its counters.
pub fn run(
    scenario: &Scenario,
    prefix: &str,
    clocking: Clocking,
) -> Result<Counters, ControllerError> {
    run_with_faults(scenario, prefix, clocking, Faults::default())
}

/// [`run`], with test-only faults.
pub fn run_with_faults(
    scenario: &Scenario,
    prefix: &str,
    clocking: Clocking,
    faults: Faults,
) -> Result<Counters, ControllerError> {
    let rt = scenario.realtime;
    let mut node = ControllerNode::new(scenario, clocking)?;
    let mut ports = ControllerPorts::open(prefix)?;
    if clocking != Clocking::Lockstep {
        let got = gecko_runtime::rt::apply(rt.sched_fifo_priority, rt.cpu, rt.mlockall);
        tracing::info!(
            policy = got.policy,
            priority = got.priority,
            "controller scheduling"
        );
    }
    tracing::info!(
        prefix,
        ?clocking,
        filter = scenario.controller.filter.mode.name(),
        "controller running"
    );
    let schedule = Schedule {
        clocking,
        period_ns: (scenario.controller.dt_s * 1e9).round() as u64,
        // State-triggered: the port is read this often outside the spin window.
        poll_ns: if clocking == Clocking::Triggered {
            POLL_NS
        } else {
            0
        },
        spin_ns: rt.spin_ns,
        spin_late_ns: rt.spin_late_ns,
        idle_ns: 10_000,
    };
    let loop_faults = LoopFaults {
        hang_after_updates: faults.hang_after_ticks,
    };
    let mut inputs = ControllerInputs::default();
    executor::run(
        &mut node,
        &mut ports,
        &mut inputs,
        schedule,
        loop_faults,
        now_ns,
    )?;
    let c = node.counters();
    tracing::info!(?c, "controller stopped");
    Ok(c)
}
