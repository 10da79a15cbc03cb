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
          "Rate of SET_ACTUATOR_CONTROL_TARGET (#139) frames; at most controller.rate_hz."),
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
           choice overrides its base's); the bridge warns every minute."),
    ],
};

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
    })
}

/// The bridge's MAVLink component id: MAV_COMP_ID_ONBOARD_COMPUTER.
pub const BRIDGE_COMPONENT_ID: u8 = 191;

#[cfg(test)]
mod tests {
    use super::*;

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
