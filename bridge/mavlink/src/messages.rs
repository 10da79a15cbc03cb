//! gecko's values as MAVLink messages and back: the actuator command (#139), the body-rate
//! command (SET_ATTITUDE_TARGET, #82, attitude ignored), the state messages (#31, #32),
//! ATTITUDE (#30), HEARTBEAT (PX4's, with its modes), COMMAND_LONG and COMMAND_ACK,
//! STATUSTEXT and TIMESYNC, and the bridge's status for a ground station (HEARTBEAT,
//! SYS_STATUS, STATUSTEXT, NAMED_VALUE_FLOAT). Pure functions, shared by the bridge and the
//! sim-autopilot so that both ends agree by construction (and pymavlink checks them from
//! outside).

use gecko_control::{ActuatorLimits, WallState};
use mavlink::dialects::common::{
    AttitudeTargetTypemask, MavAutopilot, MavCmd, MavMessage, MavModeFlag, MavResult, MavSeverity,
    MavState, MavSysStatusSensor, MavSysStatusSensorExtended, MavType, ATTITUDE_DATA,
    ATTITUDE_QUATERNION_DATA, COMMAND_ACK_DATA, COMMAND_LONG_DATA, HEARTBEAT_DATA,
    LOCAL_POSITION_NED_DATA, NAMED_VALUE_FLOAT_DATA, SET_ACTUATOR_CONTROL_TARGET_DATA,
    SET_ATTITUDE_TARGET_DATA, STATUSTEXT_DATA, SYS_STATUS_DATA, TIMESYNC_DATA,
};

use crate::frames::{
    rates_from_frd, rates_to_frd, torque_from_frd, torque_to_frd, NedState, WallFrame,
};
use crate::px4::Px4Mode;

/// The vehicle type the sim-autopilot reports. gecko's drone is driven by rotor thrust and
/// body torques (SET_ACTUATOR_CONTROL_TARGET group 0 is a multicopter's roll, pitch, yaw and
/// thrust), not by wheel steering and throttle as a rover, so it is a multicopter to PX4 and
/// the ground stations; QUADROTOR is PX4's multicopter default (its SITL's) and gives
/// QGroundControl's and MAVSDK's multicopter view with PX4's HOLD and OFFBOARD modes.
pub const VEHICLE_TYPE: MavType = MavType::MAV_TYPE_QUADROTOR;

/// The normalised actuator command of SET_ACTUATOR_CONTROL_TARGET group 0: roll, pitch, yaw
/// torque in -1..1 and thrust in 0..1, scaled by the config's actuator limits.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Normalised {
    /// controls[0..4].
    pub controls: [f32; 4],
    /// Some value was outside the limits and was clamped.
    pub clamped: bool,
}

/// The largest |torque| about forward, right, down [N m].
fn torque_max_frd(l: &ActuatorLimits) -> [f64; 3] {
    torque_to_frd(l.torque_max_nm).map(f64::abs)
}

/// Normalises a body torque and thrust; `None` if a value is not finite.
pub fn normalise(thrust_n: f64, torque_nm: [f64; 3], l: &ActuatorLimits) -> Option<Normalised> {
    if !thrust_n.is_finite() || torque_nm.iter().any(|t| !t.is_finite()) {
        return None;
    }
    let frd = torque_to_frd(torque_nm);
    let max = torque_max_frd(l);
    let mut clamped = false;
    let mut clamp = |v: f64, lo: f64, hi: f64| {
        if v < lo || v > hi {
            clamped = true;
        }
        v.clamp(lo, hi) as f32
    };
    let controls = [
        clamp(frd[0] / max[0], -1.0, 1.0),
        clamp(frd[1] / max[1], -1.0, 1.0),
        clamp(frd[2] / max[2], -1.0, 1.0),
        clamp(thrust_n / l.thrust_max_n, 0.0, 1.0),
    ];
    Some(Normalised { controls, clamped })
}

/// The thrust \[N\] and body torque [N m] of a received group-0 command; `None` when a value
/// is not finite or outside its normalised range (refused, not clamped: it came from outside).
pub fn denormalise(controls: &[f32; 8], l: &ActuatorLimits) -> Option<(f64, [f64; 3])> {
    let c = controls.map(f64::from);
    if c.iter().any(|v| !v.is_finite())
        || c[..3].iter().any(|v| v.abs() > 1.0)
        || !(0.0..=1.0).contains(&c[3])
    {
        return None;
    }
    let max = torque_max_frd(l);
    let frd = [c[0] * max[0], c[1] * max[1], c[2] * max[2]];
    Some((c[3] * l.thrust_max_n, torque_from_frd(frd)))
}

/// SET_ACTUATOR_CONTROL_TARGET (#139), group 0. `time_usec` carries the autopilot's time of
/// the state the command answers, so the autopilot can measure the round trip.
pub fn actuator_message(
    n: &Normalised,
    time_usec: u64,
    target_system: u8,
    target_component: u8,
) -> MavMessage {
    let mut controls = [0f32; 8];
    controls[..4].copy_from_slice(&n.controls);
    MavMessage::SET_ACTUATOR_CONTROL_TARGET(SET_ACTUATOR_CONTROL_TARGET_DATA {
        time_usec,
        controls,
        group_mlx: 0,
        target_system,
        target_component,
    })
}

/// The type_mask of gecko's SET_ATTITUDE_TARGET: the attitude (q) ignored; body rates and
/// thrust used; `thrust_body` not set.
pub const RATES_TYPE_MASK: AttitudeTargetTypemask =
    AttitudeTargetTypemask::ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE;

/// The body-rate command of SET_ATTITUDE_TARGET (#82): rates about forward, right, down
/// [rad/s] and thrust in 0..1 of `limits.thrust_max_n` (as #139 normalises it).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RateTarget {
    /// body_roll_rate, body_pitch_rate, body_yaw_rate [rad/s].
    pub rates_frd: [f32; 3],
    /// thrust, 0..1.
    pub thrust: f32,
    /// Some value was outside its limit and was clamped.
    pub clamped: bool,
}

/// The rate command for thrust `thrust_n` and the body rate `omega` (about b1, b2, b3)
/// [rad/s], each rate clamped to `rate_max` [rad/s]; `None` if a value is not finite.
pub fn rate_target(
    thrust_n: f64,
    omega: [f64; 3],
    l: &ActuatorLimits,
    rate_max: f64,
) -> Option<RateTarget> {
    if !thrust_n.is_finite() || omega.iter().any(|w| !w.is_finite()) {
        return None;
    }
    let frd = rates_to_frd(omega);
    let mut clamped = false;
    let mut clamp = |v: f64, lo: f64, hi: f64| {
        if v < lo || v > hi {
            clamped = true;
        }
        v.clamp(lo, hi) as f32
    };
    let rates_frd = frd.map(|w| clamp(w, -rate_max, rate_max));
    let thrust = clamp(thrust_n / l.thrust_max_n, 0.0, 1.0);
    Some(RateTarget {
        rates_frd,
        thrust,
        clamped,
    })
}

/// SET_ATTITUDE_TARGET (#82) with [`RATES_TYPE_MASK`]: the identity quaternion (ignored, but
/// a valid rotation for a receiver that looks), `time_boot_ms` the autopilot's time of the
/// state the command answers.
pub fn attitude_target_message(
    t: &RateTarget,
    time_boot_ms: u32,
    target_system: u8,
    target_component: u8,
) -> MavMessage {
    MavMessage::SET_ATTITUDE_TARGET(SET_ATTITUDE_TARGET_DATA {
        time_boot_ms,
        q: [1.0, 0.0, 0.0, 0.0],
        body_roll_rate: t.rates_frd[0],
        body_pitch_rate: t.rates_frd[1],
        body_yaw_rate: t.rates_frd[2],
        thrust: t.thrust,
        target_system,
        target_component,
        type_mask: RATES_TYPE_MASK,
        thrust_body: [0.0; 3],
    })
}

/// Why a received SET_ATTITUDE_TARGET was refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RateRefused {
    /// The type_mask does not ignore the attitude, ignores a rate or the thrust, or sets
    /// thrust_body: not a body-rate command.
    TypeMask,
    /// A rate or the thrust is not finite.
    NonFinite,
    /// A rate beyond `rate_max`, or the thrust outside 0..1.
    OutOfRange,
}

/// The thrust \[N\] and the body rate set-point (about b1, b2, b3) [rad/s] of a received
/// body-rate command; refused (not clamped: it came from outside) unless its type_mask is
/// exactly [`RATES_TYPE_MASK`] and its values are finite and within range.
pub fn rate_command(
    t: &SET_ATTITUDE_TARGET_DATA,
    l: &ActuatorLimits,
    rate_max: f64,
) -> Result<(f64, [f64; 3]), RateRefused> {
    if t.type_mask != RATES_TYPE_MASK {
        return Err(RateRefused::TypeMask);
    }
    let frd = [t.body_roll_rate, t.body_pitch_rate, t.body_yaw_rate].map(f64::from);
    let thrust = f64::from(t.thrust);
    if !thrust.is_finite() || frd.iter().any(|w| !w.is_finite()) {
        return Err(RateRefused::NonFinite);
    }
    if frd.iter().any(|w| w.abs() > rate_max) || !(0.0..=1.0).contains(&thrust) {
        return Err(RateRefused::OutOfRange);
    }
    Ok((thrust * l.thrust_max_n, rates_from_frd(frd)))
}

/// The two state messages for one autopilot sample at `time_boot_ms`.
pub fn state_messages(
    frame: &WallFrame,
    x: &WallState,
    time_boot_ms: u32,
) -> (MavMessage, MavMessage) {
    let n = frame.to_ned(x);
    let att = ATTITUDE_QUATERNION_DATA {
        time_boot_ms,
        q1: n.q[0] as f32,
        q2: n.q[1] as f32,
        q3: n.q[2] as f32,
        q4: n.q[3] as f32,
        rollspeed: n.rates[0] as f32,
        pitchspeed: n.rates[1] as f32,
        yawspeed: n.rates[2] as f32,
        repr_offset_q: [0.0; 4],
    };
    let pos = LOCAL_POSITION_NED_DATA {
        time_boot_ms,
        x: n.position[0] as f32,
        y: n.position[1] as f32,
        z: n.position[2] as f32,
        vx: n.velocity[0] as f32,
        vy: n.velocity[1] as f32,
        vz: n.velocity[2] as f32,
    };
    (
        MavMessage::ATTITUDE_QUATERNION(att),
        MavMessage::LOCAL_POSITION_NED(pos),
    )
}

/// The wall state of a pair of state messages; `None` if a value is not finite or the
/// quaternion is not a rotation (|q| off 1 by more than 1e-3).
pub fn wall_state(
    frame: &WallFrame,
    att: &ATTITUDE_QUATERNION_DATA,
    pos: &LOCAL_POSITION_NED_DATA,
) -> Option<WallState> {
    let q = [att.q1, att.q2, att.q3, att.q4].map(f64::from);
    let n = NedState {
        position: [pos.x, pos.y, pos.z].map(f64::from),
        velocity: [pos.vx, pos.vy, pos.vz].map(f64::from),
        q,
        rates: [att.rollspeed, att.pitchspeed, att.yawspeed].map(f64::from),
    };
    let all = n
        .position
        .iter()
        .chain(&n.velocity)
        .chain(&n.q)
        .chain(&n.rates);
    if all.clone().any(|v| !v.is_finite()) {
        return None;
    }
    let norm = q.iter().map(|v| v * v).sum::<f64>().sqrt();
    if (norm - 1.0).abs() > 1e-3 {
        return None;
    }
    let x = frame.to_wall(&n);
    x.is_finite().then_some(x)
}

/// HEARTBEAT of the bridge: an onboard controller, not an autopilot.
pub fn bridge_heartbeat() -> MavMessage {
    onboard_heartbeat(MavState::MAV_STATE_ACTIVE)
}

/// HEARTBEAT of the bridge to a ground station: an onboard controller whose system status
/// says whether the loop runs (ACTIVE), waits for the autopilot (STANDBY) or is in a
/// failsafe (CRITICAL).
pub fn onboard_heartbeat(system_status: MavState) -> MavMessage {
    MavMessage::HEARTBEAT(HEARTBEAT_DATA {
        custom_mode: 0,
        mavtype: MavType::MAV_TYPE_ONBOARD_CONTROLLER,
        autopilot: MavAutopilot::MAV_AUTOPILOT_INVALID,
        base_mode: MavModeFlag::empty(),
        system_status,
        mavlink_version: 3,
    })
}

/// The bridge's SYS_STATUS: no sensors of its own, no battery; the link's health in
/// `drop_rate_comm` (frames lost, in 0.01 %) and `errors_comm`, and gecko's counters in
/// `errors_count1..4` (see docs/hil.md), each saturating at 65535.
pub fn sys_status(drop_rate_comm: u16, errors_comm: u16, errors_count: [u16; 4]) -> MavMessage {
    MavMessage::SYS_STATUS(SYS_STATUS_DATA {
        onboard_control_sensors_present: MavSysStatusSensor::empty(),
        onboard_control_sensors_enabled: MavSysStatusSensor::empty(),
        onboard_control_sensors_health: MavSysStatusSensor::empty(),
        load: 0,
        voltage_battery: u16::MAX,
        current_battery: -1,
        drop_rate_comm,
        errors_comm,
        errors_count1: errors_count[0],
        errors_count2: errors_count[1],
        errors_count3: errors_count[2],
        errors_count4: errors_count[3],
        battery_remaining: -1,
        onboard_control_sensors_present_extended: MavSysStatusSensorExtended::empty(),
        onboard_control_sensors_enabled_extended: MavSysStatusSensorExtended::empty(),
        onboard_control_sensors_health_extended: MavSysStatusSensorExtended::empty(),
    })
}

/// STATUSTEXT of one line already in MAVLink's 50 NUL-padded bytes (see [`statustext`]).
pub fn statustext_bytes(severity: MavSeverity, text: [u8; 50]) -> MavMessage {
    MavMessage::STATUSTEXT(STATUSTEXT_DATA {
        severity,
        text: text.into(),
        id: 0,
        chunk_seq: 0,
    })
}

/// NAMED_VALUE_FLOAT; `name` is cut to its 10 bytes.
pub fn named_value_float(time_boot_ms: u32, name: &str, value: f32) -> MavMessage {
    let mut n = [0u8; 10];
    let b = name.as_bytes();
    let len = b.len().min(n.len());
    n[..len].copy_from_slice(&b[..len]);
    MavMessage::NAMED_VALUE_FLOAT(NAMED_VALUE_FLOAT_DATA {
        time_boot_ms,
        value,
        name: n.into(),
    })
}

/// HEARTBEAT of the sim-autopilot; its system status is CRITICAL while its offboard-loss
/// failsafe holds (as PX4 reports a failsafe).
pub fn autopilot_heartbeat(failsafe: bool) -> MavMessage {
    MavMessage::HEARTBEAT(HEARTBEAT_DATA {
        custom_mode: 0,
        mavtype: MavType::MAV_TYPE_GENERIC,
        autopilot: MavAutopilot::MAV_AUTOPILOT_GENERIC,
        base_mode: MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
            | MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED,
        system_status: if failsafe {
            MavState::MAV_STATE_CRITICAL
        } else {
            MavState::MAV_STATE_ACTIVE
        },
        mavlink_version: 3,
    })
}

/// PX4's HEARTBEAT: its mode in `custom_mode` (CUSTOM_MODE_ENABLED), SAFETY_ARMED only
/// while armed, and the system status as PX4 reports it: STANDBY disarmed, ACTIVE armed,
/// CRITICAL in a failsafe.
pub fn px4_heartbeat(mode: Px4Mode, armed: bool, failsafe: bool) -> MavMessage {
    let mut base_mode = MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED;
    if armed {
        base_mode |= MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED;
    }
    if mode == Px4Mode::OFFBOARD || mode == Px4Mode::HOLD {
        // PX4 sets these for its auto and offboard modes.
        base_mode |= MavModeFlag::MAV_MODE_FLAG_AUTO_ENABLED
            | MavModeFlag::MAV_MODE_FLAG_GUIDED_ENABLED
            | MavModeFlag::MAV_MODE_FLAG_STABILIZE_ENABLED;
    }
    MavMessage::HEARTBEAT(HEARTBEAT_DATA {
        custom_mode: mode.custom_mode(),
        mavtype: VEHICLE_TYPE,
        autopilot: MavAutopilot::MAV_AUTOPILOT_PX4,
        base_mode,
        system_status: if failsafe {
            MavState::MAV_STATE_CRITICAL
        } else if armed {
            MavState::MAV_STATE_ACTIVE
        } else {
            MavState::MAV_STATE_STANDBY
        },
        mavlink_version: 3,
    })
}

/// What a HEARTBEAT says of a PX4 autopilot: its mode and whether it is armed; `None` when
/// the sender is not PX4 (its `custom_mode` means something else).
pub fn px4_status(h: &HEARTBEAT_DATA) -> Option<(Px4Mode, bool)> {
    (h.autopilot == MavAutopilot::MAV_AUTOPILOT_PX4).then(|| {
        (
            Px4Mode::from_custom_mode(h.custom_mode),
            h.base_mode
                .contains(MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED),
        )
    })
}

/// COMMAND_LONG `command` with `params` (1 to 7) to (`target_system`, `target_component`).
pub fn command_long(
    command: MavCmd,
    params: [f32; 7],
    target_system: u8,
    target_component: u8,
) -> MavMessage {
    MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
        param1: params[0],
        param2: params[1],
        param3: params[2],
        param4: params[3],
        param5: params[4],
        param6: params[5],
        param7: params[6],
        command,
        target_system,
        target_component,
        confirmation: 0,
    })
}

/// MAV_CMD_DO_SET_MODE asking a PX4 autopilot for `mode`.
pub fn set_mode_command(mode: Px4Mode, target_system: u8, target_component: u8) -> MavMessage {
    let base = MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED.bits();
    command_long(
        MavCmd::MAV_CMD_DO_SET_MODE,
        [
            f32::from(base),
            f32::from(mode.main),
            f32::from(mode.sub),
            0.0,
            0.0,
            0.0,
            0.0,
        ],
        target_system,
        target_component,
    )
}

/// MAV_CMD_COMPONENT_ARM_DISARM: arm (`true`) or disarm.
pub fn arm_command(arm: bool, target_system: u8, target_component: u8) -> MavMessage {
    command_long(
        MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
        [f32::from(u8::from(arm)), 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
        target_system,
        target_component,
    )
}

/// COMMAND_ACK of `command` to its sender.
pub fn command_ack(
    command: MavCmd,
    result: MavResult,
    target_system: u8,
    target_component: u8,
) -> MavMessage {
    MavMessage::COMMAND_ACK(COMMAND_ACK_DATA {
        command,
        result,
        progress: 0,
        result_param2: 0,
        target_system,
        target_component,
    })
}

/// STATUSTEXT: `text`, cut at MAVLink's 50 bytes (on a character boundary).
pub fn statustext(severity: MavSeverity, text: &str) -> MavMessage {
    let mut end = text.len().min(50);
    while !text.is_char_boundary(end) {
        end -= 1;
    }
    let mut bytes = [0u8; 50];
    bytes[..end].copy_from_slice(&text.as_bytes()[..end]);
    MavMessage::STATUSTEXT(STATUSTEXT_DATA {
        severity,
        text: bytes.into(),
        id: 0,
        chunk_seq: 0,
    })
}

/// ATTITUDE (#30) of a wall state at `time_boot_ms`: roll, pitch, yaw (ZYX Euler angles of
/// the body in NED) and the body rates.
pub fn attitude_message(frame: &WallFrame, x: &WallState, time_boot_ms: u32) -> MavMessage {
    let n = frame.to_ned(x);
    let [w, qx, qy, qz] = n.q;
    let roll = (2.0 * (w * qx + qy * qz)).atan2(1.0 - 2.0 * (qx * qx + qy * qy));
    let pitch = (2.0 * (w * qy - qz * qx)).clamp(-1.0, 1.0).asin();
    let yaw = (2.0 * (w * qz + qx * qy)).atan2(1.0 - 2.0 * (qy * qy + qz * qz));
    MavMessage::ATTITUDE(ATTITUDE_DATA {
        time_boot_ms,
        roll: roll as f32,
        pitch: pitch as f32,
        yaw: yaw as f32,
        rollspeed: n.rates[0] as f32,
        pitchspeed: n.rates[1] as f32,
        yawspeed: n.rates[2] as f32,
    })
}

/// A TIMESYNC request (tc1 = 0) stamped with our clock \[ns\].
pub fn timesync_request(now_ns: i64, target_system: u8, target_component: u8) -> MavMessage {
    MavMessage::TIMESYNC(TIMESYNC_DATA {
        tc1: 0,
        ts1: now_ns,
        target_system,
        target_component,
    })
}

/// The answer to a TIMESYNC request: our clock in tc1, the request's stamp in ts1.
pub fn timesync_answer(request: &TIMESYNC_DATA, now_ns: i64, sys: u8, comp: u8) -> MavMessage {
    MavMessage::TIMESYNC(TIMESYNC_DATA {
        tc1: now_ns,
        ts1: request.ts1,
        target_system: sys,
        target_component: comp,
    })
}

/// Round trip and offset (their clock minus ours) of a TIMESYNC answer received at `now_ns`.
pub fn timesync_result(answer: &TIMESYNC_DATA, now_ns: i64) -> Option<(u64, i64)> {
    let rtt = now_ns.checked_sub(answer.ts1)?;
    if rtt < 0 {
        return None;
    }
    let mid = answer.ts1 + rtt / 2;
    Some((rtt as u64, answer.tc1 - mid))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn limits() -> ActuatorLimits {
        ActuatorLimits {
            thrust_min_n: 0.0,
            thrust_max_n: 20.0,
            torque_max_nm: [0.5, 0.4, 0.3],
        }
    }

    #[test]
    fn commands_survive_normalisation_to_f32_precision() {
        let l = limits();
        let (f, tau) = (7.5, [0.1, -0.2, 0.25]);
        let n = normalise(f, tau, &l).unwrap();
        assert!(!n.clamped);
        // roll = torque about b3 / 0.3, pitch about b2 / 0.4, yaw about -b1 / 0.5.
        assert!((n.controls[0] - 0.25 / 0.3).abs() < 1e-6);
        assert!((n.controls[1] + 0.2 / 0.4).abs() < 1e-6);
        assert!((n.controls[2] + 0.1 / 0.5).abs() < 1e-6);
        assert!((n.controls[3] - 7.5 / 20.0).abs() < 1e-6);
        let mut c = [0f32; 8];
        c[..4].copy_from_slice(&n.controls);
        let (f2, tau2) = denormalise(&c, &l).unwrap();
        assert!((f2 - f).abs() < 1e-5);
        for i in 0..3 {
            assert!((tau2[i] - tau[i]).abs() < 1e-6);
        }
    }

    #[test]
    fn out_of_range_commands_are_clamped_on_send_and_refused_on_receipt() {
        let l = limits();
        let n = normalise(25.0, [0.0, 0.0, -1.0], &l).unwrap();
        assert!(n.clamped);
        assert_eq!(n.controls[3], 1.0);
        assert_eq!(n.controls[0], -1.0);
        assert!(normalise(f64::NAN, [0.0; 3], &l).is_none());
        let mut c = [0f32; 8];
        c[0] = 1.5;
        assert!(denormalise(&c, &l).is_none());
        c[0] = 0.0;
        c[3] = -0.1;
        assert!(denormalise(&c, &l).is_none());
        c[3] = f32::NAN;
        assert!(denormalise(&c, &l).is_none());
    }

    #[test]
    fn rate_commands_carry_frd_rates_and_normalised_thrust_and_refuse_the_rest() {
        let l = limits();
        // A rate about b3 is a roll rate, about b2 pitch, about -b1 yaw.
        let omega = [0.1, -0.2, 0.3];
        let t = rate_target(5.0, omega, &l, 1.0).unwrap();
        assert!(!t.clamped);
        assert_eq!(t.rates_frd, [0.3, -0.2, -0.1]);
        assert!((t.thrust - 0.25).abs() < 1e-7);
        let MavMessage::SET_ATTITUDE_TARGET(m) = attitude_target_message(&t, 42, 1, 1) else {
            panic!("not #82");
        };
        assert_eq!(m.type_mask.bits(), 128);
        assert_eq!(m.time_boot_ms, 42);
        let (f, w) = rate_command(&m, &l, 1.0).unwrap();
        assert!((f - 5.0).abs() < 1e-5);
        for i in 0..3 {
            assert!((w[i] - omega[i]).abs() < 1e-7);
        }
        // Clamped on send.
        let c = rate_target(30.0, [0.0, 0.0, 5.0], &l, 1.0).unwrap();
        assert!(c.clamped);
        assert_eq!((c.rates_frd[0], c.thrust), (1.0, 1.0));
        assert!(rate_target(f64::NAN, omega, &l, 1.0).is_none());
        // Refused on receipt.
        let refused = |edit: &dyn Fn(&mut SET_ATTITUDE_TARGET_DATA)| {
            let mut bad = m.clone();
            edit(&mut bad);
            rate_command(&bad, &l, 1.0).unwrap_err()
        };
        use AttitudeTargetTypemask as M;
        assert_eq!(
            refused(&|b| b.type_mask = M::empty()),
            RateRefused::TypeMask
        );
        let mask = M::ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE
            | M::ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE;
        assert_eq!(refused(&|b| b.type_mask = mask), RateRefused::TypeMask);
        assert_eq!(
            refused(&|b| b.body_pitch_rate = f32::NAN),
            RateRefused::NonFinite
        );
        assert_eq!(
            refused(&|b| b.body_roll_rate = 1.5),
            RateRefused::OutOfRange
        );
        assert_eq!(refused(&|b| b.thrust = -0.1), RateRefused::OutOfRange);
        assert_eq!(
            refused(&|b| b.thrust = f32::INFINITY),
            RateRefused::NonFinite
        );
    }

    #[test]
    fn state_messages_carry_the_wall_state() {
        let f = WallFrame::new(1.0);
        let x = WallState {
            y: 0.3,
            z: 1.2,
            y_dot: -0.1,
            z_dot: 0.2,
            beta: 0.5,
            gamma: 0.26,
            beta_dot: 0.3,
            gamma_dot: -0.05,
        };
        let (a, p) = state_messages(&f, &x, 42);
        let (MavMessage::ATTITUDE_QUATERNION(a), MavMessage::LOCAL_POSITION_NED(p)) = (a, p) else {
            panic!("wrong messages");
        };
        let back = wall_state(&f, &a, &p).unwrap();
        for (u, v) in [
            (x.y, back.y),
            (x.z, back.z),
            (x.y_dot, back.y_dot),
            (x.z_dot, back.z_dot),
            (x.beta, back.beta),
            (x.gamma, back.gamma),
            (x.beta_dot, back.beta_dot),
            (x.gamma_dot, back.gamma_dot),
        ] {
            assert!((u - v).abs() < 1e-6, "{u} {v}");
        }
        let mut bad = a.clone();
        bad.q1 = 2.0;
        assert!(wall_state(&f, &bad, &p).is_none());
        let mut bad = p.clone();
        bad.vx = f32::INFINITY;
        assert!(wall_state(&f, &a, &bad).is_none());
    }

    #[test]
    fn px4_heartbeats_say_mode_armed_and_failsafe_and_read_back() {
        let MavMessage::HEARTBEAT(h) = px4_heartbeat(Px4Mode::HOLD, false, false) else {
            panic!()
        };
        assert_eq!(h.custom_mode, 0x0304_0000);
        assert_eq!(h.autopilot, MavAutopilot::MAV_AUTOPILOT_PX4);
        assert!(!h
            .base_mode
            .contains(MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED));
        assert_eq!(h.system_status, MavState::MAV_STATE_STANDBY);
        assert_eq!(px4_status(&h), Some((Px4Mode::HOLD, false)));
        let MavMessage::HEARTBEAT(h) = px4_heartbeat(Px4Mode::OFFBOARD, true, true) else {
            panic!()
        };
        assert_eq!(h.system_status, MavState::MAV_STATE_CRITICAL);
        assert_eq!(px4_status(&h), Some((Px4Mode::OFFBOARD, true)));
        let MavMessage::HEARTBEAT(g) = autopilot_heartbeat(false) else {
            panic!()
        };
        assert_eq!(px4_status(&g), None, "a generic autopilot has no PX4 mode");
    }

    #[test]
    fn statustext_is_cut_at_50_bytes_on_a_character_boundary() {
        let long = "é".repeat(40); // 80 bytes
        let MavMessage::STATUSTEXT(t) = statustext(MavSeverity::MAV_SEVERITY_INFO, &long) else {
            panic!()
        };
        assert_eq!(t.text.to_str().unwrap(), "é".repeat(25));
    }

    #[test]
    fn attitude_gives_the_euler_angles_of_the_state_quaternion() {
        let f = WallFrame::new(1.0);
        let x = WallState {
            beta: 0.4,
            gamma: 0.2,
            ..Default::default()
        };
        let (MavMessage::ATTITUDE(a), (MavMessage::ATTITUDE_QUATERNION(q), _)) =
            (attitude_message(&f, &x, 5), state_messages(&f, &x, 5))
        else {
            panic!()
        };
        // Back to a quaternion from ZYX angles: the same rotation as #31's (up to sign).
        let (r, p, y) = (a.roll / 2.0, a.pitch / 2.0, a.yaw / 2.0);
        let back = [
            r.cos() * p.cos() * y.cos() + r.sin() * p.sin() * y.sin(),
            r.sin() * p.cos() * y.cos() - r.cos() * p.sin() * y.sin(),
            r.cos() * p.sin() * y.cos() + r.sin() * p.cos() * y.sin(),
            r.cos() * p.cos() * y.sin() - r.sin() * p.sin() * y.cos(),
        ];
        let dot: f32 = back
            .iter()
            .zip([q.q1, q.q2, q.q3, q.q4])
            .map(|(a, b)| a * b)
            .sum();
        assert!((dot.abs() - 1.0).abs() < 1e-5, "{back:?} vs {q:?}");
        assert_eq!(a.time_boot_ms, 5);
    }

    #[test]
    fn timesync_gives_round_trip_and_offset() {
        let req = TIMESYNC_DATA {
            tc1: 0,
            ts1: 1_000,
            ..Default::default()
        };
        let MavMessage::TIMESYNC(ans) = timesync_answer(&req, 5_600, 1, 1) else {
            panic!()
        };
        // Sent at 1000, answered at their 5600, back at 1200: rtt 200, their clock is
        // 5600 at our 1100: offset 4500.
        assert_eq!(timesync_result(&ans, 1_200), Some((200, 4_500)));
        assert_eq!(timesync_result(&ans, 900), None);
    }
}
