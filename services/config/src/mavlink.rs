//! The `[mavlink]` table: the MAVLink link between the bridge and the autopilot (or the
//! sim-autopilot in HIL). Only the schema and its checks live here; the bridge does the I/O.

use std::path::{Path, PathBuf};

use serde::Deserialize;

use crate::{Checker, ConfigError};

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
    /// The vehicle's MAVLink system id (the autopilot's; the bridge uses it too).
    pub system_id: u8,
    /// The autopilot's component id (1: MAV_COMP_ID_AUTOPILOT1).
    pub autopilot_component_id: u8,
    /// Rate of SET_ACTUATOR_CONTROL_TARGET frames [Hz], 2 ..= the controller's rate.
    pub command_rate_hz: f64,
    /// Rate of the (sim-)autopilot's state messages [Hz].
    pub state_rate_hz: f64,
    /// No controller command for this long: the bridge sends its own hold [ns].
    pub command_timeout_ns: u64,
    /// No autopilot HEARTBEAT for this long: link lost [ns].
    pub heartbeat_timeout_ns: u64,
    /// The sim-autopilot's offboard-loss failsafe (like PX4's COM_OF_LOSS_T) [ns].
    pub offboard_loss_timeout_ns: u64,
    /// Azimuth of the wall's e2 axis, clockwise from north [rad] (the wall frame in NED).
    pub wall_azimuth_rad: f64,
    /// MAVLink 2 signing key file (32 bytes, mode 0600 or stricter), resolved against the
    /// config's directory; `None`: no signing.
    pub signing_key_file: Option<PathBuf>,
    /// The link id written into signed frames.
    pub signing_link_id: u8,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct RawMavlink {
    bridge_link: String,
    #[serde(default)]
    autopilot_link: Option<String>,
    #[serde(default = "one")]
    system_id: u8,
    #[serde(default = "one")]
    autopilot_component_id: u8,
    #[serde(default = "khz")]
    command_rate_hz: f64,
    #[serde(default = "khz")]
    state_rate_hz: f64,
    #[serde(default = "command_timeout")]
    command_timeout_ms: f64,
    #[serde(default = "heartbeat_timeout")]
    heartbeat_timeout_ms: f64,
    #[serde(default = "offboard_loss")]
    offboard_loss_timeout_ms: f64,
    #[serde(default = "azimuth")]
    wall_azimuth_deg: f64,
    #[serde(default)]
    signing_key_file: Option<PathBuf>,
    #[serde(default = "one")]
    signing_link_id: u8,
}

fn one() -> u8 {
    1
}
fn khz() -> f64 {
    1000.0
}
fn command_timeout() -> f64 {
    20.0
}
fn heartbeat_timeout() -> f64 {
    1500.0
}
fn offboard_loss() -> f64 {
    100.0
}
fn azimuth() -> f64 {
    90.0
}

pub(crate) fn validate(
    c: &Checker<'_>,
    r: &RawMavlink,
    controller_rate_hz: f64,
    file: &Path,
) -> Result<MavlinkParams, ConfigError> {
    let link = |key: &str, v: &str| {
        LinkAddress::parse(v).map_err(|reason| c.fail(key, format!("{v:?}"), &reason))
    };
    let bridge_link = link("mavlink.bridge_link", &r.bridge_link)?;
    if matches!(bridge_link, LinkAddress::Pty(_)) {
        return Err(c.fail(
            "mavlink.bridge_link",
            format!("{:?}", r.bridge_link),
            "pty: is for the sim-autopilot; the bridge opens the pty as serial:PATH:BAUD",
        ));
    }
    let autopilot_link = r
        .autopilot_link
        .as_deref()
        .map(|a| link("mavlink.autopilot_link", a))
        .transpose()?;
    let rate = |key: &str, v: f64| -> Result<f64, ConfigError> {
        c.finite(key, v)?;
        if (2.0..=controller_rate_hz).contains(&v) {
            Ok(v)
        } else {
            Err(c.fail(
                key,
                v,
                &format!("must be in [2, {controller_rate_hz}] (at least 2 Hz, at most the controller's rate)"),
            ))
        }
    };
    let command_rate_hz = rate("mavlink.command_rate_hz", r.command_rate_hz)?;
    let state_rate_hz = rate("mavlink.state_rate_hz", r.state_rate_hz)?;
    let ms =
        |key: &str, v: f64| -> Result<u64, ConfigError> { Ok((c.positive(key, v)? * 1e6) as u64) };
    let command_timeout_ns = ms("mavlink.command_timeout_ms", r.command_timeout_ms)?;
    let command_period_ns = (1e9 / command_rate_hz) as u64;
    if command_timeout_ns < 2 * command_period_ns {
        return Err(c.fail(
            "mavlink.command_timeout_ms",
            r.command_timeout_ms,
            &format!(
                "must be at least two command periods ({} ms at {command_rate_hz} Hz)",
                2.0 * 1e3 / command_rate_hz
            ),
        ));
    }
    if r.system_id == 0 {
        return Err(c.fail("mavlink.system_id", 0, "must be 1..=255 (0 is broadcast)"));
    }
    if r.autopilot_component_id == 0 || r.autopilot_component_id == BRIDGE_COMPONENT_ID {
        return Err(c.fail(
            "mavlink.autopilot_component_id",
            r.autopilot_component_id,
            "must be 1..=255 and not 191 (the bridge's own component id)",
        ));
    }
    let signing_key_file = r.signing_key_file.as_ref().map(|p| {
        if p.is_absolute() {
            p.clone()
        } else {
            file.parent().unwrap_or(Path::new(".")).join(p)
        }
    });
    Ok(MavlinkParams {
        bridge_link,
        autopilot_link,
        system_id: r.system_id,
        autopilot_component_id: r.autopilot_component_id,
        command_rate_hz,
        state_rate_hz,
        command_timeout_ns,
        heartbeat_timeout_ns: ms("mavlink.heartbeat_timeout_ms", r.heartbeat_timeout_ms)?,
        offboard_loss_timeout_ns: ms(
            "mavlink.offboard_loss_timeout_ms",
            r.offboard_loss_timeout_ms,
        )?,
        wall_azimuth_rad: c
            .finite("mavlink.wall_azimuth_deg", r.wall_azimuth_deg)?
            .to_radians(),
        signing_key_file,
        signing_link_id: r.signing_link_id,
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
