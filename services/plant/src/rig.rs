//! The plant rig: the physics with what every simulated plant process does around it, one
//! type for the loopback plant and the sim-autopilot.
//!
//! Each step it follows the command it is given, or, given none (stale, missing, refused),
//! applies the controller's documented hold law itself
//! ([`gecko_control::Controller::hold_command`]), and reports the step's truth: the applied
//! input, the forces and the true h_obst of the nearest obstacle from the plant's own
//! position. Whether a command is fresh is the process's decision (the loopback plant ages it
//! by its publish time, the autopilot by its arrival on the link); the rig counts the holds
//! and the transitions into and out of them.

use gecko_control::{ControlError, Controller, ControllerParams, FilterMode, Obstacle};
use gecko_msgs::{StateSample, TruthSample};

use crate::{Plant, PlantParams, PlantState};

/// A command for the rig to apply over one step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Follow {
    /// Thrust \[N\].
    pub thrust_n: f64,
    /// Body torque [N m].
    pub torque_nm: [f64; 3],
    /// [`TruthSample::command_seq`]: what the command answers or its seq.
    pub command_seq: u64,
    /// Tells one command from the next: the truth reports `received_ns` only on the first
    /// step a command is applied.
    pub id: u64,
    /// When the process first saw the command \[ns\].
    pub received_ns: u64,
}

/// One step of the rig.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RigStep {
    /// The step's truth (its seq is the step that began it).
    pub truth: TruthSample,
    /// `Some(true)`: the rig began to hold on this step; `Some(false)`: it follows again.
    pub hold_changed: Option<bool>,
    /// The drone left the wall or the state is no longer finite: the run is over.
    pub ended: bool,
}

/// The physics, its hold law and its truth.
#[derive(Debug)]
pub struct Rig {
    params: PlantParams,
    initial: PlantState,
    plant: Plant,
    hold_law: Controller,
    obstacles: Vec<Obstacle>,
    step: u64,
    holding: bool,
    last_applied: Option<u64>,
    hold_steps: u64,
    hold_events: u64,
}

impl Rig {
    /// A rig at `initial`; `controller` gives the hold law (its filter is not used), the
    /// obstacles of the truth and nothing else.
    pub fn new(
        controller: &ControllerParams,
        params: PlantParams,
        initial: PlantState,
    ) -> Result<Self, ControlError> {
        let mut hold_params = controller.clone();
        hold_params.filter.mode = FilterMode::None;
        Ok(Rig {
            params,
            initial,
            plant: Plant::new(params, initial),
            hold_law: Controller::new(hold_params)?,
            obstacles: controller.obstacles.clone(),
            step: 0,
            holding: false,
            last_applied: None,
            hold_steps: 0,
            hold_events: 0,
        })
    }

    /// The plant's state now.
    pub fn state(&self) -> &PlantState {
        self.plant.state()
    }

    /// Steps taken (the seq of the next state).
    pub fn steps(&self) -> u64 {
        self.step
    }

    /// Steps under the rig's own hold.
    pub fn hold_steps(&self) -> u64 {
        self.hold_steps
    }

    /// Transitions into the hold.
    pub fn hold_events(&self) -> u64 {
        self.hold_events
    }

    /// Holding now.
    pub fn holding(&self) -> bool {
        self.holding
    }

    /// The state sample of the current step at `sim_time_s`, stamped `stamp_ns`.
    pub fn state_sample(&self, sim_time_s: f64, stamp_ns: u64) -> StateSample {
        state_sample(self.step, sim_time_s, self.plant.state(), stamp_ns)
    }

    /// Back to the initial state; the step count goes on (a looping plant).
    pub fn restart(&mut self) {
        self.plant = Plant::new(self.params, self.initial);
    }

    /// One step with `command` held over it, or the hold law when `None`.
    pub fn step(&mut self, command: Option<Follow>) -> RigStep {
        let is_holding = command.is_none();
        let hold_changed = (is_holding != self.holding).then_some(is_holding);
        if hold_changed == Some(true) {
            self.hold_events += 1;
        }
        self.holding = is_holding;
        let (thrust, torque, command_seq, received) = match command {
            Some(c) => {
                let first = self.last_applied != Some(c.id);
                self.last_applied = Some(c.id);
                (
                    c.thrust_n,
                    c.torque_nm,
                    c.command_seq,
                    if first { c.received_ns } else { 0 },
                )
            }
            None => {
                self.hold_steps += 1;
                let h = self.hold_law.hold_command(&self.plant.state().measure());
                (h.thrust_n, h.torque_nm, u64::MAX, 0)
            }
        };
        let before = *self.plant.state();
        let t = self.plant.step(thrust, torque);
        let h_obst = self
            .obstacles
            .iter()
            .map(|o| o.h(before.y, before.z))
            .fold(f64::INFINITY, f64::min);
        let truth = TruthSample {
            seq: self.step,
            command_seq,
            command_received_ns: received,
            thrust_n: thrust,
            torque_nm: torque,
            lambda1: t.lambda1,
            lambda2: t.lambda2,
            h_slip: t.h_slip,
            h_obst,
            slide_distance_m: t.slide_distance_m,
            slide_speed_m_s: before.slide_speed,
            slipping: u8::from(t.slipping),
            detached: u8::from(t.detached),
            holding: u8::from(is_holding),
            _pad: [0; 5],
        };
        self.step += 1;
        RigStep {
            truth,
            hold_changed,
            ended: t.detached || t.non_finite,
        }
    }
}

/// The state sample of plant step `k` at `sim_time_s`, stamped `stamp_ns`.
pub fn state_sample(k: u64, sim_time_s: f64, s: &PlantState, stamp_ns: u64) -> StateSample {
    StateSample::new(k, stamp_ns, sim_time_s, &s.measure())
}

#[cfg(test)]
mod tests {
    use super::*;
    use gecko_control::ControllerParams;

    fn rig() -> Rig {
        let p = ControllerParams::paper_corrected();
        match Rig::new(&p, PlantParams::paper(), PlantState::default()) {
            Ok(r) => r,
            Err(e) => panic!("paper rig: {e}"),
        }
    }

    fn follow(id: u64) -> Follow {
        Follow {
            thrust_n: 9.2,
            torque_nm: [0.0; 3],
            command_seq: id,
            id,
            received_ns: 1000 + id,
        }
    }

    #[test]
    fn holds_without_a_command_and_counts_the_transitions() {
        let mut r = rig();
        let a = r.step(None);
        assert_eq!(a.hold_changed, Some(true));
        assert_eq!(a.truth.command_seq, u64::MAX);
        assert_eq!(a.truth.holding, 1);
        assert_eq!(r.step(None).hold_changed, None);
        let b = r.step(Some(follow(7)));
        assert_eq!(b.hold_changed, Some(false));
        assert_eq!(b.truth.command_seq, 7);
        assert_eq!(b.truth.seq, 2);
        assert_eq!((r.hold_steps(), r.hold_events(), r.steps()), (2, 1, 3));
    }

    #[test]
    fn the_arrival_time_is_reported_on_a_commands_first_step_only() {
        let mut r = rig();
        assert_eq!(r.step(Some(follow(1))).truth.command_received_ns, 1001);
        assert_eq!(r.step(Some(follow(1))).truth.command_received_ns, 0);
        assert_eq!(r.step(Some(follow(2))).truth.command_received_ns, 1002);
    }

    #[test]
    fn the_hold_law_matches_the_controllers() {
        let mut r = rig();
        let p = ControllerParams::paper_corrected();
        let mut hold = p.clone();
        hold.filter.mode = FilterMode::None;
        let law = Controller::new(hold).unwrap_or_else(|e| panic!("{e}"));
        let expected = law.hold_command(&r.state().measure());
        let s = r.step(None);
        assert_eq!(s.truth.thrust_n, expected.thrust_n);
        assert_eq!(s.truth.torque_nm, expected.torque_nm);
    }
}
