//! The bridge's and the sim-autopilot's configuration checks: the `[mavlink]` table and the
//! MAVLink 2 signing key.

use gecko_config::{MavlinkParams, Scenario};

/// Why a link cannot be set up.
#[derive(Debug, thiserror::Error)]
pub enum SetupError {
    /// The config has no `[mavlink]` table.
    #[error("{0}: no [mavlink] table: the bridge needs one (see configs/hil-udp.toml)")]
    NoMavlink(String),
    /// The signing key file is unusable.
    #[error("signing key {path}: {reason}")]
    Key {
        /// The file.
        path: String,
        /// Why.
        reason: String,
    },
}

/// Reads a MAVLink 2 signing key: 32 raw bytes, or 64 hex digits (a trailing newline is
/// allowed), from a file that only its owner can read or write (mode 0600 or stricter).
pub fn load_key(path: &std::path::Path) -> Result<[u8; 32], SetupError> {
    use std::os::unix::fs::PermissionsExt;
    let err = |reason: String| SetupError::Key {
        path: path.display().to_string(),
        reason,
    };
    let meta = std::fs::metadata(path).map_err(|e| err(e.to_string()))?;
    let mode = meta.permissions().mode() & 0o777;
    if mode & 0o077 != 0 {
        return Err(err(format!(
            "mode {mode:04o} lets others read or write the key; it must be 0600 or stricter \
             (chmod 600 {})",
            path.display()
        )));
    }
    let bytes = std::fs::read(path).map_err(|e| err(e.to_string()))?;
    if bytes.len() == 32 {
        let mut k = [0u8; 32];
        k.copy_from_slice(&bytes);
        return Ok(k);
    }
    let text = std::str::from_utf8(&bytes)
        .map(str::trim_end)
        .map_err(|_| {
            err(format!(
                "{} bytes: expected 32 raw bytes or 64 hex digits",
                bytes.len()
            ))
        })?;
    if text.len() != 64 || !text.bytes().all(|b| b.is_ascii_hexdigit()) {
        return Err(err(format!(
            "{} bytes: expected 32 raw bytes or 64 hex digits",
            bytes.len()
        )));
    }
    let mut k = [0u8; 32];
    for (i, byte) in k.iter_mut().enumerate() {
        *byte = u8::from_str_radix(&text[2 * i..2 * i + 2], 16).map_err(|e| err(e.to_string()))?;
    }
    Ok(k)
}

/// The `[mavlink]` table of a scenario, or a clear error.
pub fn mavlink_params(s: &Scenario) -> Result<&MavlinkParams, SetupError> {
    s.mavlink
        .as_ref()
        .ok_or_else(|| SetupError::NoMavlink(s.source.display().to_string()))
}
