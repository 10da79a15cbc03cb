//! The `[mavlink]` table: the MAVLink link between the bridge and the autopilot (or the
//! sim-autopilot in HIL): its types, its schema and its reader; the bridge does the I/O.

use std::path::{Path, PathBuf};

use crate::read::{Checker, Section};
use crate::schema::{k, Default as D, Kind, Range as R, SectionSpec};
use crate::ConfigError;

/// Where one end of the MAVLink link is.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum LinkAddress {
    /// `udpin:HOST:PORT`: bind here and answer whoever sent the last datagram.
    UdpIn(String),
    /// `udpout:HOST:PORT`: send to this address (and receive the answers).
    UdpOut(String),
    /// `serial:PATH:BAUD`: a serial port at this baud rate (8N1).
    Serial {
        /// The device, e.g. `/dev/ttyAMA0`.
        path: PathBuf,
        /// Bits per second.
        baud: u32,
    },
    /// `pty:PATH` (sim-autopilot only): create a pseudo-terminal, link its far end at PATH,
    /// and talk over it as the autopilot's UART would; the bridge opens PATH as a serial port.
    Pty(PathBuf),
}

impl LinkAddress {
    /// Parses `udpin:..`, `udpout:..`, `serial:PATH:BAUD` or `pty:PATH`.
    pub fn parse(s: &str) -> Result<Self, String> {
        let (scheme, rest) = s.split_once(':').ok_or_else(|| {
            "expected udpin:HOST:PORT, udpout:HOST:PORT, serial:PATH:BAUD or pty:PATH".to_string()
        })?;
        let host_port = |rest: &str| -> Result<String, String> {
            match rest.rsplit_once(':') {
                Some((host, port)) if !host.is_empty() && port.parse::<u16>().is_ok() => {
                    Ok(rest.to_string())
                }
                _ => Err(format!("expected HOST:PORT after {scheme}:, got {rest:?}")),
            }
        };
        match scheme {
            "udpin" => Ok(LinkAddress::UdpIn(host_port(rest)?)),
            "udpout" => Ok(LinkAddress::UdpOut(host_port(rest)?)),
            "serial" => {
                let (path, baud) = rest
                    .rsplit_once(':')
                    .ok_or_else(|| format!("expected serial:PATH:BAUD, got {s:?}"))?;
                let baud: u32 = baud
                    .parse()
                    .map_err(|_| format!("baud rate {baud:?} is not a number"))?;
                if path.is_empty() || baud == 0 {
                    return Err(format!("expected serial:PATH:BAUD with BAUD > 0, got {s:?}"));
                }
                Ok(LinkAddress::Serial {
                    path: PathBuf::from(path),
                    baud,
                })
            }
            "pty" if !rest.is_empty() => Ok(LinkAddress::Pty(PathBuf::from(rest))),
            _ => Err(format!(
                "unknown link {s:?}: expected udpin:HOST:PORT, udpout:HOST:PORT, serial:PATH:BAUD or pty:PATH"
            )),
        }
    }

    /// Whether only this machine can reach the link: UDP on a loopback address (`127.x`,
    /// `::1`, `localhost`), a serial port (a wire to the autopilot) or a pty. A UDP link on any
    /// other address, or on a host name, is reachable from the network.
    pub fn is_local(&self) -> bool {
        match self {
            LinkAddress::UdpIn(a) | LinkAddress::UdpOut(a) => {
                let host = a.rsplit_once(':').map_or(a.as_str(), |(h, _)| h);
                let host = host.trim_start_matches('[').trim_end_matches(']');
                host == "localhost"
                    || host
                        .parse::<std::net::IpAddr>()
                        .is_ok_and(|ip| ip.is_loopback())
            }
            LinkAddress::Serial { .. } | LinkAddress::Pty(_) => true,
        }
    }

    /// The baud rate of a serial link (`None` for UDP and pty links, which have no budget).
    pub fn baud(&self) -> Option<u32> {
        match self {
            LinkAddress::Serial { baud, .. } => Some(*baud),
            _ => None,
        }
    }
}

impl std::fmt::Display for LinkAddress {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            LinkAddress::UdpIn(a) => write!(f, "udpin:{a}"),
            LinkAddress::UdpOut(a) => write!(f, "udpout:{a}"),
            LinkAddress::Serial { path, baud } => write!(f, "serial:{}:{baud}", path.display()),
            LinkAddress::Pty(p) => write!(f, "pty:{}", p.display()),
        }
    }
}

/// What the bridge sends the autopilot (`mavlink.output`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum OutputMode {
    /// SET_ACTUATOR_CONTROL_TARGET (#139): the controller's thrust and torque, normalised.
    #[default]
    ActuatorControlTarget,
    /// SET_ATTITUDE_TARGET (#82) with body rates and normalised thrust, attitude ignored: the
    /// autopilot's own rate loop makes the torque.
    AttitudeTargetRates,
}

impl OutputMode {
    /// The names `mavlink.output` accepts, in the order of the variants.
    pub const NAMES: &'static [&'static str] =
        &["actuator_control_target", "attitude_target_rates"];

    /// The config's name of the mode.
    pub fn name(self) -> &'static str {
        match self {
            OutputMode::ActuatorControlTarget => Self::NAMES[0],
            OutputMode::AttitudeTargetRates => Self::NAMES[1],
        }
    }
}

/// The sim-autopilot's body-rate loop for SET_ATTITUDE_TARGET (#82), in PX4's units: gains on
/// the normalised torque (-1..1 of `limits.torque_max_nm`) per rad/s of rate error, each for
/// MAVLink's roll, pitch, yaw (about forward, right, down).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RateLoopParams {
    /// The loop's rate \[Hz\] (divides `controller.rate_hz`: one update every few plant steps).
    pub rate_hz: f64,
    /// P (PX4's MC_ROLLRATE_P, ..) per rad/s.
    pub p: [f64; 3],
    /// I (MC_ROLLRATE_I, ..) per rad.
    pub i: [f64; 3],
    /// D on the measured rate (MC_ROLLRATE_D, ..) per rad/s^2.
    pub d: [f64; 3],
    /// Feed-forward of the rate set-point (MC_ROLLRATE_FF, ..) per rad/s.
    pub ff: [f64; 3],
    /// The integrator's limit (MC_RR_INT_LIM, ..), normalised torque.
    pub i_limit: [f64; 3],
}

/// The validated `[mavlink]` table.
#[derive(Debug, Clone, PartialEq)]
pub struct MavlinkParams {
    /// The bridge's end of the link.
    pub bridge_link: LinkAddress,
    /// The sim-autopilot's end (HIL only; a real autopilot is configured on its own, and a
    /// deployment config leaves it out).
    pub autopilot_link: Option<LinkAddress>,
    /// The sim-autopilot's ground-station stream (like PX4's port 14550 beside the offboard
    /// link's 14540): telemetry at tens of Hz and command, parameter and message-request
    /// answers, for MAVSDK, MAVProxy or QGroundControl; `None`: none.
    pub autopilot_gcs_link: Option<LinkAddress>,
    /// The bridge asks for OFFBOARD (and arms) again after the autopilot left it on its own
    /// (a failsafe, a ground station's mode change); false: it leaves the autopilot in HOLD.
    pub reengage_offboard: bool,
    /// The vehicle's MAVLink system id (the autopilot's; the bridge uses it too).
    pub system_id: u8,
    /// The autopilot's component id (1: MAV_COMP_ID_AUTOPILOT1).
    pub autopilot_component_id: u8,
    /// Rate of SET_ACTUATOR_CONTROL_TARGET frames \[Hz\], 2 ..= the controller's rate.
    pub command_rate_hz: f64,
    /// Rate of the (sim-)autopilot's state messages \[Hz\].
    pub state_rate_hz: f64,
    /// No controller command for this long: the bridge sends its own hold \[ns\].
    pub command_timeout_ns: u64,
    /// No autopilot HEARTBEAT for this long: link lost \[ns\].
    pub heartbeat_timeout_ns: u64,
    /// The sim-autopilot's offboard-loss failsafe (like PX4's COM_OF_LOSS_T) \[ns\].
    pub offboard_loss_timeout_ns: u64,
    /// Azimuth of the wall's e2 axis, clockwise from north \[rad\] (the wall frame in NED).
    pub wall_azimuth_rad: f64,
    /// MAVLink 2 signing key file (32 bytes, mode 0600 or stricter), resolved against the
    /// config's directory; `None` only with `insecure_unsigned`.
    pub signing_key_file: Option<PathBuf>,
    /// The link id written into signed frames.
    pub signing_link_id: u8,
    /// Where each end keeps its signing timestamps across restarts (one file per process
    /// in it); `None`: the key file's directory.
    pub signing_state_dir: Option<PathBuf>,
    /// Run without signing: anyone on the link can send commands and states. Must be said
    /// explicitly; the bridge warns about it at start and once a minute.
    pub insecure_unsigned: bool,
    /// Ground-station links (none by default): the bridge forwards the autopilot's
    /// telemetry to each and adds its own status messages.
    pub gcs_links: Vec<LinkAddress>,
    /// The most frames per second of each message id forwarded to a ground station \[Hz\].
    pub gcs_rate_hz: f64,
    /// Frames from a ground station are forwarded to the autopilot (else only counted).
    pub gcs_forward_to_autopilot: bool,
    /// Frames to the ground stations are signed with the link's key, and only frames from
    /// them signed with it are forwarded to the autopilot.
    pub gcs_signed: bool,
    /// What the bridge sends the autopilot.
    pub output: OutputMode,
    /// `attitude_target_rates`: the bridge's rate set-point is the measured rate plus the
    /// commanded angular acceleration over this horizon \[s\], per axis: roll, pitch, yaw
    /// (about forward, right, down), to match each axis of the autopilot's rate loop.
    pub rate_horizon_s: [f64; 3],
    /// The largest body rate set-point \[rad/s\], per axis: the bridge clamps to it (counted),
    /// the sim-autopilot refuses a #82 beyond it.
    pub rate_max_rad_s: f64,
    /// The sim-autopilot's rate loop for #82.
    pub rate_loop: RateLoopParams,
}

impl MavlinkParams {
    /// The directory of the signing state files: `signing_state_dir`, else the key's
    /// directory; `None` when unsigned.
    pub fn signing_state_dir(&self) -> Option<PathBuf> {
        let key = self.signing_key_file.as_ref()?;
        Some(match &self.signing_state_dir {
            Some(d) => d.clone(),
            None => key
                .parent()
                .map_or_else(|| PathBuf::from("."), Path::to_path_buf),
        })
    }
}

/// The period of MAVLink HEARTBEAT messages \[ms\]: 1 Hz, the protocol's convention, which
/// the bridge and the sim-autopilot follow.
pub const HEARTBEAT_PERIOD_MS: f64 = 1000.0;

const LINK_SYNTAX: R = R::Syntax("udpin:HOST:PORT, udpout:HOST:PORT, serial:PATH:BAUD or pty:PATH");

/// `[mavlink]`.
#[rustfmt::skip]
pub const MAVLINK: SectionSpec = SectionSpec {
    name: "mavlink",
    variant: None,
    required: false,
    array: false,
    meaning: "The MAVLink link between the bridge and the autopilot (or the sim-autopilot in \
              HIL); none: no link (gecko sim, gecko run).",
    keys: &[
        k("bridge_link", Kind::Text, "", D::Required, LINK_SYNTAX,
          "The bridge's end of the link (not pty:, which is the sim-autopilot's)."),
        k("autopilot_link", Kind::Text, "", D::Absent, LINK_SYNTAX,
          "The sim-autopilot's end (HIL only; a deployment config leaves it out)."),
        k("autopilot_gcs_link", Kind::Text, "", D::Absent, LINK_SYNTAX,
          "The sim-autopilot's ground-station stream, e.g. udpout:127.0.0.1:14550 (PX4's GCS port \
           beside the offboard link's 14540): HEARTBEAT, SYS_STATUS, ATTITUDE, LOCAL_POSITION_NED at \
           tens of Hz, and answers to commands, parameters and message requests, for MAVSDK, MAVProxy \
           or QGroundControl; unsigned (ground stations do not sign). None: no such stream."),
        k("reengage_offboard", Kind::Bool, "", D::Bool(false), R::Any,
          "Bridge: after the autopilot left OFFBOARD on its own (offboard-loss failsafe, a ground \
           station's mode change) ask for OFFBOARD and arm again; false: leave it in HOLD, as PX4 \
           leaves the decision to the operator."),
        k("system_id", Kind::Int, "", D::Int(1), R::Ints(1, 255),
          "The vehicle's MAVLink system id (the autopilot's; the bridge uses it too); 0 is broadcast."),
        k("autopilot_component_id", Kind::Int, "", D::Int(1), R::Ints(1, 255),
          "The autopilot's component id (1: MAV_COMP_ID_AUTOPILOT1); not 191, the bridge's own."),
        k("command_rate_hz", Kind::Float, "Hz", D::Float(1000.0), R::Closed(2.0, 100_000.0),
          "Rate of SET_ACTUATOR_CONTROL_TARGET (#139) frames; at most controller.rate_hz. \
           The bridge's budget allows 2 % more over time (a late controller's repeat slots, a \
           fast clock) and bursts of three frames."),
        k("state_rate_hz", Kind::Float, "Hz", D::Float(1000.0), R::Closed(2.0, 100_000.0),
          "Rate of the (sim-)autopilot's state, ATTITUDE_QUATERNION (#31) + LOCAL_POSITION_NED \
           (#32); at most controller.rate_hz."),
        k("command_timeout_ms", Kind::Float, "ms", D::Float(20.0), R::Positive,
          "Bridge: no controller command this long -> it sends its own hold."),
        k("heartbeat_timeout_ms", Kind::Float, "ms", D::Float(1500.0), R::Above(HEARTBEAT_PERIOD_MS),
          "Bridge: no autopilot HEARTBEAT this long -> link lost; above the 1 s heartbeat period."),
        k("offboard_loss_timeout_ms", Kind::Float, "ms", D::Float(100.0), R::Positive,
          "Sim-autopilot: no #139 this long -> hold (like PX4's COM_OF_LOSS_T)."),
        k("wall_azimuth_deg", Kind::Float, "deg", D::Float(90.0), R::Any,
          "Azimuth of the wall's e2 axis, clockwise from north (the wall frame in NED)."),
        k("signing_key_file", Kind::Text, "", D::Absent, R::Syntax("a file path, relative to the file that gives it"),
          "MAVLink 2 signing key (32 raw bytes or 64 hex digits; a regular file of the running user, \
           mode 0600 or stricter; `gecko keygen FILE` makes one); none: only with insecure_unsigned."),
        k("signing_link_id", Kind::Int, "", D::Int(1), R::Ints(0, 255), "The link id written into signed frames."),
        k("signing_state_dir", Kind::Text, "", D::Absent, R::Syntax("a directory path, relative to the file that gives it"),
          "Where each end keeps its last sent and accepted signing timestamps across restarts \
           (bridge.signing-state, sim-autopilot.signing-state); none: the key file's directory."),
        k("insecure_unsigned", Kind::Bool, "", D::Bool(false), R::Any,
          "Run the link unsigned: anyone who can reach it can command the drone. Required (true) \
           when there is no signing_key_file, refused beside one in the same file (a file's own \
           choice overrides its base's); only where every link that commands the drone is one \
           this machine alone reaches (UDP on loopback, a serial port, a pty); the bridge warns \
           every minute."),
        k("gcs_links", Kind::Texts, "", D::Empty, R::Syntax("udpin:HOST:PORT, udpout:HOST:PORT or serial:PATH:BAUD, each"),
          "Ground-station links (QGroundControl, MAVProxy), any number: the bridge forwards the \
           autopilot's telemetry to each (rate-limited, gcs_rate_hz) and sends its own HEARTBEAT, \
           SYS_STATUS, STATUSTEXT and NAMED_VALUE_FLOAT as component 191. None may repeat \
           another or use the address of bridge_link or autopilot_link."),
        k("gcs_rate_hz", Kind::Float, "Hz", D::Float(10.0), R::OpenClosed(0.0, 100.0),
          "The most frames per second of each message id forwarded from the autopilot to a \
           ground station (the autopilot's 1 kHz state would flood one)."),
        k("gcs_forward_to_autopilot", Kind::Bool, "", D::Bool(false), R::Any,
          "Forward what a ground station sends to the autopilot (it can then command the \
           drone); false: frames from a ground station are decoded, counted and dropped. On a \
           signed link it needs gcs_signed (else the bridge would sign what anyone sent)."),
        k("gcs_signed", Kind::Bool, "", D::Bool(false), R::Any,
          "Sign the frames to the ground stations with signing_key_file, and forward to the \
           autopilot only ground-station frames signed with it; false: ground-station links \
           are unsigned (telemetry out, nothing in). Needs a signing_key_file."),
        k("output", Kind::Text, "", D::Text("actuator_control_target"), R::OneOf(OutputMode::NAMES),
          "What the bridge sends: SET_ACTUATOR_CONTROL_TARGET (#139, normalised thrust and torque), \
           or SET_ATTITUDE_TARGET (#82) with body rates and normalised thrust, attitude ignored, \
           for the autopilot's own rate loop (PX4 offboard, ArduPilot guided); docs/rates.md."),
        k("rate_horizon_ms", Kind::Floats(3), "ms", D::Floats(&[6.0, 6.0, 6.0]), R::Closed(0.1, 1000.0),
          "attitude_target_rates: per axis (roll, pitch, yaw: about forward, right, down), the \
           rate set-point is the measured body rate plus the commanded angular acceleration (torque \
           through the inertia, gyroscopic term included) over this horizon; matched to the \
           autopilot's rate loop: (J + D tau_max) / (P tau_max) plus the age of the measured rate \
           when the loop acts on it (docs/rates.md)."),
        k("rate_max_dps", Kind::Float, "deg/s", D::Float(360.0), R::OpenClosed(0.0, 3600.0),
          "attitude_target_rates: the largest body rate set-point per axis; the bridge clamps to it \
           (counted as clamped), the sim-autopilot refuses a #82 beyond it."),
        k("rate_loop_hz", Kind::Float, "Hz", D::Float(1000.0), R::Closed(2.0, 100_000.0),
          "Sim-autopilot: the rate of its body-rate loop for #82; divides controller.rate_hz (one \
           update every whole number of plant steps)."),
        k("rate_p", Kind::Floats(3), "", D::Floats(&[4.52, 1.14, 3.732]), R::NonNegative,
          "Sim-autopilot rate loop: P for roll, pitch, yaw (about forward, right, down), normalised \
           torque per rad/s (PX4's MC_ROLLRATE_P, MC_PITCHRATE_P, MC_YAWRATE_P); the default is \
           tuned for the paper's drone: J / (5 ms tau_max) with J = (J3, J2, J1), tau_max 0.5 N m \
           (PX4's own defaults, 0.15, 0.15, 0.2, deliver 3-13 % of the torque here: docs/rates.md)."),
        k("rate_i", Kind::Floats(3), "", D::Floats(&[0.2, 0.2, 0.1]), R::NonNegative,
          "Sim-autopilot rate loop: I, normalised torque per rad (PX4's MC_*RATE_I; default PX4's)."),
        k("rate_d", Kind::Floats(3), "", D::Floats(&[0.0, 0.0, 0.0]), R::NonNegative,
          "Sim-autopilot rate loop: D on the measured rate, normalised torque per rad/s^2 (PX4's \
           MC_*RATE_D); default 0: PX4's 0.003 acts as 0.0015 kg m^2 of extra inertia, half the \
           paper's drone's pitch inertia, and the plant has no noise for it to damp."),
        k("rate_ff", Kind::Floats(3), "", D::Floats(&[0.0, 0.0, 0.0]), R::NonNegative,
          "Sim-autopilot rate loop: feed-forward of the rate set-point, normalised torque per rad/s \
           (PX4's MC_*RATE_FF; default PX4's)."),
        k("rate_i_limit", Kind::Floats(3), "", D::Floats(&[0.3, 0.3, 0.3]), R::Closed(0.0, 1.0),
          "Sim-autopilot rate loop: the integrator's limit, normalised torque (PX4's MC_RR_INT_LIM, \
           MC_PR_INT_LIM, MC_YR_INT_LIM; default PX4's)."),
    ],
};

/// The part of a link that names a place (HOST:PORT or the device path), so that
/// `udpin:H:P` and `udpout:H:P` count as the same address.
fn place(a: &LinkAddress) -> String {
    match a {
        LinkAddress::UdpIn(hp) | LinkAddress::UdpOut(hp) => hp.clone(),
        LinkAddress::Serial { path, .. } | LinkAddress::Pty(path) => path.display().to_string(),
    }
}

/// Reads and checks `gcs_links`: each parses, is not a pty, repeats no other and does not
/// use the autopilot link's address.
fn gcs_links(
    c: &Checker<'_>,
    m: &Section<'_>,
    autopilot: &[&LinkAddress],
) -> Result<Vec<LinkAddress>, ConfigError> {
    let key = m.dotted("gcs_links");
    let mut out: Vec<LinkAddress> = Vec::new();
    for (i, v) in m.strs("gcs_links")?.into_iter().enumerate() {
        let at = format!("{key}[{i}]");
        let a = LinkAddress::parse(v).map_err(|reason| c.fail(&at, format!("{v:?}"), &reason))?;
        if matches!(a, LinkAddress::Pty(_)) {
            return Err(c.fail(
                &at,
                format!("{v:?}"),
                "pty: is the sim-autopilot's; a ground station is udpin:, udpout: or serial:",
            ));
        }
        if let Some(j) = out.iter().position(|o| place(o) == place(&a)) {
            return Err(c.fail(
                &at,
                format!("{v:?}"),
                &format!("repeats the address of {key}[{j}]"),
            ));
        }
        if let Some(l) = autopilot.iter().find(|l| place(l) == place(&a)) {
            return Err(c.fail(
                &at,
                format!("{v:?}"),
                &format!(
                    "uses the address of the autopilot link ({l}): a ground station needs its own"
                ),
            ));
        }
        out.push(a);
    }
    Ok(out)
}

/// Reads the `[mavlink]` table; the limits that depend on other keys are in `checks.rs`.
pub(crate) fn read(c: &Checker<'_>, m: &Section<'_>) -> Result<MavlinkParams, ConfigError> {
    let link = |key: &str| -> Result<Option<LinkAddress>, ConfigError> {
        m.opt_str(key)?
            .map(|v| {
                LinkAddress::parse(v)
                    .map_err(|reason| c.fail(&m.dotted(key), format!("{v:?}"), &reason))
            })
            .transpose()
    };
    let bridge_link =
        link("bridge_link")?.ok_or_else(|| ConfigError::Schema(m.dotted("bridge_link")))?;
    if let LinkAddress::Pty(p) = &bridge_link {
        return Err(c.fail(
            "mavlink.bridge_link",
            format!("\"pty:{}\"", p.display()),
            "pty: is for the sim-autopilot; the bridge opens the pty as serial:PATH:BAUD",
        ));
    }
    let autopilot_component_id: u8 = m.int("autopilot_component_id")?;
    if autopilot_component_id == BRIDGE_COMPONENT_ID {
        return Err(c.fail(
            "mavlink.autopilot_component_id",
            autopilot_component_id,
            "must not be 191 (the bridge's own component id)",
        ));
    }
    let ns = |key: &str| -> Result<u64, ConfigError> { Ok((m.f64(key)? * 1e6) as u64) };
    let path = |key: &str| -> Result<Option<PathBuf>, ConfigError> {
        Ok(m.opt_str(key)?.map(|p| {
            let p = PathBuf::from(p);
            if p.is_absolute() {
                p
            } else {
                c.dir_of(&m.dotted(key)).join(p)
            }
        }))
    };
    let mut signing_key_file = path("signing_key_file")?;
    let mut insecure_unsigned = m.bool("insecure_unsigned")?;
    if signing_key_file.is_some() && insecure_unsigned {
        // A file that extends another may choose the other way: the loaded file's own choice
        // wins over its base's (a test config running a signed base unsigned, or the other
        // way round). Both in one file, or both from bases, contradict each other.
        let own = |key: &str| c.origins.of(&m.dotted(key)) == Some(c.file);
        match (own("signing_key_file"), own("insecure_unsigned")) {
            (false, true) => signing_key_file = None,
            (true, false) => insecure_unsigned = false,
            _ => {}
        }
    }
    match (&signing_key_file, insecure_unsigned) {
        (None, false) => {
            return Err(c.fail(
                "mavlink.signing_key_file",
                "none",
                "the link must be signed: name a key file (`gecko keygen FILE` makes one), or \
                 say `insecure_unsigned = true` to let anyone who reaches the link command the drone",
            ))
        }
        (Some(k), true) => {
            return Err(c.fail(
                "mavlink.insecure_unsigned",
                true,
                &format!(
                    "contradicts signing_key_file = {:?}: give one or the other",
                    k.display().to_string()
                ),
            ))
        }
        _ => {}
    }
    let signing_state_dir = path("signing_state_dir")?;
    let autopilot_link = link("autopilot_link")?;
    let ends: Vec<&LinkAddress> = std::iter::once(&bridge_link)
        .chain(autopilot_link.as_ref())
        .collect();
    let gcs_links = gcs_links(c, m, &ends)?;
    let gcs_signed = m.bool("gcs_signed")?;
    let gcs_forward_to_autopilot = m.bool("gcs_forward_to_autopilot")?;
    if gcs_signed && signing_key_file.is_none() {
        return Err(c.fail(
            "mavlink.gcs_signed",
            true,
            "needs a signing_key_file (the link runs insecure_unsigned)",
        ));
    }
    if gcs_forward_to_autopilot && signing_key_file.is_some() && !gcs_signed {
        return Err(c.fail(
            "mavlink.gcs_forward_to_autopilot",
            true,
            "on a signed link needs gcs_signed = true: the bridge would sign, and the autopilot \
             accept, whatever anyone sent to a ground-station link",
        ));
    }
    let output = match m.str("output")? {
        "attitude_target_rates" => OutputMode::AttitudeTargetRates,
        _ => OutputMode::ActuatorControlTarget,
    };
    let autopilot_gcs_link = link("autopilot_gcs_link")?;
    if let Some(g) = autopilot_gcs_link
        .as_ref()
        .filter(|g| Some(*g) == autopilot_link.as_ref())
    {
        return Err(c.fail(
            "mavlink.autopilot_gcs_link",
            format!("{:?}", g.to_string()),
            "must differ from autopilot_link: the ground-station stream is a link of its own",
        ));
    }
    if insecure_unsigned {
        // Unsigned, whoever reaches a link that commands the drone commands it: only links
        // that this machine alone reaches (a ground-station link commands it only when it is
        // forwarded to the autopilot).
        let commanding = [
            ("mavlink.bridge_link", Some(&bridge_link)),
            ("mavlink.autopilot_link", autopilot_link.as_ref()),
            ("mavlink.autopilot_gcs_link", autopilot_gcs_link.as_ref()),
        ]
        .into_iter()
        .filter_map(|(k, l)| Some((k, l?)))
        .chain(
            gcs_links
                .iter()
                .filter(|_| gcs_forward_to_autopilot)
                .map(|l| ("mavlink.gcs_links", l)),
        );
        for (key, l) in commanding {
            if !l.is_local() {
                return Err(c.fail(
                    key,
                    format!("{:?}", l.to_string()),
                    "is reachable from the network, and insecure_unsigned lets anyone who reaches                      it command the drone: sign the link (signing_key_file), or keep it on                      loopback, a serial port or a pty",
                ));
            }
        }
    }
    Ok(MavlinkParams {
        bridge_link,
        autopilot_link,
        autopilot_gcs_link,
        reengage_offboard: m.bool("reengage_offboard")?,
        system_id: m.int("system_id")?,
        autopilot_component_id,
        command_rate_hz: m.f64("command_rate_hz")?,
        state_rate_hz: m.f64("state_rate_hz")?,
        command_timeout_ns: ns("command_timeout_ms")?,
        heartbeat_timeout_ns: ns("heartbeat_timeout_ms")?,
        offboard_loss_timeout_ns: ns("offboard_loss_timeout_ms")?,
        wall_azimuth_rad: m.f64("wall_azimuth_deg")?.to_radians(),
        signing_key_file,
        signing_link_id: m.int("signing_link_id")?,
        signing_state_dir,
        insecure_unsigned,
        gcs_links,
        gcs_rate_hz: m.f64("gcs_rate_hz")?,
        gcs_forward_to_autopilot,
        gcs_signed,
        output,
        rate_horizon_s: m.f64s("rate_horizon_ms")?.map(|v| v * 1e-3),
        rate_max_rad_s: m.f64("rate_max_dps")?.to_radians(),
        rate_loop: RateLoopParams {
            rate_hz: m.f64("rate_loop_hz")?,
            p: m.f64s("rate_p")?,
            i: m.f64s("rate_i")?,
            d: m.f64s("rate_d")?,
            ff: m.f64s("rate_ff")?,
            i_limit: m.f64s("rate_i_limit")?,
        },
    })
}

/// The horizon per axis (roll, pitch, yaw) \[s\] at which the rate loop of `r` gives back the
/// torque the bridge's set-point carries, for the drone's `inertia` (body axes b1, b2, b3)
/// [kg m^2] and `torque_max` [N m], when the set-point's state is `age_s` old as the loop
/// acts: `(J + D tau_max) / (P tau_max) + age` (docs/rates.md); infinite where P is 0.
pub fn matched_horizon_s(
    r: &RateLoopParams,
    inertia: [f64; 3],
    torque_max: [f64; 3],
    age_s: f64,
) -> [f64; 3] {
    // Roll is about b3, pitch about b2, yaw about -b1.
    let along = |v: [f64; 3]| [v[2], v[1], v[0]];
    let (j, t) = (along(inertia), along(torque_max));
    [0, 1, 2].map(|i| (j[i] + r.d[i] * t[i]) / (r.p[i] * t[i]) + age_s)
}

/// A HIL config's warnings when the bridge sends body rates: the sim-autopilot's rate loop
/// and the bridge's horizon must match per axis within 10 % (one plant step of state age),
/// else the loop gives the drone another torque than the filter chose.
pub(crate) fn horizon_mismatch(
    m: &MavlinkParams,
    inertia: [f64; 3],
    torque_max: [f64; 3],
    dt_s: f64,
) -> Vec<String> {
    if m.output != OutputMode::AttitudeTargetRates || m.autopilot_link.is_none() {
        return Vec::new();
    }
    let matched = matched_horizon_s(&m.rate_loop, inertia, torque_max, dt_s);
    let off = (0..3).any(|i| {
        !matched[i].is_finite() || (m.rate_horizon_s[i] - matched[i]).abs() > 0.1 * matched[i]
    });
    if !off {
        return Vec::new();
    }
    let ms = |v: [f64; 3]| v.map(|s| (s * 1e4).round() / 10.0);
    vec![format!(
        "mavlink.rate_horizon_ms = {:?} does not match the sim-autopilot's rate loop \
         (mavlink.rate_p, rate_d, the inertia and limits.torque_max_nm), which needs {:?}: the \
         loop gives the drone another torque than the filter chose, and the barriers may not \
         hold (docs/rates.md)",
        ms(m.rate_horizon_s),
        ms(matched)
    )]
}

/// The bridge's MAVLink component id: MAV_COMP_ID_ONBOARD_COMPUTER.
pub const BRIDGE_COMPONENT_ID: u8 = 191;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_matched_horizon_is_the_loops_time_constant_plus_the_age() {
        // configs/hil-udp-rates-px4.toml's figures: PX4's default gains on the paper's drone.
        let r = RateLoopParams {
            rate_hz: 1000.0,
            p: [0.15, 0.15, 0.2],
            i: [0.2, 0.2, 0.1],
            d: [0.003, 0.003, 0.0],
            ff: [0.0; 3],
            i_limit: [0.3; 3],
        };
        let t = matched_horizon_s(&r, [0.00933, 0.00285, 0.01130], [0.5; 3], 0.001);
        for (got, want) in t.iter().zip([0.1717, 0.0590, 0.0943]) {
            assert!((got - want).abs() < 1e-4, "{t:?}");
        }
    }

    #[test]
    fn only_loopback_udp_serial_and_pty_links_are_local() {
        for (s, local) in [
            ("udpin:127.0.0.1:14550", true),
            ("udpout:127.0.0.2:14550", true),
            ("udpin:[::1]:14550", true),
            ("udpout:localhost:14550", true),
            ("udpin:0.0.0.0:14550", false),
            ("udpout:192.0.2.7:14550", false),
            ("udpout:[::]:14550", false),
            ("udpout:drone.example:14550", false),
            ("serial:/dev/ttyAMA0:921600", true),
            ("pty:/tmp/gecko/tty", true),
        ] {
            assert_eq!(LinkAddress::parse(s).unwrap().is_local(), local, "{s}");
        }
    }

    #[test]
    fn link_addresses_parse_and_print_back() {
        for s in [
            "udpin:0.0.0.0:14550",
            "udpout:127.0.0.1:14550",
            "serial:/dev/ttyAMA0:921600",
            "pty:/tmp/gecko/tty",
        ] {
            let a = LinkAddress::parse(s).unwrap();
            assert_eq!(a.to_string(), s);
        }
        assert_eq!(
            LinkAddress::parse("serial:/dev/ttyS0:57600")
                .unwrap()
                .baud(),
            Some(57600)
        );
        for bad in [
            "udp:1.2.3.4:5",
            "udpin:14550",
            "udpout:host:notaport",
            "serial:/dev/ttyS0",
            "serial:/dev/ttyS0:fast",
            "serial::9600",
            "pty:",
            "nothing",
        ] {
            assert!(LinkAddress::parse(bad).is_err(), "{bad} parsed");
        }
    }
}
