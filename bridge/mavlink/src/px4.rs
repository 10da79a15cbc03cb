//! PX4's flight modes as MAVLink carries them, so that both ends of gecko's link and the
//! tools users already run (MAVSDK, MAVProxy, QGroundControl) agree on what a mode is.
//!
//! PX4 puts its mode in HEARTBEAT's `custom_mode` (with `MAV_MODE_FLAG_CUSTOM_MODE_ENABLED`
//! in `base_mode`): the main mode in bits 16..24 and the sub mode in bits 24..32
//! (PX4 `src/modules/commander/px4_custom_mode.h`). A ground station sets it with
//! `MAV_CMD_DO_SET_MODE` (param1 = base mode, param2 = main mode, param3 = sub mode).

/// PX4's main modes (`PX4_CUSTOM_MAIN_MODE_*`).
pub mod main_mode {
    /// Manual.
    pub const MANUAL: u8 = 1;
    /// Altitude control.
    pub const ALTCTL: u8 = 2;
    /// Position control.
    pub const POSCTL: u8 = 3;
    /// Auto (its sub mode says which: loiter, mission, ...).
    pub const AUTO: u8 = 4;
    /// Acro.
    pub const ACRO: u8 = 5;
    /// Offboard: set-points from a companion computer.
    pub const OFFBOARD: u8 = 6;
    /// Stabilized.
    pub const STABILIZED: u8 = 7;
}

/// PX4's auto sub modes (`PX4_CUSTOM_SUB_MODE_AUTO_*`).
pub mod auto_sub_mode {
    /// Hold position (loiter): where PX4 goes when offboard set-points stop.
    pub const LOITER: u8 = 3;
}

/// A PX4 flight mode: main mode and sub mode.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Px4Mode {
    /// Main mode ([`main_mode`]).
    pub main: u8,
    /// Sub mode ([`auto_sub_mode`] under AUTO, else 0).
    pub sub: u8,
}

impl Px4Mode {
    /// Hold (AUTO.LOITER): the mode before offboard and after offboard loss.
    pub const HOLD: Px4Mode = Px4Mode {
        main: main_mode::AUTO,
        sub: auto_sub_mode::LOITER,
    };
    /// OFFBOARD.
    pub const OFFBOARD: Px4Mode = Px4Mode {
        main: main_mode::OFFBOARD,
        sub: 0,
    };

    /// The mode as HEARTBEAT's `custom_mode`.
    pub fn custom_mode(self) -> u32 {
        (u32::from(self.main) << 16) | (u32::from(self.sub) << 24)
    }

    /// The mode in a HEARTBEAT's `custom_mode`.
    pub fn from_custom_mode(custom_mode: u32) -> Px4Mode {
        Px4Mode {
            main: ((custom_mode >> 16) & 0xff) as u8,
            sub: ((custom_mode >> 24) & 0xff) as u8,
        }
    }

    /// The mode that `MAV_CMD_DO_SET_MODE` asks for (param2 main, param3 sub), or `None`
    /// when the parameters are not whole numbers in 0..=255.
    pub fn from_set_mode_params(param2: f32, param3: f32) -> Option<Px4Mode> {
        let byte = |v: f32| {
            (v.is_finite() && v.fract() == 0.0 && (0.0..=255.0).contains(&v)).then_some(v as u8)
        };
        Some(Px4Mode {
            main: byte(param2)?,
            sub: byte(param3)?,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn custom_mode_packs_as_px4_does() {
        // PX4 OFFBOARD is 0x0006_0000 and AUTO.LOITER 0x0304_0000 (px4_custom_mode.h).
        assert_eq!(Px4Mode::OFFBOARD.custom_mode(), 0x0006_0000);
        assert_eq!(Px4Mode::HOLD.custom_mode(), 0x0304_0000);
        for m in [Px4Mode::OFFBOARD, Px4Mode::HOLD] {
            assert_eq!(Px4Mode::from_custom_mode(m.custom_mode()), m);
        }
    }

    #[test]
    fn set_mode_params_must_be_bytes() {
        assert_eq!(
            Px4Mode::from_set_mode_params(6.0, 0.0),
            Some(Px4Mode::OFFBOARD)
        );
        assert_eq!(Px4Mode::from_set_mode_params(4.0, 3.0), Some(Px4Mode::HOLD));
        assert_eq!(Px4Mode::from_set_mode_params(6.5, 0.0), None);
        assert_eq!(Px4Mode::from_set_mode_params(f32::NAN, 0.0), None);
        assert_eq!(Px4Mode::from_set_mode_params(256.0, 0.0), None);
        assert_eq!(Px4Mode::from_set_mode_params(-1.0, 0.0), None);
    }
}
