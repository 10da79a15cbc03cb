//! PX4's arming and flight-mode rules, as far as the sim-autopilot copies them: pure state,
//! no time, no I/O (the node says whether set-points are arriving).
//!
//! * It starts disarmed in HOLD (AUTO.LOITER), as PX4 does on the ground.
//! * MAV_CMD_DO_SET_MODE: HOLD always; OFFBOARD only while set-points arrive (PX4 refuses
//!   the switch otherwise, TEMPORARILY_REJECTED); no other PX4 mode exists on this vehicle
//!   (DENIED), nor a `base_mode` without CUSTOM_MODE_ENABLED or parameters that are not
//!   whole mode numbers (DENIED).
//! * MAV_CMD_COMPONENT_ARM_DISARM: arming is accepted (the simulated vehicle has no failing
//!   pre-arm check); disarming once the scenario runs ("in flight": the drone is on the
//!   wall) is DENIED unless forced with param2 = 21196, PX4's magic number; a forced disarm
//!   cuts the motors.
//! * Set-points stop in OFFBOARD -> HOLD, and, armed, the offboard-loss failsafe (status
//!   CRITICAL) until set-points arrive again; the mode stays HOLD then: PX4 does not go back
//!   to OFFBOARD by itself.

use gecko_mavlink::px4::Px4Mode;
use mavlink::dialects::common::{MavModeFlag, MavResult};

/// PX4's param2 of MAV_CMD_COMPONENT_ARM_DISARM that forces a disarm in flight.
pub const FORCE_DISARM: f32 = 21196.0;

/// A change the vehicle made on its own, to be told (STATUSTEXT) and counted.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Transition {
    /// Set-points stopped in OFFBOARD while armed: HOLD and the failsafe.
    FailsafeEntered,
    /// Set-points stopped in OFFBOARD while disarmed: HOLD.
    LeftOffboard,
    /// Set-points arrive again: the failsafe is over (the mode stays HOLD).
    FailsafeCleared,
}

/// The vehicle's arming and mode.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Vehicle {
    mode: Px4Mode,
    armed: bool,
    failsafe: bool,
    /// The scenario has started (the rig steps): "in flight".
    flying: bool,
    /// Disarmed by force in flight: thrust and torque are zero.
    motors_off: bool,
}

impl Default for Vehicle {
    fn default() -> Self {
        Vehicle {
            mode: Px4Mode::HOLD,
            armed: false,
            failsafe: false,
            flying: false,
            motors_off: false,
        }
    }
}

impl Vehicle {
    /// The flight mode.
    pub fn mode(&self) -> Px4Mode {
        self.mode
    }

    /// Armed.
    pub fn armed(&self) -> bool {
        self.armed
    }

    /// In the offboard-loss failsafe.
    pub fn failsafe(&self) -> bool {
        self.failsafe
    }

    /// The scenario has started.
    pub fn flying(&self) -> bool {
        self.flying
    }

    /// Disarmed in flight: the motors are off.
    pub fn motors_off(&self) -> bool {
        self.motors_off
    }

    /// Set-points move the rig: armed and in OFFBOARD. The first time, the scenario starts.
    pub fn following(&mut self) -> bool {
        let f = self.armed && self.mode == Px4Mode::OFFBOARD;
        self.flying |= f;
        f
    }

    /// MAV_CMD_DO_SET_MODE (param1 base mode, param2 main mode, param3 sub mode), with
    /// `setpoints`: valid set-points arrive now.
    pub fn set_mode(
        &mut self,
        param1: f32,
        param2: f32,
        param3: f32,
        setpoints: bool,
    ) -> MavResult {
        let custom = MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED.bits();
        let base_ok =
            param1.is_finite() && (0.0..=255.0).contains(&param1) && (param1 as u8) & custom != 0;
        let Some(want) = Px4Mode::from_set_mode_params(param2, param3).filter(|_| base_ok) else {
            return MavResult::MAV_RESULT_DENIED;
        };
        match want {
            Px4Mode::HOLD => {
                self.mode = want;
                MavResult::MAV_RESULT_ACCEPTED
            }
            Px4Mode::OFFBOARD if setpoints => {
                self.mode = want;
                MavResult::MAV_RESULT_ACCEPTED
            }
            Px4Mode::OFFBOARD => MavResult::MAV_RESULT_TEMPORARILY_REJECTED,
            _ => MavResult::MAV_RESULT_DENIED,
        }
    }

    /// MAV_CMD_COMPONENT_ARM_DISARM (param1: 1 arm, 0 disarm; param2: [`FORCE_DISARM`]).
    pub fn arm_disarm(&mut self, param1: f32, param2: f32) -> MavResult {
        if param1 == 1.0 {
            self.armed = true;
            self.motors_off = false;
            MavResult::MAV_RESULT_ACCEPTED
        } else if param1 == 0.0 {
            if !self.armed {
                MavResult::MAV_RESULT_ACCEPTED
            } else if !self.flying || param2 == FORCE_DISARM {
                self.armed = false;
                self.motors_off = self.flying;
                MavResult::MAV_RESULT_ACCEPTED
            } else {
                MavResult::MAV_RESULT_DENIED
            }
        } else {
            MavResult::MAV_RESULT_DENIED
        }
    }

    /// The offboard-loss watch, with `setpoints`: valid set-points arrive now.
    pub fn watch(&mut self, setpoints: bool) -> Option<Transition> {
        if self.mode == Px4Mode::OFFBOARD && !setpoints {
            self.mode = Px4Mode::HOLD;
            if self.armed {
                self.failsafe = true;
                return Some(Transition::FailsafeEntered);
            }
            return Some(Transition::LeftOffboard);
        }
        if self.failsafe && setpoints {
            self.failsafe = false;
            return Some(Transition::FailsafeCleared);
        }
        None
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const CUSTOM: f32 = 1.0;

    fn offboard(v: &mut Vehicle, setpoints: bool) -> MavResult {
        v.set_mode(CUSTOM, 6.0, 0.0, setpoints)
    }

    #[test]
    fn it_starts_disarmed_in_hold_and_offboard_needs_set_points() {
        let mut v = Vehicle::default();
        assert_eq!(
            (v.mode(), v.armed(), v.failsafe()),
            (Px4Mode::HOLD, false, false)
        );
        assert_eq!(
            offboard(&mut v, false),
            MavResult::MAV_RESULT_TEMPORARILY_REJECTED
        );
        assert_eq!(v.mode(), Px4Mode::HOLD);
        assert_eq!(offboard(&mut v, true), MavResult::MAV_RESULT_ACCEPTED);
        assert_eq!(v.mode(), Px4Mode::OFFBOARD);
        // In OFFBOARD but disarmed: the set-points do not move the rig yet.
        assert!(!v.following() && !v.flying());
        assert_eq!(v.arm_disarm(1.0, 0.0), MavResult::MAV_RESULT_ACCEPTED);
        assert!(v.following() && v.flying());
    }

    #[test]
    fn bad_set_mode_parameters_and_modes_this_vehicle_lacks_are_denied() {
        let mut v = Vehicle::default();
        for (p1, p2, p3) in [
            (0.0, 6.0, 0.0),      // no CUSTOM_MODE_ENABLED
            (f32::NAN, 6.0, 0.0), // not a number
            (CUSTOM, 6.5, 0.0),   // not a whole mode
            (CUSTOM, 300.0, 0.0), // not a byte
            (CUSTOM, 1.0, 0.0),   // MANUAL: not on this vehicle
            (CUSTOM, 4.0, 4.0),   // AUTO.MISSION: neither
        ] {
            assert_eq!(
                v.set_mode(p1, p2, p3, true),
                MavResult::MAV_RESULT_DENIED,
                "{p1} {p2} {p3}"
            );
            assert_eq!(v.mode(), Px4Mode::HOLD);
        }
        assert_eq!(
            v.set_mode(CUSTOM, 4.0, 3.0, false),
            MavResult::MAV_RESULT_ACCEPTED
        );
    }

    #[test]
    fn disarming_in_flight_needs_force_and_cuts_the_motors() {
        let mut v = Vehicle::default();
        // On the ground: arm and disarm freely.
        assert_eq!(v.arm_disarm(1.0, 0.0), MavResult::MAV_RESULT_ACCEPTED);
        assert_eq!(v.arm_disarm(0.0, 0.0), MavResult::MAV_RESULT_ACCEPTED);
        assert!(!v.armed() && !v.motors_off());
        assert_eq!(v.arm_disarm(0.5, 0.0), MavResult::MAV_RESULT_DENIED);
        assert_eq!(v.arm_disarm(f32::NAN, 0.0), MavResult::MAV_RESULT_DENIED);
        v.arm_disarm(1.0, 0.0);
        offboard(&mut v, true);
        assert!(v.following());
        assert_eq!(v.arm_disarm(0.0, 0.0), MavResult::MAV_RESULT_DENIED);
        assert!(v.armed());
        assert_eq!(
            v.arm_disarm(0.0, FORCE_DISARM),
            MavResult::MAV_RESULT_ACCEPTED
        );
        assert!(!v.armed() && v.motors_off() && !v.following());
    }

    #[test]
    fn set_points_lost_in_offboard_hold_and_the_mode_stays_hold_when_they_return() {
        let mut v = Vehicle::default();
        offboard(&mut v, true);
        v.arm_disarm(1.0, 0.0);
        assert_eq!(v.watch(true), None);
        assert_eq!(v.watch(false), Some(Transition::FailsafeEntered));
        assert_eq!(
            (v.mode(), v.failsafe(), v.armed()),
            (Px4Mode::HOLD, true, true)
        );
        assert_eq!(v.watch(false), None, "entered once");
        assert_eq!(v.watch(true), Some(Transition::FailsafeCleared));
        assert_eq!((v.mode(), v.failsafe()), (Px4Mode::HOLD, false));
        assert!(!v.following());
        // Asked again, it goes back to OFFBOARD.
        assert_eq!(offboard(&mut v, true), MavResult::MAV_RESULT_ACCEPTED);
        assert!(v.following());
        // Disarmed in OFFBOARD: HOLD on loss, no failsafe.
        let mut d = Vehicle::default();
        offboard(&mut d, true);
        assert_eq!(d.watch(false), Some(Transition::LeftOffboard));
        assert!(!d.failsafe());
    }
}
